//! Layers shared by the two networks, on candle's CPU-friendly primitives: conv + folded
//! batch norm with explicit (possibly asymmetric) padding, TF 'SAME' padding arithmetic,
//! pooling variants, and the 3D convolution I3D needs (candle has no conv3d).

use candle_core::{bail, CpuStorage, CustomOp1, DType, Device, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;
use std::sync::Arc;

/// TF/flax 'SAME' padding of one dimension: (before, after); the extra pixel goes after.
pub(crate) fn same_pad(input: usize, k: usize, stride: usize) -> (usize, usize) {
    let out = input.div_ceil(stride);
    let total = ((out - 1) * stride + k).saturating_sub(input);
    (total / 2, total - total / 2)
}

/// Folds an inference batch norm without scale (`(x - mean) / sqrt(var + eps) + beta`, as
/// both networks use) into the preceding bias-free conv: returns (weight, bias), with the
/// weight scaled along its first (output-channel) dim.
/// Statistics of any shape holding one value per output channel (flax keeps them as
/// [1, 1, 1, 1, C]) are flattened.
pub(crate) fn fold_bn(w: &Tensor, beta: &Tensor, mean: &Tensor, var: &Tensor, eps: f64) -> Result<(Tensor, Tensor)> {
    let o = w.dim(0)?;
    let (beta, mean, var) = (beta.flatten_all()?, mean.flatten_all()?, var.flatten_all()?);
    if beta.dim(0)? != o || mean.dim(0)? != o || var.dim(0)? != o {
        bail!("batch norm of {} / {} / {} values after a conv of {o} channels", beta.dim(0)?, mean.dim(0)?, var.dim(0)?)
    }
    let inv = (var + eps)?.sqrt()?.recip()?;
    let shape: Vec<usize> = std::iter::once(o).chain(std::iter::repeat_n(1, w.rank() - 1)).collect();
    let w = w.broadcast_mul(&inv.reshape(shape)?)?;
    let b = (beta - (mean * &inv)?)?;
    Ok((w, b))
}

/// A 2D convolution (OIHW weight, per-channel bias) with zero padding
/// `(top, bottom, left, right)` and an optional ReLU, on NCHW input. On the CPU in f32 it
/// runs as im2col + one gemm per chunk of images ([`ConvOp`]): candle 0.11.1's tiled
/// im2col spends most of its time gathering patches (measured ~45% of the Inception's time
/// vs ~16% in gemm); elsewhere it falls back to candle's conv2d.
#[derive(Debug, Clone)]
pub(crate) struct Conv2d {
    w: Tensor,
    b: Tensor,
    /// The weight as row-major [O, C*kh*kw] and the bias, for the CPU kernel.
    packed: Option<Arc<(Vec<f32>, Vec<f32>)>>,
    pub stride: usize,
    pub pad: [usize; 4],
    pub relu: bool,
}

impl Conv2d {
    pub fn new(w: Tensor, b: Tensor, stride: usize, pad: [usize; 4], relu: bool) -> Result<Self> {
        let (o, _, _, _) = w.dims4()?;
        if b.dims() != [o] {
            bail!("conv bias {:?} for a weight {:?}", b.dims(), w.dims())
        }
        let packed = if w.device().is_cpu() {
            let wv = w.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let bv = b.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            Some(Arc::new((wv, bv)))
        } else {
            None
        };
        Ok(Self { w, b, packed, stride, pad, relu })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_padded(x, self.pad)
    }

    /// The convolution with another padding (I3D's 'SAME' depends on the input size).
    pub fn forward_padded(&self, x: &Tensor, pad: [usize; 4]) -> Result<Tensor> {
        if let (Some(packed), true, DType::F32) = (&self.packed, x.device().is_cpu(), x.dtype()) {
            let (_, _, kh, kw) = self.w.dims4()?;
            let op =
                ConvOp { packed: packed.clone(), o: self.w.dim(0)?, kh, kw, stride: self.stride, pad, relu: self.relu };
            return x.contiguous()?.apply_op1_no_bwd(&op);
        }
        let [t, bo, l, r] = pad;
        let y = if t == bo && l == r && t == l {
            x.conv2d(&self.w, t, self.stride, 1, 1)?
        } else {
            let x = if t + bo > 0 { x.pad_with_zeros(2, t, bo)? } else { x.clone() };
            let x = if l + r > 0 { x.pad_with_zeros(3, l, r)? } else { x };
            x.conv2d(&self.w, 0, self.stride, 1, 1)?
        };
        let y = y.broadcast_add(&self.b.reshape((1, (), 1, 1))?)?;
        if self.relu {
            y.relu()
        } else {
            Ok(y)
        }
    }
}

/// At most this many f32 in one im2col buffer (64 MB): images are processed in chunks.
const COL_LIMIT: usize = 16 << 20;

thread_local! {
    /// The conv kernel's reusable (patch, product) buffers.
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// The CPU convolution kernel: for a chunk of `m` images, the patch matrix
/// col [C*kh*kw, m*Ho*Wo] is gathered row by row (one row = one (c, dy, dx) tap over all
/// output pixels, so the copies run along contiguous input rows), then
/// out [O, m*Ho*Wo] = bias + W [O, C*kh*kw] @ col in one gemm, then ReLU.
struct ConvOp {
    packed: Arc<(Vec<f32>, Vec<f32>)>,
    o: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: [usize; 4],
    relu: bool,
}

impl CustomOp1 for ConvOp {
    fn name(&self) -> &'static str {
        "dw-metrics-conv2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(data) = storage else { bail!("conv kernel: f32 input expected") };
        let Some((start, end)) = layout.contiguous_offsets() else { bail!("conv kernel: contiguous input expected") };
        let x = &data[start..end];
        let (n, c, h, w) = layout.shape().dims4()?;
        let (kh, kw, s, o) = (self.kh, self.kw, self.stride, self.o);
        let [pt, pb, pl, pr] = self.pad;
        if h + pt + pb < kh || w + pl + pr < kw {
            bail!("conv kernel {kh}x{kw} larger than the padded input {:?} + {:?}", layout.dims(), self.pad)
        }
        let ho = (h + pt + pb - kh) / s + 1;
        let wo = (w + pl + pr - kw) / s + 1;
        let k = c * kh * kw;
        let (wt, bias) = (&self.packed.0, &self.packed.1);
        if wt.len() != o * k {
            bail!("conv kernel: weight of {} values for {o} x {c} x {kh} x {kw}", wt.len())
        }
        let hw = ho * wo;
        let mut out = vec![0f32; n * o * hw];
        let per = (COL_LIMIT / (k * hw).max(1)).clamp(1, n.max(1));
        let direct = kh == 1 && kw == 1 && s == 1 && self.pad == [0; 4];
        let par = match candle_core::utils::get_num_threads() {
            1 => gemm::Parallelism::None,
            t => gemm::Parallelism::Rayon(t),
        };
        // Patch and product buffers are reused across calls on this thread: fresh large
        // allocations cost more in page faults than the copies into them.
        let (mut col_buf, mut y_buf) = SCRATCH.with(|sc| std::mem::take(&mut *sc.borrow_mut()));
        let mut i0 = 0;
        while i0 < n {
            let m = per.min(n - i0);
            let cols = m * hw;
            // The patch matrix, unless a 1x1 conv of one image can read its input as is.
            let col: &[f32] = if direct && m == 1 {
                &x[i0 * c * h * w..(i0 + 1) * c * h * w]
            } else {
                if col_buf.len() < k * cols {
                    col_buf.resize(k * cols, 0.0);
                }
                let col = &mut col_buf[..k * cols];
                if self.pad != [0; 4] {
                    col.par_chunks_mut(cols).for_each(|r| r.fill(0.0)); // the padding taps stay 0
                }
                col.par_chunks_mut(cols).enumerate().for_each(|(r, row)| {
                    let (ci, dy, dx) = (r / (kh * kw), (r / kw) % kh, r % kw);
                    // output columns whose input column ox*s + dx - pl lies inside [0, w)
                    let ox_lo = if pl > dx { (pl - dx).div_ceil(s) } else { 0 };
                    let ox_hi = if w + pl > dx { ((w + pl - dx - 1) / s + 1).min(wo) } else { 0 };
                    for j in 0..m {
                        let img = &x[((i0 + j) * c + ci) * h * w..((i0 + j) * c + ci + 1) * h * w];
                        for oy in 0..ho {
                            let iy = oy * s + dy;
                            if iy < pt || iy >= h + pt {
                                continue;
                            }
                            let src = &img[(iy - pt) * w..(iy - pt + 1) * w];
                            let dst = &mut row[j * hw + oy * wo..j * hw + (oy + 1) * wo];
                            if s == 1 && ox_lo < ox_hi {
                                let ix0 = ox_lo + dx - pl;
                                dst[ox_lo..ox_hi].copy_from_slice(&src[ix0..ix0 + (ox_hi - ox_lo)]);
                            } else {
                                for ox in ox_lo..ox_hi {
                                    dst[ox] = src[ox * s + dx - pl];
                                }
                            }
                        }
                    }
                });
                &col_buf[..k * cols]
            };
            // One image: the product goes straight into the output; several: into
            // [O, m*hw], then scattered to [m, O, hw]. Bias first (gemm adds to it).
            let dst: &mut [f32] = if m == 1 {
                &mut out[i0 * o * hw..(i0 + 1) * o * hw]
            } else {
                if y_buf.len() < o * cols {
                    y_buf.resize(o * cols, 0.0);
                }
                &mut y_buf[..o * cols]
            };
            dst.par_chunks_mut(cols).zip(bias.par_iter()).for_each(|(row, &b)| row.fill(b));
            // SAFETY: `dst` is [o, cols], `wt` [o, k], `col` [k, cols], all row-major.
            unsafe {
                gemm::gemm(
                    o,
                    cols,
                    k,
                    dst.as_mut_ptr(),
                    1,
                    cols as isize,
                    true,
                    wt.as_ptr(),
                    1,
                    k as isize,
                    col.as_ptr(),
                    1,
                    cols as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    par,
                );
            }
            let relu = self.relu;
            if m == 1 {
                if relu {
                    out[i0 * o * hw..(i0 + 1) * o * hw]
                        .par_chunks_mut(hw)
                        .for_each(|r| r.iter_mut().for_each(|v| *v = v.max(0.0)));
                }
            } else {
                let y = &y_buf;
                out[i0 * o * hw..(i0 + m) * o * hw].par_chunks_mut(hw).enumerate().for_each(|(idx, dst)| {
                    let (j, oi) = (idx / o, idx % o);
                    let src = &y[oi * cols + j * hw..oi * cols + (j + 1) * hw];
                    if relu {
                        for (d, &v) in dst.iter_mut().zip(src) {
                            *d = v.max(0.0);
                        }
                    } else {
                        dst.copy_from_slice(src);
                    }
                });
            }
            i0 += m;
        }
        SCRATCH.with(|sc| *sc.borrow_mut() = (col_buf, y_buf));
        Ok((CpuStorage::F32(out), Shape::from((n, o, ho, wo))))
    }
}

/// Max pooling with "-inf" padding `(top, bottom, left, right)`: replicating the edge gives
/// the same maxima whenever every window holds at least one real pixel (pad < kernel).
pub(crate) fn max_pool2d_padded(
    x: &Tensor,
    k: (usize, usize),
    stride: (usize, usize),
    pad: [usize; 4],
) -> Result<Tensor> {
    let [t, b, l, r] = pad;
    if t >= k.0 || b >= k.0 || l >= k.1 || r >= k.1 {
        bail!("max pool padding {pad:?} must be smaller than the window {k:?}")
    }
    let x = if t + b > 0 { x.pad_with_same(2, t, b)? } else { x.clone() };
    let x = if l + r > 0 { x.pad_with_same(3, l, r)? } else { x };
    x.max_pool2d_with_stride(k, stride)
}

/// 3x3, stride-1, pad-1 average pooling that divides by the number of real pixels in each
/// window (PyTorch's `count_include_pad=False`, TF's 'SAME' average pooling).
pub(crate) fn avg_pool3x3_same(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let sum = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?.avg_pool2d_with_stride((3, 3), (1, 1))?;
    // avg_pool2d divided by 9: rescale by 9 / count.
    let count = |i: usize, n: usize| -> f32 { (1 + (i > 0) as usize + (i + 1 < n) as usize) as f32 };
    let mut scale = Vec::with_capacity(h * w);
    for i in 0..h {
        for j in 0..w {
            scale.push(9.0 / (count(i, h) * count(j, w)));
        }
    }
    let scale = Tensor::from_vec(scale, (1, 1, h, w), x.device())?.to_dtype(x.dtype())?;
    sum.broadcast_mul(&scale)
}

/// Frame indices `start, start + stride, ...` (`n` of them) as a u32 tensor.
fn frame_ids(start: usize, stride: usize, n: usize, dev: &Device) -> Result<Tensor> {
    let ids: Vec<u32> = (0..n).map(|i| (start + i * stride) as u32).collect();
    Tensor::from_vec(ids, n, dev)
}

/// Selects frames `start, start + stride, ...` (`n` of them) along dim 1 of [B, T, ...].
fn select_frames(x: &Tensor, start: usize, stride: usize, n: usize) -> Result<Tensor> {
    if stride == 1 {
        x.narrow(1, start, n)
    } else {
        x.index_select(&frame_ids(start, stride, n, x.device())?, 1)
    }
}

/// A 3D convolution on [B, T, C, H, W] ("frames-major", so every 2D op sees [B*T, C, H, W])
/// with TF 'SAME' padding: the `kt` temporally shifted copies of the input are stacked along
/// channels and one 2D convolution with the matching [O, kt*C, kh, kw] weight does the rest.
#[derive(Debug, Clone)]
pub(crate) struct Conv3d {
    /// Weight [O, kt*C, kh, kw], channel index = dt * C + c; spatial stride; padding set per call.
    conv: Conv2d,
    kt: usize,
    t_stride: usize,
}

impl Conv3d {
    /// `w` in flax layout [kt, kh, kw, C, O]; `stride` = (temporal, spatial).
    pub fn from_flax(w: &Tensor, b: Tensor, stride: (usize, usize), relu: bool) -> Result<Self> {
        let (kt, kh, kw, c, o) = w.dims5()?;
        let w = w.permute((4, 0, 3, 1, 2))?.reshape((o, kt * c, kh, kw))?.contiguous()?;
        Ok(Self { conv: Conv2d::new(w, b, stride.1, [0; 4], relu)?, kt, t_stride: stride.0 })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let (_, kc, kh, kw) = self.conv.w.dims4()?;
        if kc != self.kt * c {
            bail!("conv3d: input {:?} has {c} channels, weight expects {}", x.dims(), kc / self.kt)
        }
        let (st, ss) = (self.t_stride, self.conv.stride);
        let (pt0, pt1) = same_pad(t, self.kt, st);
        let (ph0, ph1) = same_pad(h, kh, ss);
        let (pw0, pw1) = same_pad(w, kw, ss);
        let t_out = t.div_ceil(st);
        let x = if pt0 + pt1 > 0 { x.pad_with_zeros(1, pt0, pt1)? } else { x.clone() };
        let stacked = if self.kt == 1 {
            select_frames(&x, 0, st, t_out)?
        } else {
            let shifted = (0..self.kt).map(|dt| select_frames(&x, dt, st, t_out)).collect::<Result<Vec<_>>>()?;
            Tensor::cat(&shifted, 2)? // [B, T_out, kt*C, H, W]
        };
        let frames = stacked.reshape((b * t_out, kc, h, w))?;
        let y = self.conv.forward_padded(&frames, [ph0, ph1, pw0, pw1])?;
        let (_, o, ho, wo) = y.dims4()?;
        y.reshape((b, t_out, o, ho, wo))
    }
}

/// Max pooling on [B, T, C, H, W] with TF 'SAME' padding ("-inf" pads), window
/// (kt, k, k), strides (st, s, s); separable: spatial first, then over time.
pub(crate) fn max_pool3d_same(x: &Tensor, kt: usize, k: usize, st: usize, s: usize) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    let (ph0, ph1) = same_pad(h, k, s);
    let (pw0, pw1) = same_pad(w, k, s);
    let y = max_pool2d_padded(&x.reshape((b * t, c, h, w))?, (k, k), (s, s), [ph0, ph1, pw0, pw1])?;
    let (_, _, ho, wo) = y.dims4()?;
    let y = y.reshape((b, t, c, ho, wo))?;
    if kt == 1 && st == 1 {
        return Ok(y);
    }
    let (pt0, pt1) = same_pad(t, kt, st);
    let t_out = t.div_ceil(st);
    let y = if pt0 + pt1 > 0 { y.pad_with_same(1, pt0, pt1)? } else { y };
    let mut m = select_frames(&y, 0, st, t_out)?;
    for dt in 1..kt {
        m = m.maximum(&select_frames(&y, dt, st, t_out)?)?;
    }
    Ok(m)
}

