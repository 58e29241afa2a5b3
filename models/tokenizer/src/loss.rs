//! Reconstruction losses. The paper trains with Charbonnier + LPIPS + codebook terms;
//! LPIPS needs a VGG/AlexNet trunk that cannot be fetched offline and is too slow on this
//! CPU, so the perceptual term here is a structural one: 1 - SSIM with an 11-tap Gaussian
//! window, computed with two small matmuls per image (exact gradients, no pooling ops:
//! candle's avg_pool2d has no backward for overlapping windows).
//!
//! Charbonnier is a smooth L1, whose optimum is the per-pixel median; PSNR scores the
//! mean squared error. An optional term, each frame's 10 log10(MSE) (the negated PSNR),
//! lets a fine-tune aim at the metric itself: its gradient is the MSE's divided by the
//! frame's own MSE, so already-sharp frames are not left behind the blurry ones.

use crate::model::TrainOutput;
use anyhow::{bail, Result};
use candle_core::{Tensor, D};
use serde::{Deserialize, Serialize};

/// Loss weights. The codebook/commitment terms follow VQ-VAE (commitment 0.25).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossConfig {
    /// Charbonnier epsilon, in the [-1, 1] pixel scale.
    pub charbonnier_eps: f64,
    /// Weight of 1 - SSIM.
    pub structural_weight: f64,
    /// Gaussian window of the SSIM statistics: taps (odd) and sigma in pixels.
    pub ssim_window: usize,
    pub ssim_sigma: f64,
    pub codebook_weight: f64,
    pub commit_weight: f64,
    /// Weight of the mean per-frame 10 log10(MSE) (0 = off; absent from older configs).
    #[serde(default)]
    pub log_mse_weight: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            charbonnier_eps: 1e-3,
            structural_weight: 0.2,
            ssim_window: 11,
            ssim_sigma: 1.5,
            codebook_weight: 1.0,
            commit_weight: 0.25,
            log_mse_weight: 0.0,
        }
    }
}

/// The loss terms of one batch (scalar tensors; `total` is the one to backpropagate).
#[derive(Debug, Clone)]
pub struct TokenizerLoss {
    pub charbonnier: Tensor,
    /// 1 - SSIM.
    pub structural: Tensor,
    pub codebook: Tensor,
    /// Unweighted commitment term.
    pub commit: Tensor,
    /// Mean per-frame 10 log10(MSE), the negated PSNR in dB (computed only when weighted).
    pub log_mse: Option<Tensor>,
    pub total: Tensor,
}

/// The same terms as plain numbers, for logs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LossValues {
    pub charbonnier: f64,
    pub structural: f64,
    pub codebook: f64,
    pub commit: f64,
    /// Only when the term is weighted (a 0 would read as a measured 0 dB).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_mse: Option<f64>,
    pub total: f64,
}

impl TokenizerLoss {
    /// Losses of a forward pass against the target frames (B, T, 3, H, W).
    pub fn compute(out: &TrainOutput, target: &Tensor, cfg: &LossConfig) -> Result<Self> {
        if out.recon.dims() != target.dims() {
            bail!("reconstruction {:?} and target {:?} differ in shape", out.recon.dims(), target.dims());
        }
        let charb = charbonnier(&out.recon, target, cfg.charbonnier_eps)?;
        let structural = (1.0 - ssim(&out.recon, target, cfg.ssim_window, cfg.ssim_sigma)?)?;
        let mut total = (&charb
            + (&structural * cfg.structural_weight)?
            + (&out.codebook_loss * cfg.codebook_weight)?
            + (&out.commit_loss * cfg.commit_weight)?)?;
        let log_mse = if cfg.log_mse_weight > 0.0 {
            let term = log_mse(&out.recon, target)?;
            total = (total + (&term * cfg.log_mse_weight)?)?;
            Some(term)
        } else {
            None
        };
        Ok(Self {
            charbonnier: charb,
            structural,
            codebook: out.codebook_loss.clone(),
            commit: out.commit_loss.clone(),
            log_mse,
            total,
        })
    }

