//! `drivingworld train motion` / `eval motion`: the ego-motion estimator that reads the
//! path a video drives (used to score path following), and its own accuracy.

use super::batches;
use super::train::{open_split, resumes, save_atomically_with};
use crate::cli::{EvalMotionArgs, TrainMotionArgs};
use crate::progress::Progress;
use anyhow::{Context, Result};
use candle_core::{DType, Device};
use dw_data::{RelPose, SplitReader};
use dw_motion::{pairs_tensor, targets_tensor, AccuracyMeter, MotionAccuracy, MotionConfig, MotionNet, MotionTrainer};
use std::io::Write;
use std::time::Instant;

/// Frame pairs and the true step between them, for batch `step`.
fn batch(split: &SplitReader, seed: u64, step: u64, size: usize, cfg: &MotionConfig, device: &Device) -> Result<(candle_core::Tensor, candle_core::Tensor)> {
    let clips = batches::read_batch(split, seed, step, size, 2)?;
    let pairs: Vec<_> = clips.iter().map(|c| (&c.frames[0], &c.frames[1])).collect();
    let steps: Vec<RelPose> = clips.iter().map(|c| c.poses[0].step_to(&c.poses[1])).collect();
    Ok((pairs_tensor(&pairs, cfg, device)?, targets_tensor(&steps, cfg, device)?))
}

/// Step and path errors of `net` on the first `clips` clips of a split.
pub fn accuracy(net: &MotionNet, split: &SplitReader, clips: usize, horizons: &[usize]) -> Result<MotionAccuracy> {
    let mut meter = AccuracyMeter::new(horizons);
    for c in 0..clips.min(split.len()) {
        let clip = split.read_clip(c)?;
        meter.add(&clip.poses, &net.estimate(&clip.frames)?);
    }
    Ok(meter.finish())
}

pub fn train(a: TrainMotionArgs) -> Result<()> {
    let device = Device::Cpu;
    let ckpt = a.out.join("checkpoint");
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut tr = if resumes(&ckpt, &a.out, a.resume)? {
        let tr = MotionTrainer::resume(&ckpt, &device)?;
        eprintln!("resumed {} at step {}", ckpt.display(), tr.steps_done());
        tr
    } else {
        let train = open_split(&a.data, "train")?;
        let fs = train.frame_size().context("empty train split")?;
        let cfg = MotionConfig { image_height: fs.height as usize, image_width: fs.width as usize, ..MotionConfig::default() };
        MotionTrainer::new(&cfg, a.seed, a.lr, a.steps, &device)?
    };
    let cfg = tr.net().config().clone();
    let (train, val) = (open_split(&a.data, "train")?, open_split(&a.data, "val")?);
    let bar = Progress::new(tr.total_steps as u64, "steps");
    bar.set_position(tr.steps_done() as u64);
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(a.out.join("log.jsonl"))?;
    let mut last_ckpt = Instant::now();
    while tr.steps_done() < tr.total_steps {
        let (x, y) = batch(&train, a.seed, tr.steps_done() as u64, a.batch, &cfg, &device)?;
        let st = tr.step(&x, &y)?;
        bar.set_message(format!("loss {:.4} lr {:.1e} {:.0} pairs/s", st.loss, st.lr, a.batch as f64 / (st.ms / 1e3)));
        bar.inc(1);
        if st.step % 10 == 0 {
            writeln!(log, "{}", serde_json::to_string(&st)?)?;
        }
        let done = st.step >= tr.total_steps;
        if st.step % a.val_every == 0 || done {
            let acc = accuracy(tr.net(), &val, a.val_clips, &[10, 20, 30])?;
            eprintln!(
                "step {}: val step error dx {:.3} m, dy {:.4} m, yaw {:.3} deg; path error {:?}",
                st.step, acc.dx_mae_m, acc.dy_mae_m, acc.yaw_mae_deg, acc.path_error_m
            );
            writeln!(log, "{}", serde_json::json!({"step": st.step, "val": acc}))?;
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
    let acc = accuracy(&net, &split, a.clips, &[10, 20, 30])?;
    if a.json {
        super::print_json(&acc)?;
    } else {
        println!(
            "{} steps of {} clips ({} split): mean abs error dx {:.3} m, dy {:.4} m, yaw {:.3} deg per step",
            acc.steps,
            a.clips.min(split.len()),
            a.split,
            acc.dx_mae_m,
            acc.dy_mae_m,
            acc.yaw_mae_deg
        );
        for (h, e) in &acc.path_error_m {
            println!("  path integrated from the true frames, {:.1} s: {:.2} m from the logged pose", *h as f64 / 10.0, e);
        }
    }
    Ok(())
}
