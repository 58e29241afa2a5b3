//! Fused CPU kernels with their own backward for the training pass: LayerNorm, RMSNorm,
//! softmax, GELU (erf) and cross-entropy.
//!
//! Why: candle 0.11.1's fused norm/softmax kernels have no backward, and the composed
//! versions cost ~10 elementwise ops each, every one paying for a gradient buffer,
//! an accumulation add and, for broadcasts, a slow leading-dimension reduction. Profiling
//! the small preset showed those, not the matmuls, dominating a training step. Each op
//! here is one pass forward and one pass backward (f32 and f64; finite-difference tests in
//! tests/grad.rs).
//!
//! The forward kernels are also built for AVX2 and picked at run time (`multiversion`): the
//! build targets baseline x86-64, whose SSE2 loops are 4 lanes wide. LLVM neither reorders
//! nor fuses float operations, so both builds give the same bits.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor, WithDType};
use multiversion::multiversion;

/// Float types the kernels support.
pub(crate) trait Real: WithDType {
    fn sqrt(self) -> Self;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn erf(self) -> Self;
}

/// e^x in f32 to ~1e-7 relative error, written without branches or libm calls so the
/// row loops vectorise (libm's expf was a sixth of a prefill). Inputs below -87 (blocked
/// keys are -inf) give exactly 0.
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding 1.5 * 2^23 rounds to an integer held in the low mantissa bits (`f32::round`
    // is a libm call on the baseline x86-64 target and blocks vectorisation).
    const MAGIC: f32 = 12_582_912.0;
    #[allow(clippy::manual_clamp)] // max/min lower to vector min/max; NaN is masked below
    let xc = x.max(-87.0).min(88.0);
    let kf = xc * LOG2E + MAGIC;
    let k = kf - MAGIC;
    let r = xc - k * LN2_HI - k * LN2_LO; // |r| <= ln2 / 2
    // Taylor to r^7: error < 1e-8 on |r| <= 0.35.
    let p = 1.0
        + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0))))));
    let ki = (kf.to_bits() as i32).wrapping_sub(0x4B40_0000); // k as an integer
    let y = p * f32::from_bits(((ki + 127) << 23) as u32);
    let keep = ((x >= -87.0) as u32).wrapping_neg(); // all ones, or zero (also for NaN)
    f32::from_bits(y.to_bits() & keep)
}

/// erf in f32 (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7), branch-free.
#[inline(always)]
fn erf_f32(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = t * (0.254_829_6 + t * (-0.284_496_74 + t * (1.421_413_7 + t * (-1.453_152 + t * 1.061_405_4))));
    let y = 1.0 - poly * exp_f32(-a * a);
    y.copysign(x)
}

impl Real for f32 {
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn exp(self) -> Self {
        exp_f32(self)
    }
    #[inline(always)]
    fn ln(self) -> Self {
        f32::ln(self)
    }
    #[inline(always)]
    fn erf(self) -> Self {
        erf_f32(self)
    }
}

/// Max of a row with 8 independent lanes (a single running max cannot vectorise).
#[inline(always)]
fn row_max<T: Real>(xs: &[T]) -> T {
    let mut lanes = [xs[0]; 8];
    let chunks = xs.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            if c[i] > lanes[i] {
                lanes[i] = c[i];
            }
        }
    }
    let mut m = lanes[0];
    for &v in lanes.iter().chain(rest) {
        if v > m {
            m = v;
        }
    }
    m
}

/// Sum of a row with 8 independent lanes.
#[inline(always)]
fn row_sum<T: Real>(xs: &[T]) -> T {
    let mut lanes = [T::zero(); 8];
    let chunks = xs.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            lanes[i] += c[i];
        }
    }
    let mut s = T::zero();
    for &v in lanes.iter().chain(rest) {
        s += v;
    }
    s
}

// f64 (gradient tests) keeps the exact libm functions.
impl Real for f64 {
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn ln(self) -> Self {
        f64::ln(self)
    }
    fn erf(self) -> Self {
        libm::erf(self)
    }
}

