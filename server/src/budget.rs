//! The global memory budget: one bound, in bytes, over the message bodies being received and the
//! volumes the server holds (the latest-wins slots, the volume being rendered, the recorder's
//! queues).
//!
//! Per-message and per-stream limits bound what one sender can ask for; this bounds what all of
//! them can ask for together. Ingest asks for a message's memory as soon as its verified header
//! announces its size (`protocol::Announced`), before the codec buffers the body: the buffer
//! beyond the connection's base buffer and, for a volume, the voxels it decodes to. When the
//! budget cannot grant it, the message waits (at most [`MemoryConfig::wait_s`], the connection
//! reads nothing meanwhile, so the sender is slowed by TCP) and is then refused and counted; its
//! bytes are dropped as they arrive, never allocated.
//!
//! A grant is a [`Charge`]; it goes back to the budget when dropped, wherever that happens (a
//! volume replaced in its slot, rendered, written by the recorder). Waiters are woken on every
//! release; a small message never queues behind a large one.
//!
//! Not counted (the stated overhead): each connection's base receive buffer, the renderer's own
//! working memory, encoded frames and thread stacks.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use tokio::sync::Notify;

/// Smallest accepted budget: less could not hold one modest volume and its receive buffer.
pub const MIN_BUDGET_BYTES: u64 = 16 << 20;

/// Share of the machine's memory (or of the cgroup's limit) the default budget takes: the rest
/// is left for the renderer's working memory, frames, the OS and other programs.
pub const AUTO_BUDGET_PERCENT: u64 = 50;

/// Memory assumed when the machine's cannot be read (no `/proc/meminfo`): the default budget is
/// then half of this.
pub const FALLBACK_MACHINE_BYTES: u64 = 4 << 30;

/// Default longest wait of a message for memory (seconds) before it is refused.
pub const DEFAULT_WAIT_S: f64 = 2.0;

/// Longest accepted wait (seconds): a connection waiting reads nothing.
pub const MAX_WAIT_S: f64 = 60.0;

/// How big the budget is: sized from the machine at start-up, or a number of bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BudgetSetting {
    /// [`AUTO_BUDGET_PERCENT`] of the machine's memory or of the cgroup's limit, if lower.
    #[default]
    Auto,
    Bytes(u64),
}

impl BudgetSetting {
    /// The budget in bytes, and in words where it came from (for the start-up log).
    pub fn resolve(self) -> (u64, String) {
        match self {
            BudgetSetting::Bytes(b) => (b, "configured".to_owned()),
            BudgetSetting::Auto => {
                let (machine, source) = machine_memory().unwrap_or((
                    FALLBACK_MACHINE_BYTES,
                    "assumed: the machine's memory could not be read",
                ));
                let b = (machine / 100 * AUTO_BUDGET_PERCENT).max(MIN_BUDGET_BYTES);
                (
                    b,
                    format!(
                        "auto: {AUTO_BUDGET_PERCENT} % of {} ({source})",
                        format_bytes(machine)
                    ),
                )
            }
        }
    }
}

/// `1.5 GiB`-style text for logs and errors.
pub fn format_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

impl FromStr for BudgetSetting {
    type Err = String;
    /// `auto`, a byte count (`268435456`) or a binary size (`256MiB`, `4GiB`, `1TiB`).
    fn from_str(s: &str) -> Result<Self, String> {
        let t = s.trim();
        if t.eq_ignore_ascii_case("auto") {
            return Ok(BudgetSetting::Auto);
        }
        let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
        let (num, unit) = t.split_at(split);
        let shift = match unit.trim().to_ascii_lowercase().as_str() {
            "" | "b" => 0,
            "kib" => 10,
            "mib" => 20,
            "gib" => 30,
            "tib" => 40,
            _ => {
                return Err(format!(
                    "{s:?}: expected `auto`, a byte count or a size in KiB, MiB, GiB or TiB \
                     (e.g. 4GiB)"
                ));
            }
        };
        let n: u64 = num
            .parse()
            .map_err(|_| format!("{s:?}: expected `auto`, a byte count or a size such as 4GiB"))?;
        n.checked_mul(1u64 << shift)
            .map(BudgetSetting::Bytes)
            .ok_or_else(|| format!("{s:?} does not fit in 64 bits"))
    }
}

