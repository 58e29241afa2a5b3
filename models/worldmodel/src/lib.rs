//! The DrivingWorld world model (Hu et al., "DrivingWorld: Constructing World Model for
//! Autonomous Driving via Video GPT", arXiv 2412.19505, sec. 3.3) in candle, plus the
//! GPT-2 next-token baseline it is compared with (Fig. 3, Fig. 6).
//!
//! A frame is the token row `[phi_t, v_t, q_t^1 .. q_t^n]` (n = h * w image tokens in
//! raster order); a batch is a (B, T, n+2) u32 tensor. Where each paper piece lives:
//!
//! | piece | module |
//! |---|---|
//! | config, presets, parameter counts | [`config`] |
//! | next-frame AR module (causal temporal + multimodal fusion attention) | `next_frame` |
//! | internal-frame AR module (causal attention inside frame t+1) | `internal_frame` |
//! | balanced attention (eq. 6), masks, QK-norm attention | [`attention`] |
//! | random masking strategy (RMS) | [`masking`] |
//! | model, loss (eq. 7) | [`model`] |
//! | temporal ring KV cache, in-frame KV cache | [`cache`] |
//! | top-k / top-p / temperature sampling | [`sampler`] |
//! | streaming rollouts, branches, sliding window, attention capture | [`rollout`] |
//! | GPT-2 baseline | [`gpt2`] |
//! | pre-tokenized dataset (codes + pose tokens) | [`token_cache`] |
//! | trainer (AdamW from `dw-optim`), checkpoints | [`train`], [`checkpoint`] |
//! | speed measurements for the CLI | [`bench`] |
//! | computed FLOPs and cache bytes per frame (Fig. 6) | [`cost`] |
//! | attention dilution: pose-token share per layer (Fig. 3) | [`dilution`] |
//!
//! Choices the paper leaves open or that differ from the authors' release:
//! - Positions: learned slot embeddings for phi / v and learned factorised 2D embeddings
//!   (row + column) for image tokens, added to the input, instead of 2D RoPE. The grid is
//!   fixed by the config, so RoPE's resolution transfer buys nothing here, and additive
//!   embeddings keep every attention (temporal per position, fusion, internal) and both
//!   caches free of position bookkeeping and of candle ops whose backward is unverified.
//! - Time: a learned per-head bias of the frame distance inside the temporal attention
//!   instead of an absolute temporal embedding, so cached keys stay valid when the window
//!   slides (see [`cache`]).
//! - Balanced attention counts m = 3 modalities (phi, v, image); in the internal-frame
//!   layers key j carries token j-1 of the new frame, so the new pose tokens get the large
//!   bias and [sos] none.
//! - Block linears have no bias and store weights as (in, out); training uses our fused
//!   LayerNorm / RMSNorm / softmax / GELU / cross-entropy kernels with a backward, since
//!   candle 0.11.1's fused ones have none (`ops`, checked by finite differences).
//!
//! ```
//! use candle_core::{DType, Device};
//! use dw_worldmodel::{seeded_var_builder, DrivingWorld, PoseTokens, Rollout, RolloutConfig, WorldModelConfig};
//!
//! let cfg = WorldModelConfig::tiny();
//! let varmap = candle_nn::VarMap::new();
//! let model = DrivingWorld::new(&cfg, seeded_var_builder(&varmap, 0, DType::F32, &Device::Cpu))?;
//! let context = dw_worldmodel::bench::random_tokens(&cfg, 1, 3, 0, &Device::Cpu)?; // (1, 3, n+2)
//! let mut rollout = Rollout::new(&model, &context, RolloutConfig::default())?;
//! let followed = rollout.next_frame(Some(&[PoseTokens { phi: 5, v: 6 }]))?; // follow a path
//! let driven = rollout.next_frame(None)?; // or let the model choose its pose
//! assert_eq!(followed.frames[0].image.len(), cfg.image_tokens());
//! # let _ = driven;
//! # Ok::<(), anyhow::Error>(())
//! ```

pub mod attention;
pub mod bench;
pub mod cache;
pub mod checkpoint;
pub mod config;
pub mod cost;
pub mod dilution;
pub mod gpt2;
mod init;
mod fast_internal;
mod internal_frame;
mod layers;
pub mod masking;
pub mod model;
mod next_frame;
mod ops;
pub mod rollout;
pub mod sampler;
pub mod token_cache;
pub mod tokens;
pub mod train;

pub use attention::{AttentionKind, AttentionRequest, Head, HeadReduce};
pub use cache::{FrameCache, TemporalCache};
pub use checkpoint::{load_model, load_weights, read_meta, CheckpointMeta, TrainerState};
pub use config::{ParamCount, RmsConfig, WorldModelConfig};
pub use gpt2::{Gpt2Baseline, Gpt2Cache, Gpt2Stream};
pub use init::seeded_var_builder;
pub use masking::{random_mask, MaskStats, Masked};
pub use model::{DrivingWorld, LossParts, Logits};
pub use dw_optim::{AdamW, AdamWConfig, Rewarm};
pub use rollout::{guidance_error, CapturedAttention, FrameOut, Prefilled, Rollout, RolloutConfig, StageTimes, WindowMode, MAX_GUIDANCE};
pub use sampler::{BranchNoise, Sampler, SamplerConfig};
pub use token_cache::{CacheManifest, CacheWriter, TokenCache, TokenSplit, WindowSampler};
pub use tokens::{tokens_from_frames, FrameTokens, PoseTokens};
pub use train::{EvalStats, StepStats, TrainConfig, Trainer, WorldModel};

#[cfg(test)]
mod tests;
