//! 3x3 stride-1 "same" convolution by Winograd's minimal filtering F(2x2, 3x3) (Lavin &
//! Gray, "Fast Algorithms for Convolutional Neural Networks", CVPR 2016).
//!
//! A 2x2 output tile reads a 4x4 input tile d. With the kernel transformed once,
//! U = G g G^T, and the tile transformed, V = B^T d B, the tile's output is
//! Y = A^T (sum over input channels of U (.) V) A: 16 multiplies per channel pair where a
//! direct 3x3 conv (or im2col + gemm) spends 36. The channel sums are 16 gemms,
//! U_e (C_out, C_in) x V_e (C_in, tiles), one per element e of the 4x4 tile.
//!
//! Forward only: the gradients stay im2col's (`ops::conv2d`), which need the inputs and
//! the output's gradient, not the output. The results differ from im2col's in the last
//! bits (the transforms round differently).

use crate::ops::{gemm_into, Elem, MatRef};
use gemm::Parallelism;
use multiversion::multiversion;
use rayon::prelude::*;

/// Input channels below which im2col is as fast (the tile transforms cost per channel,
/// the gemm per channel pair): the RGB input conv stays on im2col.
pub(crate) const MIN_CHANNELS: usize = 8;

/// Whether convs may use this (unless `DW_NO_WINOGRAD` is set: the im2col path
/// for comparisons, `DW_NO_WINOGRAD=1 drivingworld bench`).
pub(crate) fn enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("DW_NO_WINOGRAD").is_none())
}

/// Tiles per band: gemm columns enough to amortise its packing, few enough that a band's
/// transformed tiles (16 x channels x tiles) stay near the core's L2.
fn band_tiles(c_in: usize, c_out: usize) -> usize {
    (16_384 / (c_in + c_out)).clamp(16, 512)
}

/// Shape of one convolution: frames of (c_in, h, w) -> (c_out, h, w).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Shape3x3 {
    pub n: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub h: usize,
    pub w: usize,
}

impl Shape3x3 {
    /// Tile columns and rows (an odd size's last tile reaches one past the edge).
    fn tiles(&self) -> (usize, usize) {
        (self.w.div_ceil(2), self.h.div_ceil(2))
    }
    /// Tile rows per band.
    fn band_rows(&self) -> usize {
        let (tw, th) = self.tiles();
        (band_tiles(self.c_in, self.c_out) / tw).clamp(1, th)
    }
}

/// U = G g G^T of every (c_out, c_in) kernel g (row-major 3x3), laid out [16][c_out][c_in].
/// G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0 1].
fn transform_kernels<T: Elem>(w: &[T], c_out: usize, c_in: usize) -> Vec<T> {
    let half = T::from_f64(0.5);
    let g_rows = |a: T, b: T, c: T| [a, (a + b + c) * half, (a - b + c) * half, c];
    let pairs = c_out * c_in;
    let mut u = vec![T::ZERO; 16 * pairs];
    for (p, g) in w.chunks_exact(9).enumerate() {
        // G g, column by column (kx): 4 rows x 3 columns.
        let cols: [[T; 4]; 3] = std::array::from_fn(|kx| g_rows(g[kx], g[3 + kx], g[6 + kx]));
        for i in 0..4 {
            let row = g_rows(cols[0][i], cols[1][i], cols[2][i]);
            for (j, &v) in row.iter().enumerate() {
                u[(4 * i + j) * pairs + p] = v;
            }
        }
    }
    u
}

