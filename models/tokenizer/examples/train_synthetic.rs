//! Trains a tokenizer on the crate's synthetic driving scenes and reports PSNR and code
//! usage on held-out clips: the sizing run for the `small` preset.
//!
//! cargo run --release -p dw-tokenizer --example train_synthetic -- \
//!     [--preset small] [--config cfg.json] [--minutes 60] [--steps N] [--batch 2] [--frames 4] \
//!     [--lr 4e-4] [--eval-every 250] [--out runs/tok] [--resume runs/tok] [--bench]

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use dw_tokenizer::{bench, evaluate, synthetic, TokenizerConfig, TrainConfig, Trainer};
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

struct Args {
    preset: String,
    config: Option<PathBuf>,
    minutes: f64,
    steps: usize,
    batch: usize,
    frames: usize,
    lr: f64,
    eval_every: usize,
    out: Option<PathBuf>,
    resume: Option<PathBuf>,
    bench: bool,
    per_frame: bool,
}

fn parse() -> Result<Args> {
    let mut a = Args {
        preset: "small".into(),
        config: None,
        minutes: 60.0,
        steps: usize::MAX,
        batch: 2,
        frames: 4,
        lr: 4e-4,
        eval_every: 250,
        out: None,
        resume: None,
        bench: false,
        per_frame: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--preset" => a.preset = val()?,
            "--config" => a.config = Some(val()?.into()),
            "--minutes" => a.minutes = val()?.parse()?,
            "--steps" => a.steps = val()?.parse()?,
            "--batch" => a.batch = val()?.parse()?,
            "--frames" => a.frames = val()?.parse()?,
            "--lr" => a.lr = val()?.parse()?,
            "--eval-every" => a.eval_every = val()?.parse()?,
            "--out" => a.out = Some(val()?.into()),
            "--resume" => a.resume = Some(val()?.into()),
            "--bench" => a.bench = true,
            "--per-frame" => a.per_frame = true,
            _ => bail!("unknown flag {flag}"),
        }
    }
    Ok(a)
}

fn main() -> Result<()> {
    let args = parse()?;
    let device = Device::Cpu;
    let mut cfg = match &args.config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
        None => TokenizerConfig::preset(&args.preset)?,
    };
    if args.per_frame {
        cfg.temporal = false;
    }
    println!("{}", bench::describe(&cfg)?);
    let hw = (cfg.image_height, cfg.image_width);
    if args.bench {
        for _ in 0..2 {
            let c0 = bench::process_cpu_seconds().unwrap_or(0.0);
            let t = bench::train_step_ms(&cfg, args.batch, args.frames, 3)?;
            let cpu = (bench::process_cpu_seconds().unwrap_or(0.0) - c0) * 1e3 / 4.0;
            println!(
                "train step {}x{}: {:.0} ms wall (fwd {:.0}, bwd {:.0}, opt {:.0}), {cpu:.0} ms cpu per step",
                args.batch, args.frames, t.total_ms, t.forward_ms, t.backward_ms, t.optimizer_ms
            );
        }
        // A loaded model holds plain tensors, not variables: no autograd bookkeeping.
        let path = std::env::temp_dir().join("dw-tokenizer-bench.safetensors");
        Trainer::new(&cfg, &TrainConfig::default(), &device)?.export(&path, DType::F32)?;
        let model = dw_tokenizer::load(&path, &cfg, &device)?;
        let t = bench::throughput(&model, 1, 8, 3)?;
        println!("encode {:.1} frames/s, decode {:.1} frames/s (1 clip x 8 frames)", t.encode_fps, t.decode_fps);
        return Ok(());
    }
    let train_cfg = TrainConfig { lr: args.lr, min_lr: args.lr / 10.0, total_steps: args.steps.min(100_000), ..Default::default() };
    let mut trainer = match &args.resume {
        Some(dir) => Trainer::resume(dir, &device)?,
        None => Trainer::new(&cfg, &train_cfg, &device)?,
    };
    let held_out: Vec<Tensor> =
        (0..8).map(|i| synthetic::clips(1_000_000 + 2 * i, 2, 4, 40, hw, &device)).collect::<Result<_>>()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(trainer.steps_done() as u64);
    let start = Instant::now();
    let mut window = (0.0, 0.0, 0usize);
    while trainer.steps_done() < args.steps && start.elapsed().as_secs_f64() < args.minutes * 60.0 {
        let frames = synthetic::clips(rng.random_range(0..1_000_000), args.batch, args.frames, rng.random_range(0..300), hw, &device)?;
        let s = trainer.step(&frames)?;
        window = (window.0 + s.psnr, window.1 + s.ms, window.2 + 1);
        if s.step % 25 == 0 {
            println!(
                "step {} lr {:.2e} loss {:.4} (charb {:.4} ssim {:.4} cb {:.4}) psnr {:.2} ppl {:.0} active {:.2} restarted {} grad {:.2} {:.0} ms",
                s.step, s.lr, s.loss.total, s.loss.charbonnier, s.loss.structural, s.loss.codebook,
                window.0 / window.2 as f64, s.perplexity, s.active_codes, s.restarted, s.grad_norm, window.1 / window.2 as f64
            );
            window = (0.0, 0.0, 0);
        }
        if s.step % args.eval_every == 0 {
            let e = evaluate(trainer.model(), &held_out)?;
            println!(
                "eval step {} at {:.1} min: psnr {:.2} dB, ssim {:.3}, usage {:.1}% ({} dead), perplexity {:.0}",
                s.step,
                start.elapsed().as_secs_f64() / 60.0,
                e.psnr,
                e.ssim,
                100.0 * e.usage.usage_fraction(),
                e.usage.dead(),
                e.usage.perplexity()
            );
            if let Some(out) = &args.out {
                trainer.save(out)?;
            }
        }
    }
    let e = evaluate(trainer.model(), &held_out)?;
    println!("final: step {} psnr {:.2} dB usage {:.1}%", trainer.steps_done(), e.psnr, 100.0 * e.usage.usage_fraction());
    if let Some(out) = &args.out {
        trainer.save(out)?;
        trainer.export(&out.join("tokenizer-f16.safetensors"), DType::F16)?;
    }
    Ok(())
}
