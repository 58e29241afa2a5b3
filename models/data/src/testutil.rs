//! Synthetic clips shared by the tests.

use image::{Rgb, RgbImage};

use crate::clip::{Clip, ClipMeta, Pose, RelPose};

/// A clip of `frames` frames of `height x width`: each frame a gradient shifted by its
/// index with seed-dependent speckles (so frames differ and compress unevenly), and a
/// gently curving 10 Hz drive.
pub(crate) fn synthetic_clip(
    name: &str,
    frames: usize,
    height: u32,
    width: u32,
    seed: u64,
) -> Clip {
    let mut images = Vec::with_capacity(frames);
    let mut poses = Vec::with_capacity(frames);
    let mut pose = Pose::new(seed as f64, -3.0, 0.3);
    for t in 0..frames {
        let image = RgbImage::from_fn(width, height, |x, y| {
            let h = (x as u64 * 31 + y as u64 * 17 + t as u64 * 7 + seed * 13) % 251;
            let speckle = if h % 23 == 0 { h as u8 } else { 0 };
            Rgb([
                (x as u8).wrapping_add(t as u8),
                (y as u8).wrapping_mul(3),
                speckle ^ seed as u8,
            ])
        });
        images.push(image);
        if t > 0 {
            pose = pose.then(RelPose {
                dx: 0.8 + 0.01 * t as f64,
                dy: 0.002 * (t % 3) as f64,
                dyaw_rad: 0.01 * (t as f64 * 0.3).sin(),
            });
        }
        poses.push(pose);
    }
    let meta = ClipMeta {
        name: name.to_string(),
        fps: 10.0,
        world_seed: Some(seed),
        start_time: 2.5,
        tags: vec!["synthetic".into()],
    };
    Clip {
        meta,
        frames: images,
        poses,
    }
}