/// V = B^T d B of the tiles of tile rows [ty0, ty1) of one frame x (c_in, h, w), laid out
/// [16][c_in][tiles]. B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]. Both passes run over
/// whole rows, so they vectorize: the rows of B^T combine four padded input rows, and
/// the columns of B combine the even and odd columns of each result. Built for AVX2 too
/// (picked at run time), as the group norm kernels.
#[multiversion(targets("x86_64+avx2"))]
fn transform_input<T: Elem>(s: &Shape3x3, x: &[T], (ty0, ty1): (usize, usize), v: &mut [T], rows: &mut [Vec<T>; 8]) {
    let (tw, _) = s.tiles();
    let nt = (ty1 - ty0) * tw;
    let pw = 2 * tw + 2; // padded width: one zero column left, one or two right
    for r in rows.iter_mut() {
        r.clear();
        r.resize(pw, T::ZERO);
    }
    let [r0, r1, r2, r3, t, even, odd, _] = rows;
    for ci in 0..s.c_in {
        let plane = &x[ci * s.h * s.w..(ci + 1) * s.h * s.w];
        for ty in ty0..ty1 {
            // Padded input rows 2ty-1 .. 2ty+2 (zero outside the image).
            for (k, dst) in [&mut *r0, &mut *r1, &mut *r2, &mut *r3].into_iter().enumerate() {
                match (2 * ty + k).checked_sub(1).filter(|&iy| iy < s.h) {
                    Some(iy) => {
                        dst[1..=s.w].copy_from_slice(&plane[iy * s.w..(iy + 1) * s.w]);
                        dst[s.w + 1..].fill(T::ZERO);
                    }
                    None => dst.fill(T::ZERO),
                }
            }
            let t0 = (ty - ty0) * tw;
            for i in 0..4 {
                // Row i of B^T d, then its even and odd columns.
                let (a, b): (&[T], &[T]) = match i {
                    0 => (r0, r2),
                    1 => (r1, r2),
                    2 => (r2, r1),
                    _ => (r1, r3),
                };
                if i == 1 {
                    t.iter_mut().zip(a.iter().zip(b)).for_each(|(t, (&a, &b))| *t = a + b);
                } else {
                    t.iter_mut().zip(a.iter().zip(b)).for_each(|(t, (&a, &b))| *t = a - b);
                }
                for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(t.chunks_exact(2)) {
                    (*e, *o) = (pair[0], pair[1]);
                }
                let (e0, e1, o0, o1) = (&even[..tw], &even[1..=tw], &odd[..tw], &odd[1..=tw]);
                let mut out = |j: usize, p: &[T], q: &[T], f: fn(T, T) -> T| {
                    let at = ((4 * i + j) * s.c_in + ci) * nt + t0;
                    v[at..at + tw].iter_mut().zip(p.iter().zip(q)).for_each(|(v, (&p, &q))| *v = f(p, q));
                };
                // The columns of (B^T d) B: d0 - d2, d1 + d2, d2 - d1, d1 - d3.
                out(0, e0, e1, |p, q| p - q);
                out(1, o0, e1, |p, q| p + q);
                out(2, e1, o0, |p, q| p - q);
                out(3, o0, o1, |p, q| p - q);
            }
        }
    }
}

