//! The DrivingWorld generation pipeline (Hu et al., arXiv 2412.19505, sec. 3 and 4.3):
//! the temporal-aware VQ video tokenizer (`dw-tokenizer`), the pose tokenizer (`dw-data`,
//! eq. 1-2 and 8) and the world model (`dw-worldmodel`) joined into one object that turns a
//! context clip and a set of paths into generated frames, one frame per branch per call.
//!
//! | piece | where |
//! |---|---|
//! | loading a checkpoint folder, the consistency checks, the content hash, the tiny random pipeline | [`Pipeline`] (`pipeline.rs`) |
//! | frames <-> tensors in [-1, 1] | `images.rs` |
//! | context tokens (image codes + pose tokens), world-pose paths -> pose tokens | [`Pipeline::tokenize_context`], [`Pipeline::path_tokens`] |
//! | streaming multi-branch rollouts: decoded frames, poses, attention | [`rollout`] |
//!
//! A checkpoint folder holds `tokenizer.safetensors` (dw-tokenizer format, its config in
//! the metadata) and `world.safetensors` (dw-worldmodel f16 export with `dw.meta`); the pose
//! tokenizer is the dw-data default (10 Hz bins).
//!
//! ```
//! use dw_pipeline::{BranchPlan, Pipeline, RolloutSettings};
//! let p = Pipeline::tiny_random(0)?;
//! let size = p.frame_size();
//! let frames = vec![image::RgbImage::new(size.width, size.height); 3];
//! let poses: Vec<dw_data::Pose> = (0..3).map(|i| dw_data::Pose::new(i as f64, 0.0, 0.0)).collect();
//! let context = p.tokenize_context(&frames, &poses)?;
//! let path: Vec<dw_data::Pose> = (1..=4).map(|k| dw_data::Pose::new(2.0 + k as f64, 0.0, 0.0)).collect();
//! let planned = p.path_tokens(poses[2], &path)?;
//! let plans = vec![BranchPlan::follow(path, &planned), BranchPlan::DriveItself];
//! let mut rollout = p.rollout(&context, poses[2], plans, 4, RolloutSettings::default())?;
//! while let Some(step) = rollout.next_frame()? {
//!     assert_eq!(step.branches.len(), 2); // one decoded frame and pose per branch
//! }
//! # Ok::<(), anyhow::Error>(())
//! ```

mod images;
mod pipeline;
pub mod rollout;

pub use pipeline::{
    codes_owner, codes_sha256, file_sha256, files_exist, sha256_hex, tiny_tokenizer_config, tiny_world_config, write_random_checkpoint, PathTokens, Pipeline, PipelineInfo,
    PipelineSource, TOKENIZER_FILE, WORLD_FILE,
};
pub use images::tensor_to_frames;
pub use rollout::{AttentionWeights, BranchOutput, BranchPlan, PipelineRollout, RolloutSettings, StepOutput, StreamStages, stage_threads, with_all_cores};

// What users of the pipeline name in its API, so they need no direct dependency.
pub use dw_tokenizer::TokenizerConfig;
pub use dw_worldmodel::{
    AttentionKind, AttentionRequest, BranchNoise, Head, HeadReduce, FrameTokens, PoseTokens, Prefilled, SamplerConfig, WindowMode, WorldModelConfig,
};

#[cfg(test)]
mod tests;
