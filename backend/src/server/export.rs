//! Exports of a stored rollout: an animated GIF or an MP4 of any branches side by side
//! (with their ground truth under them) and a JSON sidecar with everything needed to
//! replay it.

use super::routes::{heavy, AppError};
use super::store::RolloutRecord;
use super::AppState;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use image::{Rgb, RgbImage, Rgba, RgbaImage};
use serde::Deserialize;
use std::sync::Arc;

/// `?branches=0,1&truth=true&context=true&scale=2`
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GifQuery {
    /// Comma-separated branch indices (default: all).
    pub branches: Option<String>,
    /// Add each branch's ground truth under it (default: true when streamed).
    pub truth: Option<bool>,
    /// Start with the context frames (default: true).
    pub context: Option<bool>,
    /// Integer upscale 1..=4 (default 2).
    pub scale: Option<u32>,
}

/// The GIF layout: which branches, with or without truth and context, at which scale.
#[derive(Debug, Clone)]
pub struct GifSpec {
    pub branches: Vec<usize>,
    pub truth: bool,
    pub context: bool,
    pub scale: u32,
}

const GAP: u32 = 4;
const STRIP: u32 = 4;
const BAR: u32 = 4;
const BACKGROUND: Rgb<u8> = Rgb([17, 19, 24]);

fn hex_colour(s: &str) -> Rgb<u8> {
    let v = u32::from_str_radix(s.trim_start_matches('#'), 16).unwrap_or(0xb0b7c3);
    Rgb([(v >> 16) as u8, (v >> 8) as u8, v as u8])
}

/// The export's frames: the chosen branches side by side, each coloured strip on top, the
/// truth under it, and a progress bar.
pub fn export_frames(rec: &RolloutRecord, spec: &GifSpec) -> anyhow::Result<Vec<RgbImage>> {
    anyhow::ensure!(!spec.branches.is_empty(), "no branches to export");
    for &b in &spec.branches {
        anyhow::ensure!(b < rec.branches.len(), "branch {b} does not exist (the rollout has {})", rec.branches.len());
    }
    let decode = |png: &[u8]| -> anyhow::Result<RgbImage> { Ok(image::load_from_memory_with_format(png, image::ImageFormat::Png)?.to_rgb8()) };
    let size = rec.generator.frame_size;
    let s = spec.scale;
    let (fw, fh) = (size.width * s, size.height * s);
    let truth = spec.truth && rec.branches.iter().any(|b| b.truth);
    let rows = if truth { 2 } else { 1 };
    let cols = spec.branches.len() as u32;
    let width = cols * fw + (cols + 1) * GAP;
    let height = STRIP + rows * fh + (rows + 1) * GAP + BAR;
    let steps = spec.branches.iter().map(|&b| rec.frames[b].len()).min().unwrap_or(0);
    let ctx_n = if spec.context { rec.context.frames.len() } else { 0 };
    let total = ctx_n + steps;
    anyhow::ensure!(total > 0, "the rollout has no frames yet");

    let mut canvases = Vec::with_capacity(total);
    for t in 0..total {
        let mut img = RgbImage::from_pixel(width, height, BACKGROUND);
        for (c, &b) in spec.branches.iter().enumerate() {
            let x = GAP + c as u32 * (fw + GAP);
            let colour = hex_colour(&rec.branches[b].colour);
            for yy in 0..STRIP {
                for xx in x..x + fw {
                    img.put_pixel(xx, yy, colour);
                }
            }
            let (top, bottom) = if t < ctx_n {
                let f = rec.context.frames[t].clone();
                let f = if dw_data::FrameSize::of(&f) == size { f } else { image::imageops::resize(&f, size.width, size.height, image::imageops::FilterType::Triangle) };
                (f.clone(), truth.then_some(f))
            } else {
                let sf = &rec.frames[b][t - ctx_n];
                let top = decode(&sf.png)?;
                let bottom = match (&sf.truth, truth) {
                    (Some((_, p)), true) => Some(decode(p)?),
                    (None, true) => Some(RgbImage::from_pixel(size.width, size.height, BACKGROUND)),
                    _ => None,
                };
                (top, bottom)
            };
            let y0 = STRIP + GAP;
            image::imageops::replace(&mut img, &upscale(&top, s), x as i64, y0 as i64);
            if let Some(bt) = bottom {
                image::imageops::replace(&mut img, &upscale(&bt, s), x as i64, (y0 + fh + GAP) as i64);
            }
        }
        // Progress bar: grey over the context, white over the future.
        let done = ((t + 1) as f64 / total as f64 * width as f64).round() as u32;
        let ctx_px = (ctx_n as f64 / total as f64 * width as f64).round() as u32;
        for xx in 0..done.min(width) {
            let c = if xx < ctx_px { Rgb([110, 116, 128]) } else { Rgb([235, 238, 245]) };
            for yy in height - BAR..height {
                img.put_pixel(xx, yy, c);
            }
        }
        canvases.push(img);
    }
    Ok(canvases)
}

