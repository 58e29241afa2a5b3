//! The websocket load benchmark (not a test: `#[ignore]`d). Run it with
//! `cargo test --release -p dw-tests --test explorer_load -- --ignored --nocapture`;
//! DW_BENCH_CLIENTS, DW_BENCH_FRAMES, DW_BENCH_BRANCHES, DW_BENCH_WORKERS and
//! DW_BENCH_SUPERSAMPLE change its size; DW_BENCH_GENERATOR=tiny benchmarks the tiny random
//! world model instead of the ground truth. `drivingworld::load_bench` is the same code.

use drivingworld::{load_bench_blocking, LoadBenchOptions};
use std::time::Duration;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[test]
#[ignore = "a benchmark: prints numbers"]
fn load_bench() {
    let o = LoadBenchOptions {
        clients: env("DW_BENCH_CLIENTS", 8),
        frames: env("DW_BENCH_FRAMES", 40),
        branches: env("DW_BENCH_BRANCHES", 1),
        workers: env("DW_BENCH_WORKERS", 2),
        supersample: env("DW_BENCH_SUPERSAMPLE", 2) as u32,
        timeout: Duration::from_secs(300),
        generator: std::env::var("DW_BENCH_GENERATOR").ok(),
        ..LoadBenchOptions::default()
    };
    let r = load_bench_blocking(o).unwrap();
    println!("{r}");
    println!("{}", serde_json::to_string(&r).unwrap());
    assert!(r.per_client.iter().all(|c| c.status == "complete"), "{r}");
}
