//! Training batches from a dataset split: random windows of T frames, drawn by a
//! generator seeded by (seed, step) so a resumed run sees exactly the batches it would
//! have seen, and prefetched on a background thread.

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use dw_data::{Clip, SplitReader};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

/// The (clip, start) windows of batch `step`.
pub fn windows(split: &SplitReader, seed: u64, step: u64, batch: usize, frames: usize) -> Result<Vec<(usize, usize)>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let long: Vec<usize> = (0..split.len()).filter(|&c| split.clip_len(c).map(|n| n >= frames).unwrap_or(false)).collect();
    if long.is_empty() {
        bail!("{}: no clip has {frames} frames", split.path().display());
    }
    (0..batch)
        .map(|_| {
            let c = long[rng.random_range(0..long.len())];
            let n = split.clip_len(c)?;
            Ok((c, rng.random_range(0..=n - frames)))
        })
        .collect()
}

/// Images as one (N, 3, H, W) f32 tensor in [-1, 1] (HWC u8 -> CHW).
pub fn images_tensor(frames: &[&image::RgbImage], device: &Device) -> Result<Tensor> {
    let first = frames.first().context("no frames")?;
    let (h, w) = (first.height() as usize, first.width() as usize);
    let mut data = Vec::with_capacity(frames.len() * 3 * h * w);
    for f in frames {
        if (f.height() as usize, f.width() as usize) != (h, w) {
            bail!("frames of {}x{} and {h}x{w} in one batch", f.height(), f.width());
        }
        for c in 0..3 {
            data.extend(f.pixels().map(|p| p.0[c] as f32 / 127.5 - 1.0));
        }
    }
    Ok(Tensor::from_vec(data, (frames.len(), 3, h, w), device)?)
}

/// Frames of clips as one (B, T, 3, H, W) f32 tensor in [-1, 1].
pub fn frames_tensor(clips: &[Clip], device: &Device) -> Result<Tensor> {
    let (h, w) = clips[0].frame_size().context("empty clip")?;
    let t = clips[0].len();
    if let Some(clip) = clips.iter().find(|c| c.len() != t) {
        bail!("clip {} has {} frames, expected {t}", clip.meta.name, clip.len());
    }
    let frames: Vec<&image::RgbImage> = clips.iter().flat_map(|c| &c.frames).collect();
    Ok(images_tensor(&frames, device)?.reshape((clips.len(), t, 3, h as usize, w as usize))?)
}

/// Read the windows of batch `step`.
pub fn read_batch(split: &SplitReader, seed: u64, step: u64, batch: usize, frames: usize) -> Result<Vec<Clip>> {
    windows(split, seed, step, batch, frames)?.into_iter().map(|(c, s)| Ok(split.read_window(c, s, frames)?)).collect()
}

/// Batches `first..` read ahead on a thread (bounded: at most `depth` waiting).
pub fn prefetch(split: Arc<SplitReader>, seed: u64, first: u64, batch: usize, frames: usize, depth: usize) -> Receiver<Result<Vec<Clip>>> {
    let (tx, rx) = sync_channel(depth);
    std::thread::spawn(move || {
        let mut step = first;
        loop {
            if tx.send(read_batch(&split, seed, step, batch, frames)).is_err() {
                return; // the trainer is gone
            }
            step += 1;
        }
    });
    rx
}
