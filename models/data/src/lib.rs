//! Driving clips and everything that reads or writes them: poses, the pose tokenizer
//! (paper eq. 1-2), the binary dataset format, and loaders for real-data layouts.
//!
//! Every source (the bundled procedural world, a clip folder, nuScenes JSON) yields the
//! same [`Clip`] type, so the models never know where frames came from.

pub mod bench;
pub mod clip;
pub mod error;
pub mod format;
pub mod inspect;
pub mod loaders;
pub mod pose_tokenizer;

#[cfg(test)]
mod testutil;

pub use bench::{read_throughput, ReadThroughput};
pub use clip::{Clip, ClipMeta, FrameSize, Pose, RelPose};
pub use error::{Error, Result};
pub use format::{Dataset, DatasetInfo, DatasetWriter, SplitReader};
pub use inspect::{inspect, inspect_with, DatasetSummary, InspectOptions};
pub use pose_tokenizer::{PoseTokenizer, PoseTokenizerConfig, PoseTokens};