/// Encode the GIF (10 frames/s, looping).
pub fn gif_bytes(rec: &RolloutRecord, spec: &GifSpec) -> anyhow::Result<Vec<u8>> {
    encode_gif(export_frames(rec, spec)?)
}

fn encode_gif(canvases: Vec<RgbImage>) -> anyhow::Result<Vec<u8>> {
    use image::codecs::gif::{GifEncoder, Repeat};
    let mut out = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut out, 10);
        enc.set_repeat(Repeat::Infinite)?;
        let frames = canvases.into_iter().map(|c| {
            let rgba = RgbaImage::from_fn(c.width(), c.height(), |x, y| {
                let p = c.get_pixel(x, y).0;
                Rgba([p[0], p[1], p[2], 255])
            });
            image::Frame::from_parts(rgba, 0, 0, image::Delay::from_numer_denom_ms(100, 1))
        });
        enc.encode_frames(frames)?;
    }
    Ok(out)
}

fn upscale(img: &RgbImage, s: u32) -> RgbImage {
    if s == 1 {
        img.clone()
    } else {
        image::imageops::resize(img, img.width() * s, img.height() * s, image::imageops::FilterType::Nearest)
    }
}

fn parse_branches(s: &str, n: usize) -> Result<Vec<usize>, AppError> {
    let mut out = Vec::new();
    for part in s.split(',').filter(|p| !p.is_empty()) {
        let b: usize = part.trim().parse().map_err(|_| AppError::bad_request(format!("branches: `{part}` is not a number")))?;
        if b >= n {
            return Err(AppError::bad_request(format!("branch {b} does not exist (the rollout has {n})")));
        }
        if !out.contains(&b) {
            out.push(b);
        }
    }
    if out.is_empty() || out.len() > 8 {
        return Err(AppError::bad_request("give 1 to 8 branches"));
    }
    Ok(out)
}

fn record(state: &AppState, key: &str) -> Result<Arc<std::sync::Mutex<RolloutRecord>>, AppError> {
    state
        .engine()
        .store
        .get(key)
        .ok_or_else(|| AppError::new(StatusCode::GONE, format!("rollout {key} is no longer kept (the server keeps recent ones only): generate it again")))
}

/// `GET /api/rollouts/{key}/export.gif`
pub async fn gif(state: State<Arc<AppState>>, key: Path<String>, q: Query<GifQuery>) -> Result<Response, AppError> {
    video(state, key, q, Format::Gif).await
}

/// `GET /api/rollouts/{key}/export.mp4` (501 without ffmpeg on the server).
pub async fn mp4(state: State<Arc<AppState>>, key: Path<String>, q: Query<GifQuery>) -> Result<Response, AppError> {
    record(&state, &key)?; // an unknown rollout is 410 either way
    if !super::video::mp4_available() {
        return Err(AppError::new(StatusCode::NOT_IMPLEMENTED, "MP4 export needs ffmpeg on the server (apt install ffmpeg); the GIF export works without it"));
    }
    video(state, key, q, Format::Mp4).await
}

#[derive(Debug, Clone, Copy)]
enum Format {
    Gif,
    Mp4,
}

