//! Unit tests on the tiny random pipeline: shapes, determinism, path following, predicted
//! poses, attention, bounded memory, and the loader's consistency checks.

use std::f64::consts::PI;

use candle_core::{DType, Device};
use dw_data::{Pose, PoseTokenizer, PoseTokenizerConfig};
use image::RgbImage;

use crate::{
    tiny_tokenizer_config, tiny_world_config, write_random_checkpoint, AttentionKind, AttentionRequest, BranchPlan, Head, Pipeline, PipelineSource,
    RolloutSettings, SamplerConfig, StepOutput,
};

fn pipeline() -> Pipeline {
    Pipeline::tiny_random(7).unwrap()
}

/// K frames with some structure (so codes differ) and a straight drive at 8 m/s heading 30 deg.
fn context(p: &Pipeline, k: usize) -> (Vec<RgbImage>, Vec<Pose>) {
    let size = p.frame_size();
    let frames = (0..k)
        .map(|i| RgbImage::from_fn(size.width, size.height, |x, y| image::Rgb([(x * 2 + i as u32 * 9) as u8, (y * 4) as u8, ((x ^ y) * 3) as u8])))
        .collect();
    let yaw = PI / 6.0;
    let poses = (0..k).map(|i| Pose::new(10.0, -4.0, yaw).compose(0.8 * i as f64, 0.0, 0.0)).collect();
    (frames, poses)
}

/// `n` poses after `last` along a circle of curvature `kappa` at `v` m/s (10 Hz).
fn arc(last: Pose, n: usize, v: f64, kappa: f64) -> Vec<Pose> {
    (1..=n)
        .map(|k| {
            let s = v * k as f64 / 10.0;
            if kappa == 0.0 {
                last.compose(s, 0.0, 0.0)
            } else {
                last.compose((s * kappa).sin() / kappa, (1.0 - (s * kappa).cos()) / kappa, s * kappa)
            }
        })
        .collect()
}

fn run(p: &Pipeline, plans: Vec<BranchPlan>, frames: usize, settings: RolloutSettings) -> Vec<StepOutput> {
    let (f, poses) = context(p, 6);
    let ctx = p.tokenize_context(&f, &poses).unwrap();
    let mut r = p.rollout(&ctx, poses[5], plans, frames, settings).unwrap();
    let mut out = Vec::new();
    while let Some(step) = r.next_frame().unwrap() {
        out.push(step);
    }
    out
}

fn follow(p: &Pipeline, poses: Vec<Pose>, start: Pose) -> BranchPlan {
    let planned = p.path_tokens(start, &poses).unwrap();
    BranchPlan::follow(poses, &planned)
}

#[test]
fn the_tiny_pipeline_is_consistent_and_sized_like_the_camera() {
    let p = pipeline();
    let size = p.frame_size();
    assert_eq!((size.height, size.width), (64, 128));
    let (h, w) = p.tokenizer_config().latent_hw();
    assert_eq!((p.world_config().image_h, p.world_config().image_w), (h, w));
    assert_eq!(p.world_config().codebook_size, p.tokenizer_config().codebook_size);
    let pt = PoseTokenizer::new(PoseTokenizerConfig::default()).unwrap();
    assert_eq!((p.world_config().phi_vocab, p.world_config().v_vocab), (pt.phi_vocab() as usize, pt.v_vocab() as usize));
    assert_eq!(p.hash().len(), 64);
    assert_eq!(p.hash(), Pipeline::tiny_random(7).unwrap().hash(), "same seed, same hash");
    assert_ne!(p.hash(), Pipeline::tiny_random(8).unwrap().hash());
}

