//! A tiny procedural driving scene (flat-shaded road, lane marks, grass, sky, hills,
//! trees, cars; 4x4 supersampled) for this crate's tests, examples and sizing runs.
//! The project's real data pipeline is `dw-data`; this only has to look like it.

use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

type Rgb = [f32; 3];

/// A roadside or on-road object at a world position (x lateral, z ahead, metres).
#[derive(Debug, Clone)]
enum Object {
    Tree { x: f32, z: f32, height: f32, crown: Rgb },
    Car { x: f32, z: f32, speed: f32, body: Rgb },
}

/// One random world; `clip` renders consecutive frames of a drive through it.
#[derive(Debug, Clone)]
pub struct Scene {
    sky_top: Rgb,
    sky_bottom: Rgb,
    hills: Rgb,
    grass: [Rgb; 2],
    road: Rgb,
    curvature: f32,
    curvature_rate: f32,
    speed: f32,
    objects: Vec<Object>,
    hill_phase: f32,
}

fn jitter(rng: &mut ChaCha8Rng, c: Rgb, amount: f32) -> Rgb {
    c.map(|v| (v + rng.random_range(-amount..amount)).clamp(0.0, 1.0))
}

impl Scene {
    pub fn random(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut objects = Vec::new();
        for i in 0..24 {
            let side = if i % 2 == 0 { -1.0 } else { 1.0 };
            objects.push(Object::Tree {
                x: side * rng.random_range(6.5..14.0),
                z: rng.random_range(4.0..80.0),
                height: rng.random_range(3.0..7.0),
                crown: jitter(&mut rng, [0.15, 0.45, 0.15], 0.1),
            });
        }
        for _ in 0..rng.random_range(1..4) {
            let palette = [[0.8, 0.1, 0.1], [0.1, 0.2, 0.8], [0.9, 0.8, 0.1], [0.9, 0.9, 0.9], [0.1, 0.1, 0.1]];
            objects.push(Object::Car {
                x: if rng.random::<bool>() { -1.7 } else { 1.7 },
                z: rng.random_range(8.0..50.0),
                speed: rng.random_range(-0.3..0.6),
                body: {
                    let base = palette[rng.random_range(0..palette.len())];
                    jitter(&mut rng, base, 0.08)
                },
            });
        }
        Self {
            sky_top: jitter(&mut rng, [0.25, 0.45, 0.85], 0.1),
            sky_bottom: jitter(&mut rng, [0.7, 0.8, 0.95], 0.05),
            hills: jitter(&mut rng, [0.35, 0.5, 0.4], 0.08),
            grass: [jitter(&mut rng, [0.3, 0.6, 0.25], 0.06), jitter(&mut rng, [0.27, 0.55, 0.22], 0.06)],
            road: jitter(&mut rng, [0.35, 0.35, 0.38], 0.05),
            curvature: rng.random_range(-0.004..0.004),
            curvature_rate: rng.random_range(-0.0002..0.0002),
            speed: rng.random_range(0.8..2.0),
            objects,
            hill_phase: rng.random_range(0.0..std::f32::consts::TAU),
        }
    }

