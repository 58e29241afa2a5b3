//! Vehicle pose tokenizer (DrivingWorld, arXiv:2412.19505, eq. 1-2; decoder eq. 8).
//!
//! Each step's motion in the previous ego frame (dx forward and dy left in metres, dyaw
//! in degrees) is binned per axis, and a step becomes two tokens: `phi`, the yaw bin, and
//! `v = x_bin * gamma + y_bin` with `gamma` the number of y bins.
//!
//! Differs from the paper's `floor((d - min) / (max - min) * bins)`: every axis is
//! anchored so that 0 sits exactly on a bin centre, as the official yaw bins are. A
//! stopped car or a straight step then decodes to exactly 0 instead of half a bin, which
//! would otherwise integrate into drift over a long rollout.

use serde::{Deserialize, Serialize};

use crate::clip::{Pose, RelPose};

/// Why a tokenizer configuration or an input was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TokenizerError {
    /// One axis of the configuration is unusable.
    #[error("pose tokenizer axis `{axis}`: {problem}")]
    InvalidAxis { axis: &'static str, problem: String },
    /// `x count * y count` does not fit a `u32` token id.
    #[error("pose tokenizer: v vocabulary {x_count} x {y_count} does not fit in u32")]
    VocabOverflow { x_count: u32, y_count: u32 },
    /// A relative pose with a NaN or infinite component.
    #[error("pose tokenizer: non-finite step (dx {dx}, dy {dy}, dyaw {dyaw_rad} rad)")]
    NonFiniteStep { dx: f64, dy: f64, dyaw_rad: f64 },
    /// A global pose with a NaN or infinite component.
    #[error("pose tokenizer: non-finite pose at index {index}: {pose:?}")]
    NonFinitePose { index: usize, pose: Pose },
    /// A token id outside its vocabulary.
    #[error("pose tokenizer: {kind} token {value} out of range (vocabulary {vocab})")]
    TokenOutOfRange {
        kind: &'static str,
        value: u32,
        vocab: u32,
    },
}

/// Uniform bins of one axis: centre `i` is `(i - zero_index) * width`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisBins {
    /// Number of bins (the axis' vocabulary).
    pub count: u32,
    /// Bin width, in the axis' unit (metres, or degrees for yaw).
    pub width: f64,
    /// The bin whose centre is exactly 0.
    pub zero_index: u32,
}

/// A value's bin, and whether the value lay outside the bins and was clamped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Binned {
    /// Bin index in `[0, count)`.
    pub index: u32,
    /// True when the value was beyond the outermost bin edge.
    pub clamped: bool,
}

impl AxisBins {
    /// `count` bins with 0 at the centre bin (symmetric when `count` is odd).
    pub const fn centred(count: u32, width: f64) -> Self {
        AxisBins {
            count,
            width,
            zero_index: count / 2,
        }
    }

    /// `count` bins starting at 0 (for forward motion, which is never negative).
    pub const fn from_zero(count: u32, width: f64) -> Self {
        AxisBins {
            count,
            width,
            zero_index: 0,
        }
    }

    /// Centre of bin `index`.
    pub fn centre(&self, index: u32) -> f64 {
        (f64::from(index) - f64::from(self.zero_index)) * self.width
    }

    /// The bin nearest to `value`, clamped to the axis. NaN has no bin: it maps to the
    /// zero bin and is reported as clamped ([`PoseTokenizer::encode`] rejects it first).
    pub fn bin(&self, value: f64) -> Binned {
        let last = self.count.saturating_sub(1);
        let raw = (value / self.width).round() + f64::from(self.zero_index);
        if raw.is_nan() {
            Binned {
                index: self.zero_index.min(last),
                clamped: true,
            }
        } else if raw < 0.0 {
            Binned {
                index: 0,
                clamped: true,
            }
        } else if raw > f64::from(last) {
            Binned {
                index: last,
                clamped: true,
            }
        } else {
            // In [0, last] and integral, so the cast is exact.
            Binned {
                index: raw as u32,
                clamped: false,
            }
        }
    }

