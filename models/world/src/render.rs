//! The front camera: a pinhole ray caster on the CPU. Each supersample ray hits the
//! ground plane (road surfaces and lines from the road frames), one of the solids of
//! the props and vehicles in view, or the sky with distant hills; samples are box
//! filtered down to the output size (anti-aliasing).

use crate::palette::Rgb;
use crate::shape::{Shape, V3};
use crate::traffic::{VehicleKind, VehicleState};
use crate::world::{Part, Surface, World};
use dw_data::Pose;
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// Pinhole camera mounted on the ego car, looking forward.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view in degrees.
    pub hfov_deg: f64,
    /// Height of the optical centre above the ground, metres.
    pub mount_height: f64,
    /// Downward tilt in degrees.
    pub pitch_deg: f64,
    /// Supersamples per output pixel along each axis (anti-aliasing).
    pub supersample: u32,
    /// Nothing beyond this distance (metres) is drawn but fog and hills.
    pub far: f64,
}

impl Default for Camera {
    /// The bundled default: 64 x 128 (H x W), 2x2 supersampling.
    fn default() -> Self {
        Camera { width: 128, height: 64, hfov_deg: 80.0, mount_height: 1.6, pitch_deg: 3.0, supersample: 2, far: 350.0 }
    }
}

impl Camera {
    pub fn with_size(height: u32, width: u32) -> Camera {
        Camera { width, height, ..Camera::default() }
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.width >= 8 && self.height >= 8, "camera size {}x{} (HxW) is below 8x8", self.height, self.width);
        anyhow::ensure!(self.width <= 4096 && self.height <= 4096, "camera size {}x{} (HxW) is above 4096", self.height, self.width);
        anyhow::ensure!((1..=8).contains(&self.supersample), "supersample {} is not in 1..=8", self.supersample);
        anyhow::ensure!(self.hfov_deg > 10.0 && self.hfov_deg < 170.0, "hfov {} deg is not in (10, 170)", self.hfov_deg);
        Ok(())
    }

    /// Focal length in output pixels.
    pub fn focal_px(&self) -> f64 {
        self.width as f64 * 0.5 / (self.hfov_deg.to_radians() * 0.5).tan()
    }
}

/// Something that can be hit, prepared for one frame.
struct Solid {
    part: Part,
    /// Screen rectangle (supersample pixels) it may cover: x0, y0, x1, y1 inclusive.
    rect: [i64; 4],
}

/// Renders frames of one world from one camera; reusable across frames.
pub struct Renderer<'w> {
    world: &'w World,
    camera: Camera,
    /// Ray directions in the camera frame (forward, left, up), one per supersample.
    rays: Vec<V3>,
    sw: usize,
    sh: usize,
}

const VEHICLE_SHADOW: f64 = 0.55;

