//! Variable builders: seeded initialisation into a `VarMap` (reproducible runs, unlike
//! candle's global CPU RNG) and a shape recorder (parameter counts and checkpoint
//! validation without allocating the weights).

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::{var_builder::SimpleBackend, Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::{Arc, Mutex};

/// FNV-1a: a stable per-name seed, so a tensor's init does not depend on build order.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// N(0, 1) samples by Box-Muller (rand 0.9 has no normal distribution without rand_distr).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

struct SeededInit {
    varmap: VarMap,
    seed: u64,
    /// Tests: replace constant inits (norm gains, zero-initialised projections) by random
    /// values, so no gradient check passes trivially through a zero weight.
    randomize_all: bool,
}

impl SimpleBackend for SeededInit {
    fn get(&self, s: Shape, name: &str, init: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.varmap.data().lock().expect("varmap lock poisoned");
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("variable {name}: already created as {:?}, requested {s:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ name_hash(name));
        let n = s.elem_count();
        let values: Vec<f64> = match init {
            Init::Const(c) if self.randomize_all => (0..n).map(|_| c + 0.3 * normal(&mut rng)).collect(),
            Init::Const(c) => vec![c; n],
            Init::Randn { mean, stdev } => (0..n).map(|_| mean + stdev * normal(&mut rng)).collect(),
            Init::Uniform { lo, up } => (0..n).map(|_| lo + (up - lo) * rng.random::<f64>()).collect(),
            Init::Kaiming { .. } => candle_core::bail!("variable {name}: Kaiming init is not used by this crate"),
        };
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let v = Var::from_tensor(&t)?;
        let t = v.as_tensor().clone();
        data.insert(name.to_string(), v);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> Result<Tensor> {
        candle_core::bail!("variable {name}: shape-less lookups are not supported")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().map(|d| d.contains_key(name)).unwrap_or(false)
    }
}

/// A builder that creates every requested variable in `varmap`, initialised from `seed`.
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    let backend = SeededInit { varmap: varmap.clone(), seed, randomize_all: false };
    VarBuilder::from_backend(Box::new(backend), dtype, device.clone())
}

/// Like `seeded_var_builder` but with every constant init randomised (tests only).
#[cfg(test)]
pub(crate) fn random_var_builder(varmap: &VarMap, seed: u64, dtype: DType) -> VarBuilder<'static> {
    let backend = SeededInit { varmap: varmap.clone(), seed, randomize_all: true };
    VarBuilder::from_backend(Box::new(backend), dtype, Device::Cpu)
}

/// Records the name and shape of every variable a model asks for; hands out broadcast
/// zeros, so building even the paper-sized model allocates nothing.
#[derive(Clone, Default)]
pub(crate) struct ShapeRecorder {
    pub shapes: Arc<Mutex<Vec<(String, Shape)>>>,
}

impl SimpleBackend for ShapeRecorder {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.shapes.lock().expect("recorder lock poisoned").push((name.to_string(), s.clone()));
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> Result<Tensor> {
        candle_core::bail!("variable {name}: shape-less lookups are not supported")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        false
    }
}

impl ShapeRecorder {
    pub fn var_builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, Device::Cpu)
    }

    /// The recorded (name, shape) pairs, sorted by name.
    pub fn take(&self) -> Vec<(String, Shape)> {
        let mut v = std::mem::take(&mut *self.shapes.lock().expect("recorder lock poisoned"));
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }
}
