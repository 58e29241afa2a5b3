//! The statistics of a pairwise study: Wilson score intervals for proportions, an exact
//! sign test, Bradley-Terry strengths (Hunter's MM algorithm) and a participant-level
//! bootstrap for their intervals.
//!
//! Conventions (also in docs/study.md):
//! - Win rates count every vote, ties included: `a wins / n`, `ties / n` and `b wins / n`
//!   add up to 1 and are each shown with a 95% Wilson interval. The sign test ignores ties.
//! - Bradley-Terry counts a tie as half a win for each side, and adds a weak symmetric
//!   prior (`BT_PRIOR` wins each way for every pair) so a condition that never wins still
//!   gets a finite strength. Strengths are normalised to sum to 1; P(i beats j) is
//!   `s_i / (s_i + s_j)`.
//! - The bootstrap resamples participants (not votes), since one person's votes are not
//!   independent, with a fixed seed so that the same votes give the same intervals.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// z of a two-sided 95% interval.
pub const Z95: f64 = 1.959_963_984_540_054;
/// Pseudo-wins each way per pair added by [`bradley_terry`].
pub const BT_PRIOR: f64 = 0.1;

/// A point estimate with an interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    pub p: f64,
    pub lo: f64,
    pub hi: f64,
}

/// The Wilson score interval of `k` successes in `n` trials at `z` (None when n = 0).
pub fn wilson(k: u64, n: u64, z: f64) -> Option<Interval> {
    if n == 0 || k > n {
        return None;
    }
    let (kf, nf) = (k as f64, n as f64);
    let p = kf / nf;
    let z2 = z * z;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = z / denom * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt();
    // At k = 0 or k = n the bound is exactly 0 or 1 (rounding would leave 1e-17).
    let lo = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if k == n { 1.0 } else { (centre + half).min(1.0) };
    Some(Interval { p, lo, hi })
}

