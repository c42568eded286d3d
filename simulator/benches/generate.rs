//! Generation rate of the heart phantom, one thread (a 1-thread rayon pool), for 64³, 128³ and
//! 256³ u8 volumes, and whether 128³ meets the live 3D echo rate (25 volumes/s) or needs the
//! cine replay. `cargo bench -p simulator` prints the figures.

use simulator::phantom::{Generator, PhantomKind, PhantomSpec};
use std::time::{Duration, Instant};

/// CPU time of this process (user + system) from `/proc/self/stat`, in seconds; `None` off
/// Linux. With a one-thread pool this is the generation work itself, unaffected by other
/// processes competing for the cores (the wall-clock rate is printed too).
fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

/// The live 3D echo rate the 128³ figure is compared against.
const LIVE_RATE: f64 = 25.0;

fn rate(n: u32, threads: usize) -> (f64, Option<f64>, Duration) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("rayon pool");
    pool.install(|| {
        let spec = PhantomSpec::new(PhantomKind::Heart, [n; 3]);
        let t0 = Instant::now();
        let generator = Generator::new(&spec, 1);
        let setup = t0.elapsed();
        // Warm up, then time at least 1 s (and at least 3 volumes) of distinct phases.
        std::hint::black_box(generator.generate(0.0));
        let start = Instant::now();
        let cpu0 = cpu_seconds();
        let mut frames = 0u32;
        while frames < 3 || start.elapsed() < Duration::from_secs(2) {
            let t = f64::from(frames) / LIVE_RATE;
            std::hint::black_box(generator.generate(t));
            frames += 1;
        }
        let wall = f64::from(frames) / start.elapsed().as_secs_f64();
        let cpu = match (cpu0, cpu_seconds()) {
            (Some(a), Some(b)) if b > a => Some(f64::from(frames) / (b - a)),
            _ => None,
        };
        (wall, cpu, setup)
    })
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument is a filter we ignore.
    println!("heart phantom, u8, realistic echo (speckle, TGC, shadowing, log compression)");
    println!(
        "{:>6} {:>9} {:>16} {:>16} {:>12}",
        "size", "threads", "volumes/s wall", "volumes/CPU-s", "setup (ms)"
    );
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut live_128 = 0.0;
    let mut cpu_128 = None;
    for n in [64u32, 128, 256] {
        for th in [1, threads] {
            if th == threads && th == 1 && n != 64 {
                continue;
            }
            let (r, cpu, setup) = rate(n, th);
            if n == 128 && th == 1 {
                live_128 = r;
                cpu_128 = cpu;
            }
            // CPU time is per process: only meaningful for the one-thread runs.
            let cpu = match cpu {
                Some(c) if th == 1 => format!("{c:.2}"),
                _ => "-".to_string(),
            };
            println!(
                "{:>5}³ {th:>9} {r:>16.2} {cpu:>16} {:>12.1}",
                n,
                setup.as_secs_f64() * 1e3
            );
        }
    }
    println!(
        "(volumes/CPU-s divides by this process's CPU time: with other jobs on the machine it"
    );
    println!(" is the rate one free core would give)");
    if live_128 >= LIVE_RATE {
        println!("128³ u8, one thread, wall clock: {live_128:.1} volumes/s ≥ {LIVE_RATE}: live");
    } else {
        println!(
            "128³ u8, one thread, wall clock: {live_128:.1} volumes/s < {LIVE_RATE}: the streamer's auto mode replays a precomputed cine loop"
        );
    }
    if let Some(c) = cpu_128 {
        let verdict = if c >= LIVE_RATE {
            "live on a free core"
        } else {
            "cine loop even on a free core"
        };
        println!("128³ u8, one thread, per CPU-second: {c:.1} volumes/s: {verdict}");
    }
}
