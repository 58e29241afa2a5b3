//! Training: the loss falls on a tiny overfit set, the schedule, RMS, exact resume from a
//! checkpoint, f16 export, and the parameter counts (AdamW itself is tested in dw-optim).

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use dw_worldmodel::{
    load_model, load_weights, random_mask, DrivingWorld, Gpt2Baseline, RmsConfig, TrainConfig, Trainer,
    WorldModelConfig,
};
use rand::SeedableRng;

fn quick() -> TrainConfig {
    TrainConfig { lr: 3e-3, min_lr: 3e-4, warmup_steps: 5, total_steps: 60, ..TrainConfig::default() }
}

#[test]
fn loss_goes_down_on_a_tiny_overfit_set() {
    let cfg = WorldModelConfig { rms: RmsConfig { enabled: false, ..RmsConfig::default() }, ..WorldModelConfig::tiny() };
    let batch = common::tokens(&cfg, 2, 4, 7);
    let mut trainer = Trainer::<DrivingWorld>::new(&cfg, quick(), &Device::Cpu).unwrap();
    let first = trainer.step(&batch).unwrap();
    let mut last = first;
    for _ in 0..40 {
        last = trainer.step(&batch).unwrap();
        assert!(last.loss.is_finite() && last.grad_norm.is_finite() && last.tokens_per_s > 0.0);
    }
    assert!(last.loss < 0.5 * first.loss, "loss {} -> {}", first.loss, last.loss);
    assert!(last.pose_loss < first.pose_loss && last.image_loss < first.image_loss);
    let eval = trainer.eval(&batch).unwrap();
    assert!((eval.loss - last.loss).abs() < 0.5 * first.loss);
    assert_eq!(trainer.steps_done(), 41);
}

#[test]
fn gpt2_baseline_trains_too() {
    let cfg = WorldModelConfig { rms: RmsConfig { enabled: false, ..RmsConfig::default() }, ..WorldModelConfig::tiny() };
    let batch = common::tokens(&cfg, 2, 3, 7);
    let mut trainer = Trainer::<Gpt2Baseline>::new(&cfg, quick(), &Device::Cpu).unwrap();
    let first = trainer.step(&batch).unwrap().loss;
    let last = (0..30).map(|_| trainer.step(&batch).unwrap().loss).last().unwrap();
    assert!(last < 0.6 * first, "gpt2 loss {first} -> {last}");
}

#[test]
fn schedule_warms_up_then_decays_to_min() {
    let c = TrainConfig { lr: 1.0, min_lr: 0.1, warmup_steps: 10, total_steps: 110, ..TrainConfig::default() };
    assert!((c.lr_at(0) - 0.1).abs() < 1e-12 && (c.lr_at(9) - 1.0).abs() < 1e-12);
    assert!((c.lr_at(60) - 0.55).abs() < 1e-9, "cosine midpoint");
    assert!((c.lr_at(110) - 0.1).abs() < 1e-12 && (c.lr_at(10_000) - 0.1).abs() < 1e-12);
    assert!((1..110).all(|s| s < 10 || c.lr_at(s) <= c.lr_at(s - 1) + 1e-12));
}

