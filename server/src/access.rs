//! Who may reach the server: which addresses may send volumes (the ingest allow-list, with the
//! stream names each may send), which browser origins may change state, and whether a token may
//! cross the network without TLS.
//!
//! Ingest rules are `CIDR` or `CIDR=PREFIX` (`10.1.0.0/16`, `10.1.4.7/32=cart7-`, `::1/128`): a
//! connection from an address no rule covers is closed at accept and counted
//! (`connections_closed.not_allowed`); a connection covered only by rules with prefixes may send
//! only streams whose names start with one of them, so one sender cannot overwrite another's
//! stream. A message for any other stream is dropped as it arrives (never buffered) and counted
//! server-wide as `stream_not_allowed`. Without a list, a listener on a loopback address admits
//! everyone (only this machine can reach it) and a listener on any other address admits only
//! loopback senders, and says so at start-up.

use std::fmt;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::str::FromStr;
use std::sync::Arc;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// An address block: `a.b.c.d/n`, `v6::/n`, or a single address (`/32`, `/128`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cidr {
    net: IpAddr,
    prefix: u8,
}

impl Cidr {
    /// Whether `ip` is in the block (an IPv4 address seen through an IPv6 socket as
    /// `::ffff:a.b.c.d` counts as the IPv4 address).
    pub fn contains(&self, ip: IpAddr) -> bool {
        match (self.net, ip.to_canonical()) {
            (IpAddr::V4(n), IpAddr::V4(a)) => mask_v4(a, self.prefix) == u32::from(n),
            (IpAddr::V6(n), IpAddr::V6(a)) => mask_v6(a, self.prefix) == u128::from(n),
            _ => false,
        }
    }
}

fn mask_v4(a: Ipv4Addr, prefix: u8) -> u32 {
    let bits = u32::from(a);
    if prefix == 0 {
        0
    } else {
        bits & (u32::MAX << (32 - u32::from(prefix)))
    }
}

fn mask_v6(a: Ipv6Addr, prefix: u8) -> u128 {
    let bits = u128::from(a);
    if prefix == 0 {
        0
    } else {
        bits & (u128::MAX << (128 - u32::from(prefix)))
    }
}

impl FromStr for Cidr {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let t = s.trim();
        let (addr, prefix) = match t.split_once('/') {
            Some((a, p)) => (a, Some(p)),
            None => (t, None),
        };
        let net: IpAddr = addr.parse().map_err(|_| {
            format!("{s:?} is not an address block (e.g. 10.1.0.0/16, fd00::/8, 127.0.0.1)")
        })?;
        let max = if net.is_ipv4() { 32 } else { 128 };
        let prefix = match prefix {
            None => max,
            Some(p) => match p.parse::<u8>() {
                Ok(n) if n <= max => n,
                _ => {
                    return Err(format!(
                        "{s:?}: the prefix length must be a number in [0, {max}]"
                    ));
                }
            },
        };
        let masked = match net {
            IpAddr::V4(a) => IpAddr::V4(Ipv4Addr::from(mask_v4(a, prefix))),
            IpAddr::V6(a) => IpAddr::V6(Ipv6Addr::from(mask_v6(a, prefix))),
        };
        if masked != net {
            return Err(format!(
                "{s:?} has bits set beyond its /{prefix} prefix; the block is {masked}/{prefix}"
            ));
        }
        Ok(Cidr { net, prefix })
    }
}

impl fmt::Display for Cidr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.net, self.prefix)
    }
}

/// One ingest rule: an address block and, optionally, the prefix the names of its streams must
/// start with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IngestRule {
    pub from: Cidr,
    /// `None`: any stream name.
    pub streams: Option<String>,
}

impl FromStr for IngestRule {
    type Err = String;
    /// `CIDR` or `CIDR=PREFIX`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (net, prefix) = match s.split_once('=') {
            Some((n, p)) => (n, Some(p)),
            None => (s, None),
        };
        let from = net.parse()?;
        let streams = match prefix {
            None => None,
            Some(p) if p.is_empty() || p.len() > protocol::native::MAX_STREAM_NAME_LEN => {
                return Err(format!(
                    "{s:?}: the stream prefix after '=' must be 1 to {} bytes",
                    protocol::native::MAX_STREAM_NAME_LEN
                ));
            }
            Some(p) => Some(p.to_owned()),
        };
        Ok(IngestRule { from, streams })
    }
}

impl fmt::Display for IngestRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.streams {
            None => write!(f, "{}", self.from),
            Some(p) => write!(f, "{}={p}", self.from),
        }
    }
}

impl Serialize for IngestRule {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for IngestRule {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?
            .parse()
            .map_err(serde::de::Error::custom)
    }
}

