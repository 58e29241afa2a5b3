//! CPU kernels with hand-written backward passes, where candle 0.11.1 is too slow or
//! wrong for training on a 2-core machine (one measurement each, [8, 32, 64, 128] f32,
//! fwd+bwd, AVX-512, shared machine):
//! - conv2d + bias as tiled im2col + gemm, the input gradient as gemm + col2im: 80 ms vs
//!   432 ms for candle, whose input gradient is a direct-loop conv_transpose2d;
//! - group norm fused with SiLU: 39 ms vs 197 ms for candle's chain of element-wise ops;
//! - nearest 2x upsampling: candle's upsample_nearest2d overwrites accumulated gradients.
//!
//! All fall back to candle's own ops on other devices and dtypes (f32/f64 on CPU only), so
//! CUDA/Metal users still get a working, if slower, model. Each kernel is checked against
//! finite differences and against candle in the tests at the bottom.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use multiversion::multiversion;
use rayon::prelude::*;

/// Geometry of a square-kernel convolution with possibly asymmetric zero padding
/// (VQGAN's downsampler pads by (0, 1) before a stride-2 conv).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    pub k: usize,
    pub stride: usize,
    pub pad_lo: usize,
    pub pad_hi: usize,
}

impl ConvSpec {
    /// A `k`x`k` "same" convolution with stride 1 (odd `k`).
    pub fn same(k: usize) -> Self {
        Self { k, stride: 1, pad_lo: k / 2, pad_hi: k / 2 }
    }
}

/// Conv2d of `x` (N, C_in, H, W) with `w` (C_out, C_in, k, k) plus bias `b` (C_out).
/// 3x3 "same" convs compute their output as Winograd F(2x2, 3x3) (`winograd.rs`): 16
/// multiplies per 2x2 output tile and channel pair instead of 36. Their gradients are
/// im2col's either way (they read the inputs and the output's gradient, not the output).
pub fn conv2d(x: &Tensor, w: &Tensor, b: &Tensor, spec: ConvSpec) -> Result<Tensor> {
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        let winograd = spec == ConvSpec::same(3) && x.dim(1)? >= crate::winograd::MIN_CHANNELS && crate::winograd::enabled();
        return x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, Conv2dIm2col { spec, winograd });
    }
    let y = if spec.pad_lo == spec.pad_hi {
        x.conv2d(w, spec.pad_lo, spec.stride, 1, 1)?
    } else {
        let x = x
            .pad_with_zeros(2, spec.pad_lo, spec.pad_hi)?
            .pad_with_zeros(3, spec.pad_lo, spec.pad_hi)?;
        x.conv2d(w, 0, spec.stride, 1, 1)?
    };
    y.broadcast_add(&b.reshape((1, (), 1, 1))?)
}

/// Nearest-neighbour 2x upsampling (N, C, H, W) -> (N, C, 2H, 2W). candle's
/// upsample_nearest2d overwrites accumulated gradients instead of adding (candle-notes),
/// and the broadcast-reshape formulation is correct but ~5x slower than this kernel.
pub fn upsample2x(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        return x.contiguous()?.apply_op1(Upsample2x);
    }
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h, 1, w, 1))?.broadcast_as((n, c, h, 2, w, 2))?.reshape((n, c, 2 * h, 2 * w))
}

/// Element types the kernels run in: f32 for training, f64 for gradient checks.
pub(crate) trait Elem:
    Copy
    + Send
    + Sync
    + 'static
    + std::ops::AddAssign
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
{
    const ZERO: Self;
    const ONE: Self;
    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
}

macro_rules! impl_elem {
    ($t:ty, $exp:expr) => {
        impl Elem for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn exp(self) -> Self {
                $exp(self)
            }
        }
    };
}
impl_elem!(f32, exp_f32);
impl_elem!(f64, f64::exp);

/// e^x in f32 without a libm call, so the SiLU loops vectorize: x = (n + f) ln 2 with n
/// rounded to nearest, 2^f by its degree-6 Taylor polynomial on |f| <= 1/2 (relative
/// error ~2e-7 plus ~1e-7 |x| from rounding x log2(e); ample inside a sigmoid), 2^n
/// through the exponent bits.
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting rounds to an integer
    let t = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
    let n = (t + ROUND) - ROUND;
    let f = (t - n) * std::f32::consts::LN_2;
    let p = 1.0 + f * (1.0 + f * (0.5 + f * (1.0 / 6.0 + f * (1.0 / 24.0 + f * (1.0 / 120.0 + f * (1.0 / 720.0))))));
    // n's integer sits in the low mantissa bits of t + ROUND; reading it from there instead
    // of `n as i32` (a saturating cast, scalar code) keeps the loop vectorized.
    let n_int = (t + ROUND).to_bits().wrapping_sub(ROUND.to_bits());
    f32::from_bits(n_int.wrapping_add(127) << 23) * p
}

/// A row-major (or transposed, through the strides) matrix view for `gemm_into`.
pub(crate) struct MatRef<'a, T> {
    pub data: &'a [T],
    pub rs: usize,
    pub cs: usize,
}

/// dst (m, n) [+]= lhs (m, k) * rhs (k, n); dst is row-major with row stride `dst_rs`.
pub(crate) fn gemm_into<T: Elem>(
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    dst_rs: usize,
    lhs: MatRef<T>,
    rhs: MatRef<T>,
    accumulate: bool,
    par: Parallelism,
) {
    if m == 0 || n == 0 {
        return;
    }
    // The bounds gemm will touch; checked here so the unsafe call below cannot go out of range.
    assert!((m - 1) * dst_rs + n <= dst.len(), "gemm dst out of range");
    if k > 0 {
        assert!((m - 1) * lhs.rs + (k - 1) * lhs.cs < lhs.data.len(), "gemm lhs out of range");
        assert!((k - 1) * rhs.rs + (n - 1) * rhs.cs < rhs.data.len(), "gemm rhs out of range");
    }
    // SAFETY: all three matrices are in bounds (asserted above) and dst does not alias them.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            par,
        )
    }
}

