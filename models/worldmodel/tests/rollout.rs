//! Rollouts: sampling determinism, both driving modes, long sliding-window rollouts with
//! bounded memory, batched branches and attention capture.

mod common;

use dw_worldmodel::{Head, 
    AttentionKind, AttentionRequest, BranchNoise, PoseTokens, Rollout, RolloutConfig, SamplerConfig, WindowMode,
};

fn run(cfg_r: RolloutConfig, frames: usize, poses: Option<Vec<PoseTokens>>) -> Vec<Vec<u32>> {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 3, 1);
    let mut r = Rollout::new(&model, &ctx, cfg_r).unwrap();
    (0..frames).map(|_| r.next_frame(poses.as_deref()).unwrap().frames[0].to_row()).collect()
}

#[test]
fn same_seed_same_tokens_other_seed_other_tokens() {
    let a = run(RolloutConfig { sampler: SamplerConfig { seed: 5, ..Default::default() }, ..Default::default() }, 4, None);
    let b = run(RolloutConfig { sampler: SamplerConfig { seed: 5, ..Default::default() }, ..Default::default() }, 4, None);
    let c = run(RolloutConfig { sampler: SamplerConfig { seed: 6, ..Default::default() }, ..Default::default() }, 4, None);
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn top_k_one_is_greedy_and_greedy_ignores_the_seed() {
    let greedy = |seed| RolloutConfig { sampler: SamplerConfig { seed, ..SamplerConfig::greedy() }, ..Default::default() };
    let top1 = RolloutConfig { sampler: SamplerConfig { top_k: Some(1), seed: 9, ..Default::default() }, ..Default::default() };
    let tiny_p = RolloutConfig { sampler: SamplerConfig { top_k: None, top_p: Some(1e-6), seed: 3, ..Default::default() }, ..Default::default() };
    let g = run(greedy(1), 3, None);
    assert_eq!(g, run(greedy(2), 3, None));
    assert_eq!(g, run(top1, 3, None));
    assert_eq!(g, run(tiny_p, 3, None));
}

#[test]
fn follow_path_uses_the_given_poses_and_drive_itself_samples_valid_ones() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 2, 2);
    let mut r = Rollout::new(&model, &ctx, RolloutConfig::default()).unwrap();
    for i in 0..3u32 {
        let pose = PoseTokens { phi: i, v: 2 * i };
        let out = r.next_frame(Some(&[pose])).unwrap();
        assert_eq!(out.index, 2 * i as usize);
        assert_eq!(out.poses(), vec![pose]);
        assert_eq!(out.frames[0].image.len(), cfg.image_tokens());
        assert!(out.frames[0].image.iter().all(|&q| (q as usize) < cfg.codebook_size));
        let own = r.next_frame(None).unwrap();
        let p = own.poses()[0];
        assert!((p.phi as usize) < cfg.phi_vocab && (p.v as usize) < cfg.v_vocab);
    }
}

#[test]
fn long_rollout_with_small_window_has_bounded_memory() {
    let (cfg, model) = common::tiny();
    assert!(cfg.context_frames >= 5);
    for mode in [WindowMode::Rolling, WindowMode::Reencode] {
        let ctx = common::tokens(&cfg, 1, 8, 3); // longer than the window: truncated
        let rcfg = RolloutConfig { window: Some(5), window_mode: mode, ..Default::default() };
        let mut r = Rollout::new(&model, &ctx, rcfg).unwrap();
        assert_eq!(r.window_len(), 5);
        let bytes = r.cache_bytes();
        for i in 0..40 {
            let poses = if i % 2 == 0 { Some(vec![PoseTokens { phi: 1, v: 1 }]) } else { None };
            let out = r.next_frame(poses.as_deref()).unwrap();
            assert_eq!(out.index, i);
            assert_eq!(r.cache_bytes(), bytes, "cache size must not grow ({mode:?})");
            assert!(r.window_len() <= 5);
        }
        assert_eq!(r.frames_generated(), 40);
    }
}

#[test]
fn rollout_of_640_frames_keeps_its_cache_size() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, cfg.context_frames, 8);
    let mut r = Rollout::new(&model, &ctx, RolloutConfig::default()).unwrap();
    let bytes = r.cache_bytes();
    let straight = [PoseTokens { phi: 5, v: 6 }];
    for i in 0..640 {
        let out = r.next_frame(Some(&straight)).unwrap();
        assert_eq!(out.index, i);
    }
    assert_eq!((r.cache_bytes(), r.window_len()), (bytes, cfg.context_frames));
}

