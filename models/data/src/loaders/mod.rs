//! Loaders for real data in the official DrivingWorld release's layouts, each yielding
//! [`Clip`](crate::Clip)s: a clip folder of numbered PNGs with `pose.npy` / `yaw.npy`, and
//! nuScenes devkit JSON tables with their CAM_FRONT images.

mod clip_folder;
mod frames;
mod nuscenes;

pub use clip_folder::{
    find_clip_folders, is_clip_folder, load_clip_folder, ClipFolder, ClipFolderConfig, PoseFrame,
    YawUnit,
};
pub use frames::{Fit, Resize, ResizeFilter};
pub use nuscenes::{quaternion_yaw, NuScenes, NuScenesConfig, NuScenesFrame, NuScenesScene};

#[cfg(test)]
mod tests;
