//! Size and speed reports: parameter counts per part, and encode/decode/training
//! throughput on random frames (what the CLI's `bench` prints).

use crate::checkpoint::expected_tensors;
use crate::config::TokenizerConfig;
use crate::model::VideoTokenizer;
use crate::train::{TrainConfig, Trainer};
use anyhow::Result;
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use std::time::Instant;

/// CPU seconds (user + system) this process has used, from /proc/self/stat on Linux.
/// On a shared machine this is a steadier cost measure than wall time.
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// One line per config: geometry, codebook and parameter counts by part.
pub fn describe(cfg: &TokenizerConfig) -> Result<String> {
    let mut parts: BTreeMap<String, usize> = BTreeMap::new();
    for (name, shape) in expected_tensors(cfg)? {
        let part = name.split('.').next().unwrap_or("").to_string();
        *parts.entry(part).or_default() += shape.elem_count();
    }
    let total: usize = parts.values().sum();
    let (h, w) = cfg.latent_hw();
    let list: Vec<String> = parts.iter().map(|(k, v)| format!("{k} {:.2}M", *v as f64 / 1e6)).collect();
    Ok(format!(
        "{}x{} -> {h}x{w} = {} tokens/frame (downsample {}), codebook {} x {}, temporal {}: {:.2}M params ({})",
        cfg.image_height,
        cfg.image_width,
        cfg.num_tokens_per_frame(),
        cfg.downsample(),
        cfg.codebook_size,
        cfg.code_dim,
        match cfg.temporal {
            true => format!("window {}", cfg.temporal_window),
            false => "off".into(),
        },
        total as f64 / 1e6,
        list.join(", ")
    ))
}

/// Frames per second of `encode` and `decode_codes` on clips (batch, frames).
#[derive(Debug, Clone, Copy)]
pub struct Throughput {
    pub encode_fps: f64,
    pub decode_fps: f64,
}

fn random_frames(cfg: &TokenizerConfig, batch: usize, frames: usize, device: &Device) -> Result<Tensor> {
    let shape = (batch, frames, 3, cfg.image_height, cfg.image_width);
    Ok(Tensor::rand(-1f32, 1f32, shape, device)?)
}

/// Forward-only throughput: the fastest of `iters` calls after one warm-up call (the
/// figure least disturbed by other processes on a shared machine).
pub fn throughput(model: &VideoTokenizer, batch: usize, frames: usize, iters: usize) -> Result<Throughput> {
    let cfg = model.config();
    let device = model.codebook().device().clone();
    let x = random_frames(cfg, batch, frames, &device)?;
    let codes = model.encode(&x)?.codes;
    model.decode_codes(&codes)?;
    let (mut enc, mut dec) = (f64::MAX, f64::MAX);
    for _ in 0..iters.max(1) {
        let start = Instant::now();
        model.encode(&x)?;
        enc = enc.min(start.elapsed().as_secs_f64());
        let start = Instant::now();
        model.decode_codes(&codes)?;
        dec = dec.min(start.elapsed().as_secs_f64());
    }
    let n = (batch * frames) as f64;
    Ok(Throughput { encode_fps: n / enc, decode_fps: n / dec })
}

/// Wall milliseconds of a training step and its parts.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepTiming {
    pub total_ms: f64,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
}

/// The fastest of `iters` full training steps (forward, losses, backward, AdamW) on
/// random clips (batch, frames) after one warm-up step; the minimum is the figure least
/// disturbed by other processes on a shared machine.
pub fn train_step_ms(cfg: &TokenizerConfig, batch: usize, frames: usize, iters: usize) -> Result<StepTiming> {
    let device = Device::Cpu;
    let mut trainer = Trainer::new(cfg, &TrainConfig::default(), &device)?;
    let x = random_frames(cfg, batch, frames, &device)?;
    trainer.step(&x)?;
    let mut best = StepTiming { total_ms: f64::MAX, ..Default::default() };
    for _ in 0..iters {
        let s = trainer.step(&x)?;
        if s.ms < best.total_ms {
            best = StepTiming { total_ms: s.ms, forward_ms: s.forward_ms, backward_ms: s.backward_ms, optimizer_ms: s.optimizer_ms };
        }
    }
    Ok(best)
}