    /// Frame `t` as (3, h, w) values in [0, 1], channel-major.
    pub fn render(&self, t: usize, h: usize, w: usize) -> Vec<f32> {
        const SS: usize = 4;
        let (sh, sw) = (h * SS, w * SS);
        let travelled = self.speed * t as f32;
        let curv = self.curvature + self.curvature_rate * t as f32;
        let horizon = sh as f32 * 0.42;
        let focal = sw as f32 * 0.6;
        let cam_h = 1.5;
        let cx = sw as f32 / 2.0;
        let road_x = |z: f32| curv * z * z;
        let mut img = vec![[0f32; 3]; sh * sw];
        for py in 0..sh {
            let y = py as f32 + 0.5;
            for px in 0..sw {
                let x = px as f32 + 0.5;
                img[py * sw + px] = if y < horizon {
                    let hill = horizon - sh as f32 * (0.06 + 0.03 * ((x / sw as f32) * 9.0 + self.hill_phase).sin());
                    if y > hill {
                        self.hills
                    } else {
                        let a = y / horizon;
                        std::array::from_fn(|c| self.sky_top[c] * (1.0 - a) + self.sky_bottom[c] * a)
                    }
                } else {
                    let z = focal * cam_h / (y - horizon);
                    let wx = (x - cx) * z / focal - road_x(z);
                    let zw = z + travelled;
                    if wx.abs() < 3.5 {
                        let dash = (zw / 3.0).rem_euclid(1.0) < 0.5;
                        if (wx.abs() < 0.12 && dash) || (wx.abs() - 3.3).abs() < 0.1 {
                            [0.92, 0.92, 0.88]
                        } else {
                            self.road
                        }
                    } else {
                        self.grass[((zw / 4.0).floor() as i64).rem_euclid(2) as usize]
                    }
                };
            }
        }
        // Objects back to front, as screen-space boxes and discs.
        let mut objs: Vec<(f32, &Object)> = self
            .objects
            .iter()
            .filter_map(|o| {
                let z = match o {
                    Object::Tree { z, .. } => (z - travelled).rem_euclid(80.0),
                    Object::Car { z, speed, .. } => z + speed * t as f32,
                };
                (z > 2.0 && z < 90.0).then_some((z, o))
            })
            .collect();
        objs.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (z, o) in objs {
            let ground_y = horizon + focal * cam_h / z;
            let scale = focal / z;
            match o {
                Object::Tree { x, height, crown, .. } => {
                    let sx = cx + (x + road_x(z)) * scale;
                    let trunk_top = ground_y - height * 0.4 * scale;
                    fill_rect(&mut img, sw, sh, (sx - 0.15 * scale, trunk_top), (sx + 0.15 * scale, ground_y), [0.4, 0.25, 0.1]);
                    let r = height * 0.35 * scale;
                    fill_disc(&mut img, sw, sh, (sx, trunk_top - r * 0.8), r, *crown);
                }
                Object::Car { x, body, .. } => {
                    let sx = cx + (x + road_x(z)) * scale;
                    let (hw, bh) = (0.9 * scale, 1.4 * scale);
                    fill_rect(&mut img, sw, sh, (sx - hw, ground_y - bh), (sx + hw, ground_y - 0.2 * scale), *body);
                    let win = [0.15, 0.2, 0.25];
                    fill_rect(&mut img, sw, sh, (sx - 0.7 * hw, ground_y - 0.95 * bh), (sx + 0.7 * hw, ground_y - 0.6 * bh), win);
                    let tyre = [0.05, 0.05, 0.05];
                    fill_rect(&mut img, sw, sh, (sx - hw, ground_y - 0.25 * scale), (sx - 0.5 * hw, ground_y), tyre);
                    fill_rect(&mut img, sw, sh, (sx + 0.5 * hw, ground_y - 0.25 * scale), (sx + hw, ground_y), tyre);
                }
            }
        }
        // Box-filter the supersamples: anti-aliased edges.
        let mut out = vec![0f32; 3 * h * w];
        for y in 0..h {
            for x in 0..w {
                let mut acc = [0f32; 3];
                for sy in 0..SS {
                    for sx in 0..SS {
                        let p = img[(y * SS + sy) * sw + x * SS + sx];
                        (0..3).for_each(|c| acc[c] += p[c]);
                    }
                }
                (0..3).for_each(|c| out[c * h * w + y * w + x] = acc[c] / (SS * SS) as f32);
            }
        }
        out
    }
}

fn fill_rect(img: &mut [Rgb], sw: usize, sh: usize, (x0, y0): (f32, f32), (x1, y1): (f32, f32), c: Rgb) {
    let (xa, xb) = (x0.max(0.0) as usize, (x1.min(sw as f32)).max(0.0) as usize);
    let (ya, yb) = (y0.max(0.0) as usize, (y1.min(sh as f32)).max(0.0) as usize);
    for y in ya..yb {
        for x in xa..xb {
            img[y * sw + x] = c;
        }
    }
}

fn fill_disc(img: &mut [Rgb], sw: usize, sh: usize, (cx, cy): (f32, f32), r: f32, c: Rgb) {
    let (xa, xb) = ((cx - r).max(0.0) as usize, ((cx + r).min(sw as f32)).max(0.0) as usize);
    let (ya, yb) = ((cy - r).max(0.0) as usize, ((cy + r).min(sh as f32)).max(0.0) as usize);
    for y in ya..yb {
        for x in xa..xb {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            if dx * dx + dy * dy < r * r {
                img[y * sw + x] = c;
            }
        }
    }
}

/// `batch` clips of `frames` consecutive frames from scenes `seed, seed+1, ...`, starting
/// at frame `start`, as (B, T, 3, h, w) f32 in [-1, 1].
pub fn clips(seed: u64, batch: usize, frames: usize, start: usize, (h, w): (usize, usize), device: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(batch * frames * 3 * h * w);
    for b in 0..batch {
        let scene = Scene::random(seed + b as u64);
        for t in 0..frames {
            data.extend(scene.render(start + t, h, w).into_iter().map(|v| v * 2.0 - 1.0));
        }
    }
    Ok(Tensor::from_vec(data, (batch, frames, 3, h, w), device)?)
}
