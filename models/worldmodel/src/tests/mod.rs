//! In-crate tests that need the private blocks: finite-difference gradients, cache
//! equivalence and causality.

mod cached;
mod grad;
mod misc;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::WorldModelConfig;
use crate::init::seeded_var_builder;
use crate::model::DrivingWorld;

/// A seeded tiny model and its variables.
pub(crate) fn tiny_model(cfg: &WorldModelConfig, dtype: DType, seed: u64) -> (DrivingWorld, VarMap) {
    let varmap = VarMap::new();
    let vb = seeded_var_builder(&varmap, seed, dtype, &Device::Cpu);
    let model = DrivingWorld::new(cfg, vb).expect("build tiny model");
    (model, varmap)
}

/// Uniformly random valid (B, T, S) tokens.
pub(crate) fn random_tokens(cfg: &WorldModelConfig, b: usize, t: usize, seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = cfg.frame_tokens();
    let ids: Vec<u32> = (0..b * t * s).map(|i| rng.random_range(0..cfg.slot_vocab(i % s) as u32)).collect();
    Tensor::from_vec(ids, (b, t, s), &Device::Cpu).unwrap()
}

/// Largest absolute difference of two same-shape tensors.
pub(crate) fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}
