//! `drivingworld data`: make datasets from the bundled world, and inspect datasets.

use crate::cli::{DataCommand, InspectArgs, MakeArgs};
use anyhow::{bail, Context, Result};
use dw_data::{inspect, read_throughput, Clip, Dataset, DatasetInfo, DatasetSummary, DatasetWriter, PoseTokenizerConfig};
use dw_world::{record_clip, World};
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

pub fn run(cmd: DataCommand) -> Result<()> {
    match cmd {
        DataCommand::Make(a) => make(a),
        DataCommand::Inspect(a) => inspect_cmd(a),
        DataCommand::Tokenize(a) => super::tokenize::tokenize(a),
    }
}

/// The seed of world number `index` of a dataset (SplitMix64 of the pair), so datasets
/// with different seeds share no worlds.
pub fn world_seed(dataset_seed: u64, index: u64) -> u64 {
    let mut z = dataset_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) & 0x0000_FFFF_FFFF_FFFF // keep seeds exact in JSON numbers
}

/// Which split world `index` of `n_worlds` belongs to: the last worlds are held out,
/// so no world is shared across splits.
pub fn split_of(index: usize, n_worlds: usize, holdout: f64) -> &'static str {
    let held = if n_worlds >= 3 { ((n_worlds as f64 * holdout).round() as usize).max(1) } else { 0 };
    if index + held >= n_worlds {
        "test"
    } else if index + 2 * held >= n_worlds {
        "val"
    } else {
        "train"
    }
}

#[derive(Serialize)]
struct MakeReport {
    out: String,
    seconds: f64,
    frames_per_s: f64,
    summary: DatasetSummary,
}

fn make(a: MakeArgs) -> Result<()> {
    let camera = super::camera(&a.camera)?;
    if a.clips == 0 || a.frames < 2 || a.clips_per_world == 0 {
        bail!("--clips and --clips-per-world must be >= 1 and --frames >= 2 (got {}, {}, {})", a.clips, a.clips_per_world, a.frames);
    }
    if !(0.0..0.5).contains(&a.holdout) {
        bail!("--holdout must be in [0, 0.5), got {}", a.holdout);
    }
    if let Some(t) = a.threads {
        rayon::ThreadPoolBuilder::new().num_threads(t.max(1)).build_global().ok();
    }
    let n_worlds = a.clips.div_ceil(a.clips_per_world);
    let jobs: Vec<(usize, u64)> = (0..a.clips).map(|c| (c / a.clips_per_world, (c % a.clips_per_world) as u64)).collect();
    let mut writer = DatasetWriter::create(&a.out, &["train", "val", "test"])?;
    let bar = crate::progress::Progress::new(a.clips as u64, "clips");
    let t0 = Instant::now();
    // Render a batch of worlds in parallel, write in order: memory stays bounded.
    for batch in jobs.chunks(rayon::current_num_threads() * 8) {
        let clips: Vec<Result<(usize, Clip)>> = batch
            .par_iter()
            .map(|&(w, c)| {
                let seed = world_seed(a.seed, w as u64);
                let world = World::generate(seed);
                let clip = record_clip(&world, c, a.frames, &camera).with_context(|| format!("world {seed} clip {c}"))?;
                bar.inc(1);
                Ok((w, clip))
            })
            .collect();
        for r in clips {
            let (w, clip) = r?;
            writer.split(split_of(w, n_worlds, a.holdout))?.write_clip(&clip)?;
        }
    }
    bar.finish();
    let seconds = t0.elapsed().as_secs_f64();
    let info = DatasetInfo {
        pose_tokenizer: Some(PoseTokenizerConfig::default()),
        description: format!(
            "bundled procedural world: drivingworld data make --clips {} --frames {} --seed {} --clips-per-world {} --height {} --width {} --supersample {}",
            a.clips, a.frames, a.seed, a.clips_per_world, camera.height, camera.width, camera.supersample
        ),
    };
    writer.finish(info)?;
    let summary = inspect(&a.out)?;
    let report = MakeReport { out: a.out.display().to_string(), seconds, frames_per_s: summary.frames as f64 / seconds, summary };
    if a.json {
        super::print_json(&report)
    } else {
        println!("made {} in {:.1}s ({:.0} frames/s)", report.out, seconds, report.frames_per_s);
        print_summary(&report.summary);
        Ok(())
    }
}

