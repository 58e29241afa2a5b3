//! Token layout of one frame (paper sec. 3.3): [phi_t, v_t, q_t^1 .. q_t^n], image tokens
//! in raster order, and the checks every entry point runs on incoming ids.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::WorldModelConfig;

/// The two pose tokens of one step: orientation phi and location v.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct PoseTokens {
    /// Relative-yaw bin.
    pub phi: u32,
    /// Relative-location bin.
    pub v: u32,
}

/// All tokens of one frame.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameTokens {
    /// The pose tokens (phi, v).
    pub pose: PoseTokens,
    /// The n image tokens in raster order.
    pub image: Vec<u32>,
}

impl FrameTokens {
    /// The frame as one row [phi, v, q^1..q^n].
    pub fn to_row(&self) -> Vec<u32> {
        let mut row = Vec::with_capacity(self.image.len() + 2);
        row.push(self.pose.phi);
        row.push(self.pose.v);
        row.extend_from_slice(&self.image);
        row
    }

    /// Splits a row [phi, v, q^1..q^n] (no range check).
    pub fn from_row(row: &[u32]) -> Result<Self> {
        if row.len() < 3 {
            bail!("a frame row needs phi, v and at least one image token, got {} ids", row.len());
        }
        Ok(Self { pose: PoseTokens { phi: row[0], v: row[1] }, image: row[2..].to_vec() })
    }
}

/// Dimensions of a validated (B, T, S) token batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct BatchDims {
    pub b: usize,
    pub t: usize,
}

/// Checks dtype, rank, frame length and every id against its slot's vocabulary.
pub(crate) fn check_tokens(cfg: &WorldModelConfig, tokens: &Tensor, min_frames: usize) -> Result<BatchDims> {
    let s = cfg.frame_tokens();
    if tokens.dtype() != DType::U32 {
        bail!("tokens must be u32, got {:?} with shape {:?}", tokens.dtype(), tokens.shape());
    }
    let (b, t, s_in) = match tokens.dims() {
        &[b, t, s_in] => (b, t, s_in),
        dims => bail!("tokens must be (B, T, n+2) = (B, T, {s}), got shape {dims:?}"),
    };
    if s_in != s {
        bail!(
            "tokens have {s_in} ids per frame, the config expects n+2 = {s} ({}x{} image tokens + phi, v); shape {:?}",
            cfg.image_h,
            cfg.image_w,
            tokens.shape()
        );
    }
    if b == 0 || t < min_frames {
        bail!("tokens need B >= 1 and T >= {min_frames} frames, got shape {:?}", tokens.shape());
    }
    let ids = tokens.flatten_all()?.to_vec1::<u32>()?;
    check_rows(cfg, &ids)?;
    Ok(BatchDims { b, t })
}

/// Range-checks a flat run of whole frames.
pub(crate) fn check_rows(cfg: &WorldModelConfig, ids: &[u32]) -> Result<()> {
    let s = cfg.frame_tokens();
    for (i, &id) in ids.iter().enumerate() {
        let slot = i % s;
        let vocab = cfg.slot_vocab(slot);
        if id as usize >= vocab {
            let what = match slot {
                0 => "phi",
                1 => "v",
                _ => "image",
            };
            bail!("token id {id} out of range for {what} (vocab {vocab}) at frame {}, slot {slot}", i / s);
        }
    }
    Ok(())
}

/// Checks a per-branch pose list.
pub(crate) fn check_poses(cfg: &WorldModelConfig, poses: &[PoseTokens], branches: usize) -> Result<()> {
    if poses.len() != branches {
        bail!("got {} pose pairs for {branches} branches", poses.len());
    }
    for (b, p) in poses.iter().enumerate() {
        if p.phi as usize >= cfg.phi_vocab || p.v as usize >= cfg.v_vocab {
            bail!(
                "branch {b}: pose tokens (phi {}, v {}) out of range (phi vocab {}, v vocab {})",
                p.phi,
                p.v,
                cfg.phi_vocab,
                cfg.v_vocab
            );
        }
    }
    Ok(())
}

/// Builds a (B, T, S) u32 tensor from frame rows, checking lengths and ranges.
pub fn tokens_from_frames(cfg: &WorldModelConfig, frames: &[Vec<FrameTokens>], device: &Device) -> Result<Tensor> {
    let b = frames.len();
    let t = frames.first().map(|f| f.len()).unwrap_or(0);
    let s = cfg.frame_tokens();
    let mut ids = Vec::with_capacity(b * t * s);
    for (bi, seq) in frames.iter().enumerate() {
        if seq.len() != t {
            bail!("branch {bi} has {} frames, branch 0 has {t}", seq.len());
        }
        for f in seq {
            if f.image.len() != cfg.image_tokens() {
                bail!("a frame has {} image tokens, the config expects {}", f.image.len(), cfg.image_tokens());
            }
            ids.extend(f.to_row());
        }
    }
    check_rows(cfg, &ids)?;
    Ok(Tensor::from_vec(ids, (b, t, s), device)?)
}