impl fmt::Display for BudgetSetting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BudgetSetting::Auto => f.write_str("auto"),
            BudgetSetting::Bytes(b) => write!(f, "{b}"),
        }
    }
}

impl Serialize for BudgetSetting {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            BudgetSetting::Auto => s.serialize_str("auto"),
            BudgetSetting::Bytes(b) => s.serialize_u64(*b),
        }
    }
}

impl<'de> Deserialize<'de> for BudgetSetting {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Int(u64),
            Text(String),
        }
        match Raw::deserialize(d)? {
            Raw::Int(b) => Ok(BudgetSetting::Bytes(b)),
            Raw::Text(t) => t.parse().map_err(serde::de::Error::custom),
        }
    }
}

/// The `[memory]` table of the config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MemoryConfig {
    /// Bytes of message bodies being received and volumes held, all connections and streams
    /// together: `auto` (half the machine's memory, or of the cgroup's limit), a byte count or
    /// a size such as "8GiB".
    pub budget: BudgetSetting,
    /// Longest a message waits for memory before it is refused and counted (seconds; 0 refuses
    /// at once).
    pub wait_s: f64,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        MemoryConfig {
            budget: BudgetSetting::Auto,
            wait_s: DEFAULT_WAIT_S,
        }
    }
}

impl MemoryConfig {
    /// Checks the ranges; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if let BudgetSetting::Bytes(b) = self.budget
            && b < MIN_BUDGET_BYTES
        {
            return Err(format!(
                "memory.budget (--memory-budget) = {b} must be at least {MIN_BUDGET_BYTES} bytes ({})",
                format_bytes(MIN_BUDGET_BYTES)
            ));
        }
        if !(0.0..=MAX_WAIT_S).contains(&self.wait_s) {
            return Err(format!(
                "memory.wait_s (--memory-wait) = {} must be in [0, {MAX_WAIT_S}] seconds",
                self.wait_s
            ));
        }
        Ok(())
    }
}

/// Command-line flags of the memory budget, for `#[command(flatten)]` in the server binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct MemoryArgs {
    /// Memory budget over message bodies being received and volumes held, all connections
    /// together: `auto`, bytes, or a size such as 8GiB. A message that does not fit waits
    /// (--memory-wait) and is then refused and counted [default: auto = half the machine's
    /// memory or of the cgroup's limit].
    #[arg(long, value_name = "BYTES")]
    pub memory_budget: Option<BudgetSetting>,
    /// Longest a message waits for memory before it is refused (seconds; 0: refuse at once)
    /// [default: 2].
    #[arg(long, value_name = "SECONDS")]
    pub memory_wait: Option<f64>,
}

impl MemoryArgs {
    /// Puts the flags that were given over the config file's values.
    pub fn apply(&self, c: &mut MemoryConfig) {
        crate::set_given!(c.budget, self.memory_budget);
        crate::set_given!(c.wait_s, self.memory_wait);
    }
}

/// The value of the `/proc` field `name` (`MemTotal:` in `/proc/meminfo`, `VmRSS:` in
/// `/proc/self/status`: a line `Name:   123 kB`), in KiB.
pub fn proc_kib_field(text: &str, name: &str) -> Option<u64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// The machine's memory, bytes, and where the figure came from: the lower of `MemTotal` and the
/// process's cgroup limit (v2 `memory.max`, v1 `memory.limit_in_bytes`). `None` off Linux.
pub fn machine_memory() -> Option<(u64, &'static str)> {
    let total = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| proc_kib_field(&t, "MemTotal:")?.checked_mul(1024))?;
    let cgroup = [
        "/sys/fs/cgroup/memory.max",
        "/sys/fs/cgroup/memory/memory.limit_in_bytes",
    ]
    .iter()
    .filter_map(|p| std::fs::read_to_string(p).ok())
    .filter_map(|t| t.trim().parse::<u64>().ok())
    .min();
    match cgroup {
        Some(c) if c < total => Some((c, "the cgroup's memory limit")),
        _ => Some((total, "MemTotal")),
    }
}