#[test]
fn branches_in_one_call_match_separate_rollouts() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 3, 4);
    let straight = PoseTokens { phi: (cfg.phi_vocab / 2) as u32, v: 3 };
    let curved = PoseTokens { phi: 0, v: 7 };
    // Shared noise: each branch sees the same random numbers as a lone rollout would.
    let rcfg = RolloutConfig { sampler: SamplerConfig { seed: 11, branch_noise: BranchNoise::Shared, ..Default::default() }, ..Default::default() };
    let mut both = Rollout::branches(&model, &ctx, 2, rcfg).unwrap();
    let mut lone: Vec<Rollout> = (0..2).map(|_| Rollout::new(&model, &ctx, rcfg).unwrap()).collect();
    for _ in 0..3 {
        let out = both.next_frame(Some(&[straight, curved])).unwrap();
        let a = lone[0].next_frame(Some(&[straight])).unwrap();
        let b = lone[1].next_frame(Some(&[curved])).unwrap();
        assert_eq!(out.frames[0], a.frames[0]);
        assert_eq!(out.frames[1], b.frames[0]);
    }
    // Same path in both branches with shared noise: identical frames; independent: not.
    let mut same = Rollout::branches(&model, &ctx, 2, rcfg).unwrap();
    let out = same.next_frame(Some(&[straight, straight])).unwrap();
    assert_eq!(out.frames[0], out.frames[1]);
    let icfg = RolloutConfig { sampler: SamplerConfig { branch_noise: BranchNoise::Independent, ..rcfg.sampler }, ..rcfg };
    let mut diverse = Rollout::branches(&model, &ctx, 2, icfg).unwrap();
    let out = diverse.next_frame(Some(&[straight, straight])).unwrap();
    assert_ne!(out.frames[0], out.frames[1]);
}

#[test]
fn branches_of_one_context_share_its_prefill_and_capture_what_lone_rollouts_capture() {
    // Branches of one context prefill it once and copy the cache; the copy must be exact,
    // attention weights included (a lone rollout has one row and prefills it itself).
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 3, 8);
    let rcfg = RolloutConfig { sampler: SamplerConfig { seed: 5, branch_noise: BranchNoise::Shared, ..Default::default() }, ..Default::default() };
    for kind in [AttentionKind::Temporal, AttentionKind::Fusion] {
        let capture = Some(AttentionRequest { kind, layer: 1, head: Head::Index(1) });
        let cfg_c = RolloutConfig { capture, ..rcfg };
        let mut both = Rollout::branches(&model, &ctx, 3, cfg_c).unwrap();
        let mut lone = Rollout::new(&model, &ctx, cfg_c).unwrap();
        let pose = PoseTokens { phi: 1, v: 2 };
        for _ in 0..2 {
            let out = both.next_frame(Some(&[pose; 3])).unwrap();
            let one = lone.next_frame(Some(&[pose])).unwrap();
            let w = out.attention.unwrap().weights.to_vec3::<f32>().unwrap();
            let w1 = one.attention.unwrap().weights.to_vec3::<f32>().unwrap();
            for b in 0..3 {
                assert_eq!(out.frames[b], one.frames[0], "{kind:?} branch {b}");
                assert_eq!(w[b], w1[0], "{kind:?} branch {b} weights");
            }
        }
    }
}

