//! `drivingworld train world`: train the world model (or the GPT-2 baseline) on a token
//! cache, resumable, with progress, fixed validation windows, checkpoints and loss curves.

use super::train::{resumes, save_atomically_with};
use crate::cli::TrainWorldArgs;
use crate::plot::{line_plot, Series};
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use dw_worldmodel::{DrivingWorld, Gpt2Baseline, TokenCache, TokenSplit, TrainConfig, Trainer, WorldModel, WorldModelConfig};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// What a run folder says about its data (written once, checked on resume).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct RunInfo {
    arch: String,
    preset: String,
    tokens: String,
    /// `--extra-tokens` caches, as given (the latest call's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    extra_tokens: Vec<String>,
    tokenizer_sha256: String,
    batch: usize,
    frames: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ValRecord {
    step: usize,
    loss: f64,
    pose_loss: f64,
    image_loss: f64,
    train_loss: f64,
}

pub fn run(a: TrainWorldArgs) -> Result<()> {
    match a.arch.as_str() {
        "drivingworld" => train::<DrivingWorld>(a),
        "gpt2" => train::<Gpt2Baseline>(a),
        other => bail!("unknown --arch `{other}` (expected drivingworld or gpt2)"),
    }
}

/// Mean clean-input loss over fixed validation windows, as the record `val.jsonl` keeps
/// (beside `train_loss`, the mean training loss since the last record).
fn validate<M: WorldModel>(tr: &Trainer<M>, val: &TokenSplit, windows: &[(usize, usize)], frames: usize, batch: usize, train_loss: f64, device: &Device) -> Result<ValRecord> {
    let (mut loss, mut pose, mut image) = (0.0, 0.0, 0.0);
    for chunk in windows.chunks(batch) {
        let x = val.windows_tensor(chunk, frames, device)?;
        let st = tr.eval(&x)?;
        let w = chunk.len() as f64;
        loss += st.loss * w;
        pose += st.pose_loss * w;
        image += st.image_loss * w;
    }
    let n = windows.len() as f64;
    Ok(ValRecord { step: tr.steps_done(), loss: loss / n, pose_loss: pose / n, image_loss: image / n, train_loss })
}

/// For each code of `tokenizer` (which must have made the codes `codes_sha256`), the nearest
/// of its first `old` codes ([`dw_tokenizer::VideoTokenizer::nearest_codes`]).
fn nearest_old_codes(tokenizer: &Path, codes_sha256: &str, old: usize) -> Result<Vec<usize>> {
    let sha = dw_pipeline::codes_sha256(tokenizer)?;
    if sha != codes_sha256 {
        bail!("--tokenizer {} makes the codes of {sha}, but --tokens holds the codes of tokenizer {codes_sha256}", tokenizer.display());
    }
    dw_tokenizer::load_with_stored_config(tokenizer, &Device::Cpu)?.nearest_codes(old)
}