/// Mean over the last two dims: [N, C, H, W] -> [N, C].
pub(crate) fn spatial_mean(x: &Tensor) -> Result<Tensor> {
    x.mean(D::Minus1)?.mean(D::Minus1)
}

/// f32 on the CPU, anything else where asked (used for the inputs).
pub(crate) fn to_device_f32(v: Vec<f32>, shape: &[usize], dev: &Device) -> Result<Tensor> {
    Tensor::from_vec(v, shape, &Device::Cpu)?.to_device(dev)?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_padding_matches_tf() {
        assert_eq!(same_pad(224, 7, 2), (2, 3));
        assert_eq!(same_pad(16, 7, 2), (2, 3));
        assert_eq!(same_pad(112, 3, 2), (0, 1));
        assert_eq!(same_pad(56, 3, 1), (1, 1));
        assert_eq!(same_pad(8, 2, 2), (0, 0));
        assert_eq!(same_pad(7, 2, 2), (0, 1));
        assert_eq!(same_pad(5, 1, 1), (0, 0));
    }

    /// Direct 3D convolution with 'SAME' padding, for checking the stacked version.
    fn conv3d_ref(
        x: &[f32],
        (t, c, h, w): (usize, usize, usize, usize),
        k: &[f32],
        (kt, kh, kw, o): (usize, usize, usize, usize),
        st: usize,
        ss: usize,
    ) -> Vec<f32> {
        let (pt, _) = same_pad(t, kt, st);
        let (ph, _) = same_pad(h, kh, ss);
        let (pw, _) = same_pad(w, kw, ss);
        let (to, ho, wo) = (t.div_ceil(st), h.div_ceil(ss), w.div_ceil(ss));
        let mut out = vec![0f32; to * o * ho * wo];
        for ti in 0..to {
            for oi in 0..o {
                for yi in 0..ho {
                    for xi in 0..wo {
                        let mut acc = 0f32;
                        for dt in 0..kt {
                            for dy in 0..kh {
                                for dx in 0..kw {
                                    let (tt, yy, xx) = (
                                        (ti * st + dt) as isize - pt as isize,
                                        (yi * ss + dy) as isize - ph as isize,
                                        (xi * ss + dx) as isize - pw as isize,
                                    );
                                    if tt < 0
                                        || yy < 0
                                        || xx < 0
                                        || tt >= t as isize
                                        || yy >= h as isize
                                        || xx >= w as isize
                                    {
                                        continue;
                                    }
                                    for ci in 0..c {
                                        let xv = x[((tt as usize * c + ci) * h + yy as usize) * w + xx as usize];
                                        let kv = k[(((dt * kh + dy) * kw + dx) * c + ci) * o + oi];
                                        acc += xv * kv;
                                    }
                                }
                            }
                        }
                        out[((ti * o + oi) * ho + yi) * wo + xi] = acc;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn conv3d_matches_direct_loop() -> Result<()> {
        let dev = Device::Cpu;
        for &(t, c, h, w, kt, kh, o, st, ss) in
            &[(5, 3, 9, 8, 3, 3, 4, 1, 1), (7, 2, 11, 10, 7, 7, 3, 2, 2), (4, 3, 6, 6, 1, 1, 2, 1, 1)]
        {
            let xv: Vec<f32> = (0..t * c * h * w).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
            let kv: Vec<f32> = (0..kt * kh * kh * c * o).map(|i| ((i * 53 % 97) as f32 / 48.0) - 1.0).collect();
            let x = Tensor::from_vec(xv.clone(), (1, t, c, h, w), &dev)?;
            let k = Tensor::from_vec(kv.clone(), (kt, kh, kh, c, o), &dev)?;
            let conv = Conv3d::from_flax(&k, Tensor::zeros(o, DType::F32, &dev)?, (st, ss), false)?;
            let got = conv.forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
            let want = conv3d_ref(&xv, (t, c, h, w), &kv, (kt, kh, kh, o), st, ss);
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() < 1e-3, "{g} vs {w}");
            }
        }
        Ok(())
    }

    #[test]
    fn cpu_conv_kernel_matches_candle() -> Result<()> {
        let dev = Device::Cpu;
        // (n, c, h, w, o, kh, kw, stride, pad)
        let cases = [
            (2, 3, 11, 9, 4, 3, 3, 2, [0, 1, 2, 1]),
            (3, 5, 8, 8, 6, 1, 1, 1, [0, 0, 0, 0]),
            (1, 5, 8, 8, 6, 1, 1, 1, [0, 0, 0, 0]),
            (2, 4, 7, 10, 3, 1, 7, 1, [0, 0, 3, 3]),
            (2, 4, 10, 7, 3, 7, 1, 1, [3, 3, 0, 0]),
            (1, 2, 13, 13, 3, 7, 7, 2, [2, 3, 2, 3]),
        ];
        for &(n, c, h, w, o, kh, kw, s, pad) in &cases {
            let x = Tensor::from_vec(
                (0..n * c * h * w).map(|i| ((i * 31 % 89) as f32) / 44.0 - 1.0).collect::<Vec<_>>(),
                (n, c, h, w),
                &dev,
            )?;
            let wt = Tensor::from_vec(
                (0..o * c * kh * kw).map(|i| ((i * 17 % 71) as f32) / 35.0 - 1.0).collect::<Vec<_>>(),
                (o, c, kh, kw),
                &dev,
            )?;
            let b = Tensor::from_vec((0..o).map(|i| i as f32 * 0.1 - 0.2).collect::<Vec<_>>(), o, &dev)?;
            let got = Conv2d::new(wt.clone(), b.clone(), s, pad, true)?.forward(&x)?;
            let [t, bo, l, r] = pad;
            let want = x
                .pad_with_zeros(2, t, bo)?
                .pad_with_zeros(3, l, r)?
                .conv2d(&wt, 0, s, 1, 1)?
                .broadcast_add(&b.reshape((1, o, 1, 1))?)?
                .relu()?;
            assert_eq!(got.dims(), want.dims());
            let diff = (got - want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(diff < 1e-4, "case {:?}: max diff {diff}", (n, c, h, w, o, kh, kw, s, pad));
        }
        Ok(())
    }

    #[test]
    fn pooling_matches_definitions() -> Result<()> {
        let dev = Device::Cpu;
        let v: Vec<f32> = (0..2 * 5 * 3 * 7 * 6).map(|i| ((i * 29 % 83) as f32) - 40.0).collect();
        let x = Tensor::from_vec(v.clone(), (2, 5, 3, 7, 6), &dev)?;
        // 3x3x3 stride 2 'SAME' max pool vs a direct loop with -inf padding
        let y = max_pool3d_same(&x, 3, 3, 2, 2)?;
        assert_eq!(y.dims(), &[2, 3, 3, 4, 3]);
        let yv = y.flatten_all()?.to_vec1::<f32>()?;
        let (pt, _) = same_pad(5, 3, 2);
        let (ph, _) = same_pad(7, 3, 2);
        let (pw, _) = same_pad(6, 3, 2);
        let mut i = 0;
        for b in 0..2 {
            for to in 0..3 {
                for c in 0..3 {
                    for ho in 0..4 {
                        for wo in 0..3 {
                            let mut m = f32::NEG_INFINITY;
                            for dt in 0..3 {
                                for dy in 0..3 {
                                    for dx in 0..3 {
                                        let (tt, yy, xx) = (
                                            (to * 2 + dt) as isize - pt as isize,
                                            (ho * 2 + dy) as isize - ph as isize,
                                            (wo * 2 + dx) as isize - pw as isize,
                                        );
                                        if tt >= 0 && yy >= 0 && xx >= 0 && tt < 5 && yy < 7 && xx < 6 {
                                            m = m.max(
                                                v[(((b * 5 + tt as usize) * 3 + c) * 7 + yy as usize) * 6
                                                    + xx as usize],
                                            );
                                        }
                                    }
                                }
                            }
                            assert_eq!(yv[i], m);
                            i += 1;
                        }
                    }
                }
            }
        }
        // 3x3 average excluding padding
        let x2 = Tensor::from_vec(v[..3 * 7 * 6].to_vec(), (1, 3, 7, 6), &dev)?;
        let a = avg_pool3x3_same(&x2)?.flatten_all()?.to_vec1::<f32>()?;
        for c in 0..3 {
            for yy in 0..7isize {
                for xx in 0..6isize {
                    let (mut s, mut n) = (0f32, 0f32);
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            let (y2, x3) = (yy + dy, xx + dx);
                            if y2 >= 0 && x3 >= 0 && y2 < 7 && x3 < 6 {
                                s += v[(c * 7 + y2 as usize) * 6 + x3 as usize];
                                n += 1.0;
                            }
                        }
                    }
                    let got = a[(c * 7 + yy as usize) * 6 + xx as usize];
                    assert!((got - s / n).abs() < 1e-4, "{got} vs {}", s / n);
                }
            }
        }
        Ok(())
    }
}
