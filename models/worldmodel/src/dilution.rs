//! Attention dilution (paper Fig. 3): how much of the attention that image-token queries
//! pay goes to the pose tokens, per layer, averaged over heads, queries and frames. With
//! 128 image tokens beside 2 pose tokens, plain attention spends little on the pose (the
//! control signal is diluted); balanced attention (eq. 6) is meant to raise that share.
//!
//! Queries and keys counted, per attention:
//! - fusion: queries at the image slots 2..S of a frame, keys phi and v (slots 0, 1);
//! - internal-frame: queries that predict image slots (j >= 2), keys 1 and 2, which carry
//!   the new frame's phi and v (key j holds token j-1);
//! - GPT-2: queries that predict image tokens (position p predicts token p + 1, so the v
//!   slot and image slots but the last), keys at every earlier pose position.

use crate::attention::AttentionKind;
use crate::gpt2::Gpt2Baseline;
use crate::model::DrivingWorld;
use anyhow::Result;
use candle_core::{DType, Tensor, D};
use serde::{Deserialize, Serialize};

/// The pose share of one layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseShare {
    pub kind: AttentionKind,
    pub layer: usize,
    /// Mean attention mass on the pose keys (0..1).
    pub share: f64,
    /// The share if every visible key got equal weight: the no-preference reference.
    pub uniform: f64,
}

/// Mean over (.., queries, keys) weights of the mass on keys `keys` from queries `queries`.
fn mass(w: &Tensor, queries: std::ops::Range<usize>, keys: std::ops::Range<usize>) -> Result<f64> {
    let rank = w.rank();
    let on_keys = w.narrow(rank - 1, keys.start, keys.len())?.sum(D::Minus1)?; // (.., Lq)
    let q = on_keys.narrow(rank - 2, queries.start, queries.len())?;
    Ok(q.to_dtype(DType::F64)?.mean_all()?.to_scalar::<f64>()?)
}

/// Pose shares of every fusion and internal-frame layer of `model` on (B, T, S) tokens.
pub fn drivingworld_pose_share(model: &DrivingWorld, tokens: &Tensor) -> Result<Vec<PoseShare>> {
    let cfg = model.config();
    let s = cfg.frame_tokens();
    // Every layer's weights from one forward pass.
    let layers: Vec<(AttentionKind, usize)> = (0..cfg.n_next_frame_layers)
        .map(|l| (AttentionKind::Fusion, l))
        .chain((0..cfg.n_internal_layers).map(|l| (AttentionKind::Internal, l)))
        .collect();
    let mut weights = model.attention_heads_of(tokens, &layers)?.into_iter();
    let mut next = || weights.next().ok_or_else(|| anyhow::anyhow!("a layer's attention is missing"));
    let mut out = Vec::new();
    for layer in 0..cfg.n_next_frame_layers {
        let w = next()?; // (B, T', H, S, S)
        out.push(PoseShare { kind: AttentionKind::Fusion, layer, share: mass(&w, 2..s, 0..2)?, uniform: 2.0 / s as f64 });
    }
    // Causal: query j sees keys 0..=j, of which 1 and 2 are pose keys (for j >= 2).
    let uniform = (2..s).map(|j| 2.0 / (j + 1) as f64).sum::<f64>() / (s - 2) as f64;
    for layer in 0..cfg.n_internal_layers {
        let w = next()?;
        out.push(PoseShare { kind: AttentionKind::Internal, layer, share: mass(&w, 2..s, 1..3)?, uniform });
    }
    Ok(out)
}

/// Pose shares of every layer of the GPT-2 baseline on (B, T, S) tokens.
pub fn gpt2_pose_share(model: &Gpt2Baseline, tokens: &Tensor) -> Result<Vec<PoseShare>> {
    let cfg = model.config();
    let (s, t) = (cfg.frame_tokens(), tokens.dim(1)?);
    let l = s * t;
    let is_pose = |p: usize| p % s < 2;
    let key_mask: Vec<f32> = (0..l).map(|p| is_pose(p) as u8 as f32).collect();
    let key_mask = Tensor::from_vec(key_mask, (l, 1), tokens.device())?;
    let predicts_image = |p: usize| (1..=s - 2).contains(&(p % s));
    let queries: Vec<u32> = (0..l as u32).filter(|&p| predicts_image(p as usize)).collect();
    let uniform = queries.iter().map(|&p| (0..=p as usize).filter(|&k| is_pose(k)).count() as f64 / (p + 1) as f64).sum::<f64>() / queries.len() as f64;
    let queries = Tensor::new(queries.as_slice(), tokens.device())?;
    let layers: Vec<usize> = (0..cfg.depth()).collect();
    let mut out = Vec::new();
    // Two layers a pass: each full (B, H, L, L) matrix is large (L = T * S), so not all at once.
    let mut weights = Vec::new();
    for pair in layers.chunks(2) {
        weights.extend(pair.iter().copied().zip(model.attention_heads_of(tokens, pair)?));
    }
    for (layer, w) in weights {
        // w: (B, H, L, L)
        let on_pose = w.broadcast_matmul(&key_mask.to_dtype(w.dtype())?)?.squeeze(D::Minus1)?; // (B, H, L)
        let share = on_pose.index_select(&queries, 2)?.to_dtype(DType::F64)?.mean_all()?.to_scalar::<f64>()?;
        out.push(PoseShare { kind: AttentionKind::Gpt2, layer, share, uniform });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::{random_model, random_tokens};
    use crate::config::WorldModelConfig;
    use candle_core::Device;

    #[test]
    fn balanced_attention_raises_the_pose_share_of_the_first_fusion_layer() -> Result<()> {
        let on = WorldModelConfig::tiny();
        let off = WorldModelConfig { balanced_attention: false, ..on.clone() };
        let tokens = random_tokens(&on, 2, 4, 1, &Device::Cpu)?;
        // Same seed, same weights: only the bias differs, built either way.
        let model = random_model::<DrivingWorld>(&on, 3, &Device::Cpu)?;
        let a = drivingworld_pose_share(&model, &tokens)?;
        let b = drivingworld_pose_share(&random_model::<DrivingWorld>(&off, 3, &Device::Cpu)?, &tokens)?;
        assert_eq!(drivingworld_pose_share(&model.with_balanced_attention(false)?, &tokens)?, b);
        assert_eq!(drivingworld_pose_share(&model.with_balanced_attention(false)?.with_balanced_attention(true)?, &tokens)?, a);
        assert_eq!(a.len(), on.n_next_frame_layers + on.n_internal_layers);
        assert!(a[0].share > b[0].share, "{:?} vs {:?}", a[0], b[0]);
        for r in a.iter().chain(&b) {
            assert!(r.share > 0.0 && r.share < 1.0 && r.uniform > 0.0 && r.uniform < 1.0, "{r:?}");
        }
        // Tiny random weights attend almost uniformly: the share sits near the reference.
        assert!((b[0].share - b[0].uniform).abs() < 0.5 * b[0].uniform, "{:?}", b[0]);
        Ok(())
    }

    #[test]
    fn gpt2_share_of_uniform_attention_is_the_reference() -> Result<()> {
        let cfg = WorldModelConfig::tiny();
        let tokens = random_tokens(&cfg, 1, 3, 1, &Device::Cpu)?;
        let rows = gpt2_pose_share(&random_model::<Gpt2Baseline>(&cfg, 3, &Device::Cpu)?, &tokens)?;
        assert_eq!(rows.len(), cfg.depth());
        for r in &rows {
            assert!((r.share - r.uniform).abs() < 0.5 * r.uniform, "{r:?}");
        }
        Ok(())
    }
}