#[test]
fn a_prefilled_context_starts_the_rollouts_its_tokens_start() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 4, 9);
    let prefilled = Rollout::prefilled(&model, &ctx, None).unwrap();
    let (straight, curved) = (PoseTokens { phi: (cfg.phi_vocab / 2) as u32, v: 3 }, PoseTokens { phi: 0, v: 7 });
    let sampler = SamplerConfig { seed: 3, ..Default::default() };
    for guidance in [1.0, 2.0] {
        let rcfg = RolloutConfig { sampler, guidance, ..Default::default() };
        let mut fresh = Rollout::branches(&model, &ctx, 2, rcfg).unwrap();
        let mut reused = Rollout::from_prefilled(&model, &prefilled, 2, rcfg).unwrap();
        for _ in 0..3 {
            let (a, b) = match guidance == 1.0 {
                true => (fresh.next_frame(Some(&[straight, curved])).unwrap(), reused.next_frame(Some(&[straight, curved])).unwrap()),
                false => (
                    fresh.next_frame_guided(&[straight, curved], &[straight, straight]).unwrap(),
                    reused.next_frame_guided(&[straight, curved], &[straight, straight]).unwrap(),
                ),
            };
            assert_eq!(a.frames, b.frames, "guidance {guidance}");
        }
    }
    // The prefill is copied, never written: a lone branch started from it twice, with
    // frames generated in between, makes the same frames both times.
    let once = |n| {
        let mut r = Rollout::from_prefilled(&model, &prefilled, 1, RolloutConfig { sampler, ..Default::default() }).unwrap();
        (0..n).map(|_| r.next_frame(Some(&[straight])).unwrap().frames).collect::<Vec<_>>()
    };
    let first = once(8);
    assert_eq!(once(8), first);
    // Settings the prefill cannot serve are errors, not silent recomputation.
    let capture = Some(AttentionRequest { kind: AttentionKind::Temporal, layer: 0, head: Head::Index(0) });
    assert!(Rollout::from_prefilled(&model, &prefilled, 1, RolloutConfig { capture, ..Default::default() }).is_err());
    assert!(Rollout::from_prefilled(&model, &prefilled, 1, RolloutConfig { window: Some(2), ..Default::default() }).is_err());
    assert!(Rollout::from_prefilled(&model, &prefilled, 0, RolloutConfig::default()).is_err());
    assert!(Rollout::prefilled(&model, &common::tokens(&cfg, 2, 4, 9), None).is_err());
    assert!(prefilled.is_of(&ctx).unwrap());
    assert!(!prefilled.is_of(&common::tokens(&cfg, 1, 4, 10)).unwrap());
    assert!(!prefilled.is_of(&ctx.narrow(1, 1, 3).unwrap()).unwrap(), "a shorter context is another context");
}

#[test]
fn attention_capture_only_when_asked_with_normalised_rows() {
    let (cfg, model) = common::tiny();
    let s = cfg.frame_tokens();
    let ctx = common::tokens(&cfg, 2, 3, 5);
    let mut plain = Rollout::new(&model, &ctx, RolloutConfig::default()).unwrap();
    assert!(plain.next_frame(None).unwrap().attention.is_none());
    for (kind, layer) in [(AttentionKind::Temporal, 1), (AttentionKind::Fusion, 0), (AttentionKind::Internal, 0)] {
        let request = AttentionRequest { kind, layer, head: Head::Index(2) };
        let mut r = Rollout::new(&model, &ctx, RolloutConfig { capture: Some(request), ..Default::default() }).unwrap();
        for frame in 0..3 {
            let out = r.next_frame(None).unwrap();
            let att = out.attention.expect("requested attention");
            assert_eq!(att.request, request);
            let w = att.weights.to_vec3::<f32>().unwrap();
            let expect_cols = match kind {
                AttentionKind::Temporal => 3 + frame.min(2), // window = context_frames (5): 3 context + fed frames
                _ => s,
            };
            assert_eq!((w.len(), w[0].len(), w[0][0].len()), (2, s, expect_cols), "{kind:?}");
            for (qi, row) in w[0].iter().enumerate() {
                let sum: f32 = row.iter().sum();
                assert!((sum - 1.0).abs() < 1e-4, "{kind:?} row {qi} sums to {sum}");
                if kind == AttentionKind::Internal {
                    assert!(row[qi + 1..].iter().all(|&x| x == 0.0), "internal attention is causal");
                }
            }
        }
    }
}

#[test]
fn model_attention_maps_have_documented_shapes() {
    let (cfg, model) = common::tiny();
    let s = cfg.frame_tokens();
    let tokens = common::tokens(&cfg, 2, 4, 6);
    let t = model.attention(&tokens, AttentionRequest { kind: AttentionKind::Temporal, layer: 0, head: Head::Index(0) }).unwrap();
    assert_eq!(t.dims(), &[2, s, 3, 3]);
    // Causal in time: frame 0 attends only to itself.
    let row0 = t.get(0).unwrap().get(s - 1).unwrap().get(0).unwrap().to_vec1::<f32>().unwrap();
    assert!((row0[0] - 1.0).abs() < 1e-5 && row0[1] == 0.0 && row0[2] == 0.0);
    let f = model.attention(&tokens, AttentionRequest { kind: AttentionKind::Fusion, layer: 1, head: Head::Index(3) }).unwrap();
    assert_eq!(f.dims(), &[2, 3, s, s]);
    let i = model.attention(&tokens, AttentionRequest { kind: AttentionKind::Internal, layer: 0, head: Head::Index(1) }).unwrap();
    assert_eq!(i.dims(), &[2, 3, s, s]);
}

