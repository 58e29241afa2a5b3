//! Finite-difference gradient checks in f64 for every trainable module (candle 0.11.1 has
//! ops whose backward silently drops or corrupts gradients; see design/candle-notes.md).

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{random_tokens, tiny_model};
use crate::config::WorldModelConfig;

/// Config for gradient checks: the tiny shapes with a larger init so gradients are far
/// from zero.
fn grad_cfg() -> WorldModelConfig {
    WorldModelConfig { init_std: 0.3, ..WorldModelConfig::tiny() }
}

fn set_elem(var: &Var, idx: usize, value: f64) {
    let shape = var.shape().clone();
    let mut data = var.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    data[idx] = value;
    var.set(&Tensor::from_vec(data, shape, var.device()).unwrap()).unwrap();
}

fn get_elem(var: &Var, idx: usize) -> f64 {
    var.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap()[idx]
}

/// Compares analytic and central-difference gradients of `loss` for `per_var` random
/// elements of every variable whose name starts with one of `prefixes`; returns how many
/// variables were checked.
pub(crate) fn check_vars(varmap: &VarMap, prefixes: &[&str], per_var: usize, loss: &dyn Fn() -> Tensor) -> usize {
    let mut names: Vec<(String, Var)> =
        varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    names.sort_by(|a, b| a.0.cmp(&b.0));
    check_named(&names, prefixes, per_var, loss)
}

/// As [`check_vars`] over an explicit list of named variables.
pub(crate) fn check_named(names: &[(String, Var)], prefixes: &[&str], per_var: usize, loss: &dyn Fn() -> Tensor) -> usize {
    let l0 = loss();
    let grads = l0.backward().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let h = 1e-5;
    let mut checked = 0;
    for (name, var) in names.iter().filter(|(n, _)| prefixes.iter().any(|p| n.starts_with(p))) {
        let analytic = match grads.get(var.as_tensor()) {
            Some(g) => g.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
            None => panic!("{name}: no gradient at all"),
        };
        let n = var.elem_count();
        // The element with the largest analytic gradient, plus random ones.
        let largest = (0..n).max_by(|&a, &b| analytic[a].abs().total_cmp(&analytic[b].abs())).unwrap();
        let mut idxs = vec![largest];
        idxs.extend((0..per_var).map(|_| rng.random_range(0..n)));
        let mut max_numeric: f64 = 0.0;
        for idx in idxs {
            let x0 = get_elem(var, idx);
            set_elem(var, idx, x0 + h);
            let lp = loss().to_scalar::<f64>().unwrap();
            set_elem(var, idx, x0 - h);
            let lm = loss().to_scalar::<f64>().unwrap();
            set_elem(var, idx, x0);
            let numeric = (lp - lm) / (2.0 * h);
            let a = analytic[idx];
            max_numeric = max_numeric.max(numeric.abs());
            let tol = 1e-7 + 1e-4 * a.abs().max(numeric.abs());
            assert!((a - numeric).abs() <= tol, "{name}[{idx}]: analytic {a:e} vs numeric {numeric:e}");
        }
        assert!(max_numeric > 1e-9, "{name}: gradient too small to test ({max_numeric:e})");
        checked += 1;
    }
    checked
}

fn model_check(cfg: &WorldModelConfig, prefixes: &[&str], expect_at_least: usize) {
    let (model, varmap) = tiny_model(cfg, DType::F64, 5);
    let tokens = random_tokens(cfg, 2, 4, 8);
    let inputs = random_tokens(cfg, 2, 4, 9); // corrupted-looking inputs, clean targets
    let loss = || model.loss_parts(&inputs, &tokens, true).unwrap().loss;
    let checked = check_vars(&varmap, prefixes, 2, &loss);
    assert!(checked >= expect_at_least, "checked only {checked} variables for {prefixes:?}");
}

#[test]
fn grad_embeddings() {
    // phi, v, image tables, [sos], slot, row, col.
    model_check(&grad_cfg(), &["embed."], 7);
}

#[test]
fn grad_temporal_attention() {
    // ln, qkv (w, b), proj (w, b), q_norm, k_norm, relative time bias; both blocks.
    model_check(&grad_cfg(), &["next_frame.0.temporal", "next_frame.0.ln_temporal", "next_frame.1.temporal", "next_frame.0.time_bias", "next_frame.1.time_bias"], 12);
}

#[test]
fn grad_fusion_attention_and_mlp() {
    model_check(&grad_cfg(), &["next_frame.0.fusion", "next_frame.0.ln_fusion", "next_frame.0.mlp", "next_frame.0.ln_mlp", "next_frame.1.fusion", "next_frame.1.mlp"], 16);
}