/// Y = A^T M A + bias of each tile, M [16][c_out][tiles], into its rows of the frame's
/// output `y` (c_out, h, w).
/// A^T = [1 1 1 0; 0 1 -1 -1]. Built for AVX2 too.
#[multiversion(targets("x86_64+avx2"))]
fn transform_output<T: Elem>(s: &Shape3x3, m: &[T], b: &[T], (ty0, ty1): (usize, usize), y: &mut [T], rows: &mut [Vec<T>; 8]) {
    let (tw, _) = s.tiles();
    let nt = (ty1 - ty0) * tw;
    for r in rows.iter_mut() {
        r.clear();
        r.resize(tw, T::ZERO);
    }
    let [s00, s01, s02, s03, s10, s11, s12, s13] = rows;
    for co in 0..s.c_out {
        let bias = b[co];
        for ty in ty0..ty1 {
            let t0 = (ty - ty0) * tw;
            let me = |e: usize| &m[(e * s.c_out + co) * nt + t0..][..tw];
            // A^T M: s_0j = M_0j + M_1j + M_2j, s_1j = M_1j - M_2j - M_3j.
            for (j, (top, bottom)) in [(&mut *s00, &mut *s10), (&mut *s01, &mut *s11), (&mut *s02, &mut *s12), (&mut *s03, &mut *s13)]
                .into_iter()
                .enumerate()
            {
                let (m0, m1, m2, m3) = (me(j), me(4 + j), me(8 + j), me(12 + j));
                let m = m0.iter().zip(m1).zip(m2.iter().zip(m3));
                for ((t, b), ((&m0, &m1), (&m2, &m3))) in top.iter_mut().zip(bottom.iter_mut()).zip(m) {
                    (*t, *b) = (m0 + m1 + m2, m1 - m2 - m3);
                }
            }
            // (A^T M) A, interleaved into the tile's two output rows.
            for (a, (c0, c1, c2, c3)) in [(&*s00, &*s01, &*s02, &*s03), (&*s10, &*s11, &*s12, &*s13)].into_iter().enumerate() {
                let oy = 2 * ty + a;
                if oy >= s.h {
                    break;
                }
                let row = &mut y[(co * s.h + oy) * s.w..][..s.w];
                let (pairs, rest) = row.split_at_mut(s.w / 2 * 2);
                let c = c0.iter().zip(c1).zip(c2.iter().zip(c3));
                for (px, ((&c0, &c1), (&c2, &c3))) in pairs.chunks_exact_mut(2).zip(c) {
                    px[0] = c0 + c1 + c2 + bias;
                    px[1] = c1 - c2 - c3 + bias;
                }
                if let Some(px) = rest.first_mut() {
                    let t = tw - 1;
                    *px = c0[t] + c1[t] + c2[t] + bias;
                }
            }
        }
    }
}

/// Per-frame buffers, reused across its bands.
struct Scratch<T> {
    v: Vec<T>,
    m: Vec<T>,
    rows: [Vec<T>; 8],
}

/// One frame x (c_in, h, w) into y (c_out, h, w), band by band of tile rows.
fn frame<T: Elem>(s: &Shape3x3, x: &[T], u: &[T], b: &[T], y: &mut [T], par: Parallelism) {
    let (tw, th) = s.tiles();
    let rows = s.band_rows();
    let mut sc = Scratch { v: Vec::new(), m: Vec::new(), rows: Default::default() };
    for ty0 in (0..th).step_by(rows) {
        let tys = (ty0, (ty0 + rows).min(th));
        let nt = (tys.1 - tys.0) * tw;
        sc.v.resize(16 * s.c_in * nt, T::ZERO);
        sc.m.resize(16 * s.c_out * nt, T::ZERO);
        transform_input(s, x, tys, &mut sc.v, &mut sc.rows);
        for e in 0..16 {
            let lhs = MatRef { data: &u[e * s.c_out * s.c_in..], rs: s.c_in, cs: 1 };
            let rhs = MatRef { data: &sc.v[e * s.c_in * nt..], rs: nt, cs: 1 };
            gemm_into((s.c_out, nt, s.c_in), &mut sc.m[e * s.c_out * nt..], nt, lhs, rhs, false, par);
        }
        transform_output(s, &sc.m, b, tys, y, &mut sc.rows);
    }
}

