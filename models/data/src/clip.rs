//! The clip: frames from the ego car's front camera with one global pose per frame.

use serde::{Deserialize, Serialize};

/// Ego pose in the world frame: x, y in metres (z is up), yaw in radians,
/// counter-clockwise from +x. The ego frame has x forward and y to the left.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// World x, metres.
    pub x: f64,
    /// World y, metres.
    pub y: f64,
    /// Heading, radians counter-clockwise from +x.
    pub yaw: f64,
}

impl Pose {
    /// The world origin, facing +x.
    pub const ORIGIN: Pose = Pose {
        x: 0.0,
        y: 0.0,
        yaw: 0.0,
    };

    /// A pose from world x, y (metres) and yaw (radians).
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Pose { x, y, yaw }
    }

    /// True when no component is NaN or infinite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.yaw.is_finite()
    }

    /// `other` expressed in this pose's frame: (dx forward, dy left, dyaw radians).
    pub fn relative(&self, other: &Pose) -> (f64, f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        let (wx, wy) = (other.x - self.x, other.y - self.y);
        let dx = c * wx + s * wy;
        let dy = -s * wx + c * wy;
        (dx, dy, wrap_angle(other.yaw - self.yaw))
    }

    /// Like [`Pose::relative`], as a named [`RelPose`].
    pub fn step_to(&self, other: &Pose) -> RelPose {
        let (dx, dy, dyaw_rad) = self.relative(other);
        RelPose { dx, dy, dyaw_rad }
    }

    /// The pose reached by applying `step` in this pose's frame.
    pub fn then(&self, step: RelPose) -> Pose {
        self.compose(step.dx, step.dy, step.dyaw_rad)
    }

    /// The pose reached by moving (dx, dy, dyaw) in this pose's frame.
    pub fn compose(&self, dx: f64, dy: f64, dyaw: f64) -> Pose {
        let (s, c) = self.yaw.sin_cos();
        Pose {
            x: self.x + c * dx - s * dy,
            y: self.y + s * dx + c * dy,
            yaw: wrap_angle(self.yaw + dyaw),
        }
    }
}

/// Motion of one step expressed in the previous ego frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RelPose {
    /// Forward displacement, metres.
    pub dx: f64,
    /// Leftward displacement, metres.
    pub dy: f64,
    /// Heading change, radians (counter-clockwise positive).
    pub dyaw_rad: f64,
}

impl RelPose {
    /// No motion: the first step of every clip, and a stopped car.
    pub const ZERO: RelPose = RelPose {
        dx: 0.0,
        dy: 0.0,
        dyaw_rad: 0.0,
    };

    /// True when no component is NaN or infinite.
    pub fn is_finite(&self) -> bool {
        self.dx.is_finite() && self.dy.is_finite() && self.dyaw_rad.is_finite()
    }
}

/// Size of a frame in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct FrameSize {
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
}

impl FrameSize {
    /// The size of `frame`.
    pub fn of(frame: &image::RgbImage) -> Self {
        FrameSize {
            height: frame.height(),
            width: frame.width(),
        }
    }

    /// Bytes of one uncompressed RGB8 frame of this size.
    pub fn rgb_bytes(&self) -> u64 {
        u64::from(self.height) * u64::from(self.width) * 3
    }
}

impl std::fmt::Display for FrameSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{} (HxW)", self.height, self.width)
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    } else if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    }
    a
}

/// Where a clip came from and how it was sampled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipMeta {
    /// Human-readable identifier, unique inside a dataset (e.g. `w000123-c002`).
    pub name: String,
    /// Frames per second of the recording (the bundled world records at 10 Hz).
    pub fps: f64,
    /// Seed of the procedural world, or `None` for real data.
    pub world_seed: Option<u64>,
    /// Time in seconds of frame 0 inside its world (procedural traffic depends on it).
    pub start_time: f64,
    /// Free-form tags: palette name, source layout, policy events, ...
    #[serde(default)]
    pub tags: Vec<String>,
}

/// A sequence of RGB frames (all of one size) with one global ego pose per frame.
#[derive(Debug, Clone)]
pub struct Clip {
    /// Provenance and sampling.
    pub meta: ClipMeta,
    /// The frames, in time order.
    pub frames: Vec<image::RgbImage>,
    /// One global pose per frame.
    pub poses: Vec<Pose>,
}

impl Clip {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True for a clip without frames.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// (height, width) of the frames, or `None` for an empty clip.
    pub fn frame_size(&self) -> Option<(u32, u32)> {
        self.frames.first().map(|f| (f.height(), f.width()))
    }

