//! `drivingworld data tokenize`: encode a dataset once with the frozen tokenizer into the
//! token cache the world model trains on (dw-worldmodel's `token_cache`).

use super::batches;
use crate::cli::TokenizeArgs;
use crate::progress::Progress;
use anyhow::{Context, Result};
use candle_core::Device;
use dw_data::{Clip, Dataset, PoseTokenizer, PoseTokenizerConfig};
use dw_tokenizer::VideoTokenizer;
use dw_worldmodel::{CacheManifest, CacheWriter, FrameTokens, PoseTokens};
use serde::Serialize;
use dw_pipeline::codes_sha256;
use std::time::Instant;

/// The world-model tokens of a clip: image codes from the tokenizer over the whole clip
/// (causal, so frame t's codes see frames <= t only) and the pose step that led to each
/// frame, the first being the zero step. Also returns how many pose steps were clamped.
pub fn clip_tokens(tokenizer: &VideoTokenizer, poses: &PoseTokenizer, clip: &Clip, device: &Device) -> Result<(Vec<FrameTokens>, u64)> {
    let x = batches::frames_tensor(std::slice::from_ref(clip), device)?;
    let codes = tokenizer.encode(&x)?.codes.flatten_from(2)?.squeeze(0)?.to_vec2::<u32>()?; // (T, h*w)
    let steps = poses.encode_clip(&clip.poses).with_context(|| format!("clip {}", clip.meta.name))?;
    let frames = codes.into_iter().zip(steps.tokens).map(|(image, p)| FrameTokens { pose: PoseTokens { phi: p.phi, v: p.v }, image }).collect();
    Ok((frames, steps.clamped.clamped_steps))
}

#[derive(Serialize)]
struct SplitReport {
    name: String,
    clips: usize,
    frames: usize,
    clamped_pose_steps: u64,
}

#[derive(Serialize)]
struct TokenizeReport {
    out: String,
    seconds: f64,
    frames_per_s: f64,
    tokenizer_sha256: String,
    mirrored: bool,
    splits: Vec<SplitReport>,
}

pub fn tokenize(a: TokenizeArgs) -> Result<()> {
    let device = Device::Cpu;
    let tokenizer = dw_tokenizer::load_with_stored_config(&a.tokenizer, &device)?;
    let cfg = tokenizer.config().clone();
    let poses = PoseTokenizer::new(PoseTokenizerConfig::default())?;
    let ds = Dataset::open(&a.data)?;
    let names: Vec<String> = match &a.splits {
        Some(list) => list.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect(),
        None => ds.splits().iter().map(|s| s.name().to_string()).collect(),
    };
    for name in &names {
        let split = ds.split(name)?;
        if let Some(fs) = split.frame_size() {
            anyhow::ensure!(
                fs.height as usize == cfg.image_height && fs.width as usize == cfg.image_width,
                "{}: split {name} has {}x{} frames but the tokenizer takes {}x{} (HxW)",
                a.data.display(),
                fs.height,
                fs.width,
                cfg.image_height,
                cfg.image_width
            );
        }
    }
    let (h, w) = cfg.latent_hw();
    // The codes' owner, so a decoder fine-tune's cache is its parent's.
    let tokenizer_sha256 = codes_sha256(&a.tokenizer)?;
    let manifest = CacheManifest {
        format: 1,
        image_h: h,
        image_w: w,
        codebook_size: cfg.codebook_size,
        phi_vocab: poses.phi_vocab() as usize,
        v_vocab: poses.v_vocab() as usize,
        tokenizer_sha256: tokenizer_sha256.clone(),
        source: a.data.display().to_string(),
        zero_pose: Some({
            let z = poses.zero();
            PoseTokens { phi: z.phi, v: z.v }
        }),
        mirrored: a.mirror,
        splits: vec![],
    };
    let mut writer = CacheWriter::create(&a.out, manifest)?;
    let start = Instant::now();
    let limit = |n: usize| a.clips.map_or(n, |c| c.min(n));
    let total_clips: usize = names.iter().map(|n| ds.split(n).map(|s| limit(s.len())).unwrap_or(0)).sum();
    let bar = Progress::new(total_clips as u64, "clips");
    let mut reports = Vec::new();
    let mut frames_done = 0usize;
    for name in &names {
        let split = ds.split(name)?;
        writer.begin_split(name)?;
        let mut rep = SplitReport { name: name.clone(), clips: 0, frames: 0, clamped_pose_steps: 0 };
        for c in 0..limit(split.len()) {
            let clip = split.read_clip(c)?;
            let clip = if a.mirror { clip.mirrored() } else { clip };
            let (tokens, clamped) = clip_tokens(&tokenizer, &poses, &clip, &device)?;
            rep.clamped_pose_steps += clamped;
            writer.write_clip(&tokens).with_context(|| format!("split {name} clip {c}"))?;
            rep.clips += 1;
            rep.frames += tokens.len();
            frames_done += tokens.len();
            bar.inc(1);
            bar.set_message(format!("{name}: {:.1} frames/s", frames_done as f64 / start.elapsed().as_secs_f64()));
        }
        reports.push(rep);
    }
    writer.finish()?;
    bar.finish();
    let seconds = start.elapsed().as_secs_f64();
    let report = TokenizeReport {
        out: a.out.display().to_string(),
        seconds,
        frames_per_s: frames_done as f64 / seconds,
        tokenizer_sha256,
        mirrored: a.mirror,
        splits: reports,
    };
    if a.json {
        super::print_json(&report)?;
    } else {
        for s in &report.splits {
            println!("{}: {} clips, {} frames ({} pose steps clamped)", s.name, s.clips, s.frames, s.clamped_pose_steps);
        }
        let mirrored = if a.mirror { " (mirrored clips)" } else { "" };
        println!("wrote {}{mirrored} in {:.0} s ({:.1} frames/s)", report.out, seconds, report.frames_per_s);
    }
    Ok(())
}
