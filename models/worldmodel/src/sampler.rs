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
        let mut idx: Vec<usize> = (0..logits.len()).collect();
        let by_logit = |a: &usize, b: &usize| logits[*b].total_cmp(&logits[*a]).then(a.cmp(b));
        if let Some(k) = self.cfg.top_k {
            if k < idx.len() {
                idx.select_nth_unstable_by(k - 1, by_logit);
                idx.truncate(k);
            }
        }
        idx.sort_unstable_by(by_logit);
        let inv_t = 1.0 / self.cfg.temperature;
        let max = logits[idx[0]] as f64;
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
