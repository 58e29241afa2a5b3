//! Throughput of the two feature extractors (preprocessing included) on synthetic frames.
//!
//! `cargo run --release -p dw-metrics --example metrics_bench -- --threads 1`
//!
//! Threads: candle's CPU kernels use rayon's global pool and gemm's own threads, both
//! sized from `RAYON_NUM_THREADS`, which this sets before any work starts.

use anyhow::Result;
use candle_core::Device;
use dw_metrics::{i3d::I3d, inception::InceptionV3, setup};
use image::RgbImage;
use std::time::Instant;

struct Args {
    /// worker threads (RAYON_NUM_THREADS)
    threads: usize,
    /// Inception frames (64x128, as the bundled data) per run
    frames: usize,
    /// I3D clips (16 frames of 64x128) per run
    clips: usize,
    /// batch sizes for the two networks
    batch_frames: usize,
    batch_clips: usize,
}

fn parse() -> Result<Args> {
    let mut a = Args { threads: 2, frames: 16, clips: 2, batch_frames: 8, batch_clips: 1 };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let v: usize = it.next().ok_or_else(|| anyhow::anyhow!("{k} needs a value"))?.parse()?;
        match k.as_str() {
            "--threads" => a.threads = v,
            "--frames" => a.frames = v,
            "--clips" => a.clips = v,
            "--batch-frames" => a.batch_frames = v,
            "--batch-clips" => a.batch_clips = v,
            other => anyhow::bail!("unknown flag {other}"),
        }
    }
    Ok(a)
}

fn frame(seed: u32) -> RgbImage {
    RgbImage::from_fn(128, 64, |x, y| image::Rgb([(x * 2 + seed) as u8, (y * 3 + seed) as u8, ((x ^ y) + seed) as u8]))
}

fn main() -> Result<()> {
    let a = parse()?;
    std::env::set_var("RAYON_NUM_THREADS", a.threads.to_string());
    let paths = setup::ensure_default()?;
    let dev = Device::Cpu;

    let inc = InceptionV3::load(&paths.inception, &dev)?;
    let frames: Vec<RgbImage> = (0..a.frames as u32).map(frame).collect();
    inc.features(&frames[..a.batch_frames.min(frames.len())], a.batch_frames, &mut |_, _| {})?; // warm-up
    let t = Instant::now();
    inc.features(&frames, a.batch_frames, &mut |_, _| {})?;
    let s = t.elapsed().as_secs_f64();
    println!("inception: {} frames in {s:.2} s = {:.2} frames/s ({} threads, batch {})", a.frames, a.frames as f64 / s, a.threads, a.batch_frames);

    if a.clips == 0 {
        return Ok(());
    }
    let i3d = I3d::load(&paths.i3d, &dev)?;
    let clips: Vec<Vec<RgbImage>> = (0..a.clips as u32).map(|c| (0..16).map(|i| frame(c * 16 + i)).collect()).collect();
    i3d.features(&clips[..1], 1, &mut |_, _| {})?; // warm-up
    let t = Instant::now();
    i3d.features(&clips, a.batch_clips, &mut |_, _| {})?;
    let s = t.elapsed().as_secs_f64();
    println!("i3d: {} clips of 16 frames in {s:.2} s = {:.3} clips/s ({} threads, batch {})", a.clips, a.clips as f64 / s, a.threads, a.batch_clips);
    Ok(())
}