/// Frames go to rayon threads one each when there are enough of them; otherwise gemm
/// threads inside each product (small gemms lose to thread overhead, see candle-notes).
fn split_frames(n: usize) -> (bool, Parallelism) {
    let threads = rayon::current_num_threads();
    if threads > 1 && n >= threads {
        (true, Parallelism::None)
    } else if threads > 1 {
        (false, Parallelism::Rayon(threads))
    } else {
        (false, Parallelism::None)
    }
}

#[derive(Debug, Clone, Copy)]
struct Geom {
    n: usize,
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    spec: ConvSpec,
}

impl Geom {
    fn new(spec: ConvSpec, (n, c_in, h, w): (usize, usize, usize, usize), c_out: usize) -> Result<Self> {
        let (hp, wp) = (h + spec.pad_lo + spec.pad_hi, w + spec.pad_lo + spec.pad_hi);
        if spec.stride == 0 || spec.k == 0 || hp < spec.k || wp < spec.k {
            bail!("conv2d: input {h}x{w} padded by {spec:?} is smaller than the kernel");
        }
        let oh = (hp - spec.k) / spec.stride + 1;
        let ow = (wp - spec.k) / spec.stride + 1;
        Ok(Self { n, c_in, c_out, h, w, oh, ow, spec })
    }
    fn ckk(&self) -> usize {
        self.c_in * self.spec.k * self.spec.k
    }
    fn hw(&self) -> usize {
        self.h * self.w
    }
    fn ohw(&self) -> usize {
        self.oh * self.ow
    }
    /// A 1x1 stride-1 unpadded conv needs no im2col: the input frame is the column matrix.
    fn pointwise(&self) -> bool {
        self.spec.k == 1 && self.spec.stride == 1 && self.spec.pad_lo == 0 && self.spec.pad_hi == 0
    }
    /// For output row `oy` and kernel row `ky`, the input row, if inside the image.
    fn in_row(&self, oy: usize, ky: usize) -> Option<usize> {
        (oy * self.spec.stride + ky).checked_sub(self.spec.pad_lo).filter(|&iy| iy < self.h)
    }
    /// For kernel column `kx`: the output columns [lo, hi) that read inside the image
    /// (possibly empty), and the input column read by `lo`; the next ones follow `stride`
    /// apart (output column ox reads input column ox * stride + kx - pad_lo).
    fn valid_cols(&self, kx: usize) -> (usize, usize, usize) {
        let s = self.spec.stride;
        let lo = self.spec.pad_lo.saturating_sub(kx).div_ceil(s).min(self.ow);
        let hi = (self.w + self.spec.pad_lo).saturating_sub(kx).div_ceil(s).min(self.ow).max(lo);
        (lo, hi, (lo * s + kx).saturating_sub(self.spec.pad_lo))
    }
}

/// Output rows per im2col tile: the column tile (C_in*k*k, rows*OW) stays near 1 MiB, so
/// it is written and read by the gemm while still in L2.
fn tile_rows(g: &Geom) -> usize {
    const TILE_ELEMS: usize = 1 << 18;
    (TILE_ELEMS / (g.ckk() * g.ow).max(1)).clamp(1, g.oh)
}