    /// Relative poses (dx, dy, dyaw) of each frame in the previous frame's ego frame;
    /// the first is (0, 0, 0), as in the paper.
    pub fn relative_poses(&self) -> Vec<(f64, f64, f64)> {
        let mut out = Vec::with_capacity(self.poses.len());
        for (i, p) in self.poses.iter().enumerate() {
            out.push(if i == 0 {
                (0.0, 0.0, 0.0)
            } else {
                self.poses[i - 1].relative(p)
            });
        }
        out
    }

    /// Like [`Clip::relative_poses`], as named [`RelPose`]s.
    pub fn steps(&self) -> Vec<RelPose> {
        steps_of(&self.poses)
    }

    /// The clip seen in a mirror along the ego car's axis: frames flipped left-right and
    /// the world reflected in y, so every step keeps its dx and negates dy and dyaw (a
    /// left curve becomes a right one). The front camera sits on that axis, so the flip
    /// is the same camera driving the mirrored world. Tagged `mirrored`.
    pub fn mirrored(&self) -> Clip {
        let mut meta = self.meta.clone();
        meta.tags.push("mirrored".into());
        Clip {
            meta,
            frames: self.frames.iter().map(image::imageops::flip_horizontal).collect(),
            poses: self.poses.iter().map(|p| Pose::new(p.x, -p.y, wrap_angle(-p.yaw))).collect(),
        }
    }
}

/// Relative steps of a pose sequence; the first is [`RelPose::ZERO`], as in the paper.
pub fn steps_of(poses: &[Pose]) -> Vec<RelPose> {
    let mut out = Vec::with_capacity(poses.len());
    for (i, p) in poses.iter().enumerate() {
        out.push(if i == 0 {
            RelPose::ZERO
        } else {
            poses[i - 1].step_to(p)
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_then_compose_round_trips() {
        let a = Pose::new(3.0, -2.0, 2.9);
        let b = Pose::new(7.5, 1.0, -3.0);
        let (dx, dy, dyaw) = a.relative(&b);
        let c = a.compose(dx, dy, dyaw);
        assert!((c.x - b.x).abs() < 1e-12 && (c.y - b.y).abs() < 1e-12);
        assert!(wrap_angle(c.yaw - b.yaw).abs() < 1e-12);
    }

    #[test]
    fn mirroring_flips_frames_and_turns() {
        let mut frame = image::RgbImage::new(4, 2);
        frame.put_pixel(0, 1, image::Rgb([200, 10, 10]));
        let mut poses: Vec<Pose> = (0..5).map(|i| Pose::new(0.0, 0.0, 0.3).compose(i as f64, 0.1 * i as f64, 0.0)).collect();
        // A left turn at the end.
        poses[4] = poses[3].compose(0.8, 0.05, 0.2);
        let meta = ClipMeta { name: "c".into(), fps: 10.0, world_seed: Some(1), start_time: 0.0, tags: vec![] };
        let clip = Clip { meta, frames: vec![frame; 5], poses };
        let m = clip.mirrored();
        assert_eq!(m.frames[2].get_pixel(3, 1), &image::Rgb([200, 10, 10]));
        assert_eq!(m.frames[2].get_pixel(0, 1), &image::Rgb([0, 0, 0]));
        assert!(m.meta.tags.contains(&"mirrored".to_string()));
        for (a, b) in clip.steps().iter().zip(m.steps()) {
            assert!((a.dx - b.dx).abs() < 1e-12 && (a.dy + b.dy).abs() < 1e-12 && (a.dyaw_rad + b.dyaw_rad).abs() < 1e-12, "{a:?} vs {b:?}");
        }
        assert!(clip.steps()[4].dyaw_rad > 0.1 && m.steps()[4].dyaw_rad < -0.1);
        let back = m.mirrored();
        assert_eq!(back.frames, clip.frames);
        for (a, b) in back.poses.iter().zip(&clip.poses) {
            assert!((a.x - b.x).abs() < 1e-12 && (a.y - b.y).abs() < 1e-12 && wrap_angle(a.yaw - b.yaw).abs() < 1e-12);
        }
    }

    #[test]
    fn forward_motion_is_positive_dx() {
        let a = Pose::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let (dx, dy, _) = a.relative(&Pose::new(0.0, 2.0, std::f64::consts::FRAC_PI_2));
        assert!((dx - 2.0).abs() < 1e-12 && dy.abs() < 1e-12);
    }
}
