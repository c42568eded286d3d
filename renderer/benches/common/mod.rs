//! Helpers shared by the renderer's benches: the load line they start with, the median they
//! report, a timed median and the `--name value` flags. (Each bench compiles this module; not
//! every bench uses every helper.)

use std::time::Instant;

/// The first three fields of `/proc/loadavg` (the 1, 5 and 15 minute load averages), empty where
/// it cannot be read.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

/// The median of `v`: the upper of the two middle values for an even count. Panics on an empty
/// `v`.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The median seconds of `reps` calls of `f` (its result kept from being optimised away).
#[allow(dead_code)]
pub fn time<R>(reps: usize, mut f: impl FnMut() -> R) -> f64 {
    median(
        (0..reps)
            .map(|_| {
                let t0 = Instant::now();
                std::hint::black_box(f());
                t0.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// The value after flag `name` on the command line (`--name value`).
#[allow(dead_code)]
pub fn flag(name: &str) -> Option<String> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let i = argv.iter().position(|a| a == name)?;
    argv.get(i + 1).cloned()
}

/// A comma-separated list of numbers after flag `name`, else `default`.
#[allow(dead_code)]
pub fn flag_list(name: &str, default: &[u32]) -> Vec<u32> {
    flag(name)
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| default.to_vec())
}
