//! Computed multiply-adds of the tokenizer per frame, from its config alone: what `weights`
//! and `bench` report beside measured speed, and what the real-time decoder is sized by.

use crate::config::TokenizerConfig;
use serde::Serialize;

/// GFLOP (2 x multiply-adds) per frame of each direction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TokenizerCost {
    /// Encoder, temporal layer and quant conv for one new frame.
    pub encode_gflop: f64,
    /// Post-quant conv, temporal layer and decoder for one new frame (a streaming decode).
    pub decode_gflop: f64,
}

/// Multiply-adds of a `k`x`k` conv from `c_in` to `c_out` channels over an output of `hw` pixels.
fn conv(c_in: usize, c_out: usize, k: usize, hw: usize) -> f64 {
    (c_in * c_out * k * k * hw) as f64
}

fn res_block(c_in: usize, c_out: usize, hw: usize) -> f64 {
    let shortcut = if c_in != c_out { conv(c_in, c_out, 1, hw) } else { 0.0 };
    conv(c_in, c_out, 3, hw) + conv(c_out, c_out, 3, hw) + shortcut
}

/// ResBlock, VQGAN's single-head spatial attention over the `hw` positions, ResBlock.
fn mid_block(cfg: &TokenizerConfig, c: usize, hw: usize) -> f64 {
    let attention = match cfg.mid_attention {
        true => conv(c, 3 * c, 1, hw) + conv(c, c, 1, hw) + 2.0 * (hw * hw * c) as f64,
        false => 0.0,
    };
    2.0 * res_block(c, c, hw) + attention
}

/// One frame's positions through a temporal block attending over the whole window.
fn temporal_block(cfg: &TokenizerConfig, hw: usize) -> f64 {
    if !cfg.temporal {
        return 0.0;
    }
    let c = cfg.z_channels;
    let linears = (4 * c * c + 2 * c * c * cfg.temporal_mlp_ratio) * hw;
    (linears + 2 * cfg.temporal_window * c * hw) as f64
}

impl TokenizerCost {
    pub fn of(cfg: &TokenizerConfig) -> Self {
        let levels = cfg.channel_mult.len();
        let (lh, lw) = cfg.latent_hw();
        let latent = lh * lw;
        // Pixels of level i (0: full resolution).
        let hw = |i: usize| latent << (2 * (levels - 1 - i));

        let mut enc = conv(3, cfg.channels, 3, hw(0));
        let mut c = cfg.channels;
        for (i, m) in cfg.channel_mult.iter().enumerate() {
            for _ in 0..cfg.num_res_blocks {
                enc += res_block(c, cfg.channels * m, hw(i));
                c = cfg.channels * m;
            }
            if i + 1 < levels {
                enc += conv(c, c, 3, hw(i + 1));
            }
        }
        enc += mid_block(cfg, c, latent) + conv(c, cfg.z_channels, 3, latent);
        enc += temporal_block(cfg, latent) + conv(cfg.z_channels, cfg.code_dim, 1, latent);

        let mut c = cfg.decoder_width(levels - 1);
        let mut dec = conv(cfg.code_dim, cfg.z_channels, 1, latent) + temporal_block(cfg, latent);
        dec += conv(cfg.z_channels, c, 3, latent) + mid_block(cfg, c, latent);
        for i in (0..levels).rev() {
            for _ in 0..cfg.decoder_blocks(i) {
                dec += res_block(c, cfg.decoder_width(i), hw(i));
                c = cfg.decoder_width(i);
            }
            if i == 0 {
                break;
            }
            if cfg.decoder_shuffles_into(i - 1) {
                let next = cfg.decoder_width(i - 1);
                dec += conv(c, 4 * next, 1, hw(i));
                c = next;
            } else {
                dec += conv(c, c, 3, hw(i - 1));
            }
        }
        dec += conv(c, 3, 3, hw(0));
        Self { encode_gflop: 2.0 * enc / 1e9, decode_gflop: 2.0 * dec / 1e9 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DecoderLayout;

    #[test]
    fn decoder_cost_follows_the_layout() {
        let small = TokenizerCost::of(&TokenizerConfig::small());
        let v6 = TokenizerCost::of(&TokenizerConfig { decoder_extra_blocks: 8, codebook_size: 4096, ..TokenizerConfig::small() });
        let fast = TokenizerCost::of(&TokenizerConfig { decoder: Some(DecoderLayout::fast()), ..TokenizerConfig::small() });
        // The encoder does not depend on the decoder.
        assert_eq!(small.encode_gflop, v6.encode_gflop);
        assert_eq!(small.encode_gflop, fast.encode_gflop);
        // v6: 10 ResBlocks per level, the full-resolution ones alone 20 x 151 MFLOP.
        assert!(v6.decode_gflop > 5.0 && v6.decode_gflop < 7.0, "{v6:?}");
        assert!(fast.decode_gflop <= 1.5 && fast.decode_gflop > 1.0, "{fast:?}");
        assert!(small.decode_gflop < v6.decode_gflop);
        // Full-resolution 3x3 conv from 32 to 32 channels: 2 x 32 x 32 x 9 x 8192.
        let one_conv = 2.0 * conv(32, 32, 3, 64 * 128) / 1e9;
        assert!((one_conv - 0.151).abs() < 1e-3);
    }
}
