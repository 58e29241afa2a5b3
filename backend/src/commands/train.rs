//! `drivingworld train tokenizer`: train the temporal-aware VQ tokenizer on a dataset,
//! resumable, with a progress bar, periodic validation, checkpoints and a loss curve.

use super::batches;
use crate::cli::{TrainCommand, TrainTokenizerArgs};
use crate::plot::{line_plot, Series};
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use dw_data::{Dataset, SplitReader};
use dw_tokenizer::{psnr, CodeUsage, DecoderLayout, TokenizerConfig, TrainConfig, Trainer};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

pub fn run(cmd: TrainCommand) -> Result<()> {
    match cmd {
        TrainCommand::Tokenizer(a) => tokenizer(a),
        TrainCommand::World(a) => super::train_world::run(a),
        TrainCommand::Motion(a) => super::motion::train(a),
    }
}

/// The split file of a dataset, opened on its own so it can move to a reader thread.
pub fn open_split(data: &Path, name: &str) -> Result<SplitReader> {
    let ds = Dataset::open(data)?;
    let entry = ds.manifest().split(name).with_context(|| format!("{}: no `{name}` split", data.display()))?;
    Ok(SplitReader::open(data.join(&entry.file))?)
}

/// Whether a run resumes the checkpoint in `ckpt` (`--resume` and one is there); refuses
/// to start a fresh run over an existing checkpoint.
pub fn resumes(ckpt: &Path, out: &Path, resume: bool) -> Result<bool> {
    let exists = ckpt.join("trainer.json").is_file();
    if resume && !exists {
        eprintln!("no checkpoint in {}: starting fresh", ckpt.display());
    } else if !resume && exists {
        bail!("{} already holds a checkpoint: pass --resume to continue it, or choose another --out", out.display());
    }
    Ok(resume && exists)
}

/// One line of `log.jsonl` per logged step, one of `val.jsonl` per validation.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ValRecord {
    step: usize,
    psnr: f64,
    code_usage: f64,
    perplexity: f64,
    train_loss: f64,
}

/// Reconstruction PSNR and code usage of the model over fixed validation windows.
fn validate(tr: &Trainer, val: &SplitReader, seed: u64, windows: usize, frames: usize, device: &Device) -> Result<(f64, CodeUsage)> {
    let mut usage = CodeUsage::new(tr.config().codebook_size);
    let mut total = 0.0;
    for k in 0..windows {
        // Fixed windows: the batch generator under a seed of its own.
        let clips = batches::read_batch(val, seed ^ 0x5EED_0F_0A11, k as u64, 1, frames)?;
        let x = batches::frames_tensor(&clips, device)?;
        let out = tr.model().forward_train(&x)?;
        total += psnr(&out.recon.clamp(-1.0, 1.0)?, &x)?;
        usage.add(&out.codes)?;
    }
    Ok((total / windows as f64, usage))
}