/// The contiguous slice behind a CPU storage + layout.
fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => bail!("fused op needs a contiguous input, got layout {l:?}"),
    }
}

/// Runs `f` on the contiguous data of a CPU tensor.
fn with_data<T: WithDType, R>(t: &Tensor, f: impl FnOnce(&[T]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(slice::<T>(cpu, layout)?),
        _ => bail!("fused ops run on the CPU only"),
    }
}

fn to_tensor<T: WithDType>(data: Vec<T>, shape: &Shape, like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(data, shape.clone(), like.device())
}

/// Dispatches a generic kernel on f32 / f64.
macro_rules! dispatch {
    ($dtype:expr, $name:expr, $f:ident ( $($arg:expr),* )) => {
        match $dtype {
            DType::F32 => $f::<f32>($($arg),*),
            DType::F64 => $f::<f64>($($arg),*),
            other => bail!("{}: unsupported dtype {other:?}", $name),
        }
    };
}

// ---------------------------------------------------------------- LayerNorm

struct LayerNormOp {
    eps: f64,
}

#[inline(always)]
fn ln_stats<T: Real>(row: &[T], eps: f64) -> (T, T) {
    let c = T::from_f64(row.len() as f64);
    let mean = row_sum(row) / c;
    let mut lanes = [T::zero(); 8];
    for (i, &x) in row.iter().enumerate() {
        lanes[i % 8] += (x - mean) * (x - mean);
    }
    let var = row_sum(&lanes);
    let rstd = T::one() / (var / c + T::from_f64(eps)).sqrt();
    (mean, rstd)
}

fn ln_fwd<T: Real>(x: &[T], w: &[T], b: &[T], eps: f64) -> Vec<T> {
    let mut y = vec![T::zero(); x.len()];
    layer_norm_rows(x, w, b, eps, &mut y);
    y
}

fn ln_bwd<T: Real>(x: &Tensor, w: &Tensor, g: &Tensor, eps: f64) -> Result<(Tensor, Tensor, Tensor)> {
    with_data::<T, _>(x, |xs| {
        with_data::<T, _>(w, |ws| {
            with_data::<T, _>(g, |gs| {
                let c = ws.len();
                let inv_c = T::from_f64(1.0 / c as f64);
                let mut dx = vec![T::zero(); xs.len()];
                let mut dw = vec![T::zero(); c];
                let mut db = vec![T::zero(); c];
                let mut xhat = vec![T::zero(); c];
                for ((xr, gr), dr) in xs.chunks_exact(c).zip(gs.chunks_exact(c)).zip(dx.chunks_exact_mut(c)) {
                    let (mean, rstd) = ln_stats(xr, eps);
                    let (mut m1, mut m2) = (T::zero(), T::zero());
                    for i in 0..c {
                        xhat[i] = (xr[i] - mean) * rstd;
                        let gw = gr[i] * ws[i];
                        m1 += gw;
                        m2 += gw * xhat[i];
                        dw[i] += gr[i] * xhat[i];
                        db[i] += gr[i];
                    }
                    m1 *= inv_c;
                    m2 *= inv_c;
                    for i in 0..c {
                        dr[i] = rstd * (gr[i] * ws[i] - m1 - xhat[i] * m2);
                    }
                }
                Ok((to_tensor(dx, x.shape(), x)?, to_tensor(dw, w.shape(), w)?, to_tensor(db, w.shape(), w)?))
            })
        })
    })
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "dw-layer-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout, eps: f64) -> Result<CpuStorage> {
            let y = ln_fwd(slice::<T>(s1, l1)?, slice::<T>(s2, l2)?, slice::<T>(s3, l3)?, eps);
            Ok(T::to_cpu_storage_owned(y))
        }
        let out = dispatch!(s1.dtype(), self.name(), run(s1, l1, s2, l2, s3, l3, self.eps))?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = dispatch!(x.dtype(), self.name(), ln_bwd(x, w, g, self.eps))?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// LayerNorm over the last dimension with weight and bias, differentiable.