#[test]
fn head_mean_and_max_reduce_the_per_head_captures() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 3, 9);
    // Two frames: the first from the prefill, the second from the cached step.
    let capture = |kind, head| {
        let request = AttentionRequest { kind, layer: 0, head };
        let mut r = Rollout::new(&model, &ctx, RolloutConfig { capture: Some(request), ..Default::default() }).unwrap();
        let mut w = Vec::new();
        for _ in 0..2 {
            w.extend(r.next_frame(None).unwrap().attention.unwrap().weights.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        }
        w
    };
    for kind in [AttentionKind::Temporal, AttentionKind::Fusion, AttentionKind::Internal] {
        let heads: Vec<Vec<f32>> = (0..cfg.n_head).map(|h| capture(kind, Head::Index(h))).collect();
        let (mean, max) = (capture(kind, Head::MEAN), capture(kind, Head::MAX));
        assert_ne!(heads[0], heads[1], "{kind:?}: heads differ, so the reductions are not trivial");
        for i in 0..mean.len() {
            let m = heads.iter().map(|h| h[i]).sum::<f32>() / cfg.n_head as f32;
            let x = heads.iter().map(|h| h[i]).fold(f32::MIN, f32::max);
            assert!((mean[i] - m).abs() < 1e-5 && (max[i] - x).abs() < 1e-6, "{kind:?} weight {i}: {} vs {m}, {} vs {x}", mean[i], max[i]);
        }
    }
    // The teacher-forced maps reduce the same way (heads on dim 2 there).
    let tokens = common::tokens(&cfg, 1, 3, 4);
    let all = model.attention_heads(&tokens, AttentionKind::Fusion, 1).unwrap();
    let mean = model.attention(&tokens, AttentionRequest { kind: AttentionKind::Fusion, layer: 1, head: Head::MEAN }).unwrap();
    let max = model.attention(&tokens, AttentionRequest { kind: AttentionKind::Fusion, layer: 1, head: Head::MAX }).unwrap();
    assert_eq!(mean.dims(), &[1, 2, cfg.frame_tokens(), cfg.frame_tokens()]);
    let diff = |a: &candle_core::Tensor, b: candle_core::Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff(&mean, all.mean(2).unwrap()) < 1e-6 && diff(&max, all.max(2).unwrap()) < 1e-6);
    // In JSON a head is an index or a reduction.
    let parse = |s: &str| serde_json::from_str::<Head>(s);
    assert_eq!((parse("2").unwrap(), parse("\"mean\"").unwrap(), parse("\"max\"").unwrap()), (Head::Index(2), Head::MEAN, Head::MAX));
    assert!(parse("\"median\"").is_err() && parse("-1").is_err());
    assert_eq!(serde_json::to_string(&Head::MEAN).unwrap(), "\"mean\"");
    // And as text (URL queries), the way Display writes it.
    for h in [Head::Index(3), Head::MEAN, Head::MAX] {
        assert_eq!(h.to_string().parse::<Head>().unwrap(), h);
    }
    assert!("median".parse::<Head>().is_err() && "-1".parse::<Head>().is_err());
}

#[test]
fn several_layers_from_one_pass_equal_one_layer_at_a_time() {
    let (cfg, model) = common::tiny();
    let tokens = common::tokens(&cfg, 2, 3, 5);
    let mut layers: Vec<(AttentionKind, usize)> = Vec::new();
    for kind in [AttentionKind::Temporal, AttentionKind::Fusion] {
        layers.extend((0..cfg.n_next_frame_layers).map(|l| (kind, l)));
    }
    layers.extend((0..cfg.n_internal_layers).map(|l| (AttentionKind::Internal, l)));
    layers.reverse(); // the answer follows the request's order, not the model's
    let all = model.attention_heads_of(&tokens, &layers).unwrap();
    assert_eq!(all.len(), layers.len());
    for (&(kind, layer), w) in layers.iter().zip(&all) {
        let one = model.attention_heads(&tokens, kind, layer).unwrap();
        assert_eq!(w.dims(), one.dims(), "{kind:?} {layer}");
        assert!(common::max_diff(w, &one) < 1e-6, "{kind:?} {layer}");
    }
    assert!(model.attention_heads_of(&tokens, &[(AttentionKind::Internal, cfg.n_internal_layers)]).is_err());
    let (gcfg, gpt2) = common::tiny_gpt2();
    let gt = common::tokens(&gcfg, 1, 2, 6);
    let layers: Vec<usize> = (0..gcfg.depth()).rev().collect();
    for (&l, w) in layers.iter().zip(gpt2.attention_heads_of(&gt, &layers).unwrap()) {
        assert!(common::max_diff(&w, &gpt2.attention_heads(&gt, l).unwrap()) < 1e-6, "GPT-2 layer {l}");
    }
}

