//! Small building blocks shared by both AR modules and the GPT-2 baseline: pre-norms,
//! QK-norm, linear layers with GPT-2 init, the GELU MLP, and the pass switch.
//!
//! candle 0.11.1's fused `layer_norm`, `rms_norm` and `softmax_last_dim` have no backward
//! (gradients silently vanish), so the training pass uses our fused kernels with a
//! backward (ops.rs); inference uses candle's.

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::WorldModelConfig;
use crate::ops;

/// Which kernels a forward pass may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Pass {
    /// Differentiable composed ops (training, gradient tests).
    Train,
    /// Fused no-backward kernels (eval, sampling).
    Infer,
}

/// Pre-norm LayerNorm with weight and bias.
#[derive(Debug, Clone)]
pub(crate) struct LayerNorm {
    pub(crate) weight: Tensor,
    pub(crate) bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps: eps as f32 })
    }

    pub fn forward(&self, x: &Tensor, pass: Pass) -> Result<Tensor> {
        match pass {
            Pass::Train => ops::layer_norm(x, &self.weight, &self.bias, self.eps as f64),
            Pass::Infer => candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps),
        }
    }
}

/// RMSNorm over the head dimension, used as QK-norm.
#[derive(Debug, Clone)]
pub(crate) struct RmsNorm {
    pub(crate) weight: Tensor,
    eps: f32,
}

impl RmsNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        Ok(Self { weight, eps: eps as f32 })
    }

    /// RMSNorm(x) * weight * scale.
    pub fn forward(&self, x: &Tensor, pass: Pass, scale: f64) -> Result<Tensor> {
        match pass {
            Pass::Train => ops::rms_norm(x, &self.weight, self.eps as f64, scale),
            Pass::Infer => {
                let y = candle_nn::ops::rms_norm(&x.contiguous()?, &self.weight, self.eps)?;
                if scale == 1.0 { Ok(y) } else { y.affine(scale, 0.0) }
            }
        }
    }
}

/// y = x W (+ b) with W stored as (in, out): decoding multiplies a few rows at a time, and
/// gemm is ~4x faster on a contiguous (in, out) right-hand side than on the transposed view
/// of a PyTorch-style (out, in) weight (it would repack the whole matrix every call).
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    pub(crate) weight: Tensor,
    pub(crate) bias: Option<Tensor>,
}

impl Linear {
    /// x: (..., in) -> (..., out).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let (in_dim, out_dim) = self.weight.dims2()?;
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let mut out_dims = dims[..dims.len() - 1].to_vec();
        out_dims.push(out_dim);
        let x = x.reshape((rows, in_dim))?;
        let y = match split_rows(rows) {
            Some(half) => {
                let (a, b) = rayon::join(|| x.narrow(0, 0, half)?.matmul(&self.weight), || x.narrow(0, half, rows - half)?.matmul(&self.weight));
                Tensor::cat(&[a?, b?], 0)?
            }
            None => x.matmul(&self.weight)?,
        };
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        y.reshape(out_dims)
    }
}

/// Where to cut a matmul of `rows` rows into two halves run side by side, if anywhere:
/// only where candle's gemm runs on one thread (`RAYON_NUM_THREADS=1`, as `serve` sets it
/// for its two overlapped stages) inside a rayon pool of more (the explorer prefilling a
/// new context on every core), on enough rows to pay for the split. Each output row is
/// computed as before, so the result is the same.
fn split_rows(rows: usize) -> Option<usize> {
    const MIN_ROWS: usize = 512;
    (rows >= MIN_ROWS && rayon::current_num_threads() > 1 && candle_core::utils::get_num_threads() == 1).then_some(rows / 2)
}

/// A linear layer without bias, weights ~ N(0, std). Blocks use no biases: with pre-norm
/// they add little, and each bias costs a slow row reduction in candle's backward.
pub(crate) fn linear_no_bias(in_dim: usize, out_dim: usize, std: f64, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get_with_hints((in_dim, out_dim), "weight", Init::Randn { mean: 0.0, stdev: std })?;
    Ok(Linear { weight, bias: None })
}

/// A linear layer with bias, weights ~ N(0, std), bias 0 (GPT-2 init; the output heads).
pub(crate) fn linear(in_dim: usize, out_dim: usize, std: f64, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get_with_hints((in_dim, out_dim), "weight", Init::Randn { mean: 0.0, stdev: std })?;
    let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
    Ok(Linear { weight, bias: Some(bias) })
}

/// Init std of projections that write into the residual stream (GPT-2: scaled by depth).
pub(crate) fn residual_std(cfg: &WorldModelConfig) -> f64 {
    cfg.init_std / (2.0 * cfg.depth() as f64).sqrt()
}

/// GELU MLP with a `mlp_ratio`x hidden layer.
#[derive(Debug, Clone)]
pub(crate) struct Mlp {
    pub(crate) fc: Linear,
    pub(crate) proj: Linear,
}

impl Mlp {
    pub fn new(cfg: &WorldModelConfig, vb: VarBuilder) -> Result<Self> {
        let hidden = cfg.mlp_ratio * cfg.n_embd;
        let fc = linear_no_bias(cfg.n_embd, hidden, cfg.init_std, vb.pp("fc"))?;
        let proj = linear_no_bias(hidden, cfg.n_embd, residual_std(cfg), vb.pp("proj"))?;
        Ok(Self { fc, proj })
    }

    /// Our GELU kernel in every pass, so training and sampling compute the same function.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.proj.forward(&ops::gelu_erf(&self.fc.forward(x)?)?)
    }
}