fn train<M: WorldModel>(a: TrainWorldArgs) -> Result<()> {
    let device = Device::Cpu;
    let cache = TokenCache::open(&a.tokens)?;
    let ckpt = a.out.join("checkpoint");
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let info = RunInfo {
        arch: M::ARCH.to_string(),
        preset: a.preset.clone(),
        tokens: a.tokens.display().to_string(),
        extra_tokens: a.extra_tokens.iter().map(|p| p.display().to_string()).collect(),
        tokenizer_sha256: cache.manifest().tokenizer_sha256.clone(),
        batch: a.batch,
        frames: a.frames,
    };
    let info_path = a.out.join("run.json");
    // Set by a warm start (not a resume), whose loss before any step is then measured.
    let mut warm_started = false;
    let mut tr: Trainer<M> = if resumes(&ckpt, &a.out, a.resume)? {
        if let Ok(text) = std::fs::read_to_string(&info_path) {
            let old: RunInfo = serde_json::from_str(&text).with_context(|| format!("parsing {}", info_path.display()))?;
            if old.tokenizer_sha256 != info.tokenizer_sha256 || old.arch != info.arch {
                bail!("{} was trained by arch {} on tokens of tokenizer {}; --tokens has tokenizer {} and --arch {}", a.out.display(), old.arch, old.tokenizer_sha256, info.tokenizer_sha256, info.arch);
            }
            if old.extra_tokens != info.extra_tokens {
                eprintln!("note: the run's last call trained with --extra-tokens {:?}, this one with {:?}", old.extra_tokens, info.extra_tokens);
            }
        }
        let mut tr = Trainer::<M>::resume(&ckpt, &device)?;
        eprintln!("resumed {} at step {}", ckpt.display(), tr.steps_done());
        if let Some(n) = a.schedule_steps {
            eprintln!("schedule now ends at step {n} (was {})", tr.train_config().total_steps);
            tr.set_total_steps(n)?;
        }
        if let Some(k) = a.turn_weight {
            eprintln!("turn weight now {k} (was {})", tr.train_config().turn_weight);
            tr.set_turn_weight(k)?;
        }
        tr
    } else {
        // The preset names the architecture; the token cache decides grid and vocabularies.
        let m = cache.manifest();
        let mut cfg = WorldModelConfig { image_h: m.image_h, image_w: m.image_w, codebook_size: m.codebook_size, phi_vocab: m.phi_vocab, v_vocab: m.v_vocab, ..WorldModelConfig::preset(&a.preset)? };
        cfg.balanced_attention = !a.no_balanced_attention;
        cfg.rms.enabled = !a.no_rms;
        let train = TrainConfig { lr: a.lr, min_lr: a.lr / 10.0, warmup_steps: a.warmup, total_steps: a.steps, seed: a.seed, turn_weight: a.turn_weight.unwrap_or(0.0), ..TrainConfig::default() };
        match &a.init_from {
            Some(w) => {
                let named = dw_worldmodel::read_meta(w).with_context(|| format!("--init-from {}", w.display()))?.tokenizer_sha256;
                match named.filter(|t| *t != info.tokenizer_sha256) {
                    Some(t) if a.new_codes => eprintln!("--new-codes: {} learned the codes of tokenizer {t}; they are read as the codes of {}", w.display(), info.tokenizer_sha256),
                    Some(t) => bail!("--init-from {} learned the codes of tokenizer {t}, but --tokens holds the codes of tokenizer {}: a warm start needs the same tokenizer (or --new-codes, to start from them anyway)", w.display(), info.tokenizer_sha256),
                    None => {}
                }
                let mut tr = Trainer::<M>::warm_start(w, train, a.rewarm, &device).with_context(|| format!("--init-from {}", w.display()))?;
                let learned = tr.model().config().codebook_size;
                if a.new_codes && cfg.codebook_size > learned {
                    let tok = a.tokenizer.as_ref().ok_or_else(|| {
                        anyhow::anyhow!("--tokens holds {} codes, --init-from {} learned {learned}: growing its vocabulary needs --tokenizer, the weights that made --tokens", cfg.codebook_size, w.display())
                    })?;
                    let parents = nearest_old_codes(tok, &info.tokenizer_sha256, learned)?;
                    tr.grow_image_vocab(&parents)?;
                    eprintln!("image vocabulary grown {learned} -> {} codes: each new code starts as its nearest old code in {}", parents.len(), tok.display());
                } else if let Some(tok) = &a.tokenizer {
                    eprintln!("note: --tokenizer {} is not read: --tokens holds no more codes than --init-from learned", tok.display());
                }
                if tr.model().config() != &cfg {
                    bail!("--init-from {}: its config differs from --preset {} with these flags on this token cache", w.display(), a.preset);
                }
                eprintln!("warm start from {} at step {} (fresh optimizer moments)", w.display(), tr.steps_done());
                warm_started = true;
                tr
            }
            None => Trainer::<M>::new(&cfg, train, &device)?,
        }
    };
    let cfg = tr.model().config().clone();
    cache.manifest().check_model(&cfg)?;
    if a.frames < 2 || a.frames > cfg.context_frames + 1 {
        bail!("--frames must be in 2..={} (context_frames + 1), got {}", cfg.context_frames + 1, a.frames);
    }
    if a.batch == 0 {
        bail!("--batch must be >= 1");
    }
    let mut train_split = cache.split("train")?;
    for dir in &a.extra_tokens {
        let extra = TokenCache::open(dir)?;
        cache.manifest().check_same_codes(extra.manifest()).with_context(|| format!("--extra-tokens {}", dir.display()))?;
        let split = extra.split("train")?;
        let mirrored = if extra.manifest().mirrored { "mirrored " } else { "" };
        eprintln!("--extra-tokens {}: {} {mirrored}train clips, {} frames", dir.display(), split.len(), split.total_frames());
        train_split.extend(&split)?;
    }
    // Written once the data is known good, so a refused --extra-tokens leaves no trace.
    std::fs::write(&info_path, serde_json::to_string_pretty(&info)?)?;
    let val_split = cache.split("val")?;
    let val_windows: Vec<(usize, usize)> = val_split.tiled_windows(a.frames).into_iter().take(a.val_windows).collect();
    if val_windows.is_empty() {
        bail!("{}: the val split has no window of {} frames", a.tokens.display(), a.frames);
    }
    let total = tr.train_config().total_steps;
    eprintln!(
        "world model {} ({} params, balanced attention {}, RMS {}): {} -> {} steps, batch {}x{} frames, {} train clips / {} frames",
        M::ARCH,
        M::param_count(&cfg),
        cfg.balanced_attention,
        cfg.rms.enabled,
        tr.steps_done(),
        total,
        a.batch,
        a.frames,
        train_split.len(),
        train_split.total_frames()
    );
    let seed = tr.train_config().seed;
    let turn_weight = tr.train_config().turn_weight;
    let sampler = train_split.window_sampler(a.frames, turn_weight)?;
    if let Some((drawn, windows)) = sampler.turning_share() {
        eprintln!("turn weight {turn_weight}: windows turning more than average are {:.1}% of draws ({:.1}% of windows)", drawn * 100.0, windows * 100.0);
    }
    let bar = Progress::new(total as u64, "steps");
    bar.set_position(tr.steps_done() as u64);
    let open = |name: &str| std::fs::OpenOptions::new().create(true).append(true).open(a.out.join(name));
    let (mut log, mut val_log) = (open("log.jsonl")?, open("val.jsonl")?);
    let mut last_ckpt = Instant::now();
    let mut recent = Vec::new();
    let stop = a.until.map_or(total, |u| u.min(total));
    if warm_started {
        // What the starting weights know of this data, before any step.
        let rec = validate(&tr, &val_split, &val_windows, a.frames, a.batch, f64::NAN, &device)?;
        writeln!(val_log, "{}", serde_json::to_string(&rec)?)?;
        eprintln!("step {} (the warm start, before training): val loss {:.4} (pose {:.4}, image {:.4})", rec.step, rec.loss, rec.pose_loss, rec.image_loss);
    }
    while tr.steps_done() < stop {
        let x = train_split.windows_tensor(&sampler.draw(seed, tr.steps_done() as u64, a.batch), a.frames, &device)?;
        let st = tr.step(&x)?;
        recent.push(st.loss);
        bar.set_message(format!(
            "loss {:.3} (pose {:.3} image {:.3}) lr {:.1e} |g| {:.2} {:.0} tokens/s",
            st.loss, st.pose_loss, st.image_loss, st.lr, st.grad_norm, st.tokens_per_s
        ));
        bar.inc(1);
        if st.step % 10 == 0 {
            writeln!(log, "{}", serde_json::to_string(&st)?)?;
        }
        let done = st.step >= stop;
        if st.step % a.val_every == 0 || done {
            let train_loss = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
            recent.clear();
            let rec = validate(&tr, &val_split, &val_windows, a.frames, a.batch, train_loss, &device)?;
            writeln!(val_log, "{}", serde_json::to_string(&rec)?)?;
            eprintln!("step {}: val loss {:.4} (pose {:.4}, image {:.4}), train loss {train_loss:.4}", rec.step, rec.loss, rec.pose_loss, rec.image_loss);
            if let Err(e) = plot_curves(&a.out) {
                eprintln!("warning: no loss curve: {e:#}");
            }
        }
        if last_ckpt.elapsed().as_secs_f64() > a.ckpt_minutes * 60.0 || done {
            save_atomically_with(&ckpt, |dir| tr.save(dir))?;
            last_ckpt = Instant::now();
        }
    }
    bar.finish();
    if tr.steps_done() < total {
        // A snapshot to ship or to warm-start from (`--init-from`: the step is in the file).
        let snapshot = a.out.join(format!("world-f16-step{}.safetensors", tr.steps_done()));
        tr.export_f16(&snapshot, Some(&info.tokenizer_sha256))?;
        eprintln!("stopped at step {} of {total} (--until): {}; continue with --resume", tr.steps_done(), snapshot.display());
        return Ok(());
    }
    let export = a.out.join("world-f16.safetensors");
    tr.export_f16(&export, Some(&info.tokenizer_sha256))?;
    eprintln!("done: {} (f16 weights for shipping)", export.display());
    Ok(())
}

/// loss.png: training loss (every 10th step) and validation loss.
fn plot_curves(out: &Path) -> Result<()> {
    let read = |name: &str| -> Result<Vec<serde_json::Value>> {
        let text = std::fs::read_to_string(out.join(name))?;
        Ok(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
    };
    let pts = |rows: &[serde_json::Value], k: &str| -> Vec<(f64, f64)> {
        rows.iter().map(|v| (v["step"].as_f64().unwrap_or(0.0), v[k].as_f64().unwrap_or(f64::NAN))).collect()
    };
    let (steps, vals) = (read("log.jsonl")?, read("val.jsonl")?);
    let (train, val, val_pose, val_image) = (pts(&steps, "loss"), pts(&vals, "loss"), pts(&vals, "pose_loss"), pts(&vals, "image_loss"));
    line_plot(
        &out.join("loss.png"),
        "world model loss (cross-entropy, nats)",
        "step",
        "loss",
        &[
            Series { name: "train", points: &train },
            Series { name: "val", points: &val },
            Series { name: "val pose tokens", points: &val_pose },
            Series { name: "val image tokens", points: &val_image },
        ],
        false,
    )
}