#[test]
fn random_masking_corrupts_inputs_within_each_vocab() {
    let cfg = WorldModelConfig::tiny();
    let tokens = common::tokens(&cfg, 64, 3, 1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let off = RmsConfig { enabled: false, ..RmsConfig::default() };
    let same = random_mask(&cfg, &off, &tokens, &mut rng).unwrap();
    assert_eq!(same.stats.sequences, 0);
    assert_eq!(common::max_diff(&same.inputs.to_dtype(DType::F32).unwrap(), &tokens.to_dtype(DType::F32).unwrap()), 0.0);
    let paper = random_mask(&cfg, &RmsConfig::default(), &tokens, &mut rng).unwrap();
    let per_seq = 3 * cfg.frame_tokens();
    // About half the sequences, about 30% of their tokens.
    assert!((16..=48).contains(&paper.stats.sequences), "{} sequences", paper.stats.sequences);
    let frac = paper.stats.tokens as f64 / (paper.stats.sequences * per_seq) as f64;
    assert!((0.2..0.4).contains(&frac), "{frac} of tokens re-drawn");
    let all = RmsConfig { enabled: true, epsilon: 1.0, eta: 1.0 };
    let m = random_mask(&cfg, &all, &tokens, &mut rng).unwrap();
    assert_eq!(m.stats.tokens, 64 * per_seq);
    // Re-drawn ids stay in their own vocabulary (the model accepts them).
    let ids = m.inputs.flatten_all().unwrap().to_vec1::<u32>().unwrap();
    assert!(ids.iter().enumerate().all(|(i, &id)| (id as usize) < cfg.slot_vocab(i % cfg.frame_tokens())));
}

#[test]
fn checkpoint_resume_is_exact_and_exports_load_back() {
    let cfg = WorldModelConfig::tiny();
    let dir = std::env::temp_dir().join(format!("dw-wm-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let batches: Vec<Tensor> = (0..5).map(|i| common::tokens(&cfg, 2, 3, 100 + i)).collect();
    let mut a = Trainer::<DrivingWorld>::new(&cfg, quick(), &Device::Cpu).unwrap();
    for b in &batches[..3] {
        a.step(b).unwrap();
    }
    a.save(&dir).unwrap();
    let mut b = Trainer::<DrivingWorld>::resume(&dir, &Device::Cpu).unwrap();
    assert_eq!(b.steps_done(), 3);
    for batch in &batches[3..] {
        let (sa, sb) = (a.step(batch).unwrap(), b.step(batch).unwrap());
        assert_eq!(sa.masked_sequences, sb.masked_sequences, "same RMS draws");
        assert!((sa.loss - sb.loss).abs() < 1e-6 && (sa.lr - sb.lr).abs() < 1e-15, "{sa:?} vs {sb:?}");
    }
    // Weights-only loading gives the saved model; the f16 export is close to it.
    let saved: DrivingWorld = load_model(&dir, &Device::Cpu).unwrap();
    let probe = common::tokens(&cfg, 1, 3, 9);
    let reference = Trainer::<DrivingWorld>::resume(&dir, &Device::Cpu).unwrap();
    let l0 = reference.model().logits(&probe).unwrap().image;
    assert_eq!(common::max_diff(&saved.logits(&probe).unwrap().image, &l0), 0.0);
    let f16_path = dir.join("model-f16.safetensors");
    reference.export_f16(&f16_path, None).unwrap();
    let f32_len = std::fs::metadata(dir.join("model.safetensors")).unwrap().len();
    assert!(std::fs::metadata(&f16_path).unwrap().len() < f32_len * 6 / 10);
    let half: DrivingWorld = load_model(&f16_path, &Device::Cpu).unwrap();
    assert!(common::max_diff(&half.logits(&probe).unwrap().image, &l0) < 2e-2);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn warm_start_from_an_export_continues_the_schedule_with_a_ramp() {
    let cfg = WorldModelConfig::tiny();
    let path = std::env::temp_dir().join(format!("dw-wm-warm-{}.safetensors", std::process::id()));
    let mut a = Trainer::<DrivingWorld>::new(&cfg, quick(), &Device::Cpu).unwrap();
    for i in 0..3 {
        a.step(&common::tokens(&cfg, 2, 3, 200 + i)).unwrap();
    }
    a.export_f16(&path, None).unwrap();
    let mut b = Trainer::<DrivingWorld>::warm_start(&path, quick(), 4, &Device::Cpu).unwrap();
    assert_eq!(b.steps_done(), 3, "the step comes from the export's metadata");
    let probe = common::tokens(&cfg, 1, 3, 9);
    let diff = common::max_diff(&a.model().logits(&probe).unwrap().image, &b.model().logits(&probe).unwrap().image);
    assert!(diff < 2e-2, "the f16 weights: {diff}");
    let rates: Vec<f64> = (0..5).map(|i| b.step(&common::tokens(&cfg, 2, 3, 300 + i)).unwrap().lr).collect();
    let sched = quick();
    for (k, lr) in rates.iter().enumerate() {
        let want = sched.lr_at(3 + k) * ((k + 1) as f64 / 4.0).min(1.0);
        assert!((lr - want).abs() < 1e-15, "step {}: {lr} vs {want}", 3 + k);
    }
    let short = TrainConfig { total_steps: 3, ..quick() };
    let err = Trainer::<DrivingWorld>::warm_start(&path, short, 4, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("past the schedule"), "{err}");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn a_grown_image_vocabulary_predicts_as_before_and_reads_new_codes_as_their_parents() {
    let cfg = WorldModelConfig::tiny();
    let old = cfg.codebook_size;
    let path = std::env::temp_dir().join(format!("dw-wm-grow-{}.safetensors", std::process::id()));
    let mut a = Trainer::<DrivingWorld>::new(&cfg, quick(), &Device::Cpu).unwrap();
    a.step(&common::tokens(&cfg, 2, 3, 400)).unwrap();
    a.export_f16(&path, None).unwrap();
    let mut b = Trainer::<DrivingWorld>::warm_start(&path, quick(), 4, &Device::Cpu).unwrap();
    let base = b.model().clone();
    // Codes old.. start as code 2 (twice) and code 5.
    let mut parents: Vec<usize> = (0..old).collect();
    parents.extend([2, 5, 2]);
    assert!(b.grow_image_vocab(&parents[..old]).is_err(), "no new code");
    assert!(b.grow_image_vocab(&[&parents[..], &[old]].concat()).is_err(), "a new code as parent");
    b.grow_image_vocab(&parents).unwrap();
    assert_eq!(b.model().config().codebook_size, old + 3);

    // On old codes, each parent's probability is shared among its copies.
    let probe = common::tokens(&cfg, 1, 3, 11);
    let before = candle_nn::ops::softmax_last_dim(&base.logits(&probe).unwrap().image).unwrap();
    let after = candle_nn::ops::softmax_last_dim(&b.model().logits(&probe).unwrap().image).unwrap();
    let shares = [(2, vec![2, old, old + 2]), (5, vec![5, old + 1]), (0, vec![0])];
    for (p, codes) in shares {
        let want = before.narrow(3, p, 1).unwrap();
        for &c in &codes {
            let got = (after.narrow(3, c, 1).unwrap() * codes.len() as f64).unwrap();
            assert!(common::max_diff(&got, &want) < 1e-5, "code {c} of parent {p}");
        }
    }
    // A new code in the input (frame 1's first image token) reads as its parent.
    let mut ids = probe.to_vec3::<u32>().unwrap();
    ids[0][1][2] = 2;
    let with_parent = Tensor::new(ids.clone(), &Device::Cpu).unwrap();
    ids[0][1][2] = old as u32 + 2;
    let with_copy = Tensor::new(ids, &Device::Cpu).unwrap();
    let (x, y) = (b.model().logits(&with_parent).unwrap().image, b.model().logits(&with_copy).unwrap().image);
    assert_eq!(x.dims()[3], old + 3);
    assert!(common::max_diff(&x, &y) < 1e-5);

    // It trains, and only before its first step does it grow.
    let grown_cfg = b.model().config().clone();
    let s = b.step(&common::tokens(&grown_cfg, 2, 3, 500)).unwrap();
    assert!(s.loss.is_finite());
    let err = b.grow_image_vocab(&[parents.clone(), vec![0]].concat()).err().unwrap().to_string();
    assert!(err.contains("before a run's first step"), "{err}");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn bad_checkpoints_give_clear_errors() {
    let cfg = WorldModelConfig::tiny();
    let dir = std::env::temp_dir().join(format!("dw-wm-bad-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let trainer = Trainer::<DrivingWorld>::new(&cfg, quick(), &Device::Cpu).unwrap();
    trainer.save(&dir).unwrap();
    let weights = dir.join("model.safetensors");
    // Config vs tensor shapes.
    let wide = WorldModelConfig { n_embd: 48, ..cfg.clone() };
    let err = load_weights::<DrivingWorld>(&weights, &wide, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("different model"), "{err}");
    let plain = dir.join("plain.safetensors");
    candle_core::safetensors::save(&candle_core::safetensors::load(&weights, &Device::Cpu).unwrap(), &plain).unwrap();
    let err = load_weights::<DrivingWorld>(&plain, &wide, &Device::Cpu).unwrap_err().to_string();
    // Which mismatching tensor is named first depends on map order; any names its shape.
    assert!(err.contains("shape"), "{err}");
    assert!(load_weights::<DrivingWorld>(&plain, &cfg, &Device::Cpu).is_ok());
    // Wrong architecture.
    let err = load_model::<Gpt2Baseline>(&dir, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("drivingworld"), "{err}");
    // Truncated and garbage files.
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_model::<DrivingWorld>(&dir, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("truncated"), "{err}");
    std::fs::write(&weights, b"not a safetensors file").unwrap();
    assert!(load_model::<DrivingWorld>(&dir, &Device::Cpu).is_err());
    assert!(Trainer::<DrivingWorld>::resume(&dir, &Device::Cpu).is_err());
    assert!(load_model::<DrivingWorld>(dir.join("missing"), &Device::Cpu).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn parameter_counts_match_the_built_models() {
    for cfg in [WorldModelConfig::tiny(), WorldModelConfig::small()] {
        let count = |vm: &VarMap| vm.all_vars().iter().map(|v| v.elem_count()).sum::<usize>();
        let t = Trainer::<DrivingWorld>::new(&cfg, quick(), &Device::Cpu).unwrap();
        assert_eq!(count(t.varmap()), cfg.param_count().total);
        let g = Trainer::<Gpt2Baseline>::new(&cfg, quick(), &Device::Cpu).unwrap();
        assert_eq!(count(g.varmap()), Gpt2Baseline::param_count(&cfg));
    }
    let paper = WorldModelConfig::paper().param_count();
    println!("paper preset: {paper:?}");
    assert!((600_000_000..1_200_000_000).contains(&paper.total), "{paper:?}");
}
