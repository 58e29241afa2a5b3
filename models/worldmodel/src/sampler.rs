//! Token sampling: temperature, top-k (official default 30), top-p, fixed seed. Pose guidance,
//! which combines two rows' logits before sampling, lives in [`crate::Rollout`].

use anyhow::{bail, Result};
use candle_core::{DType, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How the random streams of several branches relate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BranchNoise {
    /// Every branch draws the same random numbers, so branches that differ only in their
    /// path (straight vs curved from one context) differ only because of the path.
    Shared,
    /// Each branch gets its own stream (diverse samples of one path).
    Independent,
}

/// Sampling settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SamplerConfig {
    /// Softmax temperature; 0 means greedy (argmax).
    pub temperature: f64,
    /// Keep only the k most likely tokens (None: all).
    pub top_k: Option<usize>,
    /// Keep the smallest set of tokens whose probability reaches p (None: all).
    pub top_p: Option<f64>,
    /// Seed of the random streams.
    pub seed: u64,
    /// Random streams across branches.
    pub branch_noise: BranchNoise,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self { temperature: 1.0, top_k: Some(30), top_p: None, seed: 0, branch_noise: BranchNoise::Shared }
    }
}

impl SamplerConfig {
    /// Greedy decoding (deterministic regardless of seed).
    pub fn greedy() -> Self {
        Self { temperature: 0.0, ..Self::default() }
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<()> {
        if !(self.temperature.is_finite() && self.temperature >= 0.0) {
            bail!("sampler: temperature {} must be finite and >= 0", self.temperature);
        }
        if self.top_k == Some(0) {
            bail!("sampler: top_k must be >= 1");
        }
        if let Some(p) = self.top_p {
            if !(p > 0.0 && p <= 1.0) {
                bail!("sampler: top_p {p} must be in (0, 1]");
            }
        }
        Ok(())
    }
}

/// Per-branch random streams and the sampling rule.
#[derive(Debug, Clone)]
pub struct Sampler {
    cfg: SamplerConfig,
    rngs: Vec<ChaCha8Rng>,
}

/// Ids by logit, best first, ties by lower id: the order of `total_cmp` on the logits,
/// descending, then the id. Each logit becomes a u32 key whose ascending order is that
/// descending order, and a stable radix sort by it keeps ties in id order: a few linear
/// passes instead of a comparator reading two logits per comparison (full-vocabulary
/// sampling sorts every token's logits).
fn sorted_by_logit(logits: &[f32]) -> Vec<usize> {
    // f32 bits mapped so unsigned order is total_cmp's order, then flipped for descending.
    let descending = |x: f32| {
        let b = x.to_bits();
        !(if b & 0x8000_0000 != 0 { !b } else { b | 0x8000_0000 })
    };
    let mut idx: Vec<usize> = (0..logits.len()).collect();
    radsort::sort_by_key(&mut idx, |&i| descending(logits[i]));
    idx
}

/// The candidate `u` (in [0, 1)) falls on when each takes its share exp(arg) of the total,
/// `idx` best first (arg 0 for the first). The exps are taken only as far as they count:
/// below exp(-37) a term is under half an ulp of a total that is already >= 1, so adding it
/// changes nothing, and the walk rarely goes past the first few. The same draw, bit for bit,
/// as summing and walking every candidate.
fn draw(idx: &[usize], arg: impl Fn(usize) -> f64, u: f64) -> usize {
    let mut total = 0.0;
    for &i in idx {
        let a = arg(i);
        if a < -37.0 {
            break;
        }
        total += a.exp();
    }
    let mut target = u * total;
    for &i in idx {
        let q = arg(i).exp();
        if target < q {
            return i;
        }
        target -= q;
    }
    idx[idx.len() - 1]
}

impl Sampler {
    /// A sampler for `branches` rows.
    pub fn new(cfg: SamplerConfig, branches: usize) -> Result<Self> {
        cfg.validate()?;
        let rngs = (0..branches)
            .map(|b| {
                let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
                if cfg.branch_noise == BranchNoise::Independent {
                    rng.set_stream(b as u64);
                }
                rng
            })
            .collect();
        Ok(Self { cfg, rngs })
    }

    /// The settings.
    pub fn config(&self) -> &SamplerConfig {
        &self.cfg
    }

