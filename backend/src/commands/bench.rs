//! `drivingworld bench`: numbers for rendering and dataset reading. Benchmarks print
//! measurements; they never assert timings.

use crate::cli::BenchArgs;
use anyhow::{bail, Result};
use dw_world::{policy, Camera, Renderer, World};
use rand::SeedableRng;
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Serialize)]
struct RenderBench {
    height: u32,
    width: u32,
    supersample: u32,
    frames: usize,
    /// One thread.
    frames_per_s_1_thread: f64,
    /// All worker threads, one frame each at a time.
    frames_per_s_all_threads: f64,
    threads: usize,
    world_build_ms: f64,
}

pub fn run(a: BenchArgs) -> Result<()> {
    let what: Vec<&str> = a.what.split(',').map(str::trim).collect();
    let known = ["all", "render", "data"];
    if let Some(w) = what.iter().find(|w| !known.contains(w)) {
        bail!("unknown benchmark `{w}`; choose from {}", known.join(", "));
    }
    if a.frames == 0 {
        bail!("--frames must be at least 1");
    }
    let all = what.contains(&"all");
    let mut report = serde_json::Map::new();
    if all || what.contains(&"render") {
        let mut rows = Vec::new();
        for (h, w, ss) in [(64, 128, 1), (64, 128, 2), (128, 256, 2)] {
            rows.push(bench_render(h, w, ss, a.frames)?);
        }
        if !a.json {
            println!("render (world seed 0, the data policy's poses):");
            for r in &rows {
                println!(
                    "  {}x{} ss{}: {:.1} frames/s on 1 thread, {:.1} frames/s on {} threads (world built in {:.0} ms)",
                    r.height, r.width, r.supersample, r.frames_per_s_1_thread, r.frames_per_s_all_threads, r.threads, r.world_build_ms
                );
            }
        }
        report.insert("render".into(), serde_json::to_value(rows)?);
    }
    if all || what.contains(&"data") {
        let v = super::data::bench_read(a.data.as_deref(), !a.json)?;
        report.insert("data".into(), v);
    }
    if a.json {
        super::print_json(&report)?;
    }
    Ok(())
}

fn bench_render(height: u32, width: u32, supersample: u32, frames: usize) -> Result<RenderBench> {
    let t0 = Instant::now();
    let world = World::generate(0);
    let world_build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let spec = policy::DriveSpec { frames, fps: dw_world::FPS, start_time: 0.0 };
    let drive = policy::drive(&world, &spec, &mut rng)?;
    let cam = Camera { supersample, ..Camera::with_size(height, width) };
    let r = Renderer::new(&world, cam)?;
    let t = Instant::now();
    for (k, p) in drive.poses.iter().enumerate() {
        std::hint::black_box(r.render(p, k as f64 / dw_world::FPS));
    }
    let one = frames as f64 / t.elapsed().as_secs_f64();
    let t = Instant::now();
    drive.poses.par_iter().enumerate().for_each(|(k, p)| {
        std::hint::black_box(r.render(p, k as f64 / dw_world::FPS));
    });
    let many = frames as f64 / t.elapsed().as_secs_f64();
    Ok(RenderBench {
        height,
        width,
        supersample,
        frames,
        frames_per_s_1_thread: one,
        frames_per_s_all_threads: many,
        threads: rayon::current_num_threads(),
        world_build_ms,
    })
}
