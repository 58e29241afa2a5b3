//! Recording clips: drive the policy, render every pose. Counterfactual rendering is
//! the same call with any other list of poses.

use crate::policy::{drive, DriveSpec};
use crate::render::{Camera, Renderer};
use crate::world::World;
use anyhow::{ensure, Result};
use dw_data::{Clip, ClipMeta, Pose};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Frames per second of the bundled world.
pub const FPS: f64 = 10.0;

/// Render the frames the camera sees along `poses`, pose k at time `start_time + k / fps`.
pub fn render_path(world: &World, camera: &Camera, poses: &[Pose], start_time: f64, fps: f64) -> Result<Vec<image::RgbImage>> {
    ensure!(fps > 0.0 && fps.is_finite(), "fps must be positive, got {fps}");
    for (k, p) in poses.iter().enumerate() {
        ensure!(p.is_finite(), "pose {k} is not finite: {p:?}");
    }
    let r = Renderer::new(world, camera.clone())?;
    Ok(poses.iter().enumerate().map(|(k, p)| r.render(p, start_time + k as f64 / fps)).collect())
}

/// Record clip number `index` of a world: the policy's drive, rendered.
/// The same (world seed, index, frames, camera) always gives the same clip.
pub fn record_clip(world: &World, index: u64, frames: usize, camera: &Camera) -> Result<Clip> {
    let mut rng = ChaCha8Rng::seed_from_u64(world.seed.wrapping_mul(0x9E37_79B9).wrapping_add(index * 7919 + 1));
    let start_time = (index as f64) * 37.0;
    let spec = DriveSpec { frames, fps: FPS, start_time };
    let drive = drive(world, &spec, &mut rng)?;
    let frames = render_path(world, camera, &drive.poses, start_time, FPS)?;
    let mut tags = vec![format!("look:{}", world.palette.look.name())];
    for e in &drive.events {
        if !tags.contains(e) {
            tags.push(e.clone());
        }
    }
    Ok(Clip {
        meta: ClipMeta { name: format!("w{:08}-c{:03}", world.seed, index), fps: FPS, world_seed: Some(world.seed), start_time, tags },
        frames,
        poses: drive.poses,
    })
}