#[test]
fn pose_guidance_combines_path_and_reference_logits() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 3, 4);
    let path = PoseTokens { phi: 0, v: 7 };
    let reference = PoseTokens { phi: (cfg.phi_vocab / 2) as u32, v: 3 };
    let sampler = SamplerConfig { seed: 11, ..Default::default() };
    let plain = RolloutConfig { sampler, ..Default::default() };
    let guided = |guidance| RolloutConfig { sampler, guidance, ..Default::default() };
    let images = |frames: Vec<dw_worldmodel::FrameTokens>| frames.into_iter().map(|f| f.image).collect::<Vec<_>>();
    // w (l_path - l_ref) vanishes when the reference is the path: the plain rollout.
    let (mut a, mut g) = (Rollout::new(&model, &ctx, plain).unwrap(), Rollout::new(&model, &ctx, guided(3.0)).unwrap());
    for _ in 0..3 {
        assert_eq!(g.next_frame_guided(&[path], &[path]).unwrap().frames, a.next_frame(Some(&[path])).unwrap().frames);
    }
    // w = 0 draws from the reference alone: the images of a rollout that follows it,
    // under the path's pose tokens.
    let (mut r, mut g0) = (Rollout::new(&model, &ctx, plain).unwrap(), Rollout::new(&model, &ctx, guided(0.0)).unwrap());
    for _ in 0..3 {
        let out = g0.next_frame_guided(&[path], &[reference]).unwrap();
        assert_eq!(out.poses(), vec![path]);
        assert_eq!(images(out.frames), images(r.next_frame(Some(&[reference])).unwrap().frames));
    }
    // w = 3 against another reference: neither the path's nor the reference's rollout.
    let (mut p, mut g3) = (Rollout::new(&model, &ctx, plain).unwrap(), Rollout::new(&model, &ctx, guided(3.0)).unwrap());
    let (guided_images, plain_images): (Vec<_>, Vec<_>) =
        (0..3).map(|_| (images(g3.next_frame_guided(&[path], &[reference]).unwrap().frames), images(p.next_frame(Some(&[path])).unwrap().frames))).unzip();
    assert_ne!(guided_images, plain_images);
    assert_eq!(g3.branches_len(), 1);
}

#[test]
fn pose_guidance_misuse_is_an_error() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 1, 2, 4);
    let pose = [PoseTokens { phi: 1, v: 1 }];
    let err = |r: anyhow::Result<dw_worldmodel::FrameOut>| r.err().expect("an error").to_string();
    let mut guided = Rollout::new(&model, &ctx, RolloutConfig { guidance: 2.0, ..Default::default() }).unwrap();
    assert!(err(guided.next_frame(Some(&pose))).contains("needs reference poses"));
    assert!(err(guided.next_frame(None)).contains("needs reference poses"));
    assert!(err(guided.next_frame_guided(&pose, &[])).contains("0 reference poses for 1 branches"));
    let mut plain = Rollout::new(&model, &ctx, RolloutConfig::default()).unwrap();
    assert!(err(plain.next_frame_guided(&pose, &pose)).contains("guidance scale other than 1"));
    for bad in [-1.0, f64::NAN] {
        let e = Rollout::new(&model, &ctx, RolloutConfig { guidance: bad, ..Default::default() }).err().expect("an error").to_string();
        assert!(e.contains("guidance scale"), "{e}");
    }
}

#[test]
fn guidance_range_for_users() {
    for ok in [0.0, 1.0, 2.5, dw_worldmodel::MAX_GUIDANCE] {
        assert_eq!(dw_worldmodel::guidance_error(ok), None, "{ok}");
    }
    for bad in [-0.5, 10.5, f64::NAN, f64::INFINITY] {
        let e = dw_worldmodel::guidance_error(bad).expect("an error");
        assert!(e.starts_with("guidance must be in 0..=10 (1: off), got "), "{e}");
    }
}
