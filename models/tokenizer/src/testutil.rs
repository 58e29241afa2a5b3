//! Finite-difference gradient checks and seeded test tensors (tests only).

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A tensor of N(0, 1) values from a fixed seed, in f64 on the CPU.
pub fn randn(shape: &[usize], seed: u64) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|_| {
            // Box-Muller: rand 0.9 has no normal distribution without rand_distr.
            let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        })
        .collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

/// A trainable variable of N(0, scale^2) values.
pub fn var(shape: &[usize], scale: f64, seed: u64) -> Result<Var> {
    Ok(Var::from_tensor(&(randn(shape, seed)? * scale)?)?)
}

/// sum(y * R) for a fixed random R: a scalar that depends on every output element.
pub fn project(y: &Tensor, seed: u64) -> Result<Tensor> {
    let r = randn(y.dims(), seed)?.to_dtype(y.dtype())?;
    Ok((y * r)?.sum_all()?)
}

/// Compares the backward-pass gradient of the scalar `f()` w.r.t. each var with central
/// differences at up to `samples` random entries per var. All vars must be f64.
pub fn check_grads(name: &str, vars: &[&Var], f: &dyn Fn() -> Result<Tensor>, samples: usize) -> Result<()> {
    check_grads_against(name, vars, f, f, samples)
}

/// Like `check_grads`, but the backward pass runs through `analytic` and the finite
/// differences through `numeric`: for estimators such as straight-through, whose
/// gradient is by design the derivative of a surrogate, not of the forward value.
pub fn check_grads_against(
    name: &str,
    vars: &[&Var],
    analytic: &dyn Fn() -> Result<Tensor>,
    f: &dyn Fn() -> Result<Tensor>,
    samples: usize,
) -> Result<()> {
    let eps = 1e-5;
    let grads = analytic()?.backward()?;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for (vi, v) in vars.iter().enumerate() {
        if v.dtype() != DType::F64 {
            bail!("{name}: gradient checks run in f64, var {vi} is {:?}", v.dtype());
        }
        let analytic: Vec<f64> = match grads.get(v.as_tensor()) {
            Some(g) => g.flatten_all()?.to_vec1()?,
            None => vec![0.0; v.elem_count()],
        };
        let base: Vec<f64> = v.as_tensor().flatten_all()?.to_vec1()?;
        let picks: Vec<usize> = if base.len() <= samples {
            (0..base.len()).collect()
        } else {
            (0..samples).map(|_| rng.random_range(0..base.len())).collect()
        };
        let mut worst = 0f64;
        for &i in &picks {
            let at = |delta: f64| -> Result<f64> {
                let mut p = base.clone();
                p[i] += delta;
                v.set(&Tensor::from_vec(p, v.shape(), &Device::Cpu)?)?;
                Ok(f()?.to_scalar::<f64>()?)
            };
            let numeric = (at(eps)? - at(-eps)?) / (2.0 * eps);
            let err = (numeric - analytic[i]).abs() / (1e-4 + numeric.abs().max(analytic[i].abs()));
            worst = worst.max(err);
            if err > 1e-4 {
                bail!("{name}: var {vi} {:?} entry {i}: backward {} vs finite difference {numeric}", v.dims(), analytic[i]);
            }
        }
        v.set(&Tensor::from_vec(base, v.shape(), &Device::Cpu)?)?;
        if analytic.iter().all(|g| *g == 0.0) {
            bail!("{name}: var {vi} {:?} got an all-zero gradient", v.dims());
        }
        eprintln!("{name}: var {vi} {:?} ok, worst relative error {worst:.1e}", v.dims());
    }
    Ok(())
}

/// All variables of a var map, sorted by name (stable test output).
pub fn vars_of(vm: &candle_nn::VarMap) -> Vec<(String, Var)> {
    let data = vm.data().lock().expect("varmap lock");
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Gradient check of every variable in `vm` plus any extra inputs, `samples` entries each.
pub fn check_module(name: &str, vm: &candle_nn::VarMap, extra: &[&Var], f: &dyn Fn() -> Result<Tensor>, samples: usize) -> Result<()> {
    let vars = vars_of(vm);
    let mut all: Vec<&Var> = extra.to_vec();
    all.extend(vars.iter().map(|(_, v)| v));
    check_grads(name, &all, f, samples)
}
