//! The stimuli job: every clip of a study is made ahead of time, so participants never
//! wait for a model. One rollout per (condition, scene) goes through the server's worker
//! pool with all the study's paths as branches; each branch becomes
//! - `stimuli/<id>.png`: a filmstrip, the context frames then the future frames, stacked
//!   top to bottom (the participant page plays two of them in sync on canvases);
//! - `stimuli/<id>.gif`: the same clip as a GIF (the explorer's GIF export), for the
//!   admin's preview grid;
//! - for catch trials, a corrupted copy of the filmstrip.
//!
//! Each scene also gets `maps/<i>.png`, a crop of its bird's-eye map, and `maps/<i>.json`
//! with every path in the crop's pixels. Files are written to a temporary name and
//! renamed, then marked done in the database, so a killed server redoes at most the
//! rollout it was in; `start` resumes unfinished jobs.

use super::super::export::{gif_bytes, GifSpec};
use super::super::generator::CancelToken;
use super::super::jobs::{Job, Outgoing};
use super::super::protocol::{decode_frame, validate_rollout, world_to_ego, EgoPoint, ErrorCode, PathSpec, RolloutParams, ServerMessage};
use super::super::scenes::{SceneId, MAP_AHEAD_M, MAP_METRES_PER_PX, MAP_SIZE};
use super::super::AppState;
use super::Studies;
use anyhow::{anyhow, bail, Context as _, Result};
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::{Arc, Weak};
use std::time::Duration;

/// Side of the map crop shown to participants, pixels.
pub const MAP_CROP: u32 = 320;

/// `maps/<i>.json`: each path of the study on that scene's map crop.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MapMeta {
    /// Size of the crop PNG (square).
    pub size: u32,
    /// Metres per pixel of the crop.
    pub metres_per_px: f64,
    /// Where the ego (end of the context) is on the crop.
    pub ego: [f64; 2],
    /// Per study path (same order as the spec), one crop pixel per future frame.
    pub paths: Vec<Vec<[f64; 2]>>,
}

/// How a job ended.
enum Finished {
    /// Every stimulus is on disk.
    Done,
    /// The server is shutting down; the job resumes at the next start.
    Stopped,
}

/// Start the stimuli job of `study` on its own thread, unless it runs already.
pub fn spawn_job(state: &Arc<AppState>, study: i64) {
    let Some(studies) = state.study.clone() else { return };
    if !studies.running.lock().unwrap().insert(study) {
        return;
    }
    let weak = Arc::downgrade(state);
    let s2 = studies.clone();
    let spawned = std::thread::Builder::new().name(format!("dw-study-{study}")).spawn(move || {
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(&weak, &s2, study)));
        let result = match outcome {
            Ok(r) => r,
            Err(_) => Err(anyhow!("the stimuli job panicked; see the server log")),
        };
        match result {
            Ok(Finished::Done) => {
                tracing::info!(study, "stimuli ready");
                let _ = s2.db.set_status(study, "ready", None);
            }
            Ok(Finished::Stopped) => tracing::info!(study, "stimuli job stopped; it resumes at the next start"),
            Err(e) => {
                tracing::error!(study, error = %format!("{e:#}"), "stimuli job failed");
                let _ = s2.db.set_status(study, "failed", Some(&format!("{e:#}")));
            }
        }
        s2.running.lock().unwrap().remove(&study);
        s2.activity.lock().unwrap().remove(&study);
    });
    if let Err(e) = spawned {
        studies.running.lock().unwrap().remove(&study);
        let _ = studies.db.set_status(study, "failed", Some(&format!("cannot start the stimuli thread: {e}")));
    }
}