    /// Outer edges `(low, high)` of the covered range; values beyond them are clamped.
    pub fn range(&self) -> (f64, f64) {
        (
            self.centre(0) - self.width / 2.0,
            self.centre(self.count.saturating_sub(1)) + self.width / 2.0,
        )
    }

    fn validate(&self, axis: &'static str) -> Result<(), TokenizerError> {
        let problem = if self.count == 0 {
            Some("count must be at least 1".to_string())
        } else if !(self.width.is_finite() && self.width > 0.0) {
            Some(format!(
                "width must be finite and positive, got {}",
                self.width
            ))
        } else if self.zero_index >= self.count {
            Some(format!(
                "zero_index {} must be below count {}",
                self.zero_index, self.count
            ))
        } else {
            None
        };
        match problem {
            Some(problem) => Err(TokenizerError::InvalidAxis { axis, problem }),
            None => Ok(()),
        }
    }
}

/// Bins of the three axes; serialised into `dataset.json` and checkpoints.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseTokenizerConfig {
    /// Forward step, metres (the paper's x, `beta` bins).
    pub dx: AxisBins,
    /// Leftward step, metres (the paper's y, `gamma` bins).
    pub dy: AxisBins,
    /// Heading change, DEGREES (the paper's theta, `alpha` bins).
    pub dyaw_deg: AxisBins,
}

impl PoseTokenizerConfig {
    /// Defaults for the bundled world at 10 Hz, from its measured spread (1240 steps of
    /// `data make --clips 40 --frames 32 --seed 3`: dx 0..2.21 m, dy -0.011..0.014 m,
    /// dyaw -2.6..2.2 deg; 3600 policy steps in the world tests reach 3.9 deg).
    /// dx: 128 bins of 2.5 cm from 0 (up to 3.2 m per step = 32 m/s); dy: 33 bins of
    /// 2 mm centred (+-3.2 cm: the kinematic car barely slips sideways); yaw: 255 bins of
    /// 0.05 deg centred (+-6.4 deg per step; tight junction turns reach 5.7).
    pub const fn hz10() -> Self {
        PoseTokenizerConfig {
            dx: AxisBins::from_zero(128, 0.025),
            dy: AxisBins::centred(33, 0.002),
            dyaw_deg: AxisBins::centred(255, 0.05),
        }
    }

    /// The official 5 Hz resolution (x 128 bins over 8 m, y 128 over 1 m, yaw 512 over
    /// 16 degrees), re-anchored so 0 is a bin centre on every axis.
    pub const fn official_5hz() -> Self {
        PoseTokenizerConfig {
            dx: AxisBins::from_zero(128, 8.0 / 128.0),
            dy: AxisBins::centred(128, 1.0 / 128.0),
            dyaw_deg: AxisBins::centred(512, 16.0 / 512.0),
        }
    }

    /// Checks every axis and that the `v` vocabulary fits a `u32`.
    pub fn validate(&self) -> Result<(), TokenizerError> {
        self.dx.validate("dx")?;
        self.dy.validate("dy")?;
        self.dyaw_deg.validate("dyaw_deg")?;
        if self.dx.count.checked_mul(self.dy.count).is_none() {
            return Err(TokenizerError::VocabOverflow {
                x_count: self.dx.count,
                y_count: self.dy.count,
            });
        }
        Ok(())
    }
}

impl Default for PoseTokenizerConfig {
    fn default() -> Self {
        Self::hz10()
    }
}

/// The two control tokens of one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct PoseTokens {
    /// Yaw bin, in `[0, phi_vocab)`.
    pub phi: u32,
    /// `x_bin * gamma + y_bin`, in `[0, v_vocab)`.
    pub v: u32,
}

/// Which axes of a step were outside their bins.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Clamped {
    /// Forward step clamped.
    pub dx: bool,
    /// Leftward step clamped.
    pub dy: bool,
    /// Heading change clamped.
    pub dyaw: bool,
}

impl Clamped {
    /// True when any axis was clamped.
    pub fn any(&self) -> bool {
        self.dx || self.dy || self.dyaw
    }
}

