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

/// Measures forward-only throughput over `iters` calls after one warm-up call.
pub fn throughput(model: &VideoTokenizer, batch: usize, frames: usize, iters: usize) -> Result<Throughput> {
    let cfg = model.config();
    let device = model.codebook().device().clone();
    let x = random_frames(cfg, batch, frames, &device)?;
    let codes = model.encode(&x)?.codes;
    let start = Instant::now();
    for _ in 0..iters {
        model.encode(&x)?;
    }
    let enc = start.elapsed().as_secs_f64();
    model.decode_codes(&codes)?;
    let start = Instant::now();
    for _ in 0..iters {
        model.decode_codes(&codes)?;
    }
    let dec = start.elapsed().as_secs_f64();
    let n = (batch * frames * iters) as f64;
    Ok(Throughput { encode_fps: n / enc, decode_fps: n / dec })
}

/// Mean milliseconds of a full training step (forward, losses, backward, AdamW) on
/// random clips (batch, frames), after one warm-up step.
pub fn train_step_ms(cfg: &TokenizerConfig, batch: usize, frames: usize, iters: usize) -> Result<f64> {
    let device = Device::Cpu;
    let mut trainer = Trainer::new(cfg, &TrainConfig::default(), &device)?;
    let x = random_frames(cfg, batch, frames, &device)?;
    trainer.step(&x)?;
    let start = Instant::now();
    for _ in 0..iters {
        trainer.step(&x)?;
    }
    Ok(start.elapsed().as_secs_f64() * 1e3 / iters.max(1) as f64)
}