    pub fn values(&self) -> Result<LossValues> {
        let v = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?) };
        Ok(LossValues {
            charbonnier: v(&self.charbonnier)?,
            structural: v(&self.structural)?,
            codebook: v(&self.codebook)?,
            commit: v(&self.commit)?,
            log_mse: self.log_mse.as_ref().map(v).transpose()?,
            total: v(&self.total)?,
        })
    }
}

/// mean sqrt((x - y)^2 + eps^2), a smooth L1.
pub fn charbonnier(x: &Tensor, y: &Tensor, eps: f64) -> Result<Tensor> {
    Ok(((x - y)?.sqr()? + eps * eps)?.sqrt()?.mean_all()?)
}

/// Mean over frames of 10 log10(MSE) of frames (..., C, H, W) in [-1, 1], the MSE taken
/// in [0, 1] as [`psnr`] does, so the value is minus the mean per-frame PSNR in dB.
pub fn log_mse(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    // The floor keeps a perfect frame's gradient finite (1e-10 is 100 dB).
    let mse = frame_mse(x, y, "log_mse")?;
    Ok(((mse + 1e-10)?.log()? * (10.0 / std::f64::consts::LN_10))?.mean_all()?)
}

/// MSE in [0, 1] of each frame of (..., C, H, W) in [-1, 1], the leading dims flattened.
fn frame_mse(x: &Tensor, y: &Tensor, what: &str) -> Result<Tensor> {
    let dims = x.dims();
    if dims.len() < 3 || x.dims() != y.dims() {
        bail!("{what}: frames {:?} and {:?} must have the same (..., C, H, W) shape", x.dims(), y.dims());
    }
    let per_frame: usize = dims[dims.len() - 3..].iter().product();
    Ok(((x - y)? * 0.5)?.sqr()?.reshape(((), per_frame))?.mean(D::Minus1)?)
}