    /// Samples one id per row of (B, V) logits.
    pub fn sample(&mut self, logits: &Tensor) -> Result<Vec<u32>> {
        let (b, _v) = logits.dims2()?;
        if b != self.rngs.len() {
            bail!("sampler built for {} branches got logits of shape {:?}", self.rngs.len(), logits.shape());
        }
        let rows = logits.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        rows.iter().enumerate().map(|(i, row)| self.sample_row(i, row)).collect()
    }

    /// Samples one id from one row of logits for branch `branch`.
    pub fn sample_row(&mut self, branch: usize, logits: &[f32]) -> Result<u32> {
        if logits.is_empty() {
            bail!("sampler: empty logits");
        }
        if logits.iter().any(|x| x.is_nan()) {
            bail!("sampler: logits contain NaN");
        }
        let rng = &mut self.rngs[branch];
        // Always draw, so greedy and sampled runs stay in step across branches.
        let u: f64 = rng.random();
        if self.cfg.temperature == 0.0 {
            let best = (0..logits.len()).max_by(|&a, &b| logits[a].total_cmp(&logits[b]).then(b.cmp(&a)));
            return Ok(best.unwrap_or(0) as u32);
        }
        // Candidates sorted by logit, best first (ties: lower id first, for determinism).
        let by_logit = |a: &usize, b: &usize| logits[*b].total_cmp(&logits[*a]).then(a.cmp(b));
        let idx: Vec<usize> = match self.cfg.top_k {
            Some(k) if k < logits.len() => {
                let mut idx: Vec<usize> = (0..logits.len()).collect();
                idx.select_nth_unstable_by(k - 1, by_logit);
                idx.truncate(k);
                idx.sort_unstable_by(by_logit);
                idx
            }
            _ => sorted_by_logit(logits),
        };
        let inv_t = 1.0 / self.cfg.temperature;
        let max = logits[idx[0]] as f64;
        if self.cfg.top_p.is_none() {
            return Ok(draw(&idx, |i| (logits[i] as f64 - max) * inv_t, u) as u32);
        }
        let mut probs: Vec<f64> = idx.iter().map(|&i| ((logits[i] as f64 - max) * inv_t).exp()).collect();
        let total: f64 = probs.iter().sum();
        if let Some(p) = self.cfg.top_p {
            let mut acc = 0.0;
            let mut keep = probs.len();
            for (i, q) in probs.iter().enumerate() {
                acc += q / total;
                if acc >= p {
                    keep = i + 1;
                    break;
                }
            }
            probs.truncate(keep);
        }
        let total: f64 = probs.iter().sum();
        let mut target = u * total;
        for (j, q) in probs.iter().enumerate() {
            if target < *q {
                return Ok(idx[j] as u32);
            }
            target -= q;
        }
        Ok(idx[probs.len() - 1] as u32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_key_sort_orders_as_the_logit_comparator() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        // Ties, both zeros, negatives, infinities and subnormals among ordinary values.
        let mut logits: Vec<f32> = (0..3000).map(|_| (rng.random::<f32>() - 0.5) * 40.0).collect();
        logits.extend([0.0, -0.0, 0.0, f32::INFINITY, f32::NEG_INFINITY, 1e-40, -1e-40, 3.5, 3.5, -7.25, -7.25]);
        logits.extend((0..200).map(|i| (i % 7) as f32));
        let mut want: Vec<usize> = (0..logits.len()).collect();
        want.sort_unstable_by(|a, b| logits[*b].total_cmp(&logits[*a]).then(a.cmp(b)));
        assert_eq!(sorted_by_logit(&logits), want);
    }

    /// `draw` against summing and walking every candidate's share (the sampler before it).
    #[test]
    fn draw_matches_the_full_sum_and_walk() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for spread in [0.5f32, 5.0, 60.0] {
            let logits: Vec<f32> = (0..4096).map(|_| (rng.random::<f32>() - 0.5) * spread).collect();
            let idx = sorted_by_logit(&logits);
            let max = logits[idx[0]] as f64;
            let probs: Vec<f64> = idx.iter().map(|&i| (logits[i] as f64 - max).exp()).collect();
            let total: f64 = probs.iter().sum();
            for _ in 0..2000 {
                let u: f64 = rng.random();
                let mut target = u * total;
                let mut want = idx[idx.len() - 1];
                for (j, q) in probs.iter().enumerate() {
                    if target < *q {
                        want = idx[j];
                        break;
                    }
                    target -= q;
                }
                assert_eq!(draw(&idx, |i| logits[i] as f64 - max, u), want, "spread {spread}, u {u}");
            }
        }
    }
}
