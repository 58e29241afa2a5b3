//! Hash-based value noise: deterministic textures without storing any texture.

/// A 64-bit mix of two lattice coordinates and a seed (SplitMix64 finaliser).
fn hash2(ix: i64, iy: i64, seed: u64) -> u64 {
    let mut z = seed
        ^ (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform value in [0, 1) at a lattice point.
pub fn lattice(ix: i64, iy: i64, seed: u64) -> f64 {
    (hash2(ix, iy, seed) >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1) with features of size `scale` metres.
pub fn value2(x: f64, y: f64, scale: f64, seed: u64) -> f64 {
    let (fx, fy) = (x / scale, y / scale);
    let (ix, iy) = (fx.floor(), fy.floor());
    let (tx, ty) = (smooth(fx - ix), smooth(fy - iy));
    let (ix, iy) = (ix as i64, iy as i64);
    let a = lattice(ix, iy, seed);
    let b = lattice(ix + 1, iy, seed);
    let c = lattice(ix, iy + 1, seed);
    let d = lattice(ix + 1, iy + 1, seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// One-dimensional smooth noise in [0, 1), periodic with `period` lattice cells.
pub fn value1_periodic(x: f64, period: i64, seed: u64) -> f64 {
    let ix = x.floor();
    let t = smooth(x - ix);
    let i = (ix as i64).rem_euclid(period);
    let a = lattice(i, 0, seed);
    let b = lattice((i + 1) % period, 0, seed);
    a + (b - a) * t
}

fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_continuous() {
        let mut prev = value2(0.0, 0.0, 4.0, 7);
        for i in 1..2000 {
            let v = value2(i as f64 * 0.01, 0.3, 4.0, 7);
            assert!((0.0..1.0).contains(&v));
            assert!((v - prev).abs() < 0.05, "jump at {i}");
            prev = v;
        }
    }

    #[test]
    fn periodic_noise_wraps() {
        let a = value1_periodic(0.25, 16, 3);
        let b = value1_periodic(16.25, 16, 3);
        assert!((a - b).abs() < 1e-12);
    }
}
