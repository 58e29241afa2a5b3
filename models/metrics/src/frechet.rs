//! The Fréchet distance between two Gaussians fitted to feature sets (FID, FVD):
//! `|mu_a - mu_b|^2 + tr(S_a) + tr(S_b) - 2 tr((S_a S_b)^(1/2))`.
//!
//! The trace of the matrix square root is computed through symmetric eigendecompositions
//! (faer), never through a general `sqrtm` of the non-symmetric product: each covariance is
//! factored as `S = R R^T` with `R = V diag(sqrt(lambda))` over its numerically nonzero
//! eigenvalues (those above `dim * eps * lambda_max`, the usual rank tolerance), and since
//! the eigenvalues of `S_a S_b` are the squared singular values of `R_a^T R_b`,
//! `tr((S_a S_b)^(1/2)) = sum sigma(R_a^T R_b)`. Taking singular values instead of square
//! roots of eigenvalues keeps rounding at `eps * |S|` rather than `sqrt(eps) * |S|`, and the
//! rank cut makes rank-deficient covariances (fewer samples than dimensions, where scipy's
//! `sqrtm` needs an `eps * I` offset) exact. Everything after the network runs in f64.

use anyhow::{bail, Result};
use faer::{Mat, Side};

/// Feature vectors, row-major [n, dim].
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    pub n: usize,
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Features {
    /// Feature vector `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// Mean and unbiased covariance (divided by n - 1, as `np.cov`) of a feature set.
#[derive(Debug, Clone, PartialEq)]
pub struct Stats {
    pub n: usize,
    pub dim: usize,
    pub mean: Vec<f64>,
    /// Row-major [dim, dim].
    pub cov: Vec<f64>,
}

impl Stats {
    /// Fits the Gaussian; needs at least two vectors.
    pub fn from_features(f: &Features) -> Result<Self> {
        if f.n < 2 || f.data.len() != f.n * f.dim {
            bail!("need >= 2 feature vectors of {} values (got {} vectors, {} values)", f.dim, f.n, f.data.len())
        }
        let (n, d) = (f.n, f.dim);
        let mut mean = vec![0f64; d];
        for i in 0..n {
            for (m, &x) in mean.iter_mut().zip(f.row(i)) {
                *m += x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let xc = Mat::<f64>::from_fn(n, d, |i, j| f.data[i * d + j] as f64 - mean[j]);
        let cov = xc.transpose() * &xc;
        let s = 1.0 / (n - 1) as f64;
        let cov = (0..d * d).map(|k| cov[(k / d, k % d)] * s).collect();
        Ok(Self { n, dim: d, mean, cov })
    }
}

/// The terms of the Fréchet distance, before any clamping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrechetTerms {
    /// `|mu_a - mu_b|^2`
    pub mean: f64,
    /// `tr(S_a)`, `tr(S_b)`
    pub trace_a: f64,
    pub trace_b: f64,
    /// `tr((S_a S_b)^(1/2))`
    pub trace_sqrt: f64,
}

impl FrechetTerms {
    /// `mean + trace_a + trace_b - 2 trace_sqrt` (may round slightly below 0).
    pub fn distance(&self) -> f64 {
        self.mean + self.trace_a + self.trace_b - 2.0 * self.trace_sqrt
    }
}

/// The terms of the Fréchet distance between two fitted Gaussians.
pub fn frechet_terms(a: &Stats, b: &Stats) -> Result<FrechetTerms> {
    if a.dim != b.dim
        || a.mean.len() != a.dim
        || b.mean.len() != b.dim
        || a.cov.len() != a.dim * a.dim
        || b.cov.len() != b.dim * b.dim
    {
        bail!("Fréchet distance of statistics of different sizes ({} vs {})", a.dim, b.dim)
    }
    let d = a.dim;
    let mean: f64 = a.mean.iter().zip(&b.mean).map(|(x, y)| (x - y) * (x - y)).sum();
    let (ra, trace_a) = sqrt_factor(&a.cov, d)?;
    let (rb, trace_b) = sqrt_factor(&b.cov, d)?;
    let trace_sqrt = if ra.ncols() == 0 || rb.ncols() == 0 {
        0.0
    } else {
        let c = ra.transpose() * &rb; // [rank_a, rank_b]
        let sv = c.singular_values().map_err(|e| anyhow::anyhow!("singular values failed: {e:?}"))?;
        sv.iter().sum()
    };
    Ok(FrechetTerms { mean, trace_a, trace_b, trace_sqrt })
}

/// `R` [d, rank] with `R R^T = S` (the symmetrised row-major `cov`) over the eigenvalues above
/// the rank tolerance, and `tr(S)`.
fn sqrt_factor(cov: &[f64], d: usize) -> Result<(Mat<f64>, f64)> {
    let s = Mat::<f64>::from_fn(d, d, |i, j| 0.5 * (cov[i * d + j] + cov[j * d + i]));
    let trace = (0..d).map(|i| s[(i, i)]).sum::<f64>();
    let eig = s.self_adjoint_eigen(Side::Lower).map_err(|e| anyhow::anyhow!("eigendecomposition failed: {e:?}"))?;
    let lam = eig.S().column_vector();
    let u = eig.U();
    let lmax = (0..d).map(|i| lam[i].abs()).fold(0.0, f64::max);
    let tol = d as f64 * f64::EPSILON * lmax;
    let keep: Vec<usize> = (0..d).filter(|&i| lam[i] > tol).collect();
    let r = Mat::<f64>::from_fn(d, keep.len(), |i, j| u[(i, keep[j])] * lam[keep[j]].sqrt());
    Ok((r, trace))
}

/// The Fréchet distance between two fitted Gaussians (>= 0: rounding below 0 is clamped).
pub fn frechet_distance(a: &Stats, b: &Stats) -> Result<f64> {
    Ok(frechet_terms(a, b)?.distance().max(0.0))
}

/// Fits both sets and returns their Fréchet distance.
pub fn frechet_distance_of(a: &Features, b: &Features) -> Result<f64> {
    frechet_distance(&Stats::from_features(a)?, &Stats::from_features(b)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feats(n: usize, dim: usize, seed: u64, shift: f32, scale: f32) -> Features {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let data = (0..n * dim)
            .map(|k| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let u = ((s >> 33) as f32) / (1u64 << 31) as f32 - 0.5;
                u * scale * (1.0 + (k % dim) as f32 * 0.1) + shift
            })
            .collect();
        Features { n, dim, data }
    }

    #[test]
    fn gaussians_with_known_distance() -> Result<()> {
        // diagonal covariances: d = |dmu|^2 + sum (sqrt(a) - sqrt(b))^2
        let a =
            Stats { n: 10, dim: 3, mean: vec![0.0, 1.0, 2.0], cov: vec![4.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 9.0] };
        let b =
            Stats { n: 10, dim: 3, mean: vec![1.0, 1.0, 0.0], cov: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 4.0] };
        let want = 1.0 + 4.0 + (1.0 + 0.0 + 1.0);
        assert!((frechet_distance(&a, &b)? - want).abs() < 1e-10);
        Ok(())
    }

    #[test]
    fn non_diagonal_2x2_matches_closed_form() -> Result<()> {
        // for 2x2, tr(sqrt(M)) = sqrt(tr M + 2 sqrt(det M))
        let sa: [f64; 4] = [2.0, 0.7, 0.7, 1.0];
        let sb: [f64; 4] = [1.5, -0.4, -0.4, 0.8];
        let m = [
            sa[0] * sb[0] + sa[1] * sb[2],
            sa[0] * sb[1] + sa[1] * sb[3],
            sa[2] * sb[0] + sa[3] * sb[2],
            sa[2] * sb[1] + sa[3] * sb[3],
        ];
        let tr_sqrt = (m[0] + m[3] + 2.0 * (m[0] * m[3] - m[1] * m[2]).sqrt()).sqrt();
        let want = 0.25 + 1.0 + (sa[0] + sa[3]) + (sb[0] + sb[3]) - 2.0 * tr_sqrt;
        let a = Stats { n: 5, dim: 2, mean: vec![0.5, 0.0], cov: sa.to_vec() };
        let b = Stats { n: 5, dim: 2, mean: vec![0.0, 1.0], cov: sb.to_vec() };
        assert!((frechet_distance(&a, &b)? - want).abs() < 1e-12, "{} vs {want}", frechet_distance(&a, &b)?);
        Ok(())
    }

    #[test]
    fn self_distance_is_zero_even_rank_deficient() -> Result<()> {
        for &(n, dim) in &[(50, 8), (6, 20)] {
            let f = feats(n, dim, 7, 0.3, 2.0);
            let s = Stats::from_features(&f)?;
            let tr: f64 = (0..dim).map(|i| s.cov[i * dim + i]).sum();
            let d = frechet_terms(&s, &s)?.distance();
            assert!(d.abs() <= 1e-12 * tr, "n={n} dim={dim}: {d} (trace {tr})");
        }
        Ok(())
    }

    #[test]
    fn symmetric_and_growing() -> Result<()> {
        let a = feats(40, 6, 1, 0.0, 1.0);
        let b = feats(40, 6, 2, 0.5, 1.5);
        let c = feats(40, 6, 3, 1.0, 2.0);
        let ab = frechet_distance_of(&a, &b)?;
        assert!((ab - frechet_distance_of(&b, &a)?).abs() < 1e-9 * ab.max(1.0));
        assert!(frechet_distance_of(&a, &c)? > ab);
        Ok(())
    }
}