/// Tokens of one step with its clamping report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncodedStep {
    /// The tokens.
    pub tokens: PoseTokens,
    /// Axes that were out of range.
    pub clamped: Clamped,
}

/// How many steps of a sequence were clamped, in total and per axis.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClampCounts {
    /// Steps encoded.
    pub steps: u64,
    /// Steps with at least one clamped axis.
    pub clamped_steps: u64,
    /// Steps whose dx was clamped.
    pub dx: u64,
    /// Steps whose dy was clamped.
    pub dy: u64,
    /// Steps whose dyaw was clamped.
    pub dyaw: u64,
}

impl ClampCounts {
    /// Counts one step.
    pub fn add(&mut self, clamped: Clamped) {
        self.steps += 1;
        self.clamped_steps += u64::from(clamped.any());
        self.dx += u64::from(clamped.dx);
        self.dy += u64::from(clamped.dy);
        self.dyaw += u64::from(clamped.dyaw);
    }
}

/// Tokens of a whole pose sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedClip {
    /// One token pair per pose; the first encodes the zero step.
    pub tokens: Vec<PoseTokens>,
    /// Out-of-range steps.
    pub clamped: ClampCounts,
}

/// Maps relative steps to `(phi, v)` tokens and back.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseTokenizer {
    cfg: PoseTokenizerConfig,
}

impl PoseTokenizer {
    /// A tokenizer for a validated `cfg`.
    pub fn new(cfg: PoseTokenizerConfig) -> Result<Self, TokenizerError> {
        cfg.validate()?;
        Ok(PoseTokenizer { cfg })
    }

    /// The configuration.
    pub fn config(&self) -> &PoseTokenizerConfig {
        &self.cfg
    }

    /// Number of distinct `phi` tokens (the paper's alpha).
    pub fn phi_vocab(&self) -> u32 {
        self.cfg.dyaw_deg.count
    }

    /// Number of distinct `v` tokens (beta * gamma).
    pub fn v_vocab(&self) -> u32 {
        // Checked in `validate`.
        self.cfg.dx.count * self.cfg.dy.count
    }

    /// Tokens of the zero step (first step of a clip, stopped car).
    pub fn zero(&self) -> PoseTokens {
        PoseTokens {
            phi: self.cfg.dyaw_deg.zero_index,
            v: self.cfg.dx.zero_index * self.cfg.dy.count + self.cfg.dy.zero_index,
        }
    }

    /// The same forward step without its turn and side step: what pose guidance contrasts
    /// a path with. Token ids out of range are returned unchanged in their other parts.
    pub fn without_turn(&self, tokens: PoseTokens) -> PoseTokens {
        let gamma = self.cfg.dy.count;
        PoseTokens {
            phi: self.cfg.dyaw_deg.zero_index,
            v: tokens.v / gamma * gamma + self.cfg.dy.zero_index,
        }
    }

    /// Tokens of `step`, reporting which axes were clamped.
    pub fn encode(&self, step: RelPose) -> Result<EncodedStep, TokenizerError> {
        if !step.is_finite() {
            return Err(TokenizerError::NonFiniteStep {
                dx: step.dx,
                dy: step.dy,
                dyaw_rad: step.dyaw_rad,
            });
        }
        let x = self.cfg.dx.bin(step.dx);
        let y = self.cfg.dy.bin(step.dy);
        let yaw = self
            .cfg
            .dyaw_deg
            .bin(crate::clip::wrap_angle(step.dyaw_rad).to_degrees());
        Ok(EncodedStep {
            tokens: PoseTokens {
                phi: yaw.index,
                v: x.index * self.cfg.dy.count + y.index,
            },
            clamped: Clamped {
                dx: x.clamped,
                dy: y.clamped,
                dyaw: yaw.clamped,
            },
        })
    }

    /// Tokens of the step (dx forward m, dy left m, dyaw radians); out-of-range axes clamp.
    pub fn encode_step(
        &self,
        dx: f64,
        dy: f64,
        dyaw_rad: f64,
    ) -> Result<PoseTokens, TokenizerError> {
        Ok(self.encode(RelPose { dx, dy, dyaw_rad })?.tokens)
    }

