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

/// This process's CPU seconds (user + system) from /proc (Linux; 0 elsewhere): on a
/// shared machine, work / CPU time is steadier than work / wall time.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
    // fields after the ")" that closes the command name: state is field 3, utime 14, stime 15
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0 // USER_HZ is 100 on Linux
}

/// Runs `f`, returns (wall s, CPU s).
fn timed(f: impl FnOnce() -> Result<()>) -> Result<(f64, f64)> {
    let (t, c) = (Instant::now(), cpu_seconds());
    f()?;
    Ok((t.elapsed().as_secs_f64(), cpu_seconds() - c))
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
    let (wall, cpu) = timed(|| inc.features(&frames, a.batch_frames, &mut |_, _| {}).map(|_| ()).map_err(Into::into))?;
    println!(
        "inception: {} frames in {wall:.2} s = {:.2} frames/s wall, {:.2} frames per CPU-second ({} threads, batch {})",
        a.frames,
        a.frames as f64 / wall,
        a.frames as f64 / cpu,
        a.threads,
        a.batch_frames
    );

    if a.clips == 0 {
        return Ok(());
    }
    let i3d = I3d::load(&paths.i3d, &dev)?;
    let clips: Vec<Vec<RgbImage>> = (0..a.clips as u32).map(|c| (0..16).map(|i| frame(c * 16 + i)).collect()).collect();
    i3d.features(&clips[..1], 1, &mut |_, _| {})?; // warm-up
    let (wall, cpu) = timed(|| i3d.features(&clips, a.batch_clips, &mut |_, _| {}).map(|_| ()).map_err(Into::into))?;
    println!(
        "i3d: {} clips of 16 frames in {wall:.2} s = {:.3} clips/s wall, {:.3} clips per CPU-second ({} threads, batch {})",
        a.clips,
        a.clips as f64 / wall,
        a.clips as f64 / cpu,
        a.threads,
        a.batch_clips
    );

    // the distance itself at full rank: 2 x 2500 random 2048-d vectors
    let feats = |seed: u64| {
        let mut s = seed | 1;
        let data = (0..2500 * 2048)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        dw_metrics::Features { n: 2500, dim: 2048, data }
    };
    let (fa, fb) = (feats(1), feats(2));
    let (wall, _) = timed(|| dw_metrics::frechet_distance_of(&fa, &fb).map(|_| ()))?;
    println!("frechet distance, 2048-d, 2500 + 2500 samples (full rank): {wall:.2} s");
    Ok(())
}
