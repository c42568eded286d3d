//! Generation rate of the heart phantom, one thread (a 1-thread rayon pool), for 64³, 128³ and
//! 256³ u8 volumes, and whether 128³ meets the live 3D echo rate (25 volumes/s) or needs the
//! cine replay. `cargo bench -p simulator` prints the figures.

use simulator::phantom::{Generator, PhantomKind, PhantomSpec};
use std::time::{Duration, Instant};

/// The live 3D echo rate the 128³ figure is compared against.
const LIVE_RATE: f64 = 25.0;

fn rate(n: u32, threads: usize) -> (f64, Duration) {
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
        let mut frames = 0u32;
        while frames < 3 || start.elapsed() < Duration::from_secs(1) {
            let t = f64::from(frames) / LIVE_RATE;
            std::hint::black_box(generator.generate(t));
            frames += 1;
        }
        (f64::from(frames) / start.elapsed().as_secs_f64(), setup)
    })
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument is a filter we ignore.
    println!("heart phantom, u8, realistic echo (speckle, TGC, shadowing, log compression)");
    println!(
        "{:>6} {:>9} {:>14} {:>14}",
        "size", "threads", "volumes/s", "setup (ms)"
    );
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut live_128 = 0.0;
    for n in [64u32, 128, 256] {
        for th in [1, threads] {
            if th == threads && th == 1 && n != 64 {
                continue;
            }
            let (r, setup) = rate(n, th);
            if n == 128 && th == 1 {
                live_128 = r;
            }
            println!(
                "{:>5}³ {th:>9} {r:>14.2} {:>14.1}",
                n,
                setup.as_secs_f64() * 1e3
            );
        }
    }
    if live_128 >= LIVE_RATE {
        println!("128³ u8 on one thread: {live_128:.1} volumes/s ≥ {LIVE_RATE}: live");
    } else {
        println!(
            "128³ u8 on one thread: {live_128:.1} volumes/s < {LIVE_RATE}: the streamer replays a precomputed cine loop"
        );
    }
}