pub(crate) fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let c = x.dim(candle_core::D::Minus1)?;
    if w.dims() != [c] || b.dims() != [c] {
        bail!("layer_norm: x {:?} vs weight {:?} / bias {:?}", x.shape(), w.shape(), b.shape());
    }
    x.contiguous()?.apply_op3_arc(&w.contiguous()?, &b.contiguous()?, std::sync::Arc::new(Box::new(LayerNormOp { eps })))
}

// ---------------------------------------------------------------- RMSNorm

struct RmsNormOp {
    eps: f64,
    /// Output multiplier (the attention's 1/sqrt(D), folded into the q norm).
    scale: f64,
}

#[inline(always)]
fn rms_rstd<T: Real>(row: &[T], eps: f64) -> T {
    let mut lanes = [T::zero(); 8];
    for (i, &x) in row.iter().enumerate() {
        lanes[i % 8] += x * x;
    }
    let ms = row_sum(&lanes);
    T::one() / (ms / T::from_f64(row.len() as f64) + T::from_f64(eps)).sqrt()
}

fn rms_fwd<T: Real>(x: &[T], w: &[T], eps: f64, scale: f64) -> Vec<T> {
    let mut y = x.to_vec();
    rms_norm_rows(&mut y, w, eps, T::from_f64(scale));
    y
}

fn rms_bwd<T: Real>(x: &Tensor, w: &Tensor, g: &Tensor, eps: f64, scale: f64) -> Result<(Tensor, Tensor)> {
    with_data::<T, _>(x, |xs| {
        with_data::<T, _>(w, |ws| {
            with_data::<T, _>(g, |gs| {
                let c = ws.len();
                let inv_c = T::from_f64(1.0 / c as f64);
                let k = T::from_f64(scale);
                let mut dx = vec![T::zero(); xs.len()];
                let mut dw = vec![T::zero(); c];
                for ((xr, gr), dr) in xs.chunks_exact(c).zip(gs.chunks_exact(c)).zip(dx.chunks_exact_mut(c)) {
                    let rstd = rms_rstd(xr, eps);
                    let mut m2 = T::zero();
                    for i in 0..c {
                        let xhat = xr[i] * rstd;
                        m2 += gr[i] * ws[i] * xhat;
                        dw[i] += gr[i] * xhat * k;
                    }
                    m2 *= inv_c;
                    for i in 0..c {
                        dr[i] = k * rstd * (gr[i] * ws[i] - xr[i] * rstd * m2);
                    }
                }
                Ok((to_tensor(dx, x.shape(), x)?, to_tensor(dw, w.shape(), w)?))
            })
        })
    })
}

impl CustomOp2 for RmsNormOp {
    fn name(&self) -> &'static str {
        "dw-rms-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, eps: f64, scale: f64) -> Result<CpuStorage> {
            Ok(T::to_cpu_storage_owned(rms_fwd(slice::<T>(s1, l1)?, slice::<T>(s2, l2)?, eps, scale)))
        }
        let out = dispatch!(s1.dtype(), self.name(), run(s1, l1, s2, l2, self.eps, self.scale))?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = dispatch!(x.dtype(), self.name(), rms_bwd(x, w, g, self.eps, self.scale))?;
        Ok((Some(dx), Some(dw)))
    }
}

/// RMSNorm over the last dimension with a weight, times `scale`, differentiable.
pub(crate) fn rms_norm(x: &Tensor, w: &Tensor, eps: f64, scale: f64) -> Result<Tensor> {
    let c = x.dim(candle_core::D::Minus1)?;
    if w.dims() != [c] {
        bail!("rms_norm: x {:?} vs weight {:?}", x.shape(), w.shape());
    }
    x.contiguous()?.apply_op2_arc(&w.contiguous()?, std::sync::Arc::new(Box::new(RmsNormOp { eps, scale })))
}

// ---------------------------------------------------------------- softmax(x + bias)

/// softmax(logits + bias) over the last dim. logits: (N, H, Lq, Lk); bias: (Hb, Lqb, Lk)
/// with Hb in {1, H} and Lqb in {1, Lq}, broadcast over the rest. Blocked keys are -inf.
struct SoftmaxBiasOp {
    /// Return a bias gradient (the bias is a learned parameter).
    bias_grad: bool,
}