/// The loopback blocks: what a non-loopback ingest listener admits without a list.
pub fn loopback_rules() -> Vec<IngestRule> {
    ["127.0.0.0/8", "::1/128"]
        .iter()
        .filter_map(|s| s.parse().ok())
        .collect()
}

/// The `[access]` table of the config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AccessConfig {
    /// Who may send volumes: `"CIDR"` or `"CIDR=PREFIX"` (only streams named PREFIX…). Absent:
    /// everyone on a loopback listener, loopback senders only on any other address.
    pub ingest_allow: Option<Vec<IngestRule>>,
    /// Browser origins besides the server's own that may change state and open the WebSocket
    /// (`https://host[:port]`), e.g. the public address of a reverse proxy.
    pub allowed_origins: Vec<String>,
    /// Serve a token over plain HTTP off loopback (behind a TLS-terminating proxy on this
    /// machine, or on a network trusted with the token in clear).
    pub insecure_http: bool,
}

impl AccessConfig {
    /// Checks the lists; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.ingest_allow.as_ref().is_some_and(Vec::is_empty) {
            return Err(
                "access.ingest_allow (--ingest-allow) is empty: no sender could connect (leave it \
                 out for the default, or list the senders' addresses)"
                    .into(),
            );
        }
        for o in &self.allowed_origins {
            crate::http::origin::Origin::parse(o)
                .map_err(|e| format!("access.allowed_origins (--allowed-origin): {e}"))?;
        }
        Ok(())
    }
}

/// Command-line flags of [`AccessConfig`], for `#[command(flatten)]` in the server binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct AccessArgs {
    /// Addresses allowed to send volumes, comma-separated or repeated: CIDR (10.1.0.0/16,
    /// 10.1.4.7) or CIDR=PREFIX (that sender may only send streams whose names start with
    /// PREFIX) [default: everyone on a loopback --listen, loopback only on any other].
    #[arg(long, value_name = "CIDR[=PREFIX]", value_delimiter = ',')]
    pub ingest_allow: Vec<IngestRule>,
    /// A browser origin besides the server's own that may change state and open the
    /// WebSocket (https://host[:port]; repeatable), e.g. a reverse proxy's public address.
    #[arg(long, value_name = "ORIGIN")]
    pub allowed_origin: Vec<String>,
    /// Serve the dashboard with a write token over plain HTTP on a non-loopback address (only
    /// behind a TLS-terminating proxy, or on a network trusted with the token in clear).
    #[arg(long)]
    pub insecure_http: bool,
}

impl AccessArgs {
    /// Puts the flags that were given over the config file's values.
    pub fn apply(&self, c: &mut AccessConfig) {
        if !self.ingest_allow.is_empty() {
            c.ingest_allow = Some(self.ingest_allow.clone());
        }
        if !self.allowed_origin.is_empty() {
            c.allowed_origins.clone_from(&self.allowed_origin);
        }
        if self.insecure_http {
            c.insecure_http = true;
        }
    }
}

/// The stream names a connection may send.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum StreamPermit {
    #[default]
    Any,
    /// Names starting with one of these.
    Prefixes(Arc<[String]>),
}

impl StreamPermit {
    pub fn allows(&self, stream: &str) -> bool {
        match self {
            StreamPermit::Any => true,
            StreamPermit::Prefixes(p) => p.iter().any(|p| stream.starts_with(p.as_str())),
        }
    }
}

impl fmt::Display for StreamPermit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StreamPermit::Any => f.write_str("any stream"),
            StreamPermit::Prefixes(p) => write!(f, "streams named {}…", p.join("…, ")),
        }
    }
}

/// The ingest allow-list in force on one listener.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IngestAllow {
    /// `None`: everyone, any stream.
    rules: Option<Vec<IngestRule>>,
}

impl IngestAllow {
    /// The list for a listener bound to `listen`, and the start-up message to print when the
    /// default narrowed it to loopback.
    pub fn for_listener(
        rules: Option<&[IngestRule]>,
        listen: SocketAddr,
    ) -> (IngestAllow, Option<String>) {
        match rules {
            Some(r) => (
                IngestAllow {
                    rules: Some(r.to_vec()),
                },
                None,
            ),
            None if listen.ip().is_loopback() => (IngestAllow { rules: None }, None),
            None => (
                IngestAllow {
                    rules: Some(loopback_rules()),
                },
                Some(format!(
                    "ingest listens on {listen} but admits only loopback senders (127.0.0.0/8, \
                     ::1): pass --ingest-allow CIDR[=PREFIX] (config access.ingest_allow) to \
                     admit the acquisition machines"
                )),
            ),
        }
    }

