//! The ground-truth "generator": the bundled world's renderer, i.e. the TRUE future
//! along each requested path. It is the reference a world model is judged against,
//! and what the explorer serves when no checkpoint is given.

use super::generator::{
    BranchFrame, BranchSpec, ContextLimits, Generator, GeneratorInfo, PoseSource, RolloutRequest, RolloutStream,
};
use anyhow::{bail, ensure, Result};
use dw_data::{FrameSize, Pose};
use dw_world::{Camera, Renderer, World};
use rayon::prelude::*;
use std::sync::Arc;

/// Renders the true frames along each path (drive-itself follows the recorded drive).
#[derive(Debug, Clone)]
pub struct GroundTruth {
    camera: Camera,
    max_frames: usize,
}

impl GroundTruth {
    /// The id requests use.
    pub const ID: &'static str = "ground-truth";

    /// A renderer with `camera` (the bundled default is 64x128, 2x2 supersampled),
    /// allowing up to `max_frames` future frames per rollout.
    pub fn new(camera: Camera, max_frames: usize) -> Result<Self> {
        camera.validate()?;
        ensure!(max_frames >= 1, "max_frames must be at least 1");
        Ok(GroundTruth { camera, max_frames })
    }

    /// The camera it renders with.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }
}

impl Generator for GroundTruth {
    fn info(&self) -> GeneratorInfo {
        GeneratorInfo {
            id: Self::ID.into(),
            name: "Ground truth".into(),
            description: "The bundled world's renderer: the true future along each path.".into(),
            checkpoint: None,
            frame_size: FrameSize { height: self.camera.height, width: self.camera.width },
            context: ContextLimits { min: 1, max: 64, default: 10 },
            max_frames: self.max_frames,
            max_branches: 8,
            stochastic: false,
            needs_world: true,
            supports_drive_itself: true,
            attention: None,
        }
    }

    fn start(&self, req: &RolloutRequest) -> Result<Box<dyn RolloutStream>> {
        let Some(world) = req.context.world.clone() else {
            bail!("the ground-truth generator needs a scene of the bundled world (this clip has no world seed)");
        };
        let mut paths = Vec::with_capacity(req.branches.len());
        for b in &req.branches {
            match b {
                BranchSpec::Path { poses, .. } => {
                    ensure!(poses.len() >= req.frames, "branch `{}` has {} poses for {} frames", b.name(), poses.len(), req.frames);
                    paths.push((poses.clone(), PoseSource::Given));
                }
                BranchSpec::DriveItself { .. } => {
                    let Some(rec) = &req.context.recorded_future else {
                        bail!("this scene has no recorded drive to follow");
                    };
                    ensure!(rec.len() >= req.frames, "the recorded drive has only {} frames after the context, {} asked", rec.len(), req.frames);
                    paths.push((rec.clone(), PoseSource::Predicted));
                }
            }
        }
        let times = (0..req.frames).map(|k| req.context.future_time(k)).collect();
        Ok(Box::new(GroundTruthStream { world, camera: self.camera.clone(), paths, times, next: 0 }))
    }
}

struct GroundTruthStream {
    world: Arc<World>,
    camera: Camera,
    /// Per branch: the poses to render and whether they were given or "predicted".
    paths: Vec<(Vec<Pose>, PoseSource)>,
    /// World time of each future frame.
    times: Vec<f64>,
    next: usize,
}

impl RolloutStream for GroundTruthStream {
    fn next_frame(&mut self) -> Result<Option<Vec<BranchFrame>>> {
        let k = self.next;
        if k >= self.times.len() {
            return Ok(None);
        }
        self.next += 1;
        let renderer = Renderer::new(&self.world, self.camera.clone())?;
        let t = self.times[k];
        // Branches render in parallel: one user comparing two paths gets both cores.
        let frames = self
            .paths
            .par_iter()
            .map(|(poses, source)| BranchFrame { image: renderer.render(&poses[k], t), pose: poses[k], pose_source: *source, attention: Vec::new(), matrices: Vec::new() })
            .collect();
        Ok(Some(frames))
    }
}
