//! The DrivingWorld world model (Hu et al., "DrivingWorld: Constructing World Model for
//! Autonomous Driving via Video GPT", arXiv 2412.19505, sec. 3.3) in candle.

pub mod attention;
pub mod bench;
pub mod cache;
pub mod checkpoint;
pub mod config;
pub mod gpt2;
mod init;
mod internal_frame;
mod layers;
pub mod masking;
pub mod model;
mod next_frame;
mod ops;
pub mod optim;
pub mod rollout;
pub mod sampler;
pub mod tokens;
pub mod train;

pub use attention::{AttentionKind, AttentionRequest};
pub use cache::{FrameCache, TemporalCache};
pub use checkpoint::{load_model, load_weights, read_meta, CheckpointMeta, TrainerState};
pub use config::{ParamCount, RmsConfig, WorldModelConfig};
pub use gpt2::{Gpt2Baseline, Gpt2Cache, Gpt2Stream};
pub use init::seeded_var_builder;
pub use masking::{random_mask, MaskStats, Masked};
pub use model::{DrivingWorld, LossParts, Logits};
pub use optim::{AdamW, AdamWConfig};
pub use rollout::{CapturedAttention, FrameOut, Rollout, RolloutConfig, WindowMode};
pub use sampler::{BranchNoise, Sampler, SamplerConfig};
pub use tokens::{tokens_from_frames, FrameTokens, PoseTokens};
pub use train::{EvalStats, StepStats, TrainConfig, Trainer, WorldModel};

#[cfg(test)]
mod tests;