    /// The bin centres of `tokens` (eq. 8).
    pub fn decode_step(&self, tokens: PoseTokens) -> Result<RelPose, TokenizerError> {
        if tokens.phi >= self.phi_vocab() {
            return Err(TokenizerError::TokenOutOfRange {
                kind: "phi",
                value: tokens.phi,
                vocab: self.phi_vocab(),
            });
        }
        if tokens.v >= self.v_vocab() {
            return Err(TokenizerError::TokenOutOfRange {
                kind: "v",
                value: tokens.v,
                vocab: self.v_vocab(),
            });
        }
        let gamma = self.cfg.dy.count;
        Ok(RelPose {
            dx: self.cfg.dx.centre(tokens.v / gamma),
            dy: self.cfg.dy.centre(tokens.v % gamma),
            dyaw_rad: self.cfg.dyaw_deg.centre(tokens.phi).to_radians(),
        })
    }

    /// Tokens of every step of a global pose sequence; the first step is (0, 0, 0).
    pub fn encode_clip(&self, poses: &[Pose]) -> Result<EncodedClip, TokenizerError> {
        if let Some(index) = poses.iter().position(|p| !p.is_finite()) {
            return Err(TokenizerError::NonFinitePose {
                index,
                pose: poses[index],
            });
        }
        let mut clamped = ClampCounts::default();
        let mut tokens = Vec::with_capacity(poses.len());
        for step in crate::clip::steps_of(poses) {
            let enc = self.encode(step)?;
            clamped.add(enc.clamped);
            tokens.push(enc.tokens);
        }
        Ok(EncodedClip { tokens, clamped })
    }

    /// Global poses from decoding and composing each step onto the previous pose; the
    /// first step is applied to `start`, so a leading zero token yields `start` exactly.
    pub fn decode_to_global(
        &self,
        start: Pose,
        tokens: &[PoseTokens],
    ) -> Result<Vec<Pose>, TokenizerError> {
        let mut out = Vec::with_capacity(tokens.len());
        let mut pose = start;
        for &t in tokens {
            pose = pose.then(self.decode_step(t)?);
            out.push(pose);
        }
        Ok(out)
    }

