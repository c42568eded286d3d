//! The short (CI) version of the memory-budget stress (`tests::stress::memory`): 12 senders push
//! 6 MiB OpenIGTLink images at once against a 64 MiB budget beside a clean control stream. The
//! server's budget is never exceeded, resident memory grows by less than the budget plus the
//! stated overhead, every message is received or refused and counted, and the control stream is
//! served. Alone in its file: it measures the process's resident memory.
//!
//! The long version: `cargo run --release -p tests --bin stress -- --scenario memory-budget`.

use tests::stress::memory::{MemoryStressConfig, run};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_large_senders_stay_within_the_memory_budget() {
    let r = run(&MemoryStressConfig::short())
        .await
        .expect("the stress ran");
    println!("{}", r.text());
    assert!(r.passed(), "{}", r.text());
}
