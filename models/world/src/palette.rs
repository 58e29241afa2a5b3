//! Time-of-day / weather looks. Each world draws one, with small per-world jitter,
//! so a model cannot memorise a single appearance.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Linear RGB colour, components in [0, 1].
pub type Rgb = [f64; 3];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Look {
    Day,
    Dusk,
    Overcast,
}

impl Look {
    pub const ALL: [Look; 3] = [Look::Day, Look::Dusk, Look::Overcast];

    pub fn name(self) -> &'static str {
        match self {
            Look::Day => "day",
            Look::Dusk => "dusk",
            Look::Overcast => "overcast",
        }
    }
}

/// Every colour and lighting constant the renderer uses.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Palette {
    pub look: Look,
    pub sky_zenith: Rgb,
    pub sky_horizon: Rgb,
    pub fog: Rgb,
    /// Fog extinction per metre: far ground fades into `fog`.
    pub fog_density: f64,
    /// Unit vector towards the sun (world frame, z up).
    pub sun_dir: [f64; 3],
    pub sun_colour: Rgb,
    pub ambient: f64,
    pub diffuse: f64,
    pub asphalt: Rgb,
    pub shoulder: Rgb,
    pub curb: Rgb,
    pub grass: Rgb,
    pub dirt: Rgb,
    pub marking_white: Rgb,
    pub marking_yellow: Rgb,
    pub hills: Rgb,
    /// Cloud cover 0..1 painted on the sky.
    pub clouds: f64,
}

fn jitter(c: Rgb, amount: f64, rng: &mut impl Rng) -> Rgb {
    let k = 1.0 + rng.random_range(-amount..amount);
    [0, 1, 2].map(|i| (c[i] * k * (1.0 + rng.random_range(-amount..amount) * 0.5)).clamp(0.0, 1.0))
}

impl Palette {
    pub fn new(look: Look, rng: &mut impl Rng) -> Palette {
        let sun_az: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let (sun_el, base) = match look {
            Look::Day => (
                rng.random_range(0.6..1.1f64),
                Palette {
                    look,
                    sky_zenith: [0.25, 0.45, 0.85],
                    sky_horizon: [0.70, 0.80, 0.92],
                    fog: [0.72, 0.79, 0.88],
                    fog_density: 0.004,
                    sun_dir: [0.0; 3],
                    sun_colour: [1.0, 0.97, 0.9],
                    ambient: 0.45,
                    diffuse: 0.65,
                    asphalt: [0.28, 0.28, 0.30],
                    shoulder: [0.45, 0.42, 0.38],
                    curb: [0.72, 0.72, 0.70],
                    grass: [0.30, 0.52, 0.20],
                    dirt: [0.50, 0.40, 0.28],
                    marking_white: [0.92, 0.92, 0.90],
                    marking_yellow: [0.90, 0.75, 0.20],
                    hills: [0.42, 0.52, 0.55],
                    clouds: 0.25,
                },
            ),
            Look::Dusk => (
                rng.random_range(0.05..0.2f64),
                Palette {
                    look,
                    sky_zenith: [0.20, 0.22, 0.45],
                    sky_horizon: [0.95, 0.55, 0.30],
                    fog: [0.70, 0.48, 0.38],
                    fog_density: 0.006,
                    sun_dir: [0.0; 3],
                    sun_colour: [1.0, 0.72, 0.55],
                    ambient: 0.62,
                    diffuse: 0.55,
                    asphalt: [0.26, 0.24, 0.26],
                    shoulder: [0.38, 0.32, 0.28],
                    curb: [0.60, 0.55, 0.52],
                    grass: [0.25, 0.35, 0.16],
                    dirt: [0.42, 0.30, 0.22],
                    marking_white: [0.85, 0.80, 0.72],
                    marking_yellow: [0.85, 0.62, 0.18],
                    hills: [0.35, 0.28, 0.36],
                    clouds: 0.35,
                },
            ),
            Look::Overcast => (
                rng.random_range(0.5..1.0f64),
                Palette {
                    look,
                    sky_zenith: [0.55, 0.57, 0.60],
                    sky_horizon: [0.75, 0.76, 0.77],
                    fog: [0.70, 0.71, 0.72],
                    fog_density: 0.009,
                    sun_dir: [0.0; 3],
                    sun_colour: [0.9, 0.9, 0.9],
                    ambient: 0.65,
                    diffuse: 0.25,
                    asphalt: [0.32, 0.32, 0.33],
                    shoulder: [0.45, 0.44, 0.42],
                    curb: [0.66, 0.66, 0.66],
                    grass: [0.28, 0.42, 0.24],
                    dirt: [0.42, 0.37, 0.30],
                    marking_white: [0.85, 0.85, 0.85],
                    marking_yellow: [0.80, 0.70, 0.25],
                    hills: [0.50, 0.54, 0.56],
                    clouds: 0.8,
                },
            ),
        };
        let mut p = base;
        p.sun_dir = [sun_el.cos() * sun_az.cos(), sun_el.cos() * sun_az.sin(), sun_el.sin()];
        p.asphalt = jitter(p.asphalt, 0.12, rng);
        p.grass = jitter(p.grass, 0.15, rng);
        p.dirt = jitter(p.dirt, 0.12, rng);
        p.sky_zenith = jitter(p.sky_zenith, 0.08, rng);
        p.hills = jitter(p.hills, 0.1, rng);
        p.fog_density *= rng.random_range(0.7..1.4);
        p
    }

    /// Lambert shading of a surface colour with normal `n`.
    pub fn shade(&self, colour: Rgb, n: [f64; 3]) -> Rgb {
        let d = (n[0] * self.sun_dir[0] + n[1] * self.sun_dir[1] + n[2] * self.sun_dir[2]).max(0.0);
        let k = self.ambient + self.diffuse * d;
        [0, 1, 2].map(|i| colour[i] * k * self.sun_colour[i])
    }

    /// Blend towards the fog colour with distance (metres).
    pub fn fog_blend(&self, c: Rgb, dist: f64) -> Rgb {
        let f = 1.0 - (-dist * self.fog_density).exp();
        [0, 1, 2].map(|i| c[i] + (self.fog[i] - c[i]) * f)
    }
}