/// Two-sided exact sign test of `wins` against `losses` (ties left out): the probability,
/// under a fair coin, of a split at least this uneven. 1 when there are no votes.
pub fn sign_test(wins: u64, losses: u64) -> f64 {
    let n = wins + losses;
    if n == 0 {
        return 1.0;
    }
    let k = wins.min(losses);
    // P(X <= k) for X ~ Bin(n, 1/2), summed in log space (n may be in the thousands).
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_c = 0.0f64; // ln C(n, 0)
    let mut tail = 0.0f64;
    for i in 0..=k {
        if i > 0 {
            ln_c += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_c + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// Square matrix of wins: `w[i][j]` is how often condition i was preferred to j (a tie
/// adds 0.5 to both `w[i][j]` and `w[j][i]`).
pub type WinMatrix = Vec<Vec<f64>>;

/// An `m x m` zero matrix.
pub fn zero_matrix(m: usize) -> WinMatrix {
    vec![vec![0.0; m]; m]
}

/// Bradley-Terry strengths of `m` conditions from a win matrix (summing to 1), fitted by
/// the MM algorithm of Hunter (2004, "MM algorithms for generalized Bradley-Terry
/// models"), with `prior` pseudo-wins each way added to every pair.
pub fn bradley_terry(w: &WinMatrix, prior: f64) -> Vec<f64> {
    let m = w.len();
    if m == 0 {
        return Vec::new();
    }
    let wins: Vec<f64> = (0..m).map(|i| (0..m).filter(|&j| j != i).map(|j| w[i][j] + prior).sum()).collect();
    let games = |i: usize, j: usize| w[i][j] + w[j][i] + 2.0 * prior;
    let mut p = vec![1.0 / m as f64; m];
    // Relative changes below 1e-10 move strengths far less than any interval is wide.
    for _ in 0..10_000 {
        let mut next: Vec<f64> = (0..m)
            .map(|i| {
                let d: f64 = (0..m).filter(|&j| j != i).map(|j| games(i, j) / (p[i] + p[j])).sum();
                if d > 0.0 {
                    wins[i] / d
                } else {
                    p[i]
                }
            })
            .collect();
        let total: f64 = next.iter().sum();
        if total.is_nan() || total <= 0.0 {
            return vec![1.0 / m as f64; m];
        }
        next.iter_mut().for_each(|x| *x /= total);
        let change = next.iter().zip(&p).map(|(a, b)| ((a - b) / b).abs()).fold(0.0, f64::max);
        p = next;
        if change < 1e-10 {
            break;
        }
    }
    p
}

/// Bradley-Terry strengths with percentile bootstrap intervals. `units` holds one win
/// matrix per participant; each of `samples` replicates draws as many participants with
/// replacement from a ChaCha8 stream seeded with `seed`.
pub fn bootstrap_bradley_terry(units: &[WinMatrix], m: usize, samples: usize, seed: u64, level: f64) -> Vec<Interval> {
    let total = sum_matrices(units.iter(), m);
    let point = bradley_terry(&total, BT_PRIOR);
    if units.is_empty() || samples == 0 {
        return point.into_iter().map(|p| Interval { p, lo: p, hi: p }).collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut draws: Vec<Vec<f64>> = vec![Vec::with_capacity(samples); m];
    for _ in 0..samples {
        let picked = (0..units.len()).map(|_| &units[rng.random_range(0..units.len())]);
        let s = bradley_terry(&sum_matrices(picked, m), BT_PRIOR);
        for (d, v) in draws.iter_mut().zip(s) {
            d.push(v);
        }
    }
    let tail = (1.0 - level) / 2.0;
    point
        .into_iter()
        .zip(draws)
        .map(|(p, mut d)| {
            d.sort_by(|a, b| a.total_cmp(b));
            Interval { p, lo: quantile(&d, tail), hi: quantile(&d, 1.0 - tail) }
        })
        .collect()
}

fn sum_matrices<'a>(ms: impl Iterator<Item = &'a WinMatrix>, m: usize) -> WinMatrix {
    let mut out = zero_matrix(m);
    for w in ms {
        for i in 0..m {
            for j in 0..m {
                out[i][j] += w[i][j];
            }
        }
    }
    out
}

/// The `q` quantile of sorted values, interpolating linearly between order statistics.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos - pos.floor());
    if i + 1 >= sorted.len() {
        sorted[sorted.len() - 1]
    } else {
        sorted[i] * (1.0 - frac) + sorted[i + 1] * frac
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn wilson_matches_published_values() {
        // Known values (e.g. Newcombe 1998, Wikipedia's 81/263 example), to 4 decimals.
        for (k, n, lo, hi) in [(0, 10, 0.0, 0.2775), (1, 10, 0.0179, 0.4042), (5, 10, 0.2366, 0.7634), (4, 20, 0.0807, 0.4160), (81, 263, 0.2553, 0.3662), (10, 10, 0.7225, 1.0)] {
            let w = wilson(k, n, Z95).unwrap();
            assert!(close(w.lo, lo, 5e-5) && close(w.hi, hi, 5e-5), "{k}/{n}: [{}, {}] != [{lo}, {hi}]", w.lo, w.hi);
            assert!(close(w.p, k as f64 / n as f64, 1e-12));
        }
        assert_eq!(wilson(0, 0, Z95), None);
        assert_eq!(wilson(0, 10, Z95).unwrap().lo, 0.0);
        assert_eq!(wilson(10, 10, Z95).unwrap().hi, 1.0);
    }

    #[test]
    fn sign_test_is_exact() {
        // 9 vs 1: 2 * (1 + 10) / 1024.
        assert!(close(sign_test(9, 1), 22.0 / 1024.0, 1e-12));
        assert!(close(sign_test(1, 9), 22.0 / 1024.0, 1e-12));
        assert_eq!(sign_test(5, 5), 1.0);
        assert_eq!(sign_test(0, 0), 1.0);
        assert!(sign_test(600, 400) < 1e-8 && sign_test(600, 400) > 0.0);
    }

    /// Votes drawn from a Bradley-Terry model with `strengths`.
    fn synthetic(strengths: &[f64], per_pair: usize, tie_rate: f64, seed: u64) -> Vec<WinMatrix> {
        let m = strengths.len();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // 20 participants, each voting on every pair `per_pair / 20` times.
        (0..20)
            .map(|_| {
                let mut w = zero_matrix(m);
                for i in 0..m {
                    for j in i + 1..m {
                        for _ in 0..per_pair / 20 {
                            if rng.random::<f64>() < tie_rate {
                                w[i][j] += 0.5;
                                w[j][i] += 0.5;
                            } else if rng.random::<f64>() < strengths[i] / (strengths[i] + strengths[j]) {
                                w[i][j] += 1.0;
                            } else {
                                w[j][i] += 1.0;
                            }
                        }
                    }
                }
                w
            })
            .collect()
    }

    #[test]
    fn bradley_terry_recovers_known_strengths() {
        let truth = [0.4, 0.3, 0.2, 0.1];
        let units = synthetic(&truth, 400, 0.0, 1);
        let fit = bradley_terry(&sum_matrices(units.iter(), 4), BT_PRIOR);
        assert!(close(fit.iter().sum::<f64>(), 1.0, 1e-9));
        for w in fit.windows(2) {
            assert!(w[0] > w[1], "order recovered: {fit:?}");
        }
        for (f, t) in fit.iter().zip(truth) {
            assert!(close(*f, t, 0.04), "{fit:?} vs {truth:?}");
        }
        // Ties dilute the differences but keep the order.
        let fit = bradley_terry(&sum_matrices(synthetic(&truth, 400, 0.3, 2).iter(), 4), BT_PRIOR);
        assert!(fit.windows(2).all(|w| w[0] > w[1]), "{fit:?}");
    }

    #[test]
    fn bradley_terry_stays_finite_when_one_never_wins() {
        let w = vec![vec![0.0, 10.0], vec![0.0, 0.0]];
        let s = bradley_terry(&w, BT_PRIOR);
        assert!(s.iter().all(|x| x.is_finite() && *x > 0.0) && s[0] > 0.95, "{s:?}");
        // Two equal conditions are equal.
        let s = bradley_terry(&vec![vec![0.0, 5.0], vec![5.0, 0.0]], BT_PRIOR);
        assert!(close(s[0], 0.5, 1e-9));
    }

    #[test]
    fn bootstrap_is_deterministic_and_covers_the_estimate() {
        let units = synthetic(&[0.5, 0.3, 0.2], 200, 0.1, 3);
        let a = bootstrap_bradley_terry(&units, 3, 300, 42, 0.95);
        let b = bootstrap_bradley_terry(&units, 3, 300, 42, 0.95);
        assert_eq!(a, b, "same seed, same intervals");
        let c = bootstrap_bradley_terry(&units, 3, 300, 43, 0.95);
        assert_ne!(a, c, "another seed, other draws");
        for iv in &a {
            assert!(iv.lo <= iv.p && iv.p <= iv.hi && iv.lo < iv.hi, "{iv:?}");
        }
        assert!(a[0].lo > a[2].hi, "clearly different strengths do not overlap: {a:?}");
        assert_eq!(bootstrap_bradley_terry(&[], 2, 100, 1, 0.95), vec![Interval { p: 0.5, lo: 0.5, hi: 0.5 }; 2]);
    }

    #[test]
    fn quantiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 5.0);
        assert_eq!(quantile(&v, 0.5), 3.0);
        assert!(close(quantile(&v, 0.1), 1.4, 1e-12));
    }
}