#[test]
fn context_tokens_have_codes_per_frame_and_the_clip_pose_tokens() {
    let p = pipeline();
    let (frames, poses) = context(&p, 20); // more than one encode chunk
    let ctx = p.tokenize_context(&frames, &poses).unwrap();
    assert_eq!(ctx.len(), 20);
    let n = p.world_config().image_tokens();
    assert!(ctx.iter().all(|f| f.image.len() == n && f.image.iter().all(|&q| (q as usize) < p.world_config().codebook_size)));
    let enc = p.pose_tokenizer().encode_clip(&poses).unwrap();
    assert_eq!(ctx[0].pose.phi, p.pose_tokenizer().zero().phi, "the first frame carries the zero step");
    assert_eq!(ctx[0].pose.v, p.pose_tokenizer().zero().v);
    for (f, t) in ctx.iter().zip(&enc.tokens) {
        assert_eq!((f.pose.phi, f.pose.v), (t.phi, t.v));
    }
    // Chunked encoding equals one call over the whole clip.
    let x = crate::images::frames_to_tensor(&frames, 64, 128, &Device::Cpu).unwrap();
    let whole = p.tokenizer().encode(&x).unwrap().codes.flatten_all().unwrap().to_vec1::<u32>().unwrap();
    let chunked: Vec<u32> = ctx.iter().flat_map(|f| f.image.clone()).collect();
    assert_eq!(chunked, whole);

    let e = p.tokenize_context(&frames[..3], &poses[..2]).unwrap_err().to_string();
    assert!(e.contains("3 frames but 2 poses"), "{e}");
    let e = p.tokenize_context(&[RgbImage::new(32, 16)], &poses[..1]).unwrap_err();
    assert!(format!("{e:#}").contains("16x32") && format!("{e:#}").contains("64x128"), "{e:#}");
}

#[test]
fn path_tokens_are_steps_from_the_previous_pose_and_report_clamping() {
    let p = pipeline();
    let start = Pose::new(3.0, 4.0, 1.0);
    let path = arc(start, 10, 10.0, 0.0);
    let t = p.path_tokens(start, &path).unwrap();
    assert_eq!(t.tokens.len(), 10);
    assert!(t.clamped.is_empty());
    let step = p.pose_tokenizer().decode_step(dw_data::PoseTokens { phi: t.tokens[0].phi, v: t.tokens[0].v }).unwrap();
    assert!((step.dx - 1.0).abs() < 0.0125 + 1e-9 && step.dy.abs() < 1e-9 && step.dyaw_rad.abs() < 1e-9, "{step:?}");
    for (q, p) in t.quantized.iter().zip(&path) {
        assert!((q.x - p.x).hypot(q.y - p.y) < 0.05, "{q:?} vs {p:?}");
    }
    // 50 m/s is 5 m per step: beyond the 3.2 m dx bins, clamped at every step.
    let fast = p.path_tokens(start, &arc(start, 4, 50.0, 0.0)).unwrap();
    assert_eq!(fast.clamped, vec![0, 1, 2, 3]);
    let e = p.path_tokens(start, &[Pose::new(f64::NAN, 0.0, 0.0)]).unwrap_err().to_string();
    assert!(e.contains("path pose 0 is not finite"), "{e}");
}

#[test]
fn a_rollout_follows_the_given_pose_tokens_exactly_and_decodes_camera_frames() {
    let p = pipeline();
    let (_, poses) = context(&p, 6);
    let last = poses[5];
    let straight = arc(last, 8, 8.0, 0.0);
    let left = arc(last, 8, 8.0, 0.04);
    let want = [p.path_tokens(last, &straight).unwrap(), p.path_tokens(last, &left).unwrap()];
    let plans = vec![follow(&p, straight.clone(), last), follow(&p, left.clone(), last)];
    let steps = run(&p, plans, 8, RolloutSettings::default());
    assert_eq!(steps.len(), 8);
    for (k, s) in steps.iter().enumerate() {
        assert_eq!(s.index, k);
        for (b, (out, path)) in s.branches.iter().zip([&straight, &left]).enumerate() {
            assert_eq!(out.tokens.pose, want[b].tokens[k], "branch {b} frame {k} follows the given tokens");
            assert_eq!(out.pose, path[k]);
            assert!(!out.predicted && out.attention.is_none());
            assert_eq!(out.image.dimensions(), (128, 64));
            assert_eq!(out.tokens.image.len(), p.world_config().image_tokens());
        }
    }
}

#[test]
fn same_seed_same_frames_other_seed_other_frames() {
    let p = pipeline();
    let (_, poses) = context(&p, 6);
    let plans = || vec![follow(&p, arc(poses[5], 5, 8.0, 0.0), poses[5]), BranchPlan::DriveItself];
    let settings = |seed| RolloutSettings { sampler: SamplerConfig { seed, ..SamplerConfig::default() }, ..RolloutSettings::default() };
    let a = run(&p, plans(), 5, settings(3));
    let b = run(&p, plans(), 5, settings(3));
    let c = run(&p, plans(), 5, settings(4));
    let key = |s: &[StepOutput]| s.iter().flat_map(|st| st.branches.iter().map(|o| (o.tokens.clone(), o.image.as_raw().clone(), o.pose))).collect::<Vec<_>>();
    assert_eq!(key(&a), key(&b), "same seed -> identical output");
    assert_ne!(key(&a), key(&c));
}

