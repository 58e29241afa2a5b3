//! The cached inference path must reproduce the uncached teacher-forced forward.

use candle_core::{DType, IndexOp, Tensor};

use super::{max_diff, random_tokens, tiny_model};
use crate::cache::{FrameCache, TemporalCache};
use crate::config::WorldModelConfig;
use crate::model::DrivingWorld;
use crate::tokens::PoseTokens;

/// Logits recorded while teacher-forcing one frame through the cached decoder:
/// `(slot, logits (B, V))` for each predicted slot.
fn forced_decode(model: &DrivingWorld, f: &Tensor, frame: &Tensor, follow: bool, cache: &mut FrameCache) -> Vec<(usize, Tensor)> {
    let rows: Vec<Vec<u32>> = frame.to_vec2::<u32>().unwrap(); // (B, S)
    let poses: Vec<PoseTokens> = rows.iter().map(|r| PoseTokens { phi: r[0], v: r[1] }).collect();
    let mut seen = Vec::new();
    let mut choose = |slot: usize, logits: &Tensor| {
        seen.push((slot, logits.clone()));
        Ok(rows.iter().map(|r| r[slot]).collect())
    };
    let decoded = model.decode_frame(f, follow.then_some(poses.as_slice()), &mut choose, cache, None).unwrap();
    for (b, fr) in decoded.frames.iter().enumerate() {
        assert_eq!(fr.to_row(), rows[b], "teacher forcing returns the forced frame");
    }
    seen
}

/// Uncached logits of slot `slot` for predicted frame index `k` (1-based in `tokens`).
fn uncached_slot(logits: &crate::model::Logits, k: usize, slot: usize) -> Tensor {
    match slot {
        0 => logits.phi.i((.., k - 1)).unwrap(),
        1 => logits.v.i((.., k - 1)).unwrap(),
        j => logits.image.i((.., k - 1, j - 2)).unwrap(),
    }
}

fn check_rolling(cfg: &WorldModelConfig, window: usize, context: usize, total: usize, follow: bool) {
    let (model, _vars) = tiny_model(cfg, DType::F32, 7);
    let b = 2;
    let tokens = random_tokens(cfg, b, total, 11);
    let reference = model.logits_windowed(&tokens, window).unwrap();

    let mut temporal = TemporalCache::new(cfg, b, window, DType::F32, &candle_core::Device::Cpu).unwrap();
    let mut frame_cache = FrameCache::new(cfg, b, DType::F32, &candle_core::Device::Cpu).unwrap();
    let mut out = model.prefill(&tokens.narrow(1, 0, context).unwrap(), &mut temporal, None).unwrap();
    let mut worst: f64 = 0.0;
    for k in context..total {
        let frame = tokens.i((.., k)).unwrap();
        for (slot, got) in forced_decode(&model, &out.f, &frame, follow, &mut frame_cache) {
            worst = worst.max(max_diff(&got, &uncached_slot(&reference, k, slot)));
        }
        out = model.advance(&tokens.narrow(1, k, 1).unwrap(), &mut temporal, None).unwrap();
        assert!(temporal.len() <= window);
    }
    assert!(worst < 1e-4, "cached vs uncached logits differ by {worst}");
}

#[test]
fn rolling_cache_matches_uncached_drive_itself() {
    let cfg = WorldModelConfig::tiny();
    // History longer than the window, so the ring wraps several times.
    check_rolling(&cfg, 3, 2, 9, false);
}

#[test]
fn rolling_cache_matches_uncached_follow_path_full_window() {
    let cfg = WorldModelConfig::tiny();
    check_rolling(&cfg, cfg.context_frames, 1, cfg.context_frames + 3, true);
}

#[test]
fn cache_matches_uncached_without_balanced_attention() {
    let cfg = WorldModelConfig { balanced_attention: false, ..WorldModelConfig::tiny() };
    check_rolling(&cfg, 4, 3, 7, false);
}

#[test]
fn uncached_forward_is_causal() {
    let cfg = WorldModelConfig::tiny();
    let (model, _vars) = tiny_model(&cfg, DType::F32, 3);
    let (b, t, s) = (1, 5, cfg.frame_tokens());
    let tokens = random_tokens(&cfg, b, t, 5);
    let base = model.logits(&tokens).unwrap();
    let mut ids = tokens.flatten_all().unwrap().to_vec1::<u32>().unwrap();
    for (frame, slot) in [(2usize, 0usize), (2, 1), (3, 4), (4, s - 1), (1, 2)] {
        let at = frame * s + slot;
        let old = ids[at];
        ids[at] = (old + 1) % cfg.slot_vocab(slot) as u32;
        let changed = Tensor::from_vec(ids.clone(), (b, t, s), &candle_core::Device::Cpu).unwrap();
        let got = model.logits(&changed).unwrap();
        ids[at] = old;
        // Every prediction of a frame before `frame`, and of slots <= `slot` of `frame`,
        // must not move; the prediction of a later slot of `frame` must.
        for k in 1..=frame {
            let last = if k == frame { slot } else { s - 1 };
            for sl in 0..=last {
                let d = max_diff(&uncached_slot(&base, k, sl), &uncached_slot(&got, k, sl));
                assert!(d == 0.0, "changing frame {frame} slot {slot} moved the logits of frame {k} slot {sl} by {d}");
            }
        }
        if slot + 1 < s {
            let d = max_diff(&uncached_slot(&base, frame, slot + 1), &uncached_slot(&got, frame, slot + 1));
            assert!(d > 0.0, "the next slot must see the changed token");
        }
    }
}

#[test]
fn reencode_prefill_matches_uncached_window() {
    // Re-encoding the last `window` frames equals the uncached forward on that window alone.
    let cfg = WorldModelConfig::tiny();
    let (model, _vars) = tiny_model(&cfg, DType::F32, 9);
    let (b, window, total) = (2, 3, 8);
    let tokens = random_tokens(&cfg, b, total, 2);
    let mut frame_cache = FrameCache::new(&cfg, b, DType::F32, &candle_core::Device::Cpu).unwrap();
    for k in window..total {
        let mut temporal = TemporalCache::new(&cfg, b, window, DType::F32, &candle_core::Device::Cpu).unwrap();
        let ctx = tokens.narrow(1, k - window, window).unwrap();
        let out = model.prefill(&ctx, &mut temporal, None).unwrap();
        let reference = model.logits(&tokens.narrow(1, k - window, window + 1).unwrap()).unwrap();
        let frame = tokens.i((.., k)).unwrap();
        for (slot, got) in forced_decode(&model, &out.f, &frame, false, &mut frame_cache) {
            let d = max_diff(&got, &uncached_slot(&reference, window, slot));
            assert!(d < 1e-4, "re-encoded logits differ by {d} at frame {k} slot {slot}");
        }
    }
}