/// The column tile (C_in*k*k, (oy1-oy0)*OW) of output rows [oy0, oy1) from one input
/// frame x (C_in, H, W); row index (c, ky, kx).
fn im2col<T: Elem>(g: &Geom, x: &[T], col: &mut [T], (oy0, oy1): (usize, usize)) {
    let (k, s, ow) = (g.spec.k, g.spec.stride, g.ow);
    let tn = (oy1 - oy0) * ow;
    for ci in 0..g.c_in {
        let plane = &x[ci * g.hw()..(ci + 1) * g.hw()];
        for ky in 0..k {
            for kx in 0..k {
                let row = &mut col[((ci * k + ky) * k + kx) * tn..][..tn];
                let (lo, hi, src0) = g.valid_cols(kx);
                for oy in oy0..oy1 {
                    let dst = &mut row[(oy - oy0) * ow..(oy - oy0 + 1) * ow];
                    let Some(iy) = g.in_row(oy, ky) else {
                        dst.fill(T::ZERO);
                        continue;
                    };
                    let src = &plane[iy * g.w..(iy + 1) * g.w];
                    dst[..lo].fill(T::ZERO);
                    dst[hi..].fill(T::ZERO);
                    // hi == lo: no output column of this kernel offset reads inside the image.
                    if hi > lo && s == 1 {
                        dst[lo..hi].copy_from_slice(&src[src0..src0 + hi - lo]);
                    } else if hi > lo {
                        for (d, &v) in dst[lo..hi].iter_mut().zip(src[src0..].iter().step_by(s)) {
                            *d = v;
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of `im2col`: scatter-add a column tile into gx (C_in, H, W).
fn col2im<T: Elem>(g: &Geom, col: &[T], gx: &mut [T], (oy0, oy1): (usize, usize)) {
    let (k, s, ow) = (g.spec.k, g.spec.stride, g.ow);
    let tn = (oy1 - oy0) * ow;
    for ci in 0..g.c_in {
        let plane = &mut gx[ci * g.hw()..(ci + 1) * g.hw()];
        for ky in 0..k {
            for kx in 0..k {
                let row = &col[((ci * k + ky) * k + kx) * tn..][..tn];
                let (lo, hi, src0) = g.valid_cols(kx);
                for oy in oy0..oy1 {
                    let Some(iy) = g.in_row(oy, ky) else { continue };
                    let src = &row[(oy - oy0) * ow..(oy - oy0 + 1) * ow];
                    let dst = &mut plane[iy * g.w..(iy + 1) * g.w];
                    if hi > lo && s == 1 {
                        for (d, &v) in dst[src0..src0 + hi - lo].iter_mut().zip(&src[lo..hi]) {
                            *d += v;
                        }
                    } else if hi > lo {
                        for (d, &v) in dst[src0..].iter_mut().step_by(s).zip(&src[lo..hi]) {
                            *d += v;
                        }
                    }
                }
            }
        }
    }
}

/// Output row ranges [oy0, oy1) of the im2col tiles of a frame.
fn tiles(g: &Geom) -> impl Iterator<Item = (usize, usize)> {
    let (rows, oh) = (tile_rows(g), g.oh);
    (0..oh.div_ceil(rows)).map(move |i| (i * rows, ((i + 1) * rows).min(oh)))
}

/// y (N, C_out, OH*OW): per frame y_f = b + W (C_out, C_in*k*k) * col_f, tile by tile.
fn conv_fwd<T: Elem>(g: &Geom, x: &[T], w: &[T], b: &[T]) -> Vec<T> {
    let (ckk, ohw, fx) = (g.ckk(), g.ohw(), g.c_in * g.hw());
    let mut y = vec![T::ZERO; g.n * g.c_out * ohw];
    let (par_frames, par) = split_frames(g.n);
    let frame = |(f, yf): (usize, &mut [T])| {
        for (row, &bv) in yf.chunks_mut(ohw).zip(b) {
            row.fill(bv);
        }
        let xf = &x[f * fx..(f + 1) * fx];
        let lhs = || MatRef { data: w, rs: ckk, cs: 1 };
        if g.pointwise() {
            let rhs = MatRef { data: xf, rs: ohw, cs: 1 };
            gemm_into((g.c_out, ohw, ckk), yf, ohw, lhs(), rhs, true, par);
            return;
        }
        let mut col = vec![T::ZERO; ckk * tile_rows(g) * g.ow];
        for (oy0, oy1) in tiles(g) {
            let tn = (oy1 - oy0) * g.ow;
            im2col(g, xf, &mut col, (oy0, oy1));
            let rhs = MatRef { data: &col[..ckk * tn], rs: tn, cs: 1 };
            gemm_into((g.c_out, tn, ckk), &mut yf[oy0 * g.ow..], ohw, lhs(), rhs, true, par);
        }
    };
    if par_frames {
        y.par_chunks_mut(g.c_out * ohw).enumerate().for_each(frame);
    } else {
        y.chunks_mut(g.c_out * ohw).enumerate().for_each(frame);
    }
    y
}

/// gx (N, C_in, H, W): per frame and tile, col2im(W^T * gy_tile).
fn conv_bwd_input<T: Elem>(g: &Geom, gy: &[T], w: &[T]) -> Vec<T> {
    let (ckk, ohw, fx) = (g.ckk(), g.ohw(), g.c_in * g.hw());
    let mut gx = vec![T::ZERO; g.n * fx];
    let (par_frames, par) = split_frames(g.n);
    let frame = |(f, gxf): (usize, &mut [T])| {
        let gyf = &gy[f * g.c_out * ohw..(f + 1) * g.c_out * ohw];
        let lhs = || MatRef { data: w, rs: 1, cs: ckk };
        if g.pointwise() {
            let rhs = MatRef { data: gyf, rs: ohw, cs: 1 };
            gemm_into((ckk, ohw, g.c_out), gxf, ohw, lhs(), rhs, false, par);
            return;
        }
        let mut gcol = vec![T::ZERO; ckk * tile_rows(g) * g.ow];
        for (oy0, oy1) in tiles(g) {
            let tn = (oy1 - oy0) * g.ow;
            let rhs = MatRef { data: &gyf[oy0 * g.ow..], rs: ohw, cs: 1 };
            gemm_into((ckk, tn, g.c_out), &mut gcol, tn, lhs(), rhs, false, par);
            col2im(g, &gcol[..ckk * tn], gxf, (oy0, oy1));
        }
    };
    if par_frames {
        gx.par_chunks_mut(fx).enumerate().for_each(frame);
    } else {
        gx.chunks_mut(fx).enumerate().for_each(frame);
    }
    gx
}

/// Packed [gw (C_out, C_in*k*k) | gb (C_out)]: sums over frames of gy_f * col_f^T and of gy_f.
fn conv_bwd_weight<T: Elem>(g: &Geom, x: &[T], gy: &[T]) -> Vec<T> {
    let (ckk, ohw, fx) = (g.ckk(), g.ohw(), g.c_in * g.hw());
    let (par_frames, par) = split_frames(g.n);
    let frame = |mut acc: Vec<T>, f: usize| {
        let xf = &x[f * fx..(f + 1) * fx];
        let gyf = &gy[f * g.c_out * ohw..(f + 1) * g.c_out * ohw];
        let (gw, gb) = acc.split_at_mut(g.c_out * ckk);
        for (b, row) in gb.iter_mut().zip(gyf.chunks(ohw)) {
            *b += T::from_f64(row.iter().map(|v| v.to_f64()).sum::<f64>());
        }
        if g.pointwise() {
            let lhs = MatRef { data: gyf, rs: ohw, cs: 1 };
            let rhs = MatRef { data: xf, rs: 1, cs: ohw };
            gemm_into((g.c_out, ckk, ohw), gw, ckk, lhs, rhs, true, par);
            return acc;
        }
        let mut col = vec![T::ZERO; ckk * tile_rows(g) * g.ow];
        for (oy0, oy1) in tiles(g) {
            let tn = (oy1 - oy0) * g.ow;
            im2col(g, xf, &mut col, (oy0, oy1));
            let lhs = MatRef { data: &gyf[oy0 * g.ow..], rs: ohw, cs: 1 };
            let rhs = MatRef { data: &col[..ckk * tn], rs: 1, cs: tn };
            gemm_into((g.c_out, ckk, tn), gw, ckk, lhs, rhs, true, par);
        }
        acc
    };
    let zeros = || vec![T::ZERO; g.c_out * (ckk + 1)];
    if !par_frames {
        return (0..g.n).fold(zeros(), frame);
    }
    // Fixed frame chunks, summed in order: the result does not depend on rayon's work
    // stealing, so training runs (and resumed runs) are bit-for-bit reproducible.
    let chunks = rayon::current_num_threads().min(g.n);
    let parts: Vec<Vec<T>> = (0..chunks)
        .into_par_iter()
        .map(|c| (c * g.n / chunks..(c + 1) * g.n / chunks).fold(zeros(), frame))
        .collect();
    let mut parts = parts.into_iter();
    let mut acc = parts.next().unwrap_or_else(zeros);
    for p in parts {
        acc.iter_mut().zip(p).for_each(|(a, b)| *a += b);
    }
    acc
}

/// The contiguous data of a storage, or an error if the layout is strided.
fn slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    if !l.is_contiguous() {
        bail!("custom op expects contiguous inputs, got strides {:?}", l.stride());
    }
    let data = s.as_slice::<T>()?;
    Ok(&data[l.start_offset()..l.start_offset() + l.shape().elem_count()])
}

/// Runs `f` on the two storages in f32 or f64.
macro_rules! dispatch2 {
    ($s1:expr, $l1:expr, $s2:expr, $l2:expr, $f:expr) => {
        match ($s1, $s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                CpuStorage::F32($f(slice::<f32>($s1, $l1)?, slice::<f32>($s2, $l2)?))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                CpuStorage::F64($f(slice::<f64>($s1, $l1)?, slice::<f64>($s2, $l2)?))
            }
            (a, b) => bail!("custom op: unsupported dtypes {:?} and {:?}", a.dtype(), b.dtype()),
        }
    };
}

/// Runs `f` on three storages in f32 or f64.
macro_rules! dispatch3 {
    ($s:expr, $f:expr) => {{
        let [(s1, l1), (s2, l2), (s3, l3)] = $s;
        match s1 {
            CpuStorage::F32(_) => CpuStorage::F32($f(
                slice::<f32>(s1, l1)?,
                slice::<f32>(s2, l2)?,
                slice::<f32>(s3, l3)?,
            )),
            CpuStorage::F64(_) => CpuStorage::F64($f(
                slice::<f64>(s1, l1)?,
                slice::<f64>(s2, l2)?,
                slice::<f64>(s3, l3)?,
            )),
            s => bail!("custom op: unsupported dtype {:?}", s.dtype()),
        }
    }};
}

fn dims4(l: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
    match l.shape().dims() {
        &[a, b, c, d] => Ok((a, b, c, d)),
        d => bail!("{what}: expected a rank-4 tensor, got shape {d:?}"),
    }
}

/// Conv2d + bias as im2col + gemm (or, for a 3x3 "same" conv, Winograd F(2x2, 3x3)), with
/// an input gradient that is also a gemm (+ col2im).
struct Conv2dIm2col {
    spec: ConvSpec,
    winograd: bool,
}

impl CustomOp3 for Conv2dIm2col {
    fn name(&self) -> &'static str {
        "conv2d-im2col"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let xd = dims4(l1, "conv2d input")?;
        let (c_out, c_in, kh, kw) = dims4(l2, "conv2d kernel")?;
        if c_in != xd.1 || kh != self.spec.k || kw != self.spec.k || l3.shape().elem_count() != c_out {
            bail!(
                "conv2d: input {:?}, kernel {:?} and bias {:?} do not fit {:?}",
                l1.dims(),
                l2.dims(),
                l3.dims(),
                self.spec
            );
        }
        let g = Geom::new(self.spec, xd, c_out)?;
        let out = if self.winograd {
            let s = crate::winograd::Shape3x3 { n: g.n, c_in, c_out, h: g.h, w: g.w };
            dispatch3!([(s1, l1), (s2, l2), (s3, l3)], |x, w, b| crate::winograd::conv3x3(&s, x, w, b))
        } else {
            dispatch3!([(s1, l1), (s2, l2), (s3, l3)], |x, w, b| conv_fwd(&g, x, w, b))
        };
        Ok((out, Shape::from((g.n, c_out, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (_, _, h, wd) = x.dims4()?;
        let gy = gy.contiguous()?;
        let gx = gy.apply_op2_no_bwd(w, &ConvInputGrad { spec: self.spec, h, w: wd })?;
        let packed = x.apply_op2_no_bwd(&gy, &ConvWeightGrad { spec: self.spec })?;
        let nw = w.elem_count();
        let gw = packed.narrow(0, 0, nw)?.reshape(w.shape())?;
        let gb = packed.narrow(0, nw, b.elem_count())?.reshape(b.shape())?;
        Ok((Some(gx), Some(gw), Some(gb)))
    }
}

/// (gy (N, C_out, OH, OW), w) -> gx (N, C_in, h, w).
struct ConvInputGrad {
    spec: ConvSpec,
    h: usize,
    w: usize,
}

impl CustomOp2 for ConvInputGrad {
    fn name(&self) -> &'static str {
        "conv2d-im2col-input-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c_out, _, _) = dims4(l1, "conv2d output grad")?;
        let (_, c_in, _, _) = dims4(l2, "conv2d kernel")?;
        let g = Geom::new(self.spec, (n, c_in, self.h, self.w), c_out)?;
        let out = dispatch2!(s1, l1, s2, l2, |gy, w| conv_bwd_input(&g, gy, w));
        Ok((out, Shape::from((n, c_in, self.h, self.w))))
    }
}

/// (x (N, C_in, H, W), gy (N, C_out, OH, OW)) -> packed [gw (C_out, C_in, k, k) | gb (C_out)].
struct ConvWeightGrad {
    spec: ConvSpec,
}

impl CustomOp2 for ConvWeightGrad {
    fn name(&self) -> &'static str {
        "conv2d-im2col-weight-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let xd = dims4(l1, "conv2d input")?;
        let (_, c_out, _, _) = dims4(l2, "conv2d output grad")?;
        let g = Geom::new(self.spec, xd, c_out)?;
        let out = dispatch2!(s1, l1, s2, l2, |x, gy| conv_bwd_weight(&g, x, gy));
        Ok((out, Shape::from(c_out * (g.ckk() + 1))))
    }
}

/// Group norm of `x` (N, C, H, W) with per-channel `gamma`, `beta` (C), optionally followed
/// by SiLU (the VQGAN ResBlock always applies them together).
pub fn group_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, groups: usize, eps: f64, silu: bool) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    if groups == 0 || c % groups != 0 {
        bail!("group norm: {c} channels do not split into {groups} groups");
    }
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        return x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, GroupNormOp { groups, eps, silu });
    }
    let (n, c, h, w) = x.dims4()?;
    let xg = x.reshape((n, groups, (c / groups) * h * w))?;
    let xg = xg.broadcast_sub(&xg.mean_keepdim(2)?)?;
    let var = xg.sqr()?.mean_keepdim(2)?;
    let xhat = xg.broadcast_div(&(var + eps)?.sqrt()?)?.reshape((n, c, h, w))?;
    let y = xhat
        .broadcast_mul(&gamma.reshape((1, c, 1, 1))?)?
        .broadcast_add(&beta.reshape((1, c, 1, 1))?)?;
    if silu {
        y.silu()
    } else {
        Ok(y)
    }
}

#[derive(Debug, Clone, Copy)]
struct GnGeom {
    n: usize,
    c: usize,
    hw: usize,
    groups: usize,
    eps: f64,
    silu: bool,
}

impl GnGeom {
    fn cg(&self) -> usize {
        self.c / self.groups
    }
    fn group_len(&self) -> usize {
        self.cg() * self.hw
    }
}

/// Sum over zipped slices of f(a_i, b_i): 8 independent accumulators within 256-element
/// blocks (no add-latency chain; vectorizes), f64 across blocks (no precision loss).
#[inline(always)]
fn lane_sum<T: Elem>(a: &[T], b: &[T], f: impl Fn(T, T) -> T) -> f64 {
    let mut total = 0f64;
    for (ab, bb) in a.chunks(256).zip(b.chunks(256)) {
        let mut acc = [T::ZERO; 8];
        let (ac, bc) = (ab.chunks_exact(8), bb.chunks_exact(8));
        let tail: f64 = ac.remainder().iter().zip(bc.remainder()).map(|(&x, &y)| f(x, y).to_f64()).sum();
        for (x8, y8) in ac.zip(bc) {
            for l in 0..8 {
                acc[l] += f(x8[l], y8[l]);
            }
        }
        total += acc.iter().map(|v| v.to_f64()).sum::<f64>() + tail;
    }
    total
}

/// Mean and 1/std of one group, two-pass.
#[inline(always)]
fn gn_stats<T: Elem>(xg: &[T], eps: f64) -> (f64, f64) {
    let m = xg.len() as f64;
    let mean = lane_sum(xg, xg, |x, _| x) / m;
    let mt = T::from_f64(mean);
    let var = lane_sum(xg, xg, |x, _| (x - mt) * (x - mt)) / m;
    (mean, 1.0 / (var + eps).sqrt())
}

#[inline(always)]
fn sigmoid<T: Elem>(v: T) -> T {
    T::ONE / (T::ONE + (T::ZERO - v).exp())
}

/// Group `ng` of gn_fwd: y = gamma * xhat + beta, then the SiLU when fused. Also built for
/// AVX2, picked at run time: the loops vectorize 8-wide instead of the baseline's 4, and as
/// LLVM neither reorders nor fuses float operations the bits are the same.
#[multiversion(targets("x86_64+avx2"))]
fn gn_fwd_group<T: Elem>(p: &GnGeom, ng: usize, x: &[T], gamma: &[T], beta: &[T], yg: &mut [T]) {
    let (cg, hw) = (p.cg(), p.hw);
    let xg = &x[ng * p.group_len()..(ng + 1) * p.group_len()];
    let (mean, rstd) = gn_stats(xg, p.eps);
    for cl in 0..cg {
        let ch = (ng % p.groups) * cg + cl;
        let a = gamma[ch].to_f64() * rstd;
        let (a, b) = (T::from_f64(a), T::from_f64(beta[ch].to_f64() - mean * a));
        let (xs, ys) = (&xg[cl * hw..(cl + 1) * hw], &mut yg[cl * hw..(cl + 1) * hw]);
        for (yv, &xv) in ys.iter_mut().zip(xs) {
            let v = xv * a + b;
            *yv = if p.silu { v * sigmoid(v) } else { v };
        }
    }
}

fn gn_fwd<T: Elem>(p: &GnGeom, x: &[T], gamma: &[T], beta: &[T]) -> Vec<T> {
    let mut y = vec![T::ZERO; x.len()];
    y.par_chunks_mut(p.group_len()).enumerate().for_each(|(ng, yg)| {
        gn_fwd_group(p, ng, x, gamma, beta, yg)
    });
    y
}

/// Group `ng` of gn_bwd: its input gradient into `gxg`, and per channel (sum dy,
/// sum dy * xhat) into `partg`. Built for AVX2 too, as gn_fwd_group.
#[multiversion(targets("x86_64+avx2"))]
#[allow(clippy::too_many_arguments)]
fn gn_bwd_group<T: Elem>(p: &GnGeom, ng: usize, x: &[T], gamma: &[T], beta: &[T], gout: &[T], gxg: &mut [T], partg: &mut [(f64, f64)]) {
    let (cg, hw, len) = (p.cg(), p.hw, p.group_len());
    let xg = &x[ng * len..(ng + 1) * len];
    let gog = &gout[ng * len..(ng + 1) * len];
    let (mean, rstd) = gn_stats(xg, p.eps);
    let (mut s1, mut s2) = (0f64, 0f64);
    let (a, b) = (T::from_f64(rstd), T::from_f64(-mean * rstd));
    for (cl, pc) in partg.iter_mut().enumerate() {
        let ch = (ng % p.groups) * cg + cl;
        let (gam, bet) = (gamma[ch], beta[ch]);
        let (xs, gos) = (&xg[cl * hw..(cl + 1) * hw], &gog[cl * hw..(cl + 1) * hw]);
        let dys = &mut gxg[cl * hw..(cl + 1) * hw];
        // dy = d loss / d (gamma * xhat + beta), through the SiLU when fused.
        for ((dy, &xv), &go) in dys.iter_mut().zip(xs).zip(gos) {
            *dy = if p.silu {
                let y = gam * (xv * a + b) + bet;
                let sg = sigmoid(y);
                go * sg * (T::ONE + y * (T::ONE - sg))
            } else {
                go
            };
        }
        let dys = &*dys;
        let c1 = lane_sum(dys, dys, |d, _| d);
        let c2 = lane_sum(dys, xs, |d, x| d * (x * a + b));
        *pc = (c1, c2);
        s1 += c1 * gam.to_f64();
        s2 += c2 * gam.to_f64();
    }
    let m = len as f64;
    let (m1, m2, r) = (T::from_f64(s1 / m), T::from_f64(s2 / m), T::from_f64(rstd));
    for cl in 0..cg {
        let gam = gamma[(ng % p.groups) * cg + cl];
        let xs = &xg[cl * hw..(cl + 1) * hw];
        for (g, &xv) in gxg[cl * hw..(cl + 1) * hw].iter_mut().zip(xs) {
            *g = r * (*g * gam - m1 - (xv * a + b) * m2);
        }
    }
}

/// Packed gradients [gx (N*C*H*W) | ggamma (C) | gbeta (C)], since a custom op has one output.
fn gn_bwd<T: Elem>(p: &GnGeom, x: &[T], gamma: &[T], beta: &[T], gout: &[T]) -> Vec<T> {
    let (cg, len) = (p.cg(), p.group_len());
    let mut out = vec![T::ZERO; x.len() + 2 * p.c];
    let (gx, gparams) = out.split_at_mut(x.len());
    // Per (n, channel): (sum dy, sum dy * xhat), reduced over n afterwards.
    let mut part = vec![(0f64, 0f64); p.n * p.c];
    gx.par_chunks_mut(len).zip(part.par_chunks_mut(cg)).enumerate().for_each(|(ng, (gxg, partg))| {
        gn_bwd_group(p, ng, x, gamma, beta, gout, gxg, partg)
    });
    let (ggamma, gbeta) = gparams.split_at_mut(p.c);
    for ch in 0..p.c {
        let (mut sb, mut sg) = (0f64, 0f64);
        for n in 0..p.n {
            let (c1, c2) = part[n * p.c + ch];
            sb += c1;
            sg += c2;
        }
        gbeta[ch] = T::from_f64(sb);
        ggamma[ch] = T::from_f64(sg);
    }
    out
}

struct GroupNormOp {
    groups: usize,
    eps: f64,
    silu: bool,
}

impl GroupNormOp {
    fn geom(&self, l: &Layout) -> Result<GnGeom> {
        let (n, c, h, w) = dims4(l, "group norm input")?;
        Ok(GnGeom { n, c, hw: h * w, groups: self.groups, eps: self.eps, silu: self.silu })
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "group-norm-silu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let p = self.geom(l1)?;
        if l2.shape().elem_count() != p.c || l3.shape().elem_count() != p.c {
            bail!("group norm: {} channels but gamma {:?}, beta {:?}", p.c, l2.dims(), l3.dims());
        }
        let out = dispatch3!([(s1, l1), (s2, l2), (s3, l3)], |x, g, b| gn_fwd(&p, x, g, b));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = gamma.elem_count();
        let params = Tensor::cat(&[gamma.flatten_all()?, beta.flatten_all()?], 0)?;
        let packed = x.apply_op3_no_bwd(&params, &grad.contiguous()?, &GroupNormBwd { fwd: *self })?;
        let gx = packed.narrow(0, 0, x.elem_count())?.reshape(x.shape())?;
        let gg = packed.narrow(0, x.elem_count(), c)?.reshape(gamma.shape())?;
        let gb = packed.narrow(0, x.elem_count() + c, c)?.reshape(beta.shape())?;
        Ok((Some(gx), Some(gg), Some(gb)))
    }
}

impl Clone for GroupNormOp {
    fn clone(&self) -> Self {
        *self
    }
}
impl Copy for GroupNormOp {}

/// (x, [gamma | beta], grad_out) -> packed gradients, see `gn_bwd`.
struct GroupNormBwd {
    fwd: GroupNormOp,
}

impl CustomOp3 for GroupNormBwd {
    fn name(&self) -> &'static str {
        "group-norm-silu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let p = self.fwd.geom(l1)?;
        let out = dispatch3!([(s1, l1), (s2, l2), (s3, l3)], |x: &[_], gb: &[_], go: &[_]| {
            gn_bwd(&p, x, &gb[..p.c], &gb[p.c..], go)
        });
        Ok((out, Shape::from(l1.shape().elem_count() + 2 * p.c)))
    }
}


/// 2x nearest upsampling of contiguous (N, C, H, W) planes.
struct Upsample2x;

fn upsample_fwd<T: Elem>(x: &[T], (h, w): (usize, usize)) -> Vec<T> {
    let mut y = vec![T::ZERO; x.len() * 4];
    y.par_chunks_mut(4 * h * w).zip(x.par_chunks(h * w)).for_each(|(yp, xp)| {
        for (iy, row) in xp.chunks(w).enumerate() {
            let (top, bottom) = yp[2 * iy * 2 * w..(2 * iy + 2) * 2 * w].split_at_mut(2 * w);
            for (ix, &v) in row.iter().enumerate() {
                top[2 * ix] = v;
                top[2 * ix + 1] = v;
            }
            bottom.copy_from_slice(top);
        }
    });
    y
}

/// The adjoint: each input pixel receives the sum of its 2x2 block.
fn upsample_bwd<T: Elem>(gy: &[T], (h, w): (usize, usize)) -> Vec<T> {
    let mut gx = vec![T::ZERO; gy.len() / 4];
    gx.par_chunks_mut(h * w).zip(gy.par_chunks(4 * h * w)).for_each(|(gp, yp)| {
        for (iy, row) in gp.chunks_mut(w).enumerate() {
            let (top, bottom) = yp[2 * iy * 2 * w..(2 * iy + 2) * 2 * w].split_at(2 * w);
            for (ix, g) in row.iter_mut().enumerate() {
                *g = top[2 * ix] + top[2 * ix + 1] + bottom[2 * ix] + bottom[2 * ix + 1];
            }
        }
    });
    gx
}

impl candle_core::CustomOp1 for Upsample2x {
    fn name(&self) -> &'static str {
        "upsample-nearest-2x"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = dims4(l, "upsample input")?;
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(upsample_fwd(slice::<f32>(s, l)?, (h, w))),
            CpuStorage::F64(_) => CpuStorage::F64(upsample_fwd(slice::<f64>(s, l)?, (h, w))),
            s => bail!("upsample: unsupported dtype {:?}", s.dtype()),
        };
        Ok((out, Shape::from((n, c, 2 * h, 2 * w))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Upsample2xBwd { like: x.dims4()? })?))
    }
}

