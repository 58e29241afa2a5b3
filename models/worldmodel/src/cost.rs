//! What one generated frame costs, computed from the config alone (paper Fig. 6): the
//! floating-point operations of every matmul (2 per multiply-add) and the bytes the KV
//! caches hold, for DrivingWorld and for the GPT-2 baseline at the same width and depth.
//! Norms, softmax and embeddings are left out: they are a few percent at these sizes.
//! `bench` measures the same two quantities, so the two can be set side by side.

use crate::config::WorldModelConfig;
use serde::{Deserialize, Serialize};

/// Bytes of one cached value (the rollouts run in f32).
const VALUE_BYTES: usize = 4;

/// The cost of one new frame after `context` frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameCost {
    pub context: usize,
    /// Floating-point operations for the frame.
    pub flops: f64,
    /// Key/value cache bytes held while the frame is made.
    pub cache_bytes: usize,
}

/// Multiply-adds of the linears of one block on one token: q, k, v, output projection
/// and the MLP.
fn block_linear_macs(cfg: &WorldModelConfig) -> f64 {
    let c = cfg.n_embd as f64;
    4.0 * c * c + 2.0 * cfg.mlp_ratio as f64 * c * c
}

/// Multiply-adds of the output heads for one frame: phi and v once, the codebook head
/// for every image token.
fn head_macs(cfg: &WorldModelConfig) -> f64 {
    cfg.n_embd as f64 * (cfg.phi_vocab + cfg.v_vocab + cfg.image_tokens() * cfg.codebook_size) as f64
}

/// DrivingWorld with a window of `context` frames: the next-frame module runs once over
/// the newest frame's S tokens (temporal attention over `context` positions in time,
/// fusion attention over the S tokens of the frame), then the internal-frame module makes
/// the S tokens of the next frame one by one against its in-frame cache.
pub fn drivingworld(cfg: &WorldModelConfig, context: usize) -> FrameCost {
    let (s, c, t) = (cfg.frame_tokens() as f64, cfg.n_embd as f64, context as f64);
    // A next-frame block has two attentions: one more set of q/k/v/proj than a plain block.
    let next = s * (block_linear_macs(cfg) + 4.0 * c * c) + s * 2.0 * t * c + 2.0 * s * s * c;
    // Token j attends to j + 1 keys: sum_j 2 (j + 1) C = S (S + 1) C.
    let internal = s * block_linear_macs(cfg) + s * (s + 1.0) * c;
    let macs = cfg.n_next_frame_layers as f64 * next + cfg.n_internal_layers as f64 * internal + head_macs(cfg);
    let kv = 2 * cfg.n_embd * VALUE_BYTES * cfg.frame_tokens();
    FrameCost { context, flops: 2.0 * macs, cache_bytes: kv * (cfg.n_next_frame_layers * context + cfg.n_internal_layers) }
}

/// The GPT-2 baseline after a cached prefix of `context` frames: every block runs on each
/// of the frame's S tokens, and token j of the frame attends to all context S + j + 1
/// earlier tokens, so the cost grows with the context.
pub fn gpt2(cfg: &WorldModelConfig, context: usize) -> FrameCost {
    let (s, c, p) = (cfg.frame_tokens() as f64, cfg.n_embd as f64, (context * cfg.frame_tokens()) as f64);
    let attention = 2.0 * c * (s * p + s * (s + 1.0) / 2.0);
    let macs = cfg.depth() as f64 * (s * block_linear_macs(cfg) + attention) + head_macs(cfg);
    let kv = 2 * cfg.n_embd * VALUE_BYTES * cfg.frame_tokens();
    FrameCost { context, flops: 2.0 * macs, cache_bytes: kv * cfg.depth() * (context + 1) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ours_is_nearly_flat_in_context_and_gpt2_grows() {
        let cfg = WorldModelConfig::small();
        let (a1, a15) = (drivingworld(&cfg, 1), drivingworld(&cfg, 15));
        let (g1, g15) = (gpt2(&cfg, 1), gpt2(&cfg, 15));
        assert!(a15.flops < 1.05 * a1.flops, "{} vs {}", a15.flops, a1.flops);
        assert!(g15.flops > 2.0 * g1.flops, "{} vs {}", g15.flops, g1.flops);
        assert!(g15.flops > a15.flops);
        // The cache sizes the rollout benchmark measured for the small config (12.4 MB ours,
        // 19.2 MB GPT-2 at 15 frames): 4 layers x 15 frames + 2 in-frame layers, of 130
        // tokens x (K, V) x 192 x f32; GPT-2: 6 layers x 16 frames.
        assert_eq!(a15.cache_bytes, (4 * 15 + 2) * 130 * 2 * 192 * 4);
        assert_eq!(g15.cache_bytes, 6 * 16 * 130 * 2 * 192 * 4);
    }

    #[test]
    fn block_macs_match_a_hand_count() {
        // tiny: C 32, ratio 4 -> 4*32*32 + 2*4*32*32 = 12288 multiply-adds per token.
        assert_eq!(block_linear_macs(&WorldModelConfig::tiny()), 12288.0);
        let cfg = WorldModelConfig::tiny();
        // GPT-2 with no context: S tokens, each attending to j + 1 keys.
        let s = cfg.frame_tokens() as f64;
        let want = 2.0 * (cfg.depth() as f64 * (s * 12288.0 + 2.0 * 32.0 * s * (s + 1.0) / 2.0) + head_macs(&cfg));
        assert_eq!(gpt2(&cfg, 0).flops, want);
    }
}
