//! Shared helpers: the weights (set up on first use), the synthetic inputs that
//! `fixtures/make_reference.py` mirrors, deterministic noise.

#![allow(dead_code)]

use dw_metrics::setup::{self, MetricPaths};
use image::RgbImage;

/// The converted weights, downloading them if needed; `None` (the test skips) only when
/// `DW_METRICS_OFFLINE=1` and the cache is incomplete.
pub fn weights() -> Option<MetricPaths> {
    match setup::ensure_default() {
        Ok(p) => Some(p),
        Err(e) if setup::offline() => {
            eprintln!("skipping: DW_METRICS_OFFLINE=1 and no metric weights ({e:#})");
            None
        }
        Err(e) => panic!("metric weight setup failed (set DW_METRICS_OFFLINE=1 to skip these tests): {e:#}"),
    }
}

/// u8 RGB `w` x `h`: v = (x'(3+c) + y(5+2c) + 17 seed + 90((x'/8 + y/8 + c) % 2) + (x' y) % 23) % 256,
/// x' = x + shift (make_reference.py's `pattern`).
pub fn pattern(h: u32, w: u32, seed: u32, shift: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let x = x + shift;
        let v = |c: u32| {
            ((x * (3 + c) + y * (5 + 2 * c) + 17 * seed + 90 * ((x / 8 + y / 8 + c) % 2) + (x * y) % 23) % 256) as u8
        };
        image::Rgb([v(0), v(1), v(2)])
    })
}

/// `t` frames, frame i = pattern(h, w, seed, 3 i) (make_reference.py's `clip`).
pub fn clip(t: u32, h: u32, w: u32, seed: u32) -> Vec<RgbImage> {
    (0..t).map(|i| pattern(h, w, seed, 3 * i)).collect()
}

/// Adds uniform noise in [-amp, amp] (deterministic in `seed`), clamped to u8.
pub fn noisy(img: &RgbImage, amp: f32, seed: u64) -> RgbImage {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    let mut out = img.clone();
    for p in out.iter_mut() {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let u = (s >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0;
        *p = (*p as f32 + u * amp).round().clamp(0.0, 255.0) as u8;
    }
    out
}