fn tokenizer(a: TrainTokenizerArgs) -> Result<()> {
    let device = Device::Cpu;
    let ckpt = a.out.join("checkpoint");
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut tr = if resumes(&ckpt, &a.out, a.resume)? {
        let mut tr = Trainer::resume(&ckpt, &device)?;
        eprintln!("resumed {} at step {}", ckpt.display(), tr.steps_done());
        if a.decoder_only && !tr.decoder_only() {
            bail!("{} trains the whole tokenizer, not only its decoder: resume it without --decoder-only", ckpt.display());
        }
        if a.grow_decoder > tr.config().decoder_extra_blocks {
            bail!("{} has {} grown decoder block(s) per level, not --grow-decoder {}: resume it as it was started", ckpt.display(), tr.config().decoder_extra_blocks, a.grow_decoder);
        }
        if let Some(name) = &a.decoder_layout {
            if tr.config().decoder.as_ref() != Some(&DecoderLayout::preset(name)?) {
                bail!("{} was not started with --decoder-layout {name}: resume it as it was started", ckpt.display());
            }
        }
        if let Some(n) = a.grow_codebook.filter(|&n| n != tr.config().codebook_size) {
            bail!("{} has a codebook of {} codes, not --grow-codebook {n}: resume it as it was started", ckpt.display(), tr.config().codebook_size);
        }
        if let Some(w) = a.log_mse_weight {
            let stored = tr.train_config().loss.log_mse_weight;
            if w != stored {
                bail!("{} was started with --log-mse-weight {stored}, not {w}: resume it as it was started", ckpt.display());
            }
        }
        if let Some(n) = a.schedule_steps {
            eprintln!("schedule now ends at step {n} (was {})", tr.train_config().total_steps);
            tr.set_total_steps(n)?;
        }
        tr
    } else {
        let mut cfg = TokenizerConfig::preset(&a.preset)?;
        if a.no_temporal {
            cfg = cfg.per_frame();
        }
        let mut train = TrainConfig { lr: a.lr, total_steps: a.steps, seed: a.seed, ..TrainConfig::default() };
        match a.log_mse_weight {
            Some(w) if !(w.is_finite() && w >= 0.0) => bail!("--log-mse-weight {w}: must be a finite weight >= 0"),
            Some(w) => train.loss.log_mse_weight = w,
            None => {}
        }
        match (&a.init_from, a.init_step) {
            (Some(w), Some(step)) => {
                let mut tr = Trainer::warm_start(w, &train, step, a.rewarm, &device)
                    .with_context(|| format!("--init-from {}", w.display()))?;
                // A grown decoder or codebook is still the preset's tokenizer.
                cfg.decoder_extra_blocks = tr.config().decoder_extra_blocks;
                cfg.decoder = tr.config().decoder.clone();
                cfg.codebook_size = cfg.codebook_size.max(tr.config().codebook_size);
                let diff = tr.config().differences(&cfg);
                if !diff.is_empty() {
                    bail!("--init-from {}: not a {} tokenizer{}: {}", w.display(), a.preset, if a.no_temporal { " (--no-temporal)" } else { "" }, diff.join(", "));
                }
                eprintln!("warm start from {} at step {step} (fresh optimizer moments)", w.display());
                if a.grow_decoder > 0 {
                    let params = tr.parameter_count();
                    tr.grow_decoder(a.grow_decoder)?;
                    eprintln!("decoder grown by {} ResBlock(s) per level: {params} -> {} params, decoding as before", a.grow_decoder, tr.parameter_count());
                }
                if let Some(name) = &a.decoder_layout {
                    let params = tr.parameter_count();
                    tr.relayout_decoder(DecoderLayout::preset(name)?)?;
                    let cost = dw_tokenizer::TokenizerCost::of(tr.config());
                    eprintln!("decoder laid out as `{name}`: {params} -> {} params, {:.2} GFLOP a decoded frame", tr.parameter_count(), cost.decode_gflop);
                }
                if let Some(n) = a.grow_codebook {
                    tr.grow_codebook(n)?;
                    eprintln!("codebook grown to {n} codes: the trained ones keep their indices, restarts place the new ones");
                }
                if a.decoder_only {
                    // A fine-tune of a fine-tune still makes the first tokenizer's codes.
                    let parent = dw_pipeline::codes_sha256(w)?;
                    tr.freeze_codes(&parent)?;
                    eprintln!("decoder only: the encoder and codebook stay those of tokenizer {}", &parent[..12]);
                }
                tr
            }
            _ if a.decoder_only => bail!("--decoder-only fine-tunes a trained tokenizer: pass it with --init-from FILE --init-step 0"),
            _ => Trainer::new(&cfg, &train, &device)?,
        }
    };
    let cfg = tr.config().clone();
    let total = tr.train_config().total_steps;
    let train_split = Arc::new(open_split(&a.data, "train")?);
    let val_split = open_split(&a.data, "val")?;
    if let Some(fs) = train_split.frame_size() {
        if fs.height as usize != cfg.image_height || fs.width as usize != cfg.image_width {
            bail!("{}: frames are {}x{} but the {} tokenizer takes {}x{} (HxW)", a.data.display(), fs.height, fs.width, a.preset, cfg.image_height, cfg.image_width);
        }
    }
    std::fs::write(a.out.join("tokenizer.json"), serde_json::to_string_pretty(&cfg)?)?;
    eprintln!(
        "tokenizer {} ({} params, temporal {}{}): {} -> {} steps, batch {}x{} frames",
        a.preset,
        tr.parameter_count(),
        cfg.temporal,
        if tr.decoder_only() { ", decoder only" } else { "" },
        tr.steps_done(),
        total,
        a.batch,
        a.frames
    );

    let seed = tr.train_config().seed;
    let rx = batches::prefetch(train_split.clone(), seed, tr.steps_done() as u64, a.batch, a.frames, 4);
    let bar = Progress::new(total as u64, "steps");
    bar.set_position(tr.steps_done() as u64);
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(a.out.join("log.jsonl"))?;
    let mut val_log = std::fs::OpenOptions::new().create(true).append(true).open(a.out.join("val.jsonl"))?;
    let mut last_ckpt = Instant::now();
    let mut recent = Vec::new();
    let stop = a.until.map_or(total, |u| u.min(total));
    while tr.steps_done() < stop {
        let clips = rx.recv().context("batch reader stopped")??;
        let x = batches::frames_tensor(&clips, &device)?;
        let st = tr.step(&x)?;
        recent.push(st.loss.total);
        let fps = (a.batch * a.frames) as f64 / (st.ms / 1e3);
        bar.set_message(format!(
            "loss {:.4} (charb {:.4} ssim {:.4} cb {:.4}) psnr {:.1} usage {:.0}% {:.1} frames/s",
            st.loss.total, st.loss.charbonnier, st.loss.structural, st.loss.codebook, st.psnr, st.active_codes * 100.0, fps
        ));
        bar.inc(1);
        if st.step % 10 == 0 {
            writeln!(log, "{}", serde_json::to_string(&st)?)?;
        }
        let done = st.step >= stop;
        if st.step % a.val_every == 0 || done {
            let (vp, usage) = validate(&tr, &val_split, seed, a.val_windows, a.frames, &device)?;
            let mean = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
            recent.clear();
            let rec = ValRecord { step: st.step, psnr: vp, code_usage: usage.usage_fraction(), perplexity: usage.perplexity(), train_loss: mean };
            writeln!(val_log, "{}", serde_json::to_string(&rec)?)?;
            eprintln!("step {}: val psnr {:.2} dB, code usage {:.1}%, perplexity {:.0}, train loss {:.4}", rec.step, rec.psnr, rec.code_usage * 100.0, rec.perplexity, mean);
            if let Err(e) = plot_curves(&a.out) {
                eprintln!("warning: no loss curve: {e:#}");
            }
        }
        if last_ckpt.elapsed().as_secs_f64() > a.ckpt_minutes * 60.0 || done {
            save_atomically(&tr, &ckpt)?;
            last_ckpt = Instant::now();
        }
    }
    bar.finish();
    if tr.steps_done() < total {
        let snapshot = a.out.join(format!("tokenizer-f16-step{}.safetensors", tr.steps_done()));
        tr.export(&snapshot, DType::F16)?;
        eprintln!("stopped at step {} of {total} (--until): {}; continue with --resume", tr.steps_done(), snapshot.display());
        return Ok(());
    }
    let export = a.out.join("tokenizer-f16.safetensors");
    tr.export(&export, DType::F16)?;
    eprintln!("done: {} (f16 weights for shipping)", export.display());
    Ok(())
}

