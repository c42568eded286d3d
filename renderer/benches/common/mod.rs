//! Helpers shared by the renderer's benches: the load line they start with and the median they
//! report.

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
