//! Bad input gives errors with the offending values, never a panic.

mod common;

use candle_core::{DType, Device, Tensor};
use dw_worldmodel::{Head, 
    AttentionKind, AttentionRequest, PoseTokens, Rollout, RolloutConfig, SamplerConfig, TrainConfig, Trainer, WorldModelConfig,
};
use dw_worldmodel::{DrivingWorld, Sampler};

fn err<T>(r: anyhow::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn token_ids_out_of_vocab_name_the_slot() {
    let (cfg, model) = common::tiny();
    let s = cfg.frame_tokens();
    for (slot, bad, what) in [(0usize, cfg.phi_vocab as u32, "phi"), (1, cfg.v_vocab as u32, "v"), (4, cfg.codebook_size as u32, "image")] {
        let mut ids = common::tokens(&cfg, 1, 3, 1).flatten_all().unwrap().to_vec1::<u32>().unwrap();
        ids[s + slot] = bad;
        let t = Tensor::from_vec(ids, (1, 3, s), &Device::Cpu).unwrap();
        let e = err(model.logits(&t));
        assert!(e.contains(what) && e.contains(&bad.to_string()) && e.contains("frame 1"), "{e}");
        assert!(Rollout::new(&model, &t, RolloutConfig::default()).is_err());
    }
}

#[test]
fn wrong_shapes_and_dtypes() {
    let (cfg, model) = common::tiny();
    let s = cfg.frame_tokens();
    let e = err(model.logits(&Tensor::zeros((1, 3, s + 1), DType::U32, &Device::Cpu).unwrap()));
    assert!(e.contains(&format!("{}", s + 1)) && e.contains("n+2"), "{e}");
    let e = err(model.logits(&Tensor::zeros((3, s), DType::U32, &Device::Cpu).unwrap()));
    assert!(e.contains("(B, T, n+2)"), "{e}");
    let e = err(model.logits(&Tensor::zeros((1, 3, s), DType::F32, &Device::Cpu).unwrap()));
    assert!(e.contains("u32"), "{e}");
    // Teacher forcing needs two frames; training at most context_frames + 1.
    assert!(err(model.logits(&common::tokens(&cfg, 1, 1, 0))).contains("T >= 2"));
    let long = common::tokens(&cfg, 1, cfg.context_frames + 2, 0);
    assert!(err(model.loss(&long)).contains("at most"));
    let mut trainer = Trainer::<DrivingWorld>::new(&cfg, TrainConfig::default(), &Device::Cpu).unwrap();
    assert!(trainer.step(&long).is_err());
    assert_eq!(trainer.steps_done(), 0, "a rejected batch takes no step");
}

#[test]
fn bad_configs_presets_and_settings() {
    let e = err(WorldModelConfig::preset("huge"));
    assert!(e.contains("huge") && e.contains("tiny"), "{e}");
    let bad = WorldModelConfig { n_head: 5, ..WorldModelConfig::tiny() };
    assert!(err(bad.validate()).contains("divisible"));
    assert!(err(WorldModelConfig::from_json(r#"{"n_embd": 0}"#)).contains("n_embd"));
    assert!(WorldModelConfig::from_json("{not json").is_err());
    let ok = WorldModelConfig::from_json(r#"{"n_embd": 64, "n_head": 4}"#).unwrap();
    assert_eq!((ok.n_embd, ok.codebook_size), (64, 1024), "missing fields take the small preset");
    assert!(Trainer::<DrivingWorld>::new(&WorldModelConfig::tiny(), TrainConfig { lr: -1.0, ..TrainConfig::default() }, &Device::Cpu).is_err());
    for bad in [
        SamplerConfig { temperature: f64::NAN, ..Default::default() },
        SamplerConfig { top_k: Some(0), ..Default::default() },
        SamplerConfig { top_p: Some(0.0), ..Default::default() },
    ] {
        assert!(Sampler::new(bad, 1).is_err(), "{bad:?}");
    }
}

#[test]
fn bad_rollout_requests() {
    let (cfg, model) = common::tiny();
    let ctx = common::tokens(&cfg, 2, 2, 3);
    for window in [0, cfg.context_frames + 1] {
        let e = err(Rollout::new(&model, &ctx, RolloutConfig { window: Some(window), ..Default::default() }));
        assert!(e.contains("window"), "{e}");
    }
    let capture = AttentionRequest { kind: AttentionKind::Fusion, layer: cfg.n_next_frame_layers, head: Head::Index(0) };
    assert!(err(Rollout::new(&model, &ctx, RolloutConfig { capture: Some(capture), ..Default::default() })).contains("layer"));
    let capture = AttentionRequest { kind: AttentionKind::Internal, layer: 0, head: Head::Index(cfg.n_head) };
    assert!(err(Rollout::new(&model, &ctx, RolloutConfig { capture: Some(capture), ..Default::default() })).contains("head"));
    let mut r = Rollout::new(&model, &ctx, RolloutConfig::default()).unwrap();
    let e = err(r.next_frame(Some(&[PoseTokens { phi: 0, v: 0 }])));
    assert!(e.contains("2 branches"), "{e}");
    let e = err(r.next_frame(Some(&[PoseTokens { phi: 0, v: 0 }, PoseTokens { phi: cfg.phi_vocab as u32, v: 0 }])));
    assert!(e.contains("branch 1") && e.contains("out of range"), "{e}");
    // The rollout is still usable after rejected requests.
    assert_eq!(r.next_frame(None).unwrap().frames.len(), 2);
    assert!(Rollout::branches(&model, &ctx, 2, RolloutConfig::default()).is_err(), "a shared context has B = 1");
    assert!(Rollout::branches(&model, &common::tokens(&cfg, 1, 2, 3), 0, RolloutConfig::default()).is_err());
}