/// Index of the bias row for logits row `r` of a (N, H, Lq) grid.
#[derive(Clone, Copy)]
struct BiasRows {
    h: usize,
    lq: usize,
    hb: usize,
    lqb: usize,
}

impl BiasRows {
    fn new(logits: &[usize], bias: &[usize]) -> Result<Self> {
        match (logits, bias) {
            (&[_n, h, lq, lk], &[hb, lqb, lkb]) if (hb == 1 || hb == h) && (lqb == 1 || lqb == lq) && lkb == lk => {
                Ok(Self { h, lq, hb, lqb })
            }
            _ => bail!("softmax_bias: logits {logits:?} cannot take a bias of shape {bias:?}"),
        }
    }

    fn row(&self, r: usize) -> usize {
        let q = r % self.lq;
        let h = (r / self.lq) % self.h;
        (if self.hb == 1 { 0 } else { h }) * self.lqb + if self.lqb == 1 { 0 } else { q }
    }
}

#[multiversion(targets("x86_64+avx2"))]
fn softmax_bias_rows<T: Real>(x: &[T], bias: &[T], rows: BiasRows, c: usize) -> Vec<T> {
    let mut y = vec![T::zero(); x.len()];
    for (r, (xr, yr)) in x.chunks_exact(c).zip(y.chunks_exact_mut(c)).enumerate() {
        let br = &bias[rows.row(r) * c..(rows.row(r) + 1) * c];
        for ((v, &a), &b) in yr.iter_mut().zip(xr).zip(br) {
            *v = a + b;
        }
        let max = row_max(yr);
        for v in yr.iter_mut() {
            *v = (*v - max).exp();
        }
        let inv = T::one() / row_sum(yr);
        for v in yr.iter_mut() {
            *v *= inv;
        }
    }
    y
}

fn softmax_bias_bwd<T: Real>(y: &Tensor, bias: &Tensor, g: &Tensor, bias_grad: bool) -> Result<(Tensor, Option<Tensor>)> {
    let c = y.dim(candle_core::D::Minus1)?;
    let rows = BiasRows::new(y.dims(), bias.dims())?;
    with_data::<T, _>(y, |ys| {
        with_data::<T, _>(g, |gs| {
            let mut dx = vec![T::zero(); ys.len()];
            let mut db = if bias_grad { vec![T::zero(); bias.elem_count()] } else { Vec::new() };
            for (r, ((yr, gr), dr)) in ys.chunks_exact(c).zip(gs.chunks_exact(c)).zip(dx.chunks_exact_mut(c)).enumerate() {
                let mut dot = T::zero();
                for i in 0..c {
                    dot += yr[i] * gr[i];
                }
                for i in 0..c {
                    dr[i] = yr[i] * (gr[i] - dot);
                }
                if bias_grad {
                    let at = rows.row(r) * c;
                    for i in 0..c {
                        db[at + i] += dr[i];
                    }
                }
            }
            let db = if bias_grad { Some(to_tensor(db, bias.shape(), bias)?) } else { None };
            Ok((to_tensor(dx, y.shape(), y)?, db))
        })
    })
}

impl CustomOp2 for SoftmaxBiasOp {
    fn name(&self) -> &'static str {
        "dw-softmax-bias"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<CpuStorage> {
            let rows = BiasRows::new(l1.dims(), l2.dims())?;
            let c = l1.dims()[3];
            Ok(T::to_cpu_storage_owned(softmax_bias_rows(slice::<T>(s1, l1)?, slice::<T>(s2, l2)?, rows, c)))
        }
        let out = dispatch!(s1.dtype(), self.name(), run(s1, l1, s2, l2))?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, bias: &Tensor, res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, db) = dispatch!(res.dtype(), self.name(), softmax_bias_bwd(res, bias, g, self.bias_grad))?;
        Ok((Some(dx), db))
    }
}