/// What a [`Charge`] holds memory for (two gauges in `/metrics`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Use {
    /// A message's receive buffer beyond the connection's base buffer.
    Receiving,
    /// Voxels of a decoded volume: in a slot, being rendered, or queued for the recorder.
    Volumes,
    /// Volumes and linear images the review's cine rings keep after their frame, granted only
    /// within [`REVIEW_SHARE`] of the budget.
    Review,
}

/// The largest share of the budget the cine rings' volumes may hold together: the rest stays
/// for ingest, so that review never makes a live message wait.
pub const REVIEW_SHARE: f64 = 0.5;

/// Why memory was not granted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// More than the whole budget: it could never fit.
    LargerThanBudget,
    /// It did not fit within the wait.
    WaitTimeout,
    /// It did not fit now, and the caller does not wait (recording copies, in-process offers).
    NoRoom,
}

impl Refusal {
    /// The counter's label.
    pub fn key(self) -> &'static str {
        match self {
            Refusal::LargerThanBudget => "larger_than_budget",
            Refusal::WaitTimeout => "wait_timeout",
            Refusal::NoRoom => "no_room",
        }
    }
}

/// The budget's numbers, for `/api/status` and `/metrics`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MemoryStatus {
    pub budget_bytes: u64,
    /// Granted now: `receiving_bytes + volumes_bytes`.
    pub used_bytes: u64,
    pub receiving_bytes: u64,
    pub volumes_bytes: u64,
    /// Held by the review's cine rings (at most [`REVIEW_SHARE`] of the budget).
    pub review_bytes: u64,
    /// The most ever granted at once.
    pub peak_bytes: u64,
    pub granted_total: u64,
    /// Grants that had to wait for memory (they may still have been refused).
    pub waits_total: u64,
    pub waited_seconds_total: f64,
    /// Requests refused, by why (`larger_than_budget`, `wait_timeout`, `no_room`).
    pub refused_total: BTreeMap<String, u64>,
}

#[derive(Debug, Default)]
struct Tally {
    receiving: u64,
    volumes: u64,
    review: u64,
    peak: u64,
    granted: u64,
    waits: u64,
    waited_s: f64,
    refused: BTreeMap<&'static str, u64>,
}

impl Tally {
    fn used(&self) -> u64 {
        self.receiving + self.volumes + self.review
    }

    fn slot(&mut self, u: Use) -> &mut u64 {
        match u {
            Use::Receiving => &mut self.receiving,
            Use::Volumes => &mut self.volumes,
            Use::Review => &mut self.review,
        }
    }
}

/// The budget, shared by every connection, the registry, the render thread and the recorders.
#[derive(Debug)]
pub struct MemoryBudget {
    limit: u64,
    wait: Duration,
    tally: Mutex<Tally>,
    released: Notify,
}

impl MemoryBudget {
    pub fn new(limit: u64, wait: Duration) -> Arc<MemoryBudget> {
        Arc::new(MemoryBudget {
            limit,
            wait,
            tally: Mutex::new(Tally::default()),
            released: Notify::new(),
        })
    }

    /// The budget a config asks for, and in words where its size came from.
    pub fn from_config(c: &MemoryConfig) -> (Arc<MemoryBudget>, String) {
        let (limit, source) = c.budget.resolve();
        (
            MemoryBudget::new(limit, Duration::from_secs_f64(c.wait_s)),
            source,
        )
    }