    /// Largest decoding error of an in-range step: half a bin per axis (yaw in radians).
    pub fn max_error(&self) -> RelPose {
        RelPose {
            dx: self.cfg.dx.width / 2.0,
            dy: self.cfg.dy.width / 2.0,
            dyaw_rad: (self.cfg.dyaw_deg.width / 2.0).to_radians(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn tokenizer() -> PoseTokenizer {
        PoseTokenizer::new(PoseTokenizerConfig::default()).unwrap()
    }

    #[test]
    fn without_turn_keeps_the_forward_step() {
        let t = PoseTokenizer::new(PoseTokenizerConfig::default()).unwrap();
        let turning = t.encode_step(1.2, 0.01, 0.02).unwrap();
        let reference = t.decode_step(t.without_turn(turning)).unwrap();
        assert_eq!((reference.dy, reference.dyaw_rad), (0.0, 0.0));
        assert_eq!(reference.dx, t.decode_step(turning).unwrap().dx);
        assert_eq!(t.without_turn(t.zero()), t.zero());
    }

    #[test]
    fn default_vocab_sizes() {
        let t = tokenizer();
        assert_eq!(t.phi_vocab(), 255);
        assert_eq!(t.v_vocab(), 128 * 33);
        let (lo, hi) = t.config().dyaw_deg.range();
        assert!(
            (lo + 6.375).abs() < 1e-12 && (hi - 6.375).abs() < 1e-12,
            "yaw range {lo}..{hi}"
        );
    }

    #[test]
    fn zero_decodes_to_exactly_zero() {
        for cfg in [
            PoseTokenizerConfig::hz10(),
            PoseTokenizerConfig::official_5hz(),
        ] {
            let t = PoseTokenizer::new(cfg).unwrap();
            let tokens = t.encode_step(0.0, 0.0, 0.0).unwrap();
            assert_eq!(tokens, t.zero());
            assert_eq!(t.decode_step(tokens).unwrap(), RelPose::ZERO);
        }
    }

    #[test]
    fn round_trip_error_is_at_most_half_a_bin() {
        let t = tokenizer();
        let max = t.max_error();
        let cfg = *t.config();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Sample strictly inside the covered ranges, shrunk by a hair so no value clamps.
        let inside = |rng: &mut ChaCha8Rng, bins: &AxisBins| {
            let (lo, hi) = bins.range();
            rng.random_range(lo + 1e-9..hi - 1e-9)
        };
        for _ in 0..20_000 {
            let dx = inside(&mut rng, &cfg.dx);
            let dy = inside(&mut rng, &cfg.dy);
            let dyaw = inside(&mut rng, &cfg.dyaw_deg).to_radians();
            let enc = t
                .encode(RelPose {
                    dx,
                    dy,
                    dyaw_rad: dyaw,
                })
                .unwrap();
            assert!(!enc.clamped.any(), "{dx} {dy} {dyaw} reported clamped");
            let dec = t.decode_step(enc.tokens).unwrap();
            assert!(
                (dec.dx - dx).abs() <= max.dx + 1e-12,
                "dx {dx} -> {}",
                dec.dx
            );
            assert!(
                (dec.dy - dy).abs() <= max.dy + 1e-12,
                "dy {dy} -> {}",
                dec.dy
            );
            assert!(
                (dec.dyaw_rad - dyaw).abs() <= max.dyaw_rad + 1e-12,
                "dyaw {dyaw} -> {}",
                dec.dyaw_rad
            );
        }
    }

    #[test]
    fn out_of_range_values_clamp_to_the_edge_bins() {
        let t = tokenizer();
        let enc = t
            .encode(RelPose {
                dx: 50.0,
                dy: -3.0,
                dyaw_rad: 20f64.to_radians(),
            })
            .unwrap();
        assert_eq!(
            enc.clamped,
            Clamped {
                dx: true,
                dy: true,
                dyaw: true
            }
        );
        assert_eq!(enc.tokens.phi, 254);
        assert_eq!(enc.tokens.v, 127 * 33);
        let dec = t.decode_step(enc.tokens).unwrap();
        assert!((dec.dx - 127.0 * 0.025).abs() < 1e-12);
        assert!((dec.dy + 16.0 * 0.002).abs() < 1e-12);

        // Reversing clamps dx to the zero bin; the other axes stay exact.
        let enc = t
            .encode(RelPose {
                dx: -0.5,
                dy: 0.0,
                dyaw_rad: 0.0,
            })
            .unwrap();
        assert_eq!(
            enc.clamped,
            Clamped {
                dx: true,
                dy: false,
                dyaw: false
            }
        );
        assert_eq!(t.decode_step(enc.tokens).unwrap(), RelPose::ZERO);
    }

    #[test]
    fn bad_config_and_inputs_are_errors() {
        let mut cfg = PoseTokenizerConfig::default();
        cfg.dy.zero_index = 65;
        let err = PoseTokenizer::new(cfg).unwrap_err().to_string();
        assert!(
            err.contains("`dy`") && err.contains("zero_index 65"),
            "{err}"
        );

        let mut cfg = PoseTokenizerConfig::default();
        cfg.dyaw_deg.width = f64::NAN;
        assert!(PoseTokenizer::new(cfg)
            .unwrap_err()
            .to_string()
            .contains("`dyaw_deg`: width"));

        let mut cfg = PoseTokenizerConfig::default();
        cfg.dx.count = 0;
        assert!(PoseTokenizer::new(cfg)
            .unwrap_err()
            .to_string()
            .contains("count must be at least 1"));

        let mut cfg = PoseTokenizerConfig::default();
        (cfg.dx.count, cfg.dy.count, cfg.dy.zero_index) = (1 << 16, 1 << 16, 0);
        assert!(matches!(
            PoseTokenizer::new(cfg),
            Err(TokenizerError::VocabOverflow { .. })
        ));

        let t = tokenizer();
        assert!(matches!(
            t.encode_step(f64::NAN, 0.0, 0.0),
            Err(TokenizerError::NonFiniteStep { .. })
        ));
        assert!(matches!(
            t.encode_step(0.0, 0.0, f64::INFINITY),
            Err(TokenizerError::NonFiniteStep { .. })
        ));
        let err = t.decode_step(PoseTokens { phi: 255, v: 0 }).unwrap_err();
        assert_eq!(
            err,
            TokenizerError::TokenOutOfRange {
                kind: "phi",
                value: 255,
                vocab: 255
            }
        );
        let poses = [Pose::ORIGIN, Pose::new(1.0, f64::NAN, 0.0)];
        assert!(matches!(
            t.encode_clip(&poses),
            Err(TokenizerError::NonFinitePose { index: 1, .. })
        ));
    }

    #[test]
    fn config_round_trips_through_json() {
        let cfg = PoseTokenizerConfig::official_5hz();
        let json = serde_json::to_string(&cfg).unwrap();
        assert_eq!(
            serde_json::from_str::<PoseTokenizerConfig>(&json).unwrap(),
            cfg
        );
    }

    /// A curving drive at 10 Hz: speed 5..15 m/s, small side slip, yaw rate drifting
    /// within +-4 degrees per step. Returns the global poses.
    fn curving_drive(steps: usize, seed: u64) -> Vec<Pose> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pose = Pose::new(120.0, -40.0, 2.5);
        let mut yaw_rate: f64 = 0.0;
        let mut poses = vec![pose];
        for _ in 1..steps {
            yaw_rate = (yaw_rate + rng.random_range(-0.5..0.5)).clamp(-4.0, 4.0);
            let step = RelPose {
                dx: rng.random_range(0.5..1.5),
                dy: rng.random_range(-0.02..0.02),
                dyaw_rad: yaw_rate.to_radians(),
            };
            pose = pose.then(step);
            poses.push(pose);
        }
        poses
    }

    #[test]
    fn decoded_steps_recompose_the_trajectory_within_the_accumulated_bound() {
        let t = tokenizer();
        let e = t.max_error();
        let truth = curving_drive(400, 11);
        let enc = t.encode_clip(&truth).unwrap();
        assert_eq!(enc.clamped.clamped_steps, 0);
        assert_eq!(enc.tokens[0], t.zero());
        let decoded = t.decode_to_global(truth[0], &enc.tokens).unwrap();
        assert_eq!(decoded[0], truth[0]);

        // Bound. With per-step errors |d^ - d| <= e_xy = hypot(e_dx, e_dy) and
        // |dyaw^ - dyaw| <= e_yaw, the heading error after k steps is at most k * e_yaw.
        // Position p_k = p_{k-1} + R(yaw_{k-1}) d_k, so its error grows per step by at most
        // |d^_k - d_k| + |d_k| * |yaw^_{k-1} - yaw_{k-1}| (rotations are isometries and
        // |R(a) - R(b)| <= |a - b|):  pos_err_k <= sum_{i<=k} (e_xy + |d_i| (i - 1) e_yaw).
        let e_xy = e.dx.hypot(e.dy);
        let mut pos_bound = 0.0;
        for k in 1..truth.len() {
            let d = truth[k - 1].step_to(&truth[k]);
            pos_bound += e_xy + d.dx.hypot(d.dy) * (k - 1) as f64 * e.dyaw_rad;
            let yaw_bound = k as f64 * e.dyaw_rad;
            let pos_err = (decoded[k].x - truth[k].x).hypot(decoded[k].y - truth[k].y);
            let yaw_err = crate::clip::wrap_angle(decoded[k].yaw - truth[k].yaw).abs();
            assert!(
                pos_err <= pos_bound + 1e-9,
                "step {k}: position error {pos_err} > bound {pos_bound}"
            );
            assert!(
                yaw_err <= yaw_bound + 1e-9,
                "step {k}: yaw error {yaw_err} > bound {yaw_bound}"
            );
        }
        // The drive went somewhere: the check is not vacuous.
        let last = truth.last().unwrap();
        assert!((last.x - truth[0].x).hypot(last.y - truth[0].y) > 50.0);
    }
}
