//! `drivingworld train motion` / `eval motion`: the ego-motion estimator that reads the
//! path a video drives (used to score path following), and its own accuracy.

use super::batches;
use dw_pipeline::codes_sha256;
use super::train::{open_split, resumes, save_atomically_with};
use crate::cli::{EvalMotionArgs, TrainMotionArgs};
use crate::progress::Progress;
use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use dw_data::SplitReader;
use dw_motion::{pairs_tensor, targets_tensor, AccuracyMeter, MotionAccuracy, MotionConfig, MotionNet, MotionTrainer};
use dw_tokenizer::VideoTokenizer;
use dw_worldmodel::{TokenCache, TokenSplit};
use image::RgbImage;
use std::io::Write;
use std::ops::Range;
use std::path::Path;
use std::time::Instant;

/// The tokenizer's reconstructions of a dataset, decoded from its token cache: each frame
/// from the codes of the tokenizer's window ending at it, as a world-model rollout decodes.
pub struct Reconstructions {
    tokenizer: VideoTokenizer,
    cache: TokenCache,
}

impl Reconstructions {
    /// Opens `tokens` and the `tokenizer` that made it (checked by SHA-256).
    pub fn open(tokens: &Path, tokenizer: &Path) -> Result<Self> {
        let cache = TokenCache::open(tokens)?;
        let sha = codes_sha256(tokenizer)?;
        ensure!(
            sha == cache.manifest().tokenizer_sha256,
            "{} was made by tokenizer {}, but --tokenizer {} makes the codes of {sha}",
            tokens.display(),
            cache.manifest().tokenizer_sha256,
            tokenizer.display()
        );
        let tokenizer = dw_tokenizer::load_with_stored_config(tokenizer, &Device::Cpu)?;
        Ok(Self { tokenizer, cache })
    }

    /// Split `name` of the cache, checked clip by clip against the dataset's split.
    pub fn split(&self, name: &str, data: &SplitReader) -> Result<TokenSplit> {
        let split = self.cache.split(name)?;
        ensure!(split.len() == data.len(), "token cache split `{name}` has {} clips, the dataset's has {}", split.len(), data.len());
        for c in 0..split.len() {
            ensure!(split.clip_len(c) == data.clip_len(c)?, "clip {c} of `{name}`: {} frames in the token cache, {} in the dataset", split.clip_len(c), data.clip_len(c)?);
        }
        Ok(split)
    }

    /// Frames `ts` of `clip`, each decoded from the window of codes ending at it.
    pub fn frames(&self, split: &TokenSplit, clip: usize, ts: Range<usize>) -> Result<Vec<RgbImage>> {
        ensure!(!ts.is_empty(), "clip {clip}: no frames to decode in {ts:?}");
        let (lh, lw) = self.tokenizer.config().latent_hw();
        let from = (ts.start + 1).saturating_sub(self.tokenizer.config().context_window());
        let rows = split.window(clip, from, ts.end - from)?;
        // A row is [phi, v, codes...]; the decoder reads the codes.
        let codes: Vec<u32> = rows.chunks(lh * lw + 2).flat_map(|r| r[2..].iter().copied()).collect();
        let codes = Tensor::from_vec(codes, (1, ts.end - from, lh, lw), &Device::Cpu)?;
        dw_pipeline::tensor_to_frames(&self.tokenizer.decode_streaming(&codes, ts.start - from)?.squeeze(0)?)
    }
}

/// Frame pairs and the true step between them, for batch `step`; with reconstructions,
/// the first `share` of the pairs are decoded from the token cache.
fn batch(split: &SplitReader, recon: Option<(&Reconstructions, &TokenSplit, f64)>, seed: u64, step: u64, size: usize, cfg: &MotionConfig, device: &Device) -> Result<(Tensor, Tensor)> {
    let windows = batches::windows(split, seed, step, size, 2)?;
    let n_recon = recon.map_or(0, |(_, _, share)| (share * size as f64).round() as usize);
    let (mut firsts, mut seconds, mut steps) = (Vec::new(), Vec::new(), Vec::new());
    for (i, &(c, s)) in windows.iter().enumerate() {
        let clip = split.read_window(c, s, 2)?;
        steps.push(clip.poses[0].step_to(&clip.poses[1]));
        let mut frames = match recon {
            Some((r, tokens, _)) if i < n_recon => r.frames(tokens, c, s..s + 2)?,
            _ => clip.frames,
        };
        seconds.push(frames.pop().context("a pair needs 2 frames")?);
        firsts.push(frames.pop().context("a pair needs 2 frames")?);
    }
    let pairs: Vec<_> = firsts.iter().zip(&seconds).collect();
    Ok((pairs_tensor(&pairs, cfg, device)?, targets_tensor(&steps, cfg, device)?))
}

/// Step and path errors of `net` on the first `clips` clips of a split, on the frames
/// `frames(clip index, rendered frames)` gives: the rendered ones themselves, or a
/// tokenizer's reconstructions of them.
pub fn accuracy(net: &MotionNet, split: &SplitReader, clips: usize, horizons: &[usize], mut frames: impl FnMut(usize, Vec<RgbImage>) -> Result<Vec<RgbImage>>) -> Result<MotionAccuracy> {
    let mut meter = AccuracyMeter::new(horizons);
    for c in 0..clips.min(split.len()) {
        let clip = split.read_clip(c)?;
        let seen = frames(c, clip.frames)?;
        meter.add(&clip.poses, &net.estimate(&seen)?);
    }
    Ok(meter.finish())
}