impl<'w> Renderer<'w> {
    pub fn new(world: &'w World, camera: Camera) -> anyhow::Result<Self> {
        camera.validate()?;
        let ss = camera.supersample as usize;
        let (sw, sh) = (camera.width as usize * ss, camera.height as usize * ss);
        let f = camera.focal_px() * ss as f64;
        let (sp, cp) = camera.pitch_deg.to_radians().sin_cos();
        let mut rays = Vec::with_capacity(sw * sh);
        for row in 0..sh {
            for col in 0..sw {
                let u = (col as f64 + 0.5) - sw as f64 * 0.5;
                let v = (row as f64 + 0.5) - sh as f64 * 0.5;
                // Camera looks along +forward, then pitches down about the left axis.
                let (fw, lf, up) = (1.0, -u / f, -v / f);
                let (fw, up) = (fw * cp + up * sp, -fw * sp + up * cp);
                let n = (fw * fw + lf * lf + up * up).sqrt();
                rays.push([fw / n, lf / n, up / n]);
            }
        }
        Ok(Renderer { world, camera, rays, sw, sh })
    }

    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The frame the ego camera sees at `pose` and world time `t` (seconds).
    pub fn render(&self, pose: &Pose, t: f64) -> RgbImage {
        let world = self.world;
        let pal = &world.palette;
        let (sy, cy) = pose.yaw.sin_cos();
        let origin = [pose.x, pose.y, self.camera.mount_height];
        let far = self.camera.far;
        let vehicles = world.vehicles_near(pose.x, pose.y, far, t);
        let solids = self.solids(pose, &vehicles);
        let mut colour = vec![[0.0f64; 3]; self.sw * self.sh];
        let mut depth = vec![f64::INFINITY; self.sw * self.sh];

        // Ground and sky first.
        for (i, r) in self.rays.iter().enumerate() {
            let d = [cy * r[0] - sy * r[1], sy * r[0] + cy * r[1], r[2]];
            if d[2] < -1e-6 {
                let tg = origin[2] / -d[2];
                if tg < far {
                    let (gx, gy) = (origin[0] + d[0] * tg, origin[1] + d[1] * tg);
                    let mut c = self.ground(gx, gy);
                    if vehicles.iter().any(|v| under(v, gx, gy)) {
                        c = c.map(|x| x * VEHICLE_SHADOW);
                    }
                    let lit = pal.shade(c, [0.0, 0.0, 1.0]);
                    colour[i] = pal.fog_blend(lit, tg);
                    depth[i] = tg;
                    continue;
                }
            }
            colour[i] = self.sky(d);
        }

        // Solids, each over its screen rectangle, nearest hit wins.
        for s in &solids {
            let [x0, y0, x1, y1] = s.rect;
            for row in y0..=y1 {
                for col in x0..=x1 {
                    let i = row as usize * self.sw + col as usize;
                    let r = self.rays[i];
                    let d = [cy * r[0] - sy * r[1], sy * r[0] + cy * r[1], r[2]];
                    if let Some(hit) = s.part.shape.intersect(origin, d, 0.05, depth[i]) {
                        depth[i] = hit.t;
                        let mut base = s.part.colour;
                        if s.part.windows && hit.normal[2].abs() < 0.5 && window(hit.local) {
                            base = [0.18, 0.22, 0.28];
                        }
                        colour[i] = pal.fog_blend(pal.shade(base, hit.normal), hit.t);
                    }
                }
            }
        }
        self.downsample(&colour)
    }

    /// Solids of props and vehicles within range and in front, with screen rectangles.
    fn solids(&self, pose: &Pose, vehicles: &[VehicleState]) -> Vec<Solid> {
        let far = self.camera.far;
        let w = self.world;
        let mut parts: Vec<Part> = Vec::new();
        for id in w.props_in_box(pose.x - far, pose.y - far, pose.x + far, pose.y + far) {
            parts.extend_from_slice(&w.props[id].parts);
        }
        for v in vehicles {
            parts.extend(vehicle_parts(v));
        }
        let (sy, cy) = pose.yaw.sin_cos();
        let (sp, cp) = self.camera.pitch_deg.to_radians().sin_cos();
        let f = self.camera.focal_px() * self.camera.supersample as f64;
        let (hw, hh) = (self.sw as f64 * 0.5, self.sh as f64 * 0.5);
        let mut out = Vec::new();
        for part in parts {
            let (c, rad) = part.shape.bounds();
            let (dx, dy, dz) = (c[0] - pose.x, c[1] - pose.y, c[2] - self.camera.mount_height);
            let fwd = cy * dx + sy * dy;
            let left = -sy * dx + cy * dy;
            // Undo the pitch to get camera-frame forward/up.
            let (fw, up) = (fwd * cp - dz * sp, fwd * sp + dz * cp);
            if fw + rad < 0.05 || fw - rad > far || (fwd * fwd + left * left).sqrt() - rad > far {
                continue;
            }
            let rect = if fw - rad <= 0.1 {
                [0, 0, self.sw as i64 - 1, self.sh as i64 - 1]
            } else {
                // Conservative bounds: the sphere projected with its nearest depth.
                let z = fw - rad;
                let cx0 = hw - f * (left + rad) / z;
                let cx1 = hw - f * (left - rad) / z;
                let cy0 = hh - f * (up + rad) / z;
                let cy1 = hh - f * (up - rad) / z;
                [cx0.floor() as i64 - 1, cy0.floor() as i64 - 1, cx1.ceil() as i64 + 1, cy1.ceil() as i64 + 1]
            };
            let rect = [rect[0].max(0), rect[1].max(0), rect[2].min(self.sw as i64 - 1), rect[3].min(self.sh as i64 - 1)];
            if rect[0] > rect[2] || rect[1] > rect[3] {
                continue;
            }
            out.push(Solid { part, rect });
        }
        out
    }

