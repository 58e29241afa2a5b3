//! `drivingworld generate`: one world-model rollout from a bundled-world context along a
//! preset, a path file, or the model's own choice, written as a GIF or PNG frames plus a
//! JSON sidecar that reproduces the run. It runs the explorer's generator code, so the
//! same scene, path, seed and sampling give the same frames as the web UI.

use crate::cli::GenerateArgs;
use crate::server::generator::{BranchSpec, CancelToken, Generator, RolloutRequest, Sampling};
use crate::server::protocol::{check_path, ego_to_world, world_to_ego, EgoPoint, Limits};
use crate::server::scenes::{SceneCatalog, SceneId};
use crate::server::{load_model_generator, paths};
use anyhow::{bail, ensure, Context as _, Result};
use dw_data::Pose;
use image::RgbImage;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Sidecar format tag (an earlier run's sidecar is accepted as `--path`).
const SIDECAR_FORMAT: &str = "drivingworld-generate";

/// Where the frames go.
enum Output {
    Gif(PathBuf),
    Mp4(PathBuf),
    Frames(PathBuf),
}

impl Output {
    fn parse(out: &Path) -> Result<Self> {
        let s = out.to_string_lossy();
        if s.ends_with('/') || out.is_dir() {
            return Ok(Output::Frames(out.to_path_buf()));
        }
        match out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("gif") => Ok(Output::Gif(out.to_path_buf())),
            Some("mp4") if !drivingworld::video::mp4_available() => {
                bail!("--out {s}: MP4 needs ffmpeg (apt install ffmpeg, or DW_FFMPEG=/path/to/ffmpeg); use OUT.gif, or DIR/ for PNG frames")
            }
            Some("mp4") => Ok(Output::Mp4(out.to_path_buf())),
            _ => bail!("--out {s}: give OUT.gif (animated GIF), OUT.mp4 (H.264, needs ffmpeg) or DIR/ (trailing slash) for PNG frames"),
        }
    }

    fn sidecar(&self) -> PathBuf {
        match self {
            Output::Gif(p) | Output::Mp4(p) => p.with_extension("json"),
            Output::Frames(d) => d.join("sidecar.json"),
        }
    }
}

/// The future path of the run.
enum PathChoice {
    /// A preset at a speed.
    Preset { kind: String, speed: f64 },
    /// Points read from a file (ego frame of the last context pose).
    File { file: PathBuf, points: Vec<EgoPoint> },
    /// The model drives itself.
    Drive,
}

/// A JSON number-free hint for files that contain NaN / Infinity (not JSON).
fn json_hint(text: &str) -> &'static str {
    if text.contains("NaN") || text.contains("Infinity") {
        " (NaN and Infinity are not JSON: every coordinate must be a finite number)"
    } else {
        ""
    }
}

/// Ego-frame points from a path file: a list of points, {"ego": [...]}, {"world": [poses]},
/// or a sidecar of this command.
fn read_path_file(file: &Path, last: &Pose) -> Result<Vec<EgoPoint>> {
    let text = std::fs::read_to_string(file).with_context(|| format!("cannot read the path file {}", file.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: not valid JSON: {e}{}", file.display(), json_hint(&text)))?;
    let bad = |what: &str, e: serde_json::Error| anyhow::anyhow!("{}: {what}: {e}", file.display());
    let value = match value.get("format").and_then(|f| f.as_str()) {
        Some(SIDECAR_FORMAT) => {
            let path = value.get("path").cloned().unwrap_or_default();
            if path.get("kind").and_then(|k| k.as_str()) == Some("drive") {
                bail!("{}: that run let the model drive itself; rerun its command line instead", file.display());
            }
            path
        }
        _ => value,
    };
    if let Some(world) = value.get("world").filter(|_| value.get("ego").is_none()) {
        let poses: Vec<Pose> = serde_json::from_value(world.clone()).map_err(|e| bad("\"world\" must be a list of {\"x\", \"y\", \"yaw\"} poses", e))?;
        if let Some(k) = poses.iter().position(|p| !p.is_finite()) {
            bail!("{}: world pose {k} is not finite", file.display());
        }
        return Ok(world_to_ego(last, &poses));
    }
    let points = value.get("ego").cloned().unwrap_or(value);
    serde_json::from_value(points).map_err(|e| bad("expected a list of ego-frame points {\"x\", \"y\"[, \"yaw\"]}", e))
}

fn write_gif(path: &Path, frames: &[&RgbImage]) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)?;
    let delay = image::Delay::from_numer_denom_ms(100, 1);
    for f in frames {
        let rgba = image::DynamicImage::ImageRgb8((*f).clone()).to_rgba8();
        enc.encode_frame(image::Frame::from_parts(rgba, 0, 0, delay))?;
    }
    Ok(())
}

