//! Random masking strategy (RMS, paper sec. 3.3): with probability epsilon a training
//! sequence is corrupted; each of its input tokens is then replaced, with probability eta,
//! by a uniformly random index of its own vocabulary. There is no [MASK] token and the
//! targets stay clean, so the model learns to predict the true next frame from imperfect
//! history (its own samples at rollout time).

use anyhow::Result;
use candle_core::Tensor;
use rand::Rng;

use crate::config::{RmsConfig, WorldModelConfig};
use crate::tokens::check_tokens;

/// Counts of what a corruption did (for logs and tests).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MaskStats {
    /// Sequences chosen for corruption.
    pub sequences: usize,
    /// Tokens re-drawn (a re-draw may land on the original id).
    pub tokens: usize,
}

/// The corrupted inputs for a (B, T, S) u32 batch, and what was done.
pub struct Masked {
    /// (B, T, S) u32, same device as the input.
    pub inputs: Tensor,
    /// What the corruption did.
    pub stats: MaskStats,
}

/// Applies RMS to a (B, T, S) u32 token batch. With `rms.enabled == false` the inputs are
/// returned unchanged (and no random numbers are drawn).
pub fn random_mask(cfg: &WorldModelConfig, rms: &RmsConfig, tokens: &Tensor, rng: &mut impl Rng) -> Result<Masked> {
    let dims = check_tokens(cfg, tokens, 1)?;
    if !rms.enabled || rms.epsilon == 0.0 || rms.eta == 0.0 {
        return Ok(Masked { inputs: tokens.clone(), stats: MaskStats::default() });
    }
    let s = cfg.frame_tokens();
    let per_seq = dims.t * s;
    let mut ids = tokens.flatten_all()?.to_vec1::<u32>()?;
    let mut stats = MaskStats::default();
    for seq in ids.chunks_mut(per_seq) {
        if !rng.random_bool(rms.epsilon) {
            continue;
        }
        stats.sequences += 1;
        for (i, id) in seq.iter_mut().enumerate() {
            if rng.random_bool(rms.eta) {
                *id = rng.random_range(0..cfg.slot_vocab(i % s) as u32);
                stats.tokens += 1;
            }
        }
    }
    let inputs = Tensor::from_vec(ids, tokens.shape(), tokens.device())?;
    Ok(Masked { inputs, stats })
}