#[test]
fn drive_itself_poses_compose_the_decoded_sampled_steps() {
    let p = pipeline();
    let (_, poses) = context(&p, 6);
    let last = poses[5];
    let plans = vec![follow(&p, arc(last, 6, 8.0, 0.0), last), BranchPlan::DriveItself, BranchPlan::DriveItself];
    let steps = run(&p, plans, 6, RolloutSettings::default());
    for b in 1..3 {
        let mut prev = last;
        for s in &steps {
            let o = &s.branches[b];
            assert!(o.predicted);
            let step = p.pose_tokenizer().decode_step(dw_data::PoseTokens { phi: o.tokens.pose.phi, v: o.tokens.pose.v }).unwrap();
            let want = prev.then(step);
            assert!((o.pose.x - want.x).abs() < 1e-12 && (o.pose.y - want.y).abs() < 1e-12 && (o.pose.yaw - want.yaw).abs() < 1e-12);
            prev = o.pose;
        }
    }
    assert!(!steps[0].branches[0].predicted, "the path branch keeps its given poses");
}

#[test]
fn attention_of_every_kind_comes_back_per_branch_with_its_shape() {
    let p = pipeline();
    let s = p.world_config().frame_tokens();
    for kind in [AttentionKind::Temporal, AttentionKind::Fusion, AttentionKind::Internal] {
        let capture = Some(AttentionRequest { kind, layer: 0, head: Head::Index(1) });
        let (_, poses) = context(&p, 6);
        let plans = vec![follow(&p, arc(poses[5], 3, 8.0, 0.0), poses[5]), BranchPlan::DriveItself];
        let steps = run(&p, plans, 3, RolloutSettings { capture, ..RolloutSettings::default() });
        for (k, st) in steps.iter().enumerate() {
            for o in &st.branches {
                let a = o.attention.as_ref().expect("attention was asked for");
                let cols = if kind == AttentionKind::Temporal { (6 + k).min(p.world_config().context_frames) } else { s };
                assert_eq!((a.rows, a.cols, a.values.len()), (s, cols, s * cols), "{kind:?} frame {k}");
                for row in a.values.chunks(a.cols) {
                    let sum: f32 = row.iter().sum();
                    assert!((sum - 1.0).abs() < 1e-4, "{kind:?}: a softmax row sums to {sum}");
                }
            }
        }
    }
}

#[test]
fn a_640_frame_rollout_keeps_its_state_bounded() {
    let p = pipeline();
    let (f, poses) = context(&p, 4);
    let ctx = p.tokenize_context(&f, &poses).unwrap();
    let mut r = p.rollout(&ctx, poses[3], vec![BranchPlan::DriveItself], 640, RolloutSettings::default()).unwrap();
    let mut bytes = Vec::new();
    let mut n = 0;
    while let Some(step) = r.next_frame().unwrap() {
        n += 1;
        assert!(r.code_window_len() <= p.temporal_window());
        bytes.push(r.state_bytes());
        assert!(step.branches[0].pose.is_finite());
    }
    assert_eq!(n, 640);
    let settled = bytes[p.temporal_window()];
    assert!(bytes[p.temporal_window()..].iter().all(|&b| b == settled), "state grows: {} -> {}", settled, bytes[639]);
}

