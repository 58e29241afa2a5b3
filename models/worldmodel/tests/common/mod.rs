//! Shared setup for the integration tests: seeded tiny models and random token batches.
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use dw_worldmodel::{seeded_var_builder, DrivingWorld, Gpt2Baseline, WorldModelConfig};

/// A seeded tiny DrivingWorld.
pub fn tiny() -> (WorldModelConfig, DrivingWorld) {
    let cfg = WorldModelConfig::tiny();
    let varmap = VarMap::new();
    let model = DrivingWorld::new(&cfg, seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu)).unwrap();
    (cfg, model)
}

/// A seeded tiny GPT-2 baseline.
pub fn tiny_gpt2() -> (WorldModelConfig, Gpt2Baseline) {
    let cfg = WorldModelConfig::tiny();
    let varmap = VarMap::new();
    let model = Gpt2Baseline::new(&cfg, seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu)).unwrap();
    (cfg, model)
}

/// Random valid (B, T, S) tokens.
pub fn tokens(cfg: &WorldModelConfig, b: usize, t: usize, seed: u64) -> Tensor {
    dw_worldmodel::bench::random_tokens(cfg, b, t, seed, &Device::Cpu).unwrap()
}

/// Largest absolute difference.
pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}