fn run(weak: &Weak<AppState>, studies: &Studies, study_id: i64) -> Result<Finished> {
    let study = studies.db.study(study_id)?.with_context(|| format!("no study {study_id}"))?;
    let spec = &study.spec;
    let stimuli = studies.db.stimuli(study_id)?;
    let dir = studies.study_dir(study_id);
    std::fs::create_dir_all(dir.join("stimuli"))?;
    std::fs::create_dir_all(dir.join("maps"))?;
    let k = spec.context_frames;
    let pending_total = stimuli.iter().filter(|s| !s.done).count();
    let mut made = 0usize;

    // Paths (shared by every condition) and map crops, per scene.
    let mut scene_paths: Vec<Vec<Vec<EgoPoint>>> = Vec::new();
    for (si, scene) in spec.scenes.iter().enumerate() {
        let Some(state) = weak.upgrade() else { return Ok(Finished::Stopped) };
        studies.set_activity(study_id, format!("map of {scene}"));
        let id = SceneId::parse(scene).map_err(|e| anyhow!("{e}"))?;
        let catalog = state.engine().catalog.clone();
        let sp = catalog.poses(&id)?;
        anyhow::ensure!(sp.world.is_some(), "scene {scene} has no bundled world (the study needs its map)");
        anyhow::ensure!(k >= 1 && k + spec.frames <= sp.poses.len(), "scene {scene} has {} frames; {k} context + {} future frames do not fit", sp.poses.len(), spec.frames);
        let last = sp.poses[k - 1];
        let prev = sp.poses[k.saturating_sub(2)];
        let speed = ((last.x - prev.x).hypot(last.y - prev.y) * sp.meta.fps).clamp(4.0, 15.0);
        let recorded = world_to_ego(&last, &sp.poses[k..]);
        let paths: Vec<Vec<EgoPoint>> = spec.paths.iter().map(|p| p.points(speed, spec.frames, sp.meta.fps, &recorded)).collect();
        let (png, json) = (studies.map_file(study_id, si, "png"), studies.map_file(study_id, si, "json"));
        if !png.exists() || !json.exists() {
            let full = catalog.map_png(&id, k)?.with_context(|| format!("scene {scene} has no map"))?;
            let full = image::load_from_memory(&full)?.to_rgb8();
            let (crop, meta) = crop_map(&full, &paths);
            write_atomic(&png, &super::super::encode_png(&crop)?)?;
            write_atomic(&json, &serde_json::to_vec(&meta)?)?;
        }
        scene_paths.push(paths);
    }

    for condition in 0..spec.conditions.len() {
        for (scene, paths) in scene_paths.iter().enumerate() {
            let todo: Vec<_> = stimuli.iter().filter(|s| s.condition == condition && s.scene == scene && !s.done).copied().collect();
            if todo.is_empty() {
                continue;
            }
            let Some(state) = weak.upgrade() else { return Ok(Finished::Stopped) };
            let c = &spec.conditions[condition];
            studies.set_activity(study_id, format!("{} on {} ({made}/{pending_total} clips done)", c.label, spec.scenes[scene]));
            // Built from JSON so that fields added to the protocol keep their defaults.
            let paths: Vec<PathSpec> = spec.paths.iter().zip(paths).map(|(p, pts)| PathSpec { name: Some(p.label().into()), points: pts.clone() }).collect();
            let params: RolloutParams = serde_json::from_value(serde_json::json!({
                "id": format!("study{study_id}-c{condition}-s{scene}"),
                "scene": spec.scenes[scene],
                "generator": c.generator,
                "context_frames": k,
                "frames": spec.frames,
                "paths": paths,
                "sampling": c.sampling.unwrap_or_default(),
                "seed": c.seed.unwrap_or_else(|| spec.seed().wrapping_add(condition as u64 * 7919 + scene as u64)),
                "ground_truth": false,
            }))?;
            let Some(rollout) = rollout_via_pool(&state, params)? else { return Ok(Finished::Stopped) };
            let context = {
                let id = SceneId::parse(&spec.scenes[scene]).map_err(|e| anyhow!("{e}"))?;
                state.engine().catalog.context(&id, k, rollout.frame_size)?
            };
            let record = state.engine().store.get(&rollout.key).map(|r| r.lock().unwrap().clone());
            drop(state);
            let mut done = Vec::new();
            for s in &todo {
                let mut future = rollout.frames[s.path].clone();
                let mut rng = ChaCha8Rng::seed_from_u64(spec.seed() ^ (s.id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                if c.noise > 0.0 {
                    future.iter_mut().for_each(|f| add_noise(f, c.noise, &mut rng));
                }
                if s.corrupt {
                    corrupt(&mut future, &mut rng);
                }
                let strip = filmstrip(&context.frames, &future);
                write_atomic(&studies.stimulus_file(study_id, s.id, "png"), &super::super::encode_png(&strip)?)?;
                if let Some(rec) = &record {
                    let mut rec = rec.clone();
                    for (sf, f) in rec.frames[s.path].iter_mut().zip(&future) {
                        sf.png = bytes::Bytes::from(super::super::encode_png(f)?);
                    }
                    let gif = gif_bytes(&rec, &GifSpec { branches: vec![s.path], truth: false, context: true, scale: 1 })?;
                    write_atomic(&studies.stimulus_file(study_id, s.id, "gif"), &gif)?;
                }
                done.push((s.id, context.frames.len() + future.len(), rollout.frame_size.width, rollout.frame_size.height));
            }
            studies.db.stimuli_done(&done)?;
            made += done.len();
        }
    }
    Ok(Finished::Done)
}

/// A finished rollout's generated frames, per branch.
struct Rollout {
    key: String,
    frame_size: dw_data::FrameSize,
    frames: Vec<Vec<RgbImage>>,
}

/// Run one rollout on the worker pool (waiting while the queue is full) and collect its
/// frames. `None` when the server shut down meanwhile.
fn rollout_via_pool(state: &AppState, params: RolloutParams) -> Result<Option<Rollout>> {
    let engine = state.engine();
    let valid = validate_rollout(params, &state.limits, &engine.infos).map_err(|e| anyhow!("{}", e.message))?;
    let frame_size = engine.infos[valid.generator].frame_size;
    let (branches, n) = (valid.branches.len(), valid.frames);
    loop {
        if *state.shutdown.borrow() {
            return Ok(None);
        }
        let (tx, mut rx) = tokio::sync::mpsc::channel(64);
        let key = state.new_key();
        match state.pool.submit(Job::new(key.clone(), valid.clone(), CancelToken::new(), tx)) {
            Ok(_) => {}
            Err(e) if e.code == ErrorCode::Busy => {
                // Explorer users come first: wait for room in the queue.
                std::thread::sleep(Duration::from_millis(250));
                continue;
            }
            Err(e) => bail!("{}", e.message),
        }
        let mut frames: Vec<Vec<Option<RgbImage>>> = vec![vec![None; n]; branches];
        while let Some(m) = rx.blocking_recv() {
            match m {
                Outgoing::Frame { bytes, .. } => {
                    let (h, parts) = decode_frame(&bytes)?;
                    if h.layer == "generated" && h.branch < branches && h.index < n {
                        let png = parts.first().context("a frame without an image")?;
                        frames[h.branch][h.index] = Some(image::load_from_memory_with_format(png, image::ImageFormat::Png)?.to_rgb8());
                    }
                }
                Outgoing::Text(ServerMessage::Done { status, .. }) => {
                    return match status.as_str() {
                        "complete" => {
                            let frames = frames
                                .into_iter()
                                .enumerate()
                                .map(|(b, fs)| fs.into_iter().enumerate().map(|(i, f)| f.with_context(|| format!("branch {b} lacks frame {i}"))).collect::<Result<Vec<_>>>())
                                .collect::<Result<Vec<_>>>()?;
                            Ok(Some(Rollout { key, frame_size, frames }))
                        }
                        "cancelled" => Ok(None),
                        other => bail!("the rollout ended `{other}`"),
                    };
                }
                Outgoing::Text(ServerMessage::Error { error, .. }) => bail!("the generator failed: {}", error.message),
                _ => {}
            }
        }
        bail!("the worker went away before the rollout finished");
    }
}

/// Crop the full bird's-eye map to a square around the ego and the paths (at least
/// 60 m across), scaled to [`MAP_CROP`] pixels.
fn crop_map(full: &RgbImage, paths: &[Vec<EgoPoint>]) -> (RgbImage, MapMeta) {
    // Ego-frame metres to full-map pixels (scenes.rs: MapInfo).
    let ego = [MAP_SIZE as f64 / 2.0, MAP_SIZE as f64 / 2.0 + MAP_AHEAD_M / MAP_METRES_PER_PX];
    let to_px = |p: &EgoPoint| [ego[0] - p.y / MAP_METRES_PER_PX, ego[1] - p.x / MAP_METRES_PER_PX];
    let mut lo = ego;
    let mut hi = ego;
    for p in paths.iter().flatten() {
        let q = to_px(p);
        lo = [lo[0].min(q[0]), lo[1].min(q[1])];
        hi = [hi[0].max(q[0]), hi[1].max(q[1])];
    }
    let margin = 12.0 / MAP_METRES_PER_PX;
    let side = ((hi[0] - lo[0]).max(hi[1] - lo[1]) + 2.0 * margin).clamp(60.0 / MAP_METRES_PER_PX, MAP_SIZE as f64);
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let x0 = (centre[0] - side / 2.0).clamp(0.0, MAP_SIZE as f64 - side).floor();
    let y0 = (centre[1] - side / 2.0).clamp(0.0, MAP_SIZE as f64 - side).floor();
    let side_px = side.round() as u32;
    let cropped = image::imageops::crop_imm(full, x0 as u32, y0 as u32, side_px.min(full.width() - x0 as u32), side_px.min(full.height() - y0 as u32)).to_image();
    let scaled = image::imageops::resize(&cropped, MAP_CROP, MAP_CROP, image::imageops::FilterType::Triangle);
    let s = MAP_CROP as f64 / side_px as f64;
    let map = |q: [f64; 2]| [((q[0] - x0) * s * 10.0).round() / 10.0, ((q[1] - y0) * s * 10.0).round() / 10.0];
    let meta = MapMeta {
        size: MAP_CROP,
        metres_per_px: MAP_METRES_PER_PX / s,
        ego: map(ego),
        paths: paths.iter().map(|p| p.iter().map(|q| map(to_px(q))).collect()).collect(),
    };
    (scaled, meta)
}

/// Context frames then future frames, stacked top to bottom.
fn filmstrip(context: &[RgbImage], future: &[RgbImage]) -> RgbImage {
    let (w, h) = future.first().or(context.first()).map_or((1, 1), |f| (f.width(), f.height()));
    let all: Vec<&RgbImage> = context.iter().chain(future).collect();
    let mut strip = RgbImage::new(w, h * all.len() as u32);
    for (i, f) in all.into_iter().enumerate() {
        let f = if f.width() == w && f.height() == h { f.clone() } else { image::imageops::resize(f, w, h, image::imageops::FilterType::Triangle) };
        image::imageops::replace(&mut strip, &f, 0, (i as u32 * h) as i64);
    }
    strip
}

/// A standard normal sample (Box-Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-12);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Add Gaussian noise of standard deviation `sigma` (0-255 scale) to every channel.
pub fn add_noise(img: &mut RgbImage, sigma: f64, rng: &mut ChaCha8Rng) {
    for p in img.pixels_mut() {
        for c in p.0.iter_mut() {
            *c = (*c as f64 + sigma * gaussian(rng)).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// The catch trials' corruption, meant to be obvious at a glance: heavy noise, rows
/// torn sideways by a random offset per frame, and every fourth frame nearly black.
pub fn corrupt(frames: &mut [RgbImage], rng: &mut ChaCha8Rng) {
    for (i, f) in frames.iter_mut().enumerate() {
        let (w, h) = (f.width(), f.height());
        let src = f.clone();
        let tear: i64 = rng.random_range(-(w as i64) / 6..=(w as i64) / 6);
        for y in 0..h {
            let shift = if (y / 4) % 2 == 0 { tear } else { -tear };
            for x in 0..w {
                let sx = (x as i64 + shift).rem_euclid(w as i64) as u32;
                let mut p = *src.get_pixel(sx, y);
                if i % 4 == 3 {
                    p = Rgb([p[0] / 6, p[1] / 6, p[2] / 6]);
                }
                f.put_pixel(x, y, p);
            }
        }
        add_noise(f, 55.0, rng);
    }
}

/// Write `bytes` to a temporary file beside `path`, then rename it into place.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} into place", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::design::PathKind;
    use super::*;

    #[test]
    fn corruption_is_large_and_noise_is_centred() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let base = RgbImage::from_fn(64, 32, |x, y| Rgb([(x * 4) as u8, (y * 8) as u8, 128]));
        let mut frames = vec![base.clone(); 4];
        corrupt(&mut frames, &mut rng);
        let diff = |a: &RgbImage, b: &RgbImage| a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.as_raw().len() as f64;
        assert!(frames.iter().all(|f| diff(f, &base) > 30.0), "every frame is clearly different");
        let mut noisy = RgbImage::from_pixel(64, 64, Rgb([128, 128, 128]));
        add_noise(&mut noisy, 10.0, &mut rng);
        let mean = noisy.as_raw().iter().map(|&v| v as f64).sum::<f64>() / noisy.as_raw().len() as f64;
        assert!((mean - 128.0).abs() < 1.0 && diff(&noisy, &RgbImage::from_pixel(64, 64, Rgb([128, 128, 128]))) > 5.0);
    }

    #[test]
    fn map_crops_contain_the_paths() {
        let full = RgbImage::new(MAP_SIZE, MAP_SIZE);
        let paths = vec![PathKind::CurveLeft.points(10.0, 30, 10.0, &[]), PathKind::Straight.points(10.0, 30, 10.0, &[])];
        let (crop, meta) = crop_map(&full, &paths);
        assert_eq!((crop.width(), crop.height()), (MAP_CROP, MAP_CROP));
        for q in meta.paths.iter().flatten().chain(std::iter::once(&meta.ego)) {
            assert!((0.0..=MAP_CROP as f64).contains(&q[0]) && (0.0..=MAP_CROP as f64).contains(&q[1]), "{q:?}");
        }
        // Straight ahead is up the map.
        let s = &meta.paths[1];
        assert!(s[29][1] < meta.ego[1] && (s[29][0] - meta.ego[0]).abs() < 0.5);
    }
}