#[test]
fn loading_checks_every_part_against_the_others_and_names_both_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let tok = tiny_tokenizer_config();
    let world = tiny_world_config(&tok);

    let good = dir.path().join("good");
    write_random_checkpoint(&good, &tok, &world, 5).unwrap();
    let a = Pipeline::load(&good, &Device::Cpu).unwrap();
    let b = Pipeline::load(&good, &Device::Cpu).unwrap();
    assert_eq!(a.hash(), b.hash());
    assert_eq!(a.info().world_step, Some(0));
    assert_eq!(a.frame_size(), Pipeline::tiny_random(0).unwrap().frame_size());
    let other = dir.path().join("other");
    write_random_checkpoint(&other, &tok, &world, 6).unwrap();
    assert_ne!(Pipeline::load(&other, &Device::Cpu).unwrap().hash(), a.hash());
    // Two files from different places: a world model with the tokenizer it was trained
    // on is the folder's pipeline, wherever the files lie.
    let elsewhere = dir.path().join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let (t, w) = (good.join(crate::TOKENIZER_FILE), elsewhere.join("variant.safetensors"));
    std::fs::copy(good.join(crate::WORLD_FILE), &w).unwrap();
    let same = Pipeline::load_files(&t, &w, &Device::Cpu).unwrap();
    assert_eq!(same.info().source, PipelineSource::Files { tokenizer: t.clone(), world: w.clone() });
    assert_eq!(same.hash(), a.hash());
    // With another tokenizer (same shapes, other weights) it is refused by name: its
    // codes would mean nothing to it.
    let e = format!("{:#}", Pipeline::load_files(&t, &other.join(crate::WORLD_FILE), &Device::Cpu).unwrap_err());
    assert!(e.contains("was trained on the codes of tokenizer") && e.contains("other/world.safetensors"), "{e}");
    // A decoder fine-tune of the tokenizer (its metadata names the parent whose encoder and
    // codebook it kept) makes the same codes, so the world model reads them; one that
    // names another parent is refused, saying whose fine-tune it is.
    let tensors = candle_core::safetensors::load(&t, &Device::Cpu).unwrap();
    let parent = crate::file_sha256(&t).unwrap();
    let fine_tune = elsewhere.join("fine-tune.safetensors");
    dw_tokenizer::save_tensors(&fine_tune, &tensors, &tok, DType::F16, Some(&parent)).unwrap();
    let tuned = Pipeline::load_files(&fine_tune, &w, &Device::Cpu).unwrap();
    assert_eq!(tuned.info().codes_sha256.as_deref(), Some(parent.as_str()));
    assert_ne!(tuned.info().tokenizer_sha256, tuned.info().codes_sha256);
    assert_eq!(a.info().codes_sha256, a.info().tokenizer_sha256, "a tokenizer trained whole makes its own codes");
    let stranger = elsewhere.join("stranger.safetensors");
    dw_tokenizer::save_tensors(&stranger, &tensors, &tok, DType::F16, Some(&"0".repeat(64))).unwrap();
    let e = format!("{:#}", Pipeline::load_files(&stranger, &w, &Device::Cpu).unwrap_err());
    assert!(e.contains("a decoder fine-tune of 000000000000"), "{e}");
    let e = format!("{:#}", Pipeline::load_files(&t, &dir.path().join("nowhere.safetensors"), &Device::Cpu).unwrap_err());
    assert!(e.contains("nowhere.safetensors (dw-worldmodel weights) does not exist"), "{e}");
    // A loaded pipeline generates.
    let (f, poses) = context(&a, 3);
    let ctx = a.tokenize_context(&f, &poses).unwrap();
    let mut r = a.rollout(&ctx, poses[2], vec![BranchPlan::DriveItself], 2, RolloutSettings::default()).unwrap();
    assert!(r.next_frame().unwrap().is_some());

    let err = |name: &str, world: crate::WorldModelConfig| {
        let d = dir.path().join(name);
        write_random_checkpoint(&d, &tok, &world, 1).unwrap();
        format!("{:#}", Pipeline::load(&d, &Device::Cpu).unwrap_err())
    };
    let e = err("grid", crate::WorldModelConfig { image_w: 16, ..world.clone() });
    assert!(e.contains("4x8") && e.contains("4x16") && e.contains("tokenizer.safetensors") && e.contains("world.safetensors"), "{e}");
    let e = err("codebook", crate::WorldModelConfig { codebook_size: 100, ..world.clone() });
    assert!(e.contains("64 codes") && e.contains("100"), "{e}");
    let e = err("phi", crate::WorldModelConfig { phi_vocab: 512, ..world.clone() });
    assert!(e.contains("255") && e.contains("512") && e.contains("phi"), "{e}");
    let e = err("v", crate::WorldModelConfig { v_vocab: 128 * 128, ..world.clone() });
    assert!(e.contains("4224") && e.contains("16384"), "{e}");

    let missing = dir.path().join("missing");
    std::fs::create_dir_all(&missing).unwrap();
    std::fs::copy(good.join(crate::TOKENIZER_FILE), missing.join(crate::TOKENIZER_FILE)).unwrap();
    let e = format!("{:#}", Pipeline::load(&missing, &Device::Cpu).unwrap_err());
    assert!(e.contains("world.safetensors is missing"), "{e}");
    let e = format!("{:#}", Pipeline::load(dir.path().join("nowhere"), &Device::Cpu).unwrap_err());
    assert!(e.contains("does not exist"), "{e}");
    std::fs::write(missing.join(crate::WORLD_FILE), b"not a safetensors file").unwrap();
    let e = format!("{:#}", Pipeline::load(&missing, &Device::Cpu).unwrap_err());
    assert!(e.contains("world.safetensors"), "{e}");
}