    /// What a connection from `ip` may send; `None`: it may not connect.
    pub fn check(&self, ip: IpAddr) -> Option<StreamPermit> {
        let Some(rules) = &self.rules else {
            return Some(StreamPermit::Any);
        };
        let mut prefixes = Vec::new();
        let mut any_rule = false;
        for r in rules.iter().filter(|r| r.from.contains(ip)) {
            any_rule = true;
            match &r.streams {
                None => return Some(StreamPermit::Any),
                Some(p) => prefixes.push(p.clone()),
            }
        }
        any_rule.then(|| StreamPermit::Prefixes(prefixes.into()))
    }

    /// The rules in words, for the start-up log.
    pub fn describe(&self) -> String {
        match &self.rules {
            None => "everyone (loopback listener)".into(),
            Some(r) => r
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(", "),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn cidrs_parse_strictly() {
        let c: Cidr = "10.1.0.0/16".parse().unwrap();
        assert!(c.contains(ip("10.1.200.3")));
        assert!(!c.contains(ip("10.2.0.1")));
        assert!(c.contains(ip("::ffff:10.1.0.9")), "IPv4-mapped");
        let one: Cidr = "127.0.0.2".parse().unwrap();
        assert!(one.contains(ip("127.0.0.2")) && !one.contains(ip("127.0.0.1")));
        assert!("0.0.0.0/0".parse::<Cidr>().unwrap().contains(ip("8.8.8.8")));
        let v6: Cidr = "fd00::/8".parse().unwrap();
        assert!(v6.contains(ip("fd12::1")) && !v6.contains(ip("fe80::1")));
        assert!(!v6.contains(ip("10.0.0.1")));
        for (bad, says) in [
            ("10.1.0.1/16", "10.1.0.0/16"),
            ("10.1.0.0/33", "[0, 32]"),
            ("10.1.0.0/x", "[0, 32]"),
            ("fd00::/129", "[0, 128]"),
            ("10.1.0", "not an address block"),
            ("", "not an address block"),
            ("host.example/24", "not an address block"),
        ] {
            let e = bad.parse::<Cidr>().unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn rules_round_trip_and_refuse_bad_prefixes() {
        let r: IngestRule = "10.1.4.7/32=cart7-".parse().unwrap();
        assert_eq!(r.streams.as_deref(), Some("cart7-"));
        assert_eq!(r.to_string(), "10.1.4.7/32=cart7-");
        assert!("10.1.4.7/32=".parse::<IngestRule>().is_err());
        assert!(
            format!("10.0.0.0/8={}", "x".repeat(300))
                .parse::<IngestRule>()
                .is_err()
        );
        let c: AccessConfig =
            toml::from_str("ingest_allow = [\"127.0.0.2/32\", \"::1=a-\"]").unwrap();
        assert_eq!(c.ingest_allow.as_ref().map(Vec::len), Some(2));
        let back: AccessConfig = toml::from_str(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        assert!(toml::from_str::<AccessConfig>("ingest_allow = [\"10.0.0.1/8\"]").is_err());
        let empty: AccessConfig = toml::from_str("ingest_allow = []").unwrap();
        assert!(
            empty
                .validate()
                .unwrap_err()
                .contains("access.ingest_allow")
        );
    }

    #[test]
    fn the_default_is_loopback_only_off_loopback() {
        let lo: SocketAddr = "127.0.0.1:18944".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:18944".parse().unwrap();
        let (a, msg) = IngestAllow::for_listener(None, lo);
        assert!(msg.is_none());
        assert_eq!(a.check(ip("10.0.0.1")), Some(StreamPermit::Any));
        let (a, msg) = IngestAllow::for_listener(None, any);
        assert!(msg.unwrap().contains("--ingest-allow"));
        assert_eq!(a.check(ip("127.0.0.1")), Some(StreamPermit::Any));
        assert_eq!(a.check(ip("::1")), Some(StreamPermit::Any));
        assert_eq!(a.check(ip("10.0.0.1")), None);
    }

    #[test]
    fn prefixes_bind_streams_to_their_senders() {
        let rules: Vec<IngestRule> = ["127.0.0.2=cart-a", "127.0.0.3=cart-b", "127.0.0.3=lab-"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        let (a, _) = IngestAllow::for_listener(Some(&rules), "0.0.0.0:1".parse().unwrap());
        assert_eq!(a.check(ip("127.0.0.1")), None);
        let p2 = a.check(ip("127.0.0.2")).unwrap();
        assert!(p2.allows("cart-a1") && !p2.allows("cart-b1"));
        let p3 = a.check(ip("127.0.0.3")).unwrap();
        assert!(p3.allows("cart-b") && p3.allows("lab-x") && !p3.allows("cart-a"));
        // A rule without a prefix admits any stream from its block.
        let mut open = rules.clone();
        open.push("127.0.0.0/8".parse().unwrap());
        let (a, _) = IngestAllow::for_listener(Some(&open), "0.0.0.0:1".parse().unwrap());
        assert_eq!(a.check(ip("127.0.0.2")), Some(StreamPermit::Any));
    }
}