pub fn train(a: TrainMotionArgs) -> Result<()> {
    let device = Device::Cpu;
    ensure!((0.0..=1.0).contains(&a.recon_share), "--recon-share must be in 0..=1, got {}", a.recon_share);
    let ckpt = a.out.join("checkpoint");
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut tr = if resumes(&ckpt, &a.out, a.resume)? {
        let tr = MotionTrainer::resume(&ckpt, &device)?;
        eprintln!("resumed {} at step {}", ckpt.display(), tr.steps_done());
        tr
    } else if let Some(w) = &a.init_from {
        eprintln!("fine-tuning {}", w.display());
        MotionTrainer::init_from(w, a.lr, a.steps, &device)?
    } else {
        let train = open_split(&a.data, "train")?;
        let fs = train.frame_size().context("empty train split")?;
        let base = match a.preset.as_str() {
            "small" => MotionConfig::default(),
            "tiny" => MotionConfig::tiny(),
            other => bail!("unknown motion preset `{other}` (known: small, tiny)"),
        };
        let cfg = MotionConfig { image_height: fs.height as usize, image_width: fs.width as usize, ..base };
        MotionTrainer::new(&cfg, a.seed, a.lr, a.steps, &device)?
    };
    let cfg = tr.net().config().clone();
    let (train, val) = (open_split(&a.data, "train")?, open_split(&a.data, "val")?);
    let fs = train.frame_size().context("empty train split")?;
    ensure!(
        (cfg.image_height, cfg.image_width) == (fs.height as usize, fs.width as usize),
        "the estimator takes {}x{} frames but {} has {}x{}",
        cfg.image_height,
        cfg.image_width,
        a.data.display(),
        fs.height,
        fs.width
    );
    let recon = a.tokens.as_deref().map(|t| Reconstructions::open(t, &a.tokenizer)).transpose()?;
    let recon_splits = match &recon {
        Some(r) => Some((r.split("train", &train)?, r.split("val", &val)?)),
        None => None,
    };
    let bar = Progress::new(tr.total_steps as u64, "steps");
    bar.set_position(tr.steps_done() as u64);
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(a.out.join("log.jsonl"))?;
    let mut last_ckpt = Instant::now();
    while tr.steps_done() < tr.total_steps {
        let mixed = recon.as_ref().zip(recon_splits.as_ref()).map(|(r, (t, _))| (r, t, a.recon_share));
        let (x, y) = batch(&train, mixed, a.seed, tr.steps_done() as u64, a.batch, &cfg, &device)?;
        let st = tr.step(&x, &y)?;
        bar.set_message(format!("loss {:.4} lr {:.1e} {:.0} pairs/s", st.loss, st.lr, a.batch as f64 / (st.ms / 1e3)));
        bar.inc(1);
        if st.step % 10 == 0 {
            writeln!(log, "{}", serde_json::to_string(&st)?)?;
        }
        let done = st.step >= tr.total_steps;
        if st.step % a.val_every == 0 || done {
            let acc = accuracy(tr.net(), &val, a.val_clips, &[10, 20, 30], |_, frames| Ok(frames))?;
            eprintln!(
                "step {}: val step error dx {:.3} m, dy {:.4} m, yaw {:.3} deg; path error {:?}",
                st.step, acc.dx_mae_m, acc.dy_mae_m, acc.yaw_mae_deg, acc.path_error_m
            );
            let on_recon = match recon.as_ref().zip(recon_splits.as_ref()) {
                Some((r, (_, v))) => {
                    let acc = accuracy(tr.net(), &val, a.val_clips, &[10, 20, 30], |c, rendered| r.frames(v, c, 0..rendered.len()))?;
                    eprintln!("  on the tokenizer's reconstructions: dx {:.3} m, dy {:.4} m, yaw {:.3} deg; path error {:?}", acc.dx_mae_m, acc.dy_mae_m, acc.yaw_mae_deg, acc.path_error_m);
                    Some(acc)
                }
                None => None,
            };
            writeln!(log, "{}", serde_json::json!({"step": st.step, "val": acc, "val_reconstructed": on_recon}))?;
        }
        if last_ckpt.elapsed().as_secs_f64() > a.ckpt_minutes * 60.0 || done {
            save_atomically_with(&ckpt, |dir| tr.save(dir))?;
            last_ckpt = Instant::now();
        }
    }
    bar.finish();
    let export = a.out.join("motion-f16.safetensors");
    tr.save_weights(&export, DType::F16)?;
    eprintln!("done: {}", export.display());
    Ok(())
}

pub fn eval(a: EvalMotionArgs) -> Result<()> {
    let net = MotionNet::load(&a.weights, &Device::Cpu)?;
    let split = open_split(&a.data, &a.split)?;
    let recon = a.tokens.as_deref().map(|t| Reconstructions::open(t, &a.tokenizer)).transpose()?;
    let tokens = recon.as_ref().map(|r| r.split(&a.split, &split)).transpose()?;
    let acc = accuracy(&net, &split, a.clips, &[10, 20, 30], |c, rendered| match recon.as_ref().zip(tokens.as_ref()) {
        Some((r, tokens)) => r.frames(tokens, c, 0..rendered.len()),
        None => Ok(rendered),
    })?;
    if a.json {
        super::print_json(&acc)?;
    } else {
        println!(
            "{} steps of {} clips ({} split{}): mean abs error dx {:.3} m, dy {:.4} m, yaw {:.3} deg per step",
            acc.steps,
            a.clips.min(split.len()),
            a.split,
            if recon.is_some() { ", frames decoded from the token cache" } else { "" },
            acc.dx_mae_m,
            acc.dy_mae_m,
            acc.yaw_mae_deg
        );
        for (h, e) in &acc.path_error_m {
            println!("  path integrated from the estimates, {:.1} s: {:.2} m from the logged pose", *h as f64 / 10.0, e);
        }
    }
    Ok(())
}
