//! The temporal-aware VQ video tokenizer of DrivingWorld (Hu et al., arXiv 2412.19505,
//! sec. 3.2) in candle: a VQGAN encoder/decoder with causal temporal attention before and
//! after an l2-normalised codebook, its losses, a training step, checkpoints and a
//! throughput helper.
//!
//! ```no_run
//! use candle_core::{DType, Device};
//! use dw_tokenizer::{synthetic, TokenizerConfig, TrainConfig, Trainer};
//! # fn main() -> anyhow::Result<()> {
//! let cfg = TokenizerConfig::small(); // 64x128 -> 8x16 = 128 tokens per frame
//! let mut trainer = Trainer::new(&cfg, &TrainConfig::default(), &Device::Cpu)?;
//! let frames = synthetic::clips(0, 2, 4, 0, (64, 128), &Device::Cpu)?; // (B, T, 3, H, W)
//! let stats = trainer.step(&frames)?;
//! println!("loss {:.4} psnr {:.2} dB", stats.loss.total, stats.psnr);
//! trainer.save("runs/tok".as_ref())?; // exact resume: Trainer::resume
//! trainer.export("tokenizer.safetensors".as_ref(), DType::F16)?;
//! let model = dw_tokenizer::load("tokenizer.safetensors".as_ref(), &cfg, &Device::Cpu)?;
//! let codes = model.encode(&frames)?.codes; // (B, T, 8, 16) u32, causal in T
//! let recon = model.decode_codes(&codes)?; // (B, T, 3, 64, 128)
//! # Ok(()) }
//! ```
//!
//! Speed on CPU: convolutions, group norm (+SiLU) and nearest upsampling run through the
//! hand-written kernels in `ops` (im2col + gemm, exact backward passes; 3x3 convs
//! compute their output as Winograd F(2x2, 3x3), `winograd`); candle 0.11.1's own
//! conv2d backward is ~5x slower here and its upsample gradient is wrong. On a 2-core
//! machine set `CANDLE_NUM_THREADS=1`: candle's element-wise thread pool otherwise spins
//! against rayon's (which the kernels and gemm use), costing ~25% of a training step.

pub mod bench;
mod checkpoint;
mod config;
pub mod cost;
mod loss;
mod model;
/// The CPU kernels with backward passes (conv2d, group norm + SiLU, 2x upsampling), public
/// for the project's other conv nets.
pub mod ops;
mod params;
pub mod synthetic;
#[cfg(test)]
mod testutil;
mod train;
mod usage;
mod winograd;

pub use checkpoint::{
    expected_tensors, load, load_with_stored_config, parameter_count, read_codes_of, read_config, save_tensors,
    save_varmap, CONFIG_KEY,
};
pub use config::{DecoderLayout, TokenizerConfig};
pub use cost::TokenizerCost;
pub use loss::{charbonnier, log_mse, psnr, psnr_per_frame, ssim, LossConfig, LossValues, TokenizerLoss};
pub use model::{Encoded, TrainOutput, VideoTokenizer};
pub use params::seeded_var_builder;
pub use train::{evaluate, EvalStats, StepStats, TrainConfig, Trainer};
pub use usage::CodeUsage;