/// (out, in) matrix of a valid 1-D Gaussian blur along an axis of length `n`.
fn blur_matrix(n: usize, window: usize, sigma: f64, like: &Tensor) -> Result<Tensor> {
    let half = (window / 2) as f64;
    let taps: Vec<f64> = (0..window).map(|i| (-(i as f64 - half).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f64 = taps.iter().sum();
    let out = n + 1 - window;
    let mut m = vec![0f64; out * n];
    for o in 0..out {
        for (j, t) in taps.iter().enumerate() {
            m[o * n + o + j] = t / sum;
        }
    }
    Ok(Tensor::from_vec(m, (out, n), like.device())?.to_dtype(like.dtype())?)
}

/// Valid Gaussian blur of (M, H, W) images -> (M, W', H') (transposed; only averaged).
fn blur(x: &Tensor, bh: &Tensor, bw: &Tensor) -> Result<Tensor> {
    let (m, h, w) = x.dims3()?;
    let (wo, ho) = (bw.dim(0)?, bh.dim(0)?);
    let x = x.reshape((m * h, w))?.matmul(&bw.t()?)?; // (M*H, W')
    let x = x.reshape((m, h, wo))?.transpose(1, 2)?.reshape((m * wo, h))?; // (M*W', H)
    Ok(x.matmul(&bh.t()?)?.reshape((m, wo, ho))?)
}

/// Mean SSIM of images (..., H, W) in [-1, 1] (mapped to [0, 1], standard constants).
pub fn ssim(x: &Tensor, y: &Tensor, window: usize, sigma: f64) -> Result<Tensor> {
    let dims = x.dims();
    if dims.len() < 2 || x.dims() != y.dims() {
        bail!("ssim: images {:?} and {:?} must have the same (..., H, W) shape", x.dims(), y.dims());
    }
    let (h, w) = (dims[dims.len() - 2], dims[dims.len() - 1]);
    if window % 2 == 0 || h < window || w < window {
        bail!("ssim: window {window} must be odd and fit the {h}x{w} images");
    }
    let x = ((x.reshape(((), h, w))? + 1.0)? * 0.5)?;
    let y = ((y.reshape(((), h, w))? + 1.0)? * 0.5)?;
    let m = x.dim(0)?;
    let (bh, bw) = (blur_matrix(h, window, sigma, &x)?, blur_matrix(w, window, sigma, &x)?);
    // One blur for the five statistics stacked along the batch axis.
    let stats = blur(&Tensor::cat(&[&x, &y, &x.sqr()?, &y.sqr()?, &(&x * &y)?], 0)?, &bh, &bw)?;
    let part = |i: usize| stats.narrow(0, i * m, m);
    let (mx, my) = (part(0)?, part(1)?);
    let (mx2, my2, mxy) = (mx.sqr()?, my.sqr()?, (&mx * &my)?);
    let (vx, vy, cxy) = ((part(2)? - &mx2)?, (part(3)? - &my2)?, (part(4)? - &mxy)?);
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let num = (((mxy * 2.0)? + c1)? * ((cxy * 2.0)? + c2)?)?;
    let den = (((mx2 + my2)? + c1)? * ((vx + vy)? + c2)?)?;
    Ok((num / den)?.mean_all()?)
}

/// Mean per-frame PSNR in dB of frames (..., C, H, W) in [-1, 1], peak 1 after mapping
/// to [0, 1]. `x` and `y` must have at least 3 dims; frames are the leading ones.
pub fn psnr(x: &Tensor, y: &Tensor) -> Result<f64> {
    let per_frame = psnr_per_frame(x, y)?;
    Ok(per_frame.iter().sum::<f64>() / per_frame.len() as f64)
}

/// PSNR in dB of each frame of (..., C, H, W), the leading dims flattened in order:
/// what [`psnr`] averages.
pub fn psnr_per_frame(x: &Tensor, y: &Tensor) -> Result<Vec<f64>> {
    let mse = frame_mse(x, y, "psnr")?.to_dtype(candle_core::DType::F64)?.to_vec1::<f64>()?;
    Ok(mse.iter().map(|m| -10.0 * m.max(1e-10).log10()).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{check_grads, randn, var};

    #[test]
    fn loss_gradients() -> Result<()> {
        let x = var(&[2, 3, 12, 14], 0.5, 1)?;
        let y = randn(&[2, 3, 12, 14], 2)?.tanh()?;
        check_grads("charbonnier", &[&x], &|| charbonnier(&x, &y, 1e-3), 30)?;
        check_grads("ssim", &[&x], &|| ssim(&x, &y, 7, 1.5), 30)?;
        check_grads("log_mse", &[&x], &|| log_mse(&x, &y), 30)?;
        Ok(())
    }

    #[test]
    fn ssim_and_psnr_values() -> Result<()> {
        let x = randn(&[2, 3, 16, 20], 3)?.tanh()?;
        assert!((ssim(&x, &x, 7, 1.5)?.to_scalar::<f64>()? - 1.0).abs() < 1e-9);
        let noise = randn(&[2, 3, 16, 20], 4)?;
        let s1 = ssim(&x, &(&x + (&noise * 0.1)?)?, 7, 1.5)?.to_scalar::<f64>()?;
        let s2 = ssim(&x, &(&x + (&noise * 0.5)?)?, 7, 1.5)?.to_scalar::<f64>()?;
        assert!(1.0 > s1 && s1 > s2 && s2 > 0.0, "ssim should fall with noise: {s1} {s2}");
        // A constant error of 0.02 in [-1, 1] is 0.01 in [0, 1]: 40 dB.
        assert!((psnr(&(&x + 0.02)?, &x)? - 40.0).abs() < 1e-6);
        assert!(psnr(&x, &x)? > 99.0);
        // log_mse is the negated psnr, frame by frame (up to its 1e-10 floor).
        let noisy = (&x + (&noise * 0.1)?)?;
        assert!((log_mse(&noisy, &x)?.to_scalar::<f64>()? + psnr(&noisy, &x)?).abs() < 1e-6);
        assert!(ssim(&x, &x, 8, 1.5).is_err() && ssim(&x, &x, 21, 1.5).is_err());
        Ok(())
    }
}