    pub fn limit(&self) -> u64 {
        self.limit
    }

    fn lock(&self) -> MutexGuard<'_, Tally> {
        // Counters only; a panic elsewhere cannot leave them unsafe to read.
        self.tally.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Grants `bytes` if they fit now.
    fn take(self: &Arc<Self>, bytes: u64, what: Use) -> Option<Charge> {
        self.take_within(bytes, what, self.limit)
    }

    /// Grants `bytes` if everything granted then stays within `cap`.
    fn take_within(self: &Arc<Self>, bytes: u64, what: Use, cap: u64) -> Option<Charge> {
        let mut t = self.lock();
        if t.used().checked_add(bytes)? > cap {
            return None;
        }
        *t.slot(what) += bytes;
        t.peak = t.peak.max(t.used());
        t.granted += 1;
        Some(Charge {
            budget: self.clone(),
            bytes,
            what,
        })
    }

    fn refuse(&self, why: Refusal) -> Refusal {
        *self.lock().refused.entry(why.key()).or_default() += 1;
        why
    }

    /// Grants `bytes` of the review's share now, if everything granted then stays within
    /// [`REVIEW_SHARE`] of the budget; `None` otherwise (not a refusal: the review keeps the
    /// frame's images without its volume, and counts that itself).
    pub fn try_charge_review(self: &Arc<Self>, bytes: u64) -> Option<Charge> {
        let cap = (self.limit as f64 * REVIEW_SHARE) as u64;
        self.take_within(bytes, Use::Review, cap)
    }

    /// Grants `bytes` now or refuses ([`Refusal::NoRoom`]), counted.
    pub fn try_charge(self: &Arc<Self>, bytes: u64, what: Use) -> Result<Charge, Refusal> {
        if bytes > self.limit {
            return Err(self.refuse(Refusal::LargerThanBudget));
        }
        self.take(bytes, what)
            .ok_or_else(|| self.refuse(Refusal::NoRoom))
    }

    /// Grants `bytes`, waiting for releases at most the configured wait; refusals are counted.
    pub async fn charge(self: &Arc<Self>, bytes: u64, what: Use) -> Result<Charge, Refusal> {
        if bytes > self.limit {
            return Err(self.refuse(Refusal::LargerThanBudget));
        }
        if let Some(c) = self.take(bytes, what) {
            return Ok(c);
        }
        let t0 = Instant::now();
        let deadline = tokio::time::Instant::now() + self.wait;
        let granted = loop {
            // Registered before the check, so a release between the check and the wait wakes it.
            let released = self.released.notified();
            tokio::pin!(released);
            released.as_mut().enable();
            if let Some(c) = self.take(bytes, what) {
                break Some(c);
            }
            if tokio::time::timeout_at(deadline, released).await.is_err() {
                break self.take(bytes, what);
            }
        };
        {
            let mut t = self.lock();
            t.waits += 1;
            t.waited_s += t0.elapsed().as_secs_f64();
        }
        granted.ok_or_else(|| self.refuse(Refusal::WaitTimeout))
    }

    fn release(&self, bytes: u64, what: Use) {
        if bytes == 0 {
            return;
        }
        {
            let mut t = self.lock();
            let s = t.slot(what);
            *s = s.saturating_sub(bytes);
        }
        self.released.notify_waiters();
    }

    pub fn status(&self) -> MemoryStatus {
        let t = self.lock();
        MemoryStatus {
            budget_bytes: self.limit,
            used_bytes: t.used(),
            receiving_bytes: t.receiving,
            volumes_bytes: t.volumes,
            review_bytes: t.review,
            peak_bytes: t.peak,
            granted_total: t.granted,
            waits_total: t.waits,
            waited_seconds_total: t.waited_s,
            refused_total: t
                .refused
                .iter()
                .map(|(k, v)| ((*k).to_owned(), *v))
                .collect(),
        }
    }
}

