//! Codebook usage statistics: how many codes a set of tokens uses, and how evenly.

use anyhow::{bail, Result};
use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

/// Usage of a codebook over some set of tokens (a batch, or a whole evaluation set).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CodeUsage {
    /// How often each code occurred.
    pub counts: Vec<u64>,
}

impl CodeUsage {
    pub fn new(codebook_size: usize) -> Self {
        Self { counts: vec![0; codebook_size] }
    }

    /// Counts the codes in `codes` (any shape, integer dtype).
    pub fn from_codes(codes: &Tensor, codebook_size: usize) -> Result<Self> {
        let mut u = Self::new(codebook_size);
        u.add(codes)?;
        Ok(u)
    }

    /// Adds the codes of another batch.
    pub fn add(&mut self, codes: &Tensor) -> Result<()> {
        for c in codes.flatten_all()?.to_dtype(DType::U32)?.to_vec1::<u32>()? {
            match self.counts.get_mut(c as usize) {
                Some(n) => *n += 1,
                None => bail!("code {c} is out of range for a codebook of {}", self.counts.len()),
            }
        }
        Ok(())
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Codes that occurred at least once.
    pub fn used(&self) -> usize {
        self.counts.iter().filter(|&&n| n > 0).count()
    }

    /// Codes that never occurred.
    pub fn dead(&self) -> usize {
        self.counts.len() - self.used()
    }

    /// used / codebook size.
    pub fn usage_fraction(&self) -> f64 {
        self.used() as f64 / self.counts.len().max(1) as f64
    }

    /// exp(entropy) of the code distribution: K when all codes are equally likely.
    pub fn perplexity(&self) -> f64 {
        let total = self.total() as f64;
        if total == 0.0 {
            return 0.0;
        }
        let h: f64 = self
            .counts
            .iter()
            .filter(|&&n| n > 0)
            .map(|&n| {
                let p = n as f64 / total;
                -p * p.ln()
            })
            .sum();
        h.exp()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_perplexity_and_dead_codes() -> Result<()> {
        let codes = Tensor::new(&[[0u32, 1], [1, 0]], &candle_core::Device::Cpu)?;
        let mut u = CodeUsage::from_codes(&codes, 4)?;
        assert_eq!((u.used(), u.dead(), u.usage_fraction()), (2, 2, 0.5));
        assert!((u.perplexity() - 2.0).abs() < 1e-12);
        u.add(&Tensor::new(&[2u32, 3, 2, 3], &candle_core::Device::Cpu)?)?;
        assert!((u.perplexity() - 4.0).abs() < 1e-12 && u.dead() == 0 && u.total() == 8);
        let e = u.add(&Tensor::new(&[4u32], &candle_core::Device::Cpu)?).unwrap_err().to_string();
        assert!(e.contains("code 4 is out of range for a codebook of 4"), "{e}");
        Ok(())
    }
}