#[test]
fn a_bad_rollout_request_is_an_error() {
    let p = pipeline();
    let (f, poses) = context(&p, 3);
    let ctx = p.tokenize_context(&f, &poses).unwrap();
    let short = follow(&p, arc(poses[2], 2, 8.0, 0.0), poses[2]);
    let e = p.rollout(&ctx, poses[2], vec![short], 5, RolloutSettings::default()).err().unwrap().to_string();
    assert!(e.contains("branch 0: 2 poses"), "{e}");
    assert!(p.rollout(&ctx, poses[2], vec![], 5, RolloutSettings::default()).is_err());
    let bad = RolloutSettings { capture: Some(AttentionRequest { kind: AttentionKind::Internal, layer: 5, head: Head::Index(0) }), ..RolloutSettings::default() };
    let e = p.rollout(&ctx, poses[2], vec![BranchPlan::DriveItself], 1, bad).err().unwrap().to_string();
    assert!(e.contains("layer 5 out of range"), "{e}");
    // A prefill of another context is refused, not used.
    let other = p.prefill(&ctx[..2]).unwrap();
    let e = p.rollout_prefilled(&ctx, Some(&other), poses[2], vec![BranchPlan::DriveItself], 1, RolloutSettings::default()).err().unwrap().to_string();
    assert!(e.contains("another context"), "{e}");
    assert!(p.rollout_prefilled(&ctx, Some(&p.prefill(&ctx).unwrap()), poses[2], vec![BranchPlan::DriveItself], 1, RolloutSettings::default()).is_ok());
}

#[test]
fn reconstruct_decodes_each_frame_from_the_window_of_codes_ending_at_it() {
    let p = pipeline();
    let (frames, _) = context(&p, 7);
    assert_eq!(p.temporal_window(), 4, "the tiny tokenizer's window, as `small`'s");
    let recon = p.reconstruct(&frames).unwrap();
    assert_eq!(recon.len(), frames.len());
    let codes = p.encode_frames(&frames).unwrap();
    let (lh, lw) = p.tokenizer_config().latent_hw();
    // (frame, first code frame of its window): the window grows to 4 frames, then slides.
    for (i, from) in [(0, 0), (3, 0), (4, 1), (6, 3)] {
        let t = candle_core::Tensor::from_vec(codes[from..=i].concat(), (1, i + 1 - from, lh, lw), &Device::Cpu).unwrap();
        // The full decode of that window: its last frame is what a rollout shows at frame i.
        let full = crate::images::tensor_to_frames(&p.tokenizer().decode_codes(&t).unwrap().squeeze(0).unwrap()).unwrap();
        let want = full.last().unwrap();
        let diff = recon[i].pixels().zip(want.pixels()).map(|(a, b)| a.0.iter().zip(b.0).map(|(x, y)| x.abs_diff(y)).max().unwrap()).max().unwrap();
        assert!(diff <= 1, "frame {i}: reconstruct differs from the window's full decode by {diff} levels");
    }
}

#[test]
fn guidance_leaves_straight_paths_and_drive_itself_alone_and_changes_curves() {
    let p = pipeline();
    let (_, poses) = context(&p, 6);
    let last = poses[5];
    let plans = |kappa| vec![follow(&p, arc(last, 4, 8.0, kappa), last), BranchPlan::DriveItself];
    let guided = RolloutSettings { guidance: 3.0, ..RolloutSettings::default() };
    let tokens = |steps: Vec<StepOutput>, b: usize| steps.iter().map(|s| s.branches[b].tokens.clone()).collect::<Vec<_>>();
    // A straight path is its own reference (same speed, no turn): nothing to amplify.
    let (straight, straight_guided) = (run(&p, plans(0.0), 4, RolloutSettings::default()), run(&p, plans(0.0), 4, guided));
    assert_eq!(tokens(straight.clone(), 0), tokens(straight_guided, 0));
    let (curve, curve_guided) = (run(&p, plans(0.05), 4, RolloutSettings::default()), run(&p, plans(0.05), 4, guided));
    assert_ne!(tokens(curve.clone(), 0), tokens(curve_guided.clone(), 0));
    assert_eq!(tokens(curve, 1), tokens(curve_guided, 1), "drive-itself branches are not guided");
}