    /// Unlit ground colour at (x, y): road surfaces with texture, or terrain.
    fn ground(&self, x: f64, y: f64) -> Rgb {
        let pal = &self.world.palette;
        let seed = self.world.seed;
        let n = crate::noise::value2(x, y, 2.5, seed);
        match self.world.surface(x, y) {
            Surface::Marking { yellow } => {
                if yellow {
                    pal.marking_yellow
                } else {
                    pal.marking_white
                }
            }
            Surface::Asphalt => {
                let stain = crate::noise::value2(x, y, 9.0, seed ^ 1);
                pal.asphalt.map(|c| c * (0.9 + 0.12 * n + 0.1 * stain))
            }
            Surface::Shoulder => pal.shoulder.map(|c| c * (0.9 + 0.2 * n)),
            Surface::Curb => pal.curb,
            Surface::Offroad => {
                let patch = crate::noise::value2(x, y, 14.0, seed ^ 2);
                let k = ((patch - 0.55) * 5.0).clamp(0.0, 1.0);
                let base = [0, 1, 2].map(|i| pal.grass[i] + (pal.dirt[i] - pal.grass[i]) * k);
                base.map(|c| c * (0.85 + 0.3 * n))
            }
        }
    }

    /// Sky gradient, clouds, sun and the distant hill silhouette along direction `d`.
    fn sky(&self, d: V3) -> Rgb {
        let pal = &self.world.palette;
        let elev = d[2].clamp(-1.0, 1.0).asin();
        let az = d[1].atan2(d[0]);
        let turns = (az / std::f64::consts::TAU + 0.5) * 48.0;
        let ridge = 0.015
            + 0.05 * crate::noise::value1_periodic(turns, 48, self.world.hills_seed)
            + 0.02 * crate::noise::value1_periodic(turns * 4.0, 192, self.world.hills_seed ^ 9);
        if elev < ridge {
            let k = 0.75 + 0.25 * (elev / ridge).max(0.0);
            let hill = pal.hills.map(|c| c * k);
            return [0, 1, 2].map(|i| hill[i] * 0.6 + pal.fog[i] * 0.4);
        }
        let h = (elev / 0.6).clamp(0.0, 1.0).sqrt();
        let mut c = [0, 1, 2].map(|i| pal.sky_horizon[i] + (pal.sky_zenith[i] - pal.sky_horizon[i]) * h);
        if d[2] > 0.02 && pal.clouds > 0.0 {
            let (px, py) = (d[0] / d[2] * 800.0, d[1] / d[2] * 800.0);
            let cloud = crate::noise::value2(px, py, 700.0, self.world.hills_seed ^ 5);
            let k = ((cloud - (1.0 - pal.clouds)) * 3.0).clamp(0.0, 1.0) * (d[2] * 8.0).min(1.0);
            let white = if pal.clouds > 0.5 { 0.82 } else { 0.95 };
            c = c.map(|x| x + (white - x) * k * 0.8);
        }
        let sun = d[0] * pal.sun_dir[0] + d[1] * pal.sun_dir[1] + d[2] * pal.sun_dir[2];
        if sun > 0.995 && pal.clouds < 0.6 {
            c = [0, 1, 2].map(|i| c[i] + (pal.sun_colour[i] - c[i]) * ((sun - 0.995) / 0.004).min(1.0));
        }
        c
    }