fn inspect_cmd(a: InspectArgs) -> Result<()> {
    let s = inspect(&a.path)?;
    if a.json {
        super::print_json(&s)
    } else {
        print_summary(&s);
        Ok(())
    }
}

fn print_summary(s: &DatasetSummary) {
    let size = s.frame_size.map(|f| format!("{}x{}", f.height, f.width)).unwrap_or_else(|| "-".into());
    println!("{} ({:?}): {} clips, {} frames of {} (HxW) at {} fps", s.path.display(), s.kind, s.clips, s.frames, size, s.fps.unwrap_or(0.0));
    println!(
        "  {:.2} MB on disk, {} MB per 1000 frames, compression {}x, frames verified: {}",
        s.mb_on_disk,
        s.mb_per_1000_frames.map_or("-".into(), |v| format!("{v:.2}")),
        s.compression_ratio.map_or("-".into(), |v| format!("{v:.2}")),
        s.frames_verified
    );
    for sp in &s.splits {
        println!("  split {:<6} {:>6} clips {:>8} frames {:>4} worlds {:.2} MB", sp.name, sp.clips, sp.frames, sp.world_seeds, sp.bytes as f64 / 1e6);
    }
    if let Some(p) = &s.pose_stats {
        println!("  relative steps: {}", p.steps);
        for (name, ax) in [("dx (m)", &p.dx_m), ("dy (m)", &p.dy_m), ("dyaw (deg)", &p.dyaw_deg)] {
            let total: u64 = ax.histogram.counts.iter().sum::<u64>().max(1);
            let bars: String = ax.histogram.counts.iter().map(|&c| " .:-=+*#%@".chars().nth(((c as f64 / total as f64).sqrt() * 9.0).round() as usize).unwrap_or('@')).collect();
            println!("    {name:<10} min {:>8.3} max {:>8.3} mean {:>8.3} std {:>7.3}  [{bars}]", ax.min, ax.max, ax.mean, ax.std);
        }
        println!("    {}", dw_data::inspect::turning_line(&p.turning));
        println!("    clamped by the pose tokenizer's bins: {:?}", p.clamped);
    }
}

/// Read throughput of a dataset's train split (or a small one made on the fly).
pub fn bench_read(data: Option<&Path>, print: bool) -> Result<serde_json::Value> {
    let tmp;
    let dir = match data {
        Some(d) => d.to_path_buf(),
        None => {
            tmp = tempfile::tempdir()?;
            let out = tmp.path().join("bench");
            make(MakeArgs {
                out: out.clone(),
                clips: 16,
                frames: 32,
                seed: 1,
                clips_per_world: 4,
                holdout: 0.0,
                camera: crate::cli::CameraArgs { height: 64, width: 128, supersample: 1 },
                threads: None,
                json: true,
            })
            .map(|_| ())?;
            out
        }
    };
    let ds = Dataset::open(&dir)?;
    let split = ds.splits().iter().find(|s| s.total_frames() > 0).context("the dataset has no frames")?;
    let summary = inspect(&dir)?;
    let mut rows = Vec::new();
    for (window, threads) in [(16, 1), (16, 2), (1, 1)] {
        let r = read_throughput(split, 4096, window, threads)?;
        if print {
            println!(
                "read {}: window {window}, {threads} thread(s): {:.0} frames/s ({:.0} MB/s decoded)",
                split.name(), r.frames_per_s(), r.mb_per_s()
            );
        }
        rows.push(serde_json::json!({ "window": window, "threads": threads, "frames_per_s": r.frames_per_s(), "mb_per_s": r.mb_per_s() }));
    }
    if print {
        println!("size: {} MB per 1000 frames", summary.mb_per_1000_frames.map_or("-".into(), |v| format!("{v:.2}")));
    }
    Ok(serde_json::json!({ "dataset": dir, "mb_per_1000_frames": summary.mb_per_1000_frames, "read": rows }))
}