pub fn run(a: GenerateArgs) -> Result<()> {
    let limits = Limits::default();
    ensure!(a.frames >= 1 && a.frames <= limits.max_frames, "--frames must be in 1..={}, got {}", limits.max_frames, a.frames);
    super::check_sampling(a.temperature, a.top_p)?;
    if let Some(e) = dw_worldmodel::guidance_error(a.guidance) {
        bail!("--{e}");
    }
    if let Some(v) = a.speed {
        ensure!(v.is_finite() && (0.0..=limits.max_speed_mps).contains(&v), "--speed must be in 0..={} m/s, got {v}", limits.max_speed_mps);
    }
    let output = Output::parse(&a.out)?;
    let is_preset = paths::PRESETS.contains(&a.path.as_str()) || a.path == "drive";
    if !is_preset && !Path::new(&a.path).is_file() {
        if a.path.ends_with(".json") || a.path.contains('/') {
            bail!("--path {}: no such file", a.path);
        }
        bail!("--path {}: unknown preset (expected one of {}, drive, or a .json path file)", a.path, paths::PRESETS.join(", "));
    }

    let generator = load_model_generator(a.checkpoint.as_deref(), limits.max_frames)?;
    let info = generator.info();
    let k = a.context.unwrap_or(info.context.default);
    ensure!(k >= info.context.min && k <= info.context.max, "--context must be in {}..={} for this model, got {k}", info.context.min, info.context.max);

    let scene = SceneId::World { seed: a.seed, clip: a.clip };
    let catalog = SceneCatalog::new(None, dw_world::Camera::default())?;
    let ctx = catalog.context(&scene, k, info.frame_size)?;
    let last = ctx.last_pose();
    let drive = catalog.poses(&scene)?;

    let choice = if a.path == "drive" {
        PathChoice::Drive
    } else if is_preset {
        // The explorer's default: the ego's speed over its last context step.
        let recent = if k >= 2 { &drive.poses[k - 2..k] } else { &drive.poses[..2.min(drive.poses.len())] };
        let speed = a.speed.unwrap_or_else(|| paths::default_speed(recent, ctx.fps));
        PathChoice::Preset { kind: a.path.clone(), speed }
    } else {
        let file = PathBuf::from(&a.path);
        let points = read_path_file(&file, &last)?;
        PathChoice::File { file, points }
    };
    let points = match &choice {
        PathChoice::Preset { kind, speed } => Some(paths::preset(kind, *speed, a.frames)?),
        PathChoice::File { points, .. } => Some(points.clone()),
        PathChoice::Drive => None,
    };
    let (branch, name) = match &points {
        Some(points) => {
            check_path(0, points, a.frames, &limits).map_err(|e| anyhow::anyhow!("--path {}: {}", a.path, e.message))?;
            let poses = ego_to_world(&last, &points[..a.frames]);
            (BranchSpec::Path { name: a.path.clone(), poses }, a.path.clone())
        }
        None => (BranchSpec::DriveItself { name: "drive itself".into() }, "drive itself".to_string()),
    };
    let planned = match &branch {
        BranchSpec::Path { poses, .. } => Some(generator.pipeline().path_tokens(last, poses)?),
        BranchSpec::DriveItself { .. } => None,
    };
    if let Some(p) = planned.as_ref().filter(|p| !p.clamped.is_empty()) {
        eprintln!(
            "warning: {} of {} path steps are outside the pose tokenizer's bins and were clamped (first: step {}); the model is told the clamped motion",
            p.clamped.len(),
            a.frames,
            p.clamped[0]
        );
    }

    let sampling = Sampling { temperature: a.temperature, top_k: a.top_k, top_p: a.top_p, guidance: a.guidance };
    let req = RolloutRequest {
        context: ctx.clone(),
        branches: vec![branch],
        frames: a.frames,
        sampling,
        seed: a.sampling_seed,
        attention: false,
        attention_map: None,
        cancel: CancelToken::new(),
    };
    let t0 = Instant::now();
    let mut stream = generator.start(&req)?;
    let mut frames = Vec::with_capacity(a.frames);
    while let Some(mut step) = stream.next_frame()? {
        frames.push(step.remove(0));
        if frames.len() % 20 == 0 && frames.len() < a.frames {
            eprintln!("  {}/{} frames", frames.len(), a.frames);
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    ensure!(frames.len() == a.frames, "the generator stopped after {} of {} frames", frames.len(), a.frames);

    let written = match &output {
        Output::Gif(p) => {
            let all: Vec<&RgbImage> = ctx.frames.iter().chain(frames.iter().map(|f| &f.image)).collect();
            write_gif(p, &all)?;
            p.display().to_string()
        }
        Output::Mp4(p) => {
            let all: Vec<RgbImage> = ctx.frames.iter().cloned().chain(frames.iter().map(|f| f.image.clone())).collect();
            let bytes = drivingworld::video::mp4_bytes(&all, ctx.fps)?;
            std::fs::write(p, bytes).with_context(|| format!("writing {}", p.display()))?;
            p.display().to_string()
        }
        Output::Frames(dir) => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            for (i, f) in frames.iter().enumerate() {
                let p = dir.join(format!("{i:06}.png"));
                f.image.save(&p).with_context(|| format!("writing {}", p.display()))?;
            }
            format!("{} ({} PNG frames)", dir.display(), frames.len())
        }
    };

    let poses: Vec<Pose> = frames.iter().map(|f| f.pose).collect();
    let path_json = match &choice {
        PathChoice::Preset { kind, speed } => serde_json::json!({ "kind": "preset", "preset": kind, "speed_mps": speed, "ego": points }),
        PathChoice::File { file, .. } => serde_json::json!({ "kind": "file", "file": file, "ego": points }),
        PathChoice::Drive => serde_json::json!({ "kind": "drive" }),
    };
    let mut path_json = path_json;
    path_json["world"] = serde_json::to_value(&poses)?;
    if let Some(p) = &planned {
        path_json["tokens"] = serde_json::to_value(p.tokens.iter().map(|t| [t.phi, t.v]).collect::<Vec<_>>())?;
        path_json["clamped_steps"] = serde_json::to_value(&p.clamped)?;
    }
    let sidecar = serde_json::json!({
        "format": SIDECAR_FORMAT,
        "version": 1,
        "command": std::env::args().collect::<Vec<_>>(),
        "scene": scene.to_string(),
        "world_seed": a.seed,
        "clip": a.clip,
        "context_frames": k,
        "context_poses": ctx.poses,
        "frames": a.frames,
        "fps": ctx.fps,
        "generator": info,
        "checkpoint": info.checkpoint,
        "sampling": { "temperature": a.temperature, "top_k": a.top_k, "top_p": a.top_p, "guidance": a.guidance, "seed": a.sampling_seed },
        "path": path_json,
        "ego": world_to_ego(&last, &poses),
        "pose_source": frames.first().map(|f| f.pose_source),
        "seconds": secs,
        "frames_per_s": a.frames as f64 / secs.max(1e-9),
        "output": written,
    });
    let side = output.sidecar();
    std::fs::write(&side, serde_json::to_vec_pretty(&sidecar)?).with_context(|| format!("writing {}", side.display()))?;
    let hash = info.checkpoint.as_deref().unwrap_or("-");
    println!(
        "wrote {written}: {} frames generated after a {k}-frame context of {} along `{name}` ({} model {}, {:.1} frames/s); sidecar {}",
        a.frames,
        scene,
        info.id,
        &hash[..hash.len().min(12)],
        a.frames as f64 / secs.max(1e-9),
        side.display()
    );
    Ok(())
}