/// Memory granted by the budget; given back when dropped.
#[derive(Debug)]
pub struct Charge {
    budget: Arc<MemoryBudget>,
    bytes: u64,
    what: Use,
}

impl Charge {
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Gives back what is held beyond `bytes` (a volume smaller than its bound).
    pub fn shrink_to(&mut self, bytes: u64) {
        if bytes < self.bytes {
            self.budget.release(self.bytes - bytes, self.what);
            self.bytes = bytes;
        }
    }

    /// Moves `bytes` of this charge (at most all of it) into a new charge for `what`.
    pub fn split(&mut self, bytes: u64, what: Use) -> Charge {
        let bytes = bytes.min(self.bytes);
        self.bytes -= bytes;
        if what != self.what {
            let mut t = self.budget.lock();
            *t.slot(self.what) -= bytes;
            *t.slot(what) += bytes;
        }
        Charge {
            budget: self.budget.clone(),
            bytes,
            what,
        }
    }
}

impl Drop for Charge {
    fn drop(&mut self) {
        self.budget.release(self.bytes, self.what);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proc_fields_are_read_in_kib() {
        let meminfo = "MemTotal:       24587532 kB\nMemFree:         1234 kB\n";
        assert_eq!(proc_kib_field(meminfo, "MemTotal:"), Some(24_587_532));
        assert_eq!(proc_kib_field(meminfo, "MemFree:"), Some(1234));
        assert_eq!(proc_kib_field(meminfo, "MemAvailable:"), None);
        assert_eq!(proc_kib_field("VmRSS:\tgarbage kB\n", "VmRSS:"), None);
    }

    #[test]
    fn settings_parse_and_print() {
        assert_eq!("auto".parse(), Ok(BudgetSetting::Auto));
        assert_eq!("123".parse(), Ok(BudgetSetting::Bytes(123)));
        assert_eq!("256MiB".parse(), Ok(BudgetSetting::Bytes(256 << 20)));
        assert_eq!(" 4 GiB".parse(), Ok(BudgetSetting::Bytes(4 << 30)));
        for bad in ["", "-1", "4GB", "1.5GiB", "lots", "99999999999TiB"] {
            assert!(bad.parse::<BudgetSetting>().is_err(), "{bad:?} accepted");
        }
        let c: MemoryConfig = toml::from_str("budget = \"8GiB\"\nwait_s = 0.5").unwrap();
        assert_eq!(c.budget, BudgetSetting::Bytes(8 << 30));
        let c: MemoryConfig = toml::from_str("budget = 33554432").unwrap();
        assert_eq!(c.budget, BudgetSetting::Bytes(32 << 20));
        let back: MemoryConfig = toml::from_str(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        assert!(toml::from_str::<MemoryConfig>("budget = \"much\"").is_err());
        assert_eq!(format_bytes(1536 << 20), "1.5 GiB");
    }

    #[test]
    fn ranges_name_the_key() {
        MemoryConfig::default().validate().unwrap();
        let small = MemoryConfig {
            budget: BudgetSetting::Bytes(1 << 20),
            ..MemoryConfig::default()
        };
        assert!(small.validate().unwrap_err().contains("memory.budget"));
        for w in [-1.0, 61.0, f64::NAN] {
            let c = MemoryConfig {
                wait_s: w,
                ..MemoryConfig::default()
            };
            assert!(c.validate().unwrap_err().contains("memory.wait_s"), "{w}");
        }
    }

    #[test]
    fn auto_is_half_the_machine() {
        let (b, source) = BudgetSetting::Auto.resolve();
        assert!(b >= MIN_BUDGET_BYTES);
        if let Some((machine, _)) = machine_memory() {
            assert_eq!(
                b,
                (machine / 100 * AUTO_BUDGET_PERCENT).max(MIN_BUDGET_BYTES)
            );
        }
        assert!(source.starts_with("auto"), "{source}");
    }

    #[test]
    fn the_review_gets_at_most_its_share_and_never_refuses_ingest() {
        let b = MemoryBudget::new(1000, Duration::ZERO);
        let r1 = b.try_charge_review(300).expect("within the review's share");
        assert!(b.try_charge_review(300).is_none(), "600 > half of 1000");
        assert_eq!(b.status().review_bytes, 300);
        // Ingest still has the rest of the budget.
        let v = b
            .try_charge(700, Use::Volumes)
            .expect("ingest gets the rest");
        assert!(
            b.try_charge_review(1).is_none(),
            "no review share when the budget is busy"
        );
        assert_eq!(b.status().used_bytes, 1000);
        drop(r1);
        drop(v);
        assert_eq!(b.status().used_bytes, 0);
        assert!(
            b.status().refused_total.is_empty(),
            "review misses are not refusals"
        );
    }

    #[test]
    fn charges_are_bounded_released_on_drop_and_counted() {
        let b = MemoryBudget::new(100, Duration::ZERO);
        let a = b.try_charge(60, Use::Volumes).unwrap();
        assert_eq!(
            b.try_charge(50, Use::Receiving).unwrap_err(),
            Refusal::NoRoom
        );
        assert_eq!(
            b.try_charge(101, Use::Receiving).unwrap_err(),
            Refusal::LargerThanBudget
        );
        let mut c = b.try_charge(40, Use::Receiving).unwrap();
        let st = b.status();
        assert_eq!(
            (
                st.used_bytes,
                st.volumes_bytes,
                st.receiving_bytes,
                st.peak_bytes
            ),
            (100, 60, 40, 100)
        );
        let v = c.split(30, Use::Volumes);
        assert_eq!((c.bytes(), v.bytes()), (10, 30));
        assert_eq!(b.status().volumes_bytes, 90);
        drop(a);
        drop(c);
        let mut v = v;
        v.shrink_to(5);
        let st = b.status();
        assert_eq!(
            (st.used_bytes, st.volumes_bytes, st.receiving_bytes),
            (5, 5, 0)
        );
        drop(v);
        let st = b.status();
        assert_eq!(
            (st.used_bytes, st.peak_bytes, st.granted_total),
            (0, 100, 2)
        );
        assert_eq!(st.refused_total.get("no_room"), Some(&1));
        assert_eq!(st.refused_total.get("larger_than_budget"), Some(&1));
    }

    #[tokio::test(start_paused = true)]
    async fn a_waiting_charge_gets_released_memory_or_times_out() {
        let b = MemoryBudget::new(100, Duration::from_secs(2));
        let held = b.try_charge(80, Use::Volumes).unwrap();
        // Released after 1 s of the 2 s wait: granted.
        let waiter = tokio::spawn({
            let b = b.clone();
            async move { b.charge(50, Use::Receiving).await.map(|c| c.bytes()) }
        });
        tokio::time::sleep(Duration::from_secs(1)).await;
        assert!(!waiter.is_finished());
        drop(held);
        assert_eq!(waiter.await.unwrap(), Ok(50));
        // Nothing released: refused after the wait, counted.
        let _held = b.try_charge(90, Use::Volumes).unwrap();
        let t0 = tokio::time::Instant::now();
        assert_eq!(
            b.charge(20, Use::Receiving).await.unwrap_err(),
            Refusal::WaitTimeout
        );
        assert_eq!(t0.elapsed(), Duration::from_secs(2));
        // A small request passes while a large one waits.
        let big = tokio::spawn({
            let b = b.clone();
            async move { b.charge(50, Use::Receiving).await.is_ok() }
        });
        tokio::task::yield_now().await;
        assert!(b.charge(10, Use::Receiving).await.is_ok());
        assert!(!big.await.unwrap());
        let st = b.status();
        assert_eq!(st.waits_total, 3);
        assert_eq!(st.refused_total.get("wait_timeout"), Some(&2));
        assert!(st.peak_bytes <= 100);
    }
}