    fn downsample(&self, colour: &[[f64; 3]]) -> RgbImage {
        let ss = self.camera.supersample as usize;
        let (w, h) = (self.camera.width, self.camera.height);
        let norm = 1.0 / (ss * ss) as f64;
        let mut img = RgbImage::new(w, h);
        for (x, y, px) in img.enumerate_pixels_mut() {
            let mut acc = [0.0; 3];
            for dy in 0..ss {
                let row = (y as usize * ss + dy) * self.sw;
                for dx in 0..ss {
                    let c = colour[row + x as usize * ss + dx];
                    acc = [acc[0] + c[0], acc[1] + c[1], acc[2] + c[2]];
                }
            }
            *px = image::Rgb(acc.map(|c| (c * norm * 255.0).round().clamp(0.0, 255.0) as u8));
        }
        img
    }
}

/// Is (x, y) inside vehicle `v`'s shadow (its footprint grown a little)?
fn under(v: &VehicleState, x: f64, y: f64) -> bool {
    let (s, c) = v.pose.yaw.sin_cos();
    let (dx, dy) = (x - v.pose.x, y - v.pose.y);
    let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
    lx.abs() < v.length * 0.5 + 0.15 && ly.abs() < v.width * 0.5 + 0.15
}

/// A grid of windows on a building face (local coordinates of the hit).
fn window(local: V3) -> bool {
    let z = local[2] + 100.0; // local z is centred on the box
    let h = local[0] + local[1] + 100.0;
    (z / 3.2).fract() > 0.35 && (z / 3.2).fract() < 0.75 && (h / 3.0).fract() > 0.25 && (h / 3.0).fract() < 0.75
}

/// Solids of a vehicle: lower body, cabin with glass, tail lights.
fn vehicle_parts(v: &VehicleState) -> Vec<Part> {
    let (s, c) = v.pose.yaw.sin_cos();
    let at = |along: f64| [v.pose.x + c * along, v.pose.y + s * along];
    let (hl, hw) = (v.length * 0.5, v.width * 0.5);
    let body_top = match v.kind {
        VehicleKind::Car => v.height * 0.6,
        _ => v.height * 0.85,
    };
    let body = Part {
        shape: Shape::Box { c: [v.pose.x, v.pose.y, (body_top + 0.3) * 0.5], half: [hl, hw, (body_top - 0.3) * 0.5], yaw: v.pose.yaw },
        colour: v.colour,
        windows: false,
    };
    let glass = [0.15, 0.18, 0.22];
    let (cab_len, cab_off) = match v.kind {
        VehicleKind::Car => (v.length * 0.28, -0.1 * v.length),
        VehicleKind::Van => (v.length * 0.42, 0.0),
        VehicleKind::Truck => (0.9, hl - 1.1),
    };
    let cc = at(cab_off);
    let cabin = Part {
        shape: Shape::Box {
            c: [cc[0], cc[1], (v.height + body_top) * 0.5],
            half: [cab_len, hw * 0.92, (v.height - body_top) * 0.5],
            yaw: v.pose.yaw,
        },
        colour: glass,
        windows: false,
    };
    let mut parts = vec![body, cabin];
    let rear = at(-hl - 0.02);
    for side in [-1.0, 1.0] {
        let (lx, ly) = (-s * side * (hw - 0.25), c * side * (hw - 0.25));
        parts.push(Part {
            shape: Shape::Box { c: [rear[0] + lx, rear[1] + ly, body_top - 0.15], half: [0.04, 0.18, 0.08], yaw: v.pose.yaw },
            colour: [0.9, 0.08, 0.05],
            windows: false,
        });
    }
    parts
}