/// y (n, c_out, h, w) = conv3x3(x, w, padding 1) + b, x (n, c_in, h, w), w (c_out, c_in, 3, 3).
/// Frames go to rayon threads one each when there are enough of them, else gemm threads
/// inside each product, as `ops::conv2d` does; gemm splits no sums, so the results do not
/// depend on the thread count.
pub(crate) fn conv3x3<T: Elem>(s: &Shape3x3, x: &[T], w: &[T], b: &[T]) -> Vec<T> {
    let u = transform_kernels(w, s.c_out, s.c_in);
    let (fx, fy) = (s.c_in * s.h * s.w, s.c_out * s.h * s.w);
    let mut y = vec![T::ZERO; s.n * fy];
    let threads = rayon::current_num_threads();
    if threads > 1 && s.n >= threads {
        y.par_chunks_mut(fy).enumerate().for_each(|(f, yf)| frame(s, &x[f * fx..][..fx], &u, b, yf, Parallelism::None));
    } else {
        let par = if threads > 1 { Parallelism::Rayon(threads) } else { Parallelism::None };
        for (f, yf) in y.chunks_mut(fy).enumerate() {
            frame(s, &x[f * fx..][..fx], &u, b, yf, par);
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3x3 "same" correlation in f64, the reference.
    fn direct(s: &Shape3x3, x: &[f64], w: &[f64], b: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; s.n * s.c_out * s.h * s.w];
        for f in 0..s.n {
            for co in 0..s.c_out {
                for oy in 0..s.h {
                    for ox in 0..s.w {
                        let mut acc = b[co];
                        for ci in 0..s.c_in {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (iy, ix) = ((oy + ky).wrapping_sub(1), (ox + kx).wrapping_sub(1));
                                    if iy < s.h && ix < s.w {
                                        acc += x[((f * s.c_in + ci) * s.h + iy) * s.w + ix] * w[((co * s.c_in + ci) * 3 + ky) * 3 + kx];
                                    }
                                }
                            }
                        }
                        y[((f * s.c_out + co) * s.h + oy) * s.w + ox] = acc;
                    }
                }
            }
        }
        y
    }

    /// Uniform values in [-1, 1) from a fixed seed.
    fn noise(len: usize, seed: u64) -> Vec<f64> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn winograd_equals_the_direct_convolution() {
        // Odd and even sizes (an odd side's last tile hangs over the edge), several bands
        // per frame, one band, several frames, channel counts either side of each other.
        let shapes = [(1, 3, 5, 7, 9), (2, 8, 4, 6, 4), (1, 16, 16, 40, 128), (3, 12, 20, 9, 10), (1, 4, 4, 1, 1), (1, 5, 3, 2, 3)];
        for (i, &(n, c_in, c_out, h, w)) in shapes.iter().enumerate() {
            let s = Shape3x3 { n, c_in, c_out, h, w };
            let x = noise(n * c_in * h * w, 3 * i as u64 + 1);
            let k = noise(c_out * c_in * 9, 3 * i as u64 + 2);
            let b = noise(c_out, 3 * i as u64 + 3);
            let want = direct(&s, &x, &k, &b);
            let got = conv3x3(&s, &x, &k, &b);
            assert_eq!(got.len(), want.len(), "{s:?}");
            let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(err < 1e-12, "{s:?}: max error {err:e}");
            // f32 rounds differently from im2col, by little.
            let f = |v: &[f64]| v.iter().map(|&v| v as f32).collect::<Vec<f32>>();
            let got32 = conv3x3(&s, &f(&x), &f(&k), &f(&b));
            let err32 = got32.iter().zip(&want).map(|(&a, b)| (a as f64 - b).abs()).fold(0.0, f64::max);
            assert!(err32 < 1e-5 * (9 * c_in) as f64, "{s:?}: max f32 error {err32:e}");
        }
    }

    #[test]
    fn winograd_results_do_not_depend_on_the_thread_count() {
        let s = Shape3x3 { n: 3, c_in: 16, c_out: 24, h: 36, w: 70 };
        let f = |v: Vec<f64>| v.into_iter().map(|v| v as f32).collect::<Vec<f32>>();
        let (x, k, b) = (f(noise(3 * 16 * 36 * 70, 7)), f(noise(24 * 16 * 9, 8)), f(noise(24, 9)));
        let on = |t: usize| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap().install(|| conv3x3(&s, &x, &k, &b));
        let one = on(1);
        assert!(one == on(2) && one == on(3), "bit-identical on 1, 2 and 3 threads");
        let single = Shape3x3 { n: 1, ..s };
        let first = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(|| conv3x3(&single, &x, &k, &b));
        assert!(first[..] == one[..first.len()], "a frame alone gives the bits it gives among others");
    }
}