/// softmax(logits + bias) over the last dim, differentiable in the logits and, with
/// `bias_grad`, in the bias. logits: (N, H, Lq, Lk); bias: (Hb, Lqb, Lk), Hb in {1, H},
/// Lqb in {1, Lq}.
pub(crate) fn softmax_bias(logits: &Tensor, bias: &Tensor, bias_grad: bool) -> Result<Tensor> {
    BiasRows::new(logits.dims(), bias.dims())?;
    logits.contiguous()?.apply_op2_arc(&bias.contiguous()?, std::sync::Arc::new(Box::new(SoftmaxBiasOp { bias_grad })))
}

// ---------------------------------------------------------------- GELU (erf)

struct GeluOp;

const FRAC_1_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi)
const INV_SQRT_2PI: f64 = 0.398_942_280_401_432_7;

fn gelu_fwd<T: Real>(xs: &[T]) -> Vec<T> {
    let mut y = xs.to_vec();
    gelu_in_place(&mut y);
    y
}

fn gelu_bwd<T: Real>(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    with_data::<T, _>(x, |xs| {
        with_data::<T, _>(g, |gs| {
            let (half, k, inv) = (T::from_f64(0.5), T::from_f64(FRAC_1_SQRT_2), T::from_f64(INV_SQRT_2PI));
            let dx: Vec<T> = xs
                .iter()
                .zip(gs)
                .map(|(&x, &g)| {
                    let cdf = half * (T::one() + (x * k).erf());
                    let pdf = inv * (T::zero() - half * x * x).exp();
                    g * (cdf + x * pdf)
                })
                .collect();
            to_tensor(dx, x.shape(), x)
        })
    })
}

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "dw-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(s: &CpuStorage, l: &Layout) -> Result<CpuStorage> {
            Ok(T::to_cpu_storage_owned(gelu_fwd(slice::<T>(s, l)?)))
        }
        let out = dispatch!(s.dtype(), self.name(), run(s, l))?;
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(dispatch!(x.dtype(), self.name(), gelu_bwd(x, g))?))
    }
}

/// GELU with the erf form, differentiable (f32 uses a 1.5e-7-accurate erf).
pub(crate) fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1_arc(std::sync::Arc::new(Box::new(GeluOp)))
}

// ---------------------------------------------------------------- cross-entropy

struct CrossEntropyOp;

/// log-sum-exp of a row; `scratch` is reused between rows.
fn lse<T: Real>(row: &[T], scratch: &mut Vec<T>) -> T {
    let max = row_max(row);
    scratch.clear();
    scratch.extend(row.iter().map(|&v| (v - max).exp()));
    max + row_sum(scratch).ln()
}

fn ce_bwd<T: Real>(logits: &Tensor, targets: &Tensor, g: &Tensor) -> Result<Tensor> {
    let (m, v) = logits.dims2()?;
    let targets = targets.to_vec1::<u32>()?;
    with_data::<T, _>(logits, |xs| {
        with_data::<T, _>(g, |gs| {
            let mut dx = vec![T::zero(); m * v];
            let mut scratch = Vec::with_capacity(v);
            for (r, (xr, dr)) in xs.chunks_exact(v).zip(dx.chunks_exact_mut(v)).enumerate() {
                let l = lse(xr, &mut scratch);
                for i in 0..v {
                    dr[i] = gs[r] * (xr[i] - l).exp();
                }
                dr[targets[r] as usize] -= gs[r];
            }
            to_tensor(dx, logits.shape(), logits)
        })
    })
}

impl CustomOp2 for CrossEntropyOp {
    fn name(&self) -> &'static str {
        "dw-cross-entropy"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<CpuStorage> {
            let v = l1.dims()[1];
            let xs = slice::<T>(s1, l1)?;
            let ts = slice::<u32>(s2, l2)?;
            let mut out = Vec::with_capacity(ts.len());
            let mut scratch = Vec::with_capacity(v);
            for (xr, &t) in xs.chunks_exact(v).zip(ts) {
                if t as usize >= v {
                    bail!("cross_entropy: target {t} out of range for {v} classes");
                }
                out.push(lse(xr, &mut scratch) - xr[t as usize]);
            }
            Ok(T::to_cpu_storage_owned(out))
        }
        let out = dispatch!(s1.dtype(), self.name(), run(s1, l1, s2, l2))?;
        Ok((out, Shape::from(l1.dims()[0])))
    }

    fn bwd(&self, logits: &Tensor, targets: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = dispatch!(logits.dtype(), self.name(), ce_bwd(logits, targets, g))?;
        Ok((Some(dx), None))
    }
}