/// Save into a temporary folder, then swap it in, so a kill mid-save keeps the old one.
fn save_atomically(tr: &Trainer, dir: &Path) -> Result<()> {
    save_atomically_with(dir, |tmp| tr.save(tmp))
}

/// [`save_atomically`] for any saver that writes a checkpoint folder.
pub fn save_atomically_with(dir: &Path, save: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    let old = dir.with_extension("old");
    let _ = std::fs::remove_dir_all(&tmp);
    save(&tmp)?;
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(dir, &old)?;
    }
    std::fs::rename(&tmp, dir)?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// loss.png from log.jsonl and psnr.png from val.jsonl.
fn plot_curves(out: &Path) -> Result<()> {
    let read = |name: &str| -> Result<Vec<serde_json::Value>> {
        let text = std::fs::read_to_string(out.join(name))?;
        Ok(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
    };
    let steps = read("log.jsonl")?;
    let get = |v: &serde_json::Value, k: &str| v["loss"][k].as_f64().unwrap_or(f64::NAN);
    let series = |k: &str| steps.iter().map(|v| (v["step"].as_f64().unwrap_or(0.0), get(v, k))).collect::<Vec<_>>();
    let (total, charb, ssim) = (series("total"), series("charbonnier"), series("structural"));
    line_plot(
        &out.join("loss.png"),
        "tokenizer training loss",
        "step",
        "loss",
        &[Series { name: "total", points: &total }, Series { name: "charbonnier", points: &charb }, Series { name: "1 - SSIM", points: &ssim }],
        // A weighted log-MSE term (minus the PSNR) takes the total below zero.
        total.iter().all(|&(_, y)| y > 0.0),
    )?;
    let vals = read("val.jsonl")?;
    let psnr: Vec<(f64, f64)> = vals.iter().map(|v| (v["step"].as_f64().unwrap_or(0.0), v["psnr"].as_f64().unwrap_or(f64::NAN))).collect();
    let usage: Vec<(f64, f64)> = vals.iter().map(|v| (v["step"].as_f64().unwrap_or(0.0), 30.0 * v["code_usage"].as_f64().unwrap_or(f64::NAN))).collect();
    line_plot(&out.join("val.png"), "validation", "step", "PSNR dB / code usage x30", &[Series { name: "val PSNR (dB)", points: &psnr }, Series { name: "code usage x 30", points: &usage }], false)
}
