//! Preset paths, the Rust twin of `preset()` in frontend/js/paths.js (same geometry, so
//! `drivingworld generate --path left` drives what the explorer's "Curve left" button
//! draws). Points are in the ego frame of the last context frame, one per future frame.

use super::protocol::EgoPoint;
use anyhow::{bail, Result};
use dw_data::Pose;
use dw_world::FPS;

/// The preset names, as the UI's buttons send them.
pub const PRESETS: [&str; 7] = ["straight", "left", "right", "wide-left", "wide-right", "lane", "stop"];

/// Yaw rates of the curve presets, rad/s: about a 40 m radius at 10 m/s for `left` /
/// `right`, 100 m for the wide ones (closer to the bundled world's road curves).
const YAW_RATE: f64 = 0.25;
const WIDE_YAW_RATE: f64 = 0.1;
/// Lateral offset and duration of the lane change, metres and seconds.
const LANE_WIDTH_M: f64 = 3.5;
const LANE_CHANGE_S: f64 = 3.0;

fn smoothstep(t: f64) -> f64 {
    if t <= 0.0 {
        0.0
    } else if t >= 1.0 {
        1.0
    } else {
        t * t * (3.0 - 2.0 * t)
    }
}

/// The signed yaw rate (left positive) of a curve preset; None for the others.
fn curve_yaw_rate(kind: &str) -> Option<f64> {
    match kind {
        "left" => Some(YAW_RATE),
        "right" => Some(-YAW_RATE),
        "wide-left" => Some(WIDE_YAW_RATE),
        "wide-right" => Some(-WIDE_YAW_RATE),
        _ => None,
    }
}

/// `frames` points of preset `kind` at `speed` m/s: straight, left / right and their wide
/// twins (constant yaw rate), lane (a left lane change over 3 s), stop (brake to a stop
/// within about 3 s).
pub fn preset(kind: &str, speed: f64, frames: usize) -> Result<Vec<EgoPoint>> {
    if !PRESETS.contains(&kind) {
        bail!("unknown path preset `{kind}` (expected one of {})", PRESETS.join(", "));
    }
    let v = speed.max(0.0);
    let brake = (v / 3.0).max(2.0); // m/s^2
    Ok((1..=frames)
        .map(|k| {
            let t = k as f64 / FPS;
            let (x, y) = match (kind, curve_yaw_rate(kind)) {
                (_, Some(w)) => {
                    let r = v / w.abs();
                    (r * (w.abs() * t).sin(), w.signum() * r * (1.0 - (w.abs() * t).cos()))
                }
                ("lane", _) => (v * t, LANE_WIDTH_M * smoothstep(t / LANE_CHANGE_S)),
                ("stop", _) => {
                    let tt = t.min(v / brake);
                    (v * tt - 0.5 * brake * tt * tt, 0.0)
                }
                _ => (v * t, 0.0),
            };
            EgoPoint { x, y, yaw: None }
        })
        .collect())
}

/// The explorer's default speed for a context ending with `poses` (10 Hz): the ego's
/// speed over its last step, capped at 30 m/s and rounded to 0.5 m/s; 8 m/s when stopped.
pub fn default_speed(poses: &[Pose], fps: f64) -> f64 {
    let v = match poses {
        [.., a, b] => (b.x - a.x).hypot(b.y - a.y) * fps,
        _ => 0.0,
    };
    let rounded = (v.min(30.0) * 2.0).round() / 2.0;
    if rounded > 0.0 {
        rounded
    } else {
        8.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_match_the_ui_geometry() {
        // The same numbers the browser test checks for paths.js.
        assert!(preset("left", 10.0, 40).unwrap()[39].y > 0.0);
        assert!(preset("right", 10.0, 40).unwrap()[39].y < 0.0);
        // After 4 s at 10 m/s: 100 m * (1 - cos 0.4) to the side, a quarter of the sharp curve's heading.
        assert!((preset("wide-left", 10.0, 40).unwrap()[39].y - 100.0 * (1.0 - 0.4f64.cos())).abs() < 1e-9);
        assert!(preset("wide-right", 10.0, 40).unwrap()[39].y < 0.0);
        assert!((preset("lane", 10.0, 40).unwrap()[39].y - 3.5).abs() < 1e-12);
        assert!((preset("stop", 10.0, 60).unwrap()[59].x - 15.0).abs() < 1e-9);
        let s = preset("straight", 8.0, 5).unwrap();
        assert!((s[4].x - 4.0).abs() < 1e-12 && s[4].y == 0.0);
        let e = preset("zigzag", 8.0, 5).unwrap_err().to_string();
        assert!(e.contains("zigzag") && e.contains("straight, left"), "{e}");
        assert_eq!(default_speed(&[Pose::new(0.0, 0.0, 0.0), Pose::new(0.83, 0.0, 0.0)], 10.0), 8.5);
        assert_eq!(default_speed(&[Pose::new(0.0, 0.0, 0.0)], 10.0), 8.0);
    }
}