async fn video(State(state): State<Arc<AppState>>, Path(key): Path<String>, Query(q): Query<GifQuery>, format: Format) -> Result<Response, AppError> {
    let rec = record(&state, &key)?;
    let n = rec.lock().unwrap().branches.len();
    let branches = match &q.branches {
        Some(s) => parse_branches(s, n)?,
        None => (0..n.min(8)).collect(),
    };
    let scale = q.scale.unwrap_or(2);
    if !(1..=4).contains(&scale) {
        return Err(AppError::bad_request("scale must be 1..=4"));
    }
    let spec = GifSpec { branches: branches.clone(), truth: q.truth.unwrap_or(true), context: q.context.unwrap_or(true), scale };
    let name = {
        let r = rec.lock().unwrap();
        let which = if branches.len() == 1 { format!("b{}", branches[0]) } else { "side-by-side".into() };
        let ext = match format {
            Format::Gif => "gif",
            Format::Mp4 => "mp4",
        };
        format!("{}-{}-{which}.{ext}", r.scene, sanitize(&r.id))
    };
    // Encode from a snapshot: a rollout still streaming must not wait for the encoder.
    let snapshot = rec.lock().unwrap().clone();
    let (bytes, mime) = heavy(&state, move || {
        // Laying out the frames fails on the request (say, no frames yet); encoding them, on the server.
        let frames = export_frames(&snapshot, &spec).map_err(|e| AppError::bad_request(format!("{e:#}")))?;
        let encoded = match format {
            Format::Gif => encode_gif(frames).map(|b| (b, "image/gif")),
            Format::Mp4 => super::video::mp4_bytes(&frames, snapshot.context.fps).map(|b| (b, "video/mp4")),
        };
        encoded.map_err(|e| AppError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("{e:#}")))
    })
    .await?;
    Ok((
        [(header::CONTENT_TYPE, mime.to_string()), (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{name}\""))],
        bytes,
    )
        .into_response())
}

fn sanitize(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).take(40).collect()
}

/// The sidecar: generator (with checkpoint hash), scene, the request as sent, context
/// poses, and per branch every frame's pose, timing, PSNR and road checks.
pub fn sidecar_json(r: &RolloutRecord) -> serde_json::Value {
    let branches: Vec<serde_json::Value> = r
        .branches
        .iter()
        .zip(&r.frames)
        .map(|(b, frames)| {
            let frames: Vec<serde_json::Value> = frames
                .iter()
                .map(|f| {
                    let t = f.truth.as_ref().map(|(h, _)| h);
                    serde_json::json!({
                        "index": f.header.index,
                        "pose": f.header.pose,
                        "ego": f.header.ego,
                        "pose_source": f.header.pose_source,
                        "ms": f.header.ms,
                        "mse": t.and_then(|h| h.mse),
                        "psnr_db": t.and_then(|h| h.psnr_db),
                        "identical_to_truth": t.map(|h| h.mse == Some(0.0)),
                        "on_road": f.header.on_road,
                        "collision": f.header.collision,
                    })
                })
                .collect();
            serde_json::json!({ "index": b.index, "name": b.name, "kind": b.kind, "colour": b.colour, "truth": b.truth, "frames": frames })
        })
        .collect();
    serde_json::json!({
        "format": "drivingworld-rollout",
        "version": 1,
        "rollout": r.key,
        "id": r.id,
        "created_unix_s": r.created_unix_s,
        "scene": r.scene,
        "generator": r.generator,
        "request": r.params,
        "context_poses": r.context.poses,
        "fps": r.context.fps,
        "branches": branches,
        "summary": r.done,
        "replay": format!("/scene/{}", r.scene),
    })
}

/// `GET /api/rollouts/{key}/sidecar.json`
pub async fn sidecar(State(state): State<Arc<AppState>>, Path(key): Path<String>) -> Result<Response, AppError> {
    let rec = record(&state, &key)?;
    let r = rec.lock().unwrap();
    let name = format!("{}-{}.json", r.scene, sanitize(&r.id));
    let body = serde_json::to_vec_pretty(&sidecar_json(&r)).map_err(|e| AppError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    Ok(([(header::CONTENT_TYPE, "application/json".to_string()), (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{name}\""))], body).into_response())
}