#[test]
fn grad_internal_frame() {
    model_check(&grad_cfg(), &["internal."], 10);
}

#[test]
fn grad_heads() {
    model_check(&grad_cfg(), &["ln_f", "head_phi", "head_v", "head_image"], 8);
}

#[test]
fn grad_without_balanced_attention() {
    let cfg = WorldModelConfig { balanced_attention: false, ..grad_cfg() };
    model_check(&cfg, &["internal.0.attn", "next_frame.1.fusion"], 8);
}

#[test]
fn pose_and_image_losses_have_gradients() {
    let cfg = grad_cfg();
    let (model, varmap) = tiny_model(&cfg, DType::F64, 5);
    let tokens = random_tokens(&cfg, 2, 3, 8);
    let pose = || model.loss_parts(&tokens, &tokens, true).unwrap().pose_loss;
    assert!(check_vars(&varmap, &["head_phi", "head_v", "embed.sos"], 1, &pose) == 5);
    let image = || model.loss_parts(&tokens, &tokens, true).unwrap().image_loss;
    assert!(check_vars(&varmap, &["head_image", "internal.0.attn.qkv"], 1, &image) == 3);
}

// ---- the fused kernels (ops.rs), each on its own

fn rand_var(shape: &[usize], seed: u64, scale: f64) -> Var {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let data: Vec<f64> = (0..n).map(|_| scale * (rng.random::<f64>() * 2.0 - 1.0)).collect();
    Var::from_tensor(&Tensor::from_vec(data, shape, &candle_core::Device::Cpu).unwrap()).unwrap()
}

/// sum(op(x) * r) for a fixed random r, so every output element matters differently.
fn weighted_sum(y: &Tensor, seed: u64) -> Tensor {
    let r = rand_var(y.dims(), seed, 1.0);
    (y * r.as_tensor()).unwrap().sum_all().unwrap()
}

#[test]
fn grad_fused_layer_norm() {
    let (x, w, b) = (rand_var(&[3, 4, 8], 1, 2.0), rand_var(&[8], 2, 1.0), rand_var(&[8], 3, 1.0));
    let vars = vec![("x".to_string(), x.clone()), ("w".to_string(), w.clone()), ("b".to_string(), b.clone())];
    let loss = || weighted_sum(&crate::ops::layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap(), 9);
    assert_eq!(check_named(&vars, &[""], 6, &loss), 3);
    // Same values as candle's composed LayerNorm.
    let ours = crate::ops::layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
    let theirs = candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
    // candle's eps is an f32, so agreement is to ~1e-10, not to the last bit.
    assert!(super::max_diff(&ours, &theirs) < 1e-9);
}

#[test]
fn grad_fused_rms_norm() {
    let (x, w) = (rand_var(&[2, 3, 5, 8], 4, 2.0), rand_var(&[8], 5, 1.0));
    let vars = vec![("x".to_string(), x.clone()), ("w".to_string(), w.clone())];
    // With the folded attention scale.
    let loss = || weighted_sum(&crate::ops::rms_norm(x.as_tensor(), w.as_tensor(), 1e-5, 0.3).unwrap(), 9);
    assert_eq!(check_named(&vars, &[""], 6, &loss), 2);
    let ours = crate::ops::rms_norm(x.as_tensor(), w.as_tensor(), 1e-5, 0.3).unwrap();
    let theirs = (candle_nn::ops::rms_norm_slow(x.as_tensor(), w.as_tensor(), 1e-5).unwrap() * 0.3).unwrap();
    assert!(super::max_diff(&ours, &theirs) < 1e-9);
}

#[test]
fn grad_fused_softmax_bias() {
    let x = rand_var(&[2, 3, 4, 6], 6, 3.0);
    // Bias shapes of the temporal (H, Lq, Lk), internal (1, Lq, Lk) and fusion (1, 1, Lk)
    // layers; blocked (-inf) logits must get zero weight and zero gradient.
    for (shape, seed) in [([3usize, 4, 6], 10u64), ([1, 4, 6], 11), ([1, 1, 6], 12)] {
        let b = rand_var(&shape, seed, 1.0);
        let n: usize = shape.iter().product();
        let lk = 6;
        let mask: Vec<f64> = (0..n).map(|i| if shape[1] > 1 && i % lk > (i / lk) % shape[1] + 2 { f64::NEG_INFINITY } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, shape.as_slice(), &candle_core::Device::Cpu).unwrap();
        let vars = vec![("x".to_string(), x.clone()), ("b".to_string(), b.clone())];
        let bias = || b.as_tensor().add(&mask).unwrap();
        let y = || crate::ops::softmax_bias(x.as_tensor(), &bias(), true).unwrap();
        let loss = || weighted_sum(&y(), 9);
        assert_eq!(check_named(&vars, &[""], 12, &loss), 2, "bias {shape:?}");
        let theirs = candle_nn::ops::softmax(&x.as_tensor().broadcast_add(&bias()).unwrap(), candle_core::D::Minus1).unwrap();
        assert!(super::max_diff(&y(), &theirs) < 1e-12, "bias {shape:?}");
    }
    let bad = Tensor::zeros((2, 4, 6), DType::F64, &candle_core::Device::Cpu).unwrap();
    assert!(crate::ops::softmax_bias(x.as_tensor(), &bad, false).is_err(), "a bias with 2 heads for 3 must error");
}