struct Upsample2xBwd {
    like: (usize, usize, usize, usize),
}

impl candle_core::CustomOp1 for Upsample2xBwd {
    fn name(&self) -> &'static str {
        "upsample-nearest-2x-bwd"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = self.like;
        if l.shape().dims() != [n, c, 2 * h, 2 * w] {
            bail!("upsample backward: gradient {:?} does not match input {:?}", l.dims(), self.like);
        }
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(upsample_bwd(slice::<f32>(s, l)?, (h, w))),
            CpuStorage::F64(_) => CpuStorage::F64(upsample_bwd(slice::<f64>(s, l)?, (h, w))),
            s => bail!("upsample: unsupported dtype {:?}", s.dtype()),
        };
        Ok((out, Shape::from(self.like)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{check_grads, project, randn, var};

    const SPECS: [ConvSpec; 6] = [
        ConvSpec { k: 3, stride: 1, pad_lo: 1, pad_hi: 1 },
        ConvSpec { k: 1, stride: 1, pad_lo: 0, pad_hi: 0 },
        ConvSpec { k: 3, stride: 2, pad_lo: 0, pad_hi: 1 },
        ConvSpec { k: 3, stride: 1, pad_lo: 0, pad_hi: 0 },
        // Strided with padding on both sides: the first output column's left taps fall
        // outside, so the strided column ranges start past zero.
        ConvSpec { k: 3, stride: 2, pad_lo: 1, pad_hi: 1 },
        ConvSpec { k: 5, stride: 3, pad_lo: 2, pad_hi: 0 },
    ];

    /// candle's own conv, the reference (correct but slow backward).
    fn reference(x: &Tensor, w: &Tensor, b: &Tensor, s: ConvSpec) -> Result<Tensor> {
        let x = x.pad_with_zeros(2, s.pad_lo, s.pad_hi)?.pad_with_zeros(3, s.pad_lo, s.pad_hi)?;
        x.conv2d(w, 0, s.stride, 1, 1)?.broadcast_add(&b.reshape((1, (), 1, 1))?)
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap()
    }

    #[test]
    fn conv_matches_candle_forward_and_backward() -> anyhow::Result<()> {
        // n = 1 runs the gemm-threaded path, n = 3 the frame-parallel one. Square inputs:
        // candle's own conv2d backward takes the output padding of both axes from the height,
        // which breaks for strided convs on inputs whose height and width differ in parity.
        for (i, spec) in SPECS.iter().enumerate() {
            for n in [1, 3] {
                let x = var(&[n, 3, 7, 7], 1.0, i as u64)?;
                let w = var(&[4, 3, spec.k, spec.k], 0.5, 10 + i as u64)?;
                let b = var(&[4], 0.5, 15 + i as u64)?;
                let ours = conv2d(&x, &w, &b, *spec)?;
                let theirs = reference(&x, &w, &b, *spec)?;
                assert_eq!(ours.dims(), theirs.dims(), "{spec:?}");
                assert!(max_diff(&ours, &theirs) < 1e-12, "{spec:?} forward");
                let g1 = project(&ours, 3)?.backward()?;
                let g2 = project(&theirs, 3)?.backward()?;
                for t in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
                    let d = max_diff(g1.get(t).unwrap(), g2.get(t).unwrap());
                    assert!(d < 1e-10, "{spec:?} n={n}: gradient differs from candle's by {d}");
                }
            }
        }
        Ok(())
    }

    #[test]
    fn conv_multi_tile_matches_candle() -> anyhow::Result<()> {
        // Enough channels that a frame spans several im2col tiles (see `tile_rows`).
        for (spec, c, hw) in [(SPECS[0], 64, 30), (SPECS[2], 256, 31)] {
            let x = var(&[2, c, hw, hw], 1.0, 60)?;
            let w = var(&[3, c, 3, 3], 0.1, 61)?;
            let b = var(&[3], 0.5, 62)?;
            let g = Geom::new(spec, (2, c, hw, hw), 3)?;
            assert!(tiles(&g).count() > 1, "{spec:?} should need several tiles");
            let (ours, theirs) = (conv2d(&x, &w, &b, spec)?, reference(&x, &w, &b, spec)?);
            assert!(max_diff(&ours, &theirs) < 1e-10);
            let (g1, g2) = (project(&ours, 3)?.backward()?, project(&theirs, 3)?.backward()?);
            for t in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
                assert!(max_diff(g1.get(t).unwrap(), g2.get(t).unwrap()) < 1e-9, "{spec:?}");
            }
        }
        Ok(())
    }

    #[test]
    fn conv_gradients_match_finite_differences() -> anyhow::Result<()> {
        for (i, spec) in SPECS.iter().enumerate() {
            let x = var(&[2, 3, 6, 5], 1.0, 20 + i as u64)?;
            let w = var(&[2, 3, spec.k, spec.k], 0.5, 30 + i as u64)?;
            let b = var(&[2], 0.5, 35 + i as u64)?;
            let f = || project(&conv2d(&x, &w, &b, *spec)?, 4);
            check_grads(&format!("conv {spec:?}"), &[&x, &w, &b], &f, 40)?;
        }
        Ok(())
    }

    #[test]
    fn conv_f32_matches_f64() -> anyhow::Result<()> {
        let x = randn(&[2, 8, 9, 12], 1)?;
        let w = (randn(&[5, 8, 3, 3], 2)? * 0.2)?;
        let b = randn(&[5], 3)?;
        let spec = SPECS[0];
        let y64 = conv2d(&x, &w, &b, spec)?;
        let y32 = conv2d(&x.to_dtype(DType::F32)?, &w.to_dtype(DType::F32)?, &b.to_dtype(DType::F32)?, spec)?;
        assert!(max_diff(&y64, &y32.to_dtype(DType::F64)?) < 1e-4);
        Ok(())
    }

    #[test]
    fn upsample_matches_broadcast_and_finite_differences() -> anyhow::Result<()> {
        let x = var(&[2, 3, 3, 5], 1.0, 50)?;
        let ours = upsample2x(&x)?;
        let (n, c, h, w) = x.dims4()?;
        let reference =
            x.reshape((n, c, h, 1, w, 1))?.broadcast_as((n, c, h, 2, w, 2))?.reshape((n, c, 2 * h, 2 * w))?;
        assert_eq!(ours.dims(), &[2, 3, 6, 10]);
        assert!(max_diff(&ours, &reference) == 0.0);
        // Used twice so the two gradient contributions must add up (the candle bug).
        let f = || Ok((project(&upsample2x(&x)?, 6)? + project(&upsample2x(&x)?, 7)?)?);
        check_grads("upsample2x", &[&x], &f, 30)?;
        Ok(())
    }

    #[test]
    fn fast_exp_is_accurate() {
        for i in -2000..=2000 {
            let x = i as f32 * 0.04;
            let (fast, exact) = (exp_f32(x) as f64, (x as f64).exp());
            // Polynomial error ~2e-7, plus the f32 rounding of x * log2(e), which grows with |x|.
            let tol = (3e-7 + 1e-7 * x.abs() as f64) * exact;
            assert!((fast - exact).abs() <= tol, "exp({x}) = {fast}, want {exact}");
        }
        assert!(exp_f32(-200.0) >= 0.0 && exp_f32(200.0).is_finite());
    }

    #[test]
    fn group_norm_f32_matches_f64() -> anyhow::Result<()> {
        // The f32 path uses the polynomial exp inside SiLU; the f64 path (checked against
        // finite differences below) uses libm.
        let x = var(&[2, 8, 5, 7], 3.0, 43)?;
        let (g, b) = (var(&[8], 1.0, 44)?, var(&[8], 1.0, 45)?);
        let y64 = group_norm(&x, &g, &b, 4, 1e-6, true)?;
        let grads64 = project(&y64, 46)?.backward()?;
        let (x32, g32, b32) = (
            candle_core::Var::from_tensor(&x.to_dtype(DType::F32)?)?,
            candle_core::Var::from_tensor(&g.to_dtype(DType::F32)?)?,
            candle_core::Var::from_tensor(&b.to_dtype(DType::F32)?)?,
        );
        let y32 = group_norm(&x32, &g32, &b32, 4, 1e-6, true)?;
        assert!(max_diff(&y64, &y32.to_dtype(DType::F64)?) < 1e-5);
        let grads32 = project(&y32, 46)?.backward()?;
        for (t64, t32) in [(&x, &x32), (&g, &g32), (&b, &b32)] {
            let d = max_diff(grads64.get(t64).unwrap(), &grads32.get(t32).unwrap().to_dtype(DType::F64)?);
            assert!(d < 1e-4, "f32 group norm gradient differs by {d}");
        }
        Ok(())
    }

    #[test]
    fn group_norm_matches_reference_and_finite_differences() -> anyhow::Result<()> {
        for silu in [false, true] {
            let x = var(&[2, 6, 3, 4], 2.0, 40)?;
            let gamma = candle_core::Var::from_tensor(&((randn(&[6], 41)? * 0.5)? + 1.0)?)?;
            let beta = var(&[6], 0.5, 42)?;
            let ours = group_norm(&x, &gamma, &beta, 3, 1e-6, silu)?;
            // The composite path is what non-CPU devices run; it is built from ops whose
            // gradients candle gets right, so it doubles as the reference here.
            let xg = x.reshape((2, 3, 24))?;
            let xc = xg.broadcast_sub(&xg.mean_keepdim(2)?)?;
            let var_ = xc.sqr()?.mean_keepdim(2)?;
            let xhat = xc.broadcast_div(&(var_ + 1e-6)?.sqrt()?)?.reshape((2, 6, 3, 4))?;
            let r = xhat
                .broadcast_mul(&gamma.reshape((1, 6, 1, 1))?)?
                .broadcast_add(&beta.reshape((1, 6, 1, 1))?)?;
            let r = if silu { r.silu()? } else { r };
            assert!(max_diff(&ours, &r) < 1e-12);
            let f = || project(&group_norm(&x, &gamma, &beta, 3, 1e-6, silu)?, 5);
            check_grads(&format!("group norm silu={silu}"), &[&x, &gamma, &beta], &f, 40)?;
        }
        Ok(())
    }
}