/// Mean cross-entropy of (M, V) logits against (M,) u32 targets, differentiable in the logits.
pub(crate) fn cross_entropy(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let (m, _v) = logits.dims2()?;
    if targets.dims() != [m] || targets.dtype() != DType::U32 {
        bail!("cross_entropy: logits {:?} need (M,) u32 targets, got {:?} {:?}", logits.shape(), targets.shape(), targets.dtype());
    }
    logits.contiguous()?.apply_op2_arc(&targets.contiguous()?, std::sync::Arc::new(Box::new(CrossEntropyOp)))?.mean_all()
}

// ---------------------------------------------------------------- row kernels into given buffers
// The forward passes above, and the internal-frame token loop (`fast_internal`), which runs
// on preallocated buffers.

/// LayerNorm of each `w.len()`-wide row of `x` into `y`.
#[multiversion(targets("x86_64+avx2"))]
pub(crate) fn layer_norm_rows<T: Real>(x: &[T], w: &[T], b: &[T], eps: f64, y: &mut [T]) {
    let c = w.len();
    for (xr, yr) in x.chunks_exact(c).zip(y.chunks_exact_mut(c)) {
        let (mean, rstd) = ln_stats(xr, eps);
        for i in 0..c {
            yr[i] = (xr[i] - mean) * rstd * w[i] + b[i];
        }
    }
}

/// RMSNorm of each `w.len()`-wide row of `x` in place, times `scale`.
#[multiversion(targets("x86_64+avx2"))]
pub(crate) fn rms_norm_rows<T: Real>(x: &mut [T], w: &[T], eps: f64, scale: T) {
    let c = w.len();
    for xr in x.chunks_exact_mut(c) {
        let rstd = rms_rstd(xr, eps) * scale;
        for i in 0..c {
            xr[i] = xr[i] * rstd * w[i];
        }
    }
}

/// GELU (erf form) in place: the function of [`gelu_erf`].
#[multiversion(targets("x86_64+avx2"))]
pub(crate) fn gelu_in_place<T: Real>(xs: &mut [T]) {
    let (half, k) = (T::from_f64(0.5), T::from_f64(FRAC_1_SQRT_2));
    // A plain loop, not map-collect: std's collect loop is not built for AVX2, and it could
    // not inline an AVX2 closure.
    for x in xs.iter_mut() {
        *x = half * *x * (T::one() + (*x * k).erf());
    }
}

/// sum_i a_i b_i, in 8 lanes so it vectorises.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            lanes[i] += x[i] * y[i];
        }
    }
    row_sum(&lanes) + tail
}

/// One query's attention over the keys cached so far: `y = softmax(K q + bias) V`, with
/// `k` and `v` (len, D) row-major, `bias` and `scores` of length len (q is pre-scaled).
#[multiversion(targets("x86_64+avx2"))]
pub(crate) fn attend_cached(q: &[f32], k: &[f32], v: &[f32], bias: &[f32], scores: &mut [f32], y: &mut [f32]) {
    let d = q.len();
    for ((s, kr), &b) in scores.iter_mut().zip(k.chunks_exact(d)).zip(bias) {
        *s = dot(q, kr) + b;
    }
    let max = row_max(scores);
    for s in scores.iter_mut() {
        *s = exp_f32(*s - max);
    }
    let inv = 1.0 / row_sum(scores);
    y.fill(0.0);
    for (&w, vr) in scores.iter().zip(v.chunks_exact(d)) {
        let w = w * inv;
        for (o, &u) in y.iter_mut().zip(vr) {
            *o += w * u;
        }
    }
}