#[test]
fn grad_fused_gelu() {
    let x = rand_var(&[4, 7], 7, 3.0);
    let vars = vec![("x".to_string(), x.clone())];
    let loss = || weighted_sum(&crate::ops::gelu_erf(x.as_tensor()).unwrap(), 9);
    assert_eq!(check_named(&vars, &[""], 10, &loss), 1);
    let theirs = x.as_tensor().gelu_erf().unwrap();
    assert!(super::max_diff(&crate::ops::gelu_erf(x.as_tensor()).unwrap(), &theirs) < 1e-12);
}

#[test]
fn grad_fused_cross_entropy() {
    let x = rand_var(&[5, 9], 8, 3.0);
    let t = Tensor::new(&[0u32, 8, 3, 3, 5], &candle_core::Device::Cpu).unwrap();
    let vars = vec![("x".to_string(), x.clone())];
    let loss = || crate::ops::cross_entropy(x.as_tensor(), &t).unwrap();
    assert_eq!(check_named(&vars, &[""], 10, &loss), 1);
    let theirs = candle_nn::loss::cross_entropy(x.as_tensor(), &t).unwrap();
    assert!(super::max_diff(&loss(), &theirs) < 1e-12);
    let bad = Tensor::new(&[0u32, 9, 3, 3, 5], &candle_core::Device::Cpu).unwrap();
    assert!(crate::ops::cross_entropy(x.as_tensor(), &bad).is_err(), "out-of-range target must error");
}

#[test]
fn fast_f32_exp_and_erf_are_accurate() {
    let cpu = candle_core::Device::Cpu;
    let xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.01).collect();
    let x = Tensor::new(xs.as_slice(), &cpu).unwrap();
    // GELU of the f32 kernel against the f64 kernel (exact libm erf).
    let ours = crate::ops::gelu_erf(&x).unwrap().to_dtype(DType::F64).unwrap();
    let exact = crate::ops::gelu_erf(&x.to_dtype(DType::F64).unwrap()).unwrap();
    let d = super::max_diff(&ours, &exact);
    assert!(d < 5e-6, "f32 gelu off by {d}");
    // Softmax rows with very negative and blocked logits: exact zeros where blocked.
    let logits = Tensor::new(&[[[[0f32, -1.0, -90.0, f32::NEG_INFINITY, 5.0, -30.0]]]], &cpu).unwrap();
    let zero_bias = Tensor::zeros((1, 1, 6), DType::F32, &cpu).unwrap();
    let y = crate::ops::softmax_bias(&logits, &zero_bias, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let l64: Vec<f64> = vec![0.0, -1.0, -90.0, f64::NEG_INFINITY, 5.0, -30.0];
    let z: f64 = l64.iter().map(|v| (v - 5.0).exp()).sum();
    for (i, v) in l64.iter().enumerate() {
        let want = (v - 5.0).exp() / z;
        assert!(((y[i] as f64) - want).abs() < 1e-6 * want.max(1e-30) + 1e-12, "softmax[{i}] = {} vs {want}", y[i]);
    }
    assert_eq!(y[3], 0.0, "a blocked key gets exactly zero weight");
}

#[test]
fn grad_gpt2_baseline() {
    let cfg = grad_cfg();
    let varmap = VarMap::new();
    let vb = crate::init::seeded_var_builder(&varmap, 4, DType::F64, &candle_core::Device::Cpu);
    let model = crate::gpt2::Gpt2Baseline::new(&cfg, vb).unwrap();
    let tokens = random_tokens(&cfg, 2, 3, 8);
    let inputs = random_tokens(&cfg, 2, 3, 9);
    let loss = || model.loss_parts(&inputs, &tokens, true).unwrap().loss;
    // embed (phi, v, image, slot, row, col, frame) + 3 blocks x 10 + ln_f 2 + heads 6.
    let checked = check_vars(&varmap, &[""], 1, &loss);
    assert_eq!(checked, 7 + 3 * 10 + 2 + 6);
}
