use serde::{Deserialize, Serialize};

/// A learning-rate ramp after a warm start: fresh Adam moments take full-size steps at
/// first, so the schedule's rate is scaled linearly up over `steps` steps from `from`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rewarm {
    pub from: usize,
    pub steps: usize,
}

impl Rewarm {
    /// The factor on the schedule's rate at `step`: 1/steps at `from`, 1 from `from + steps - 1`.
    pub fn factor(&self, step: usize) -> f64 {
        ((step.saturating_sub(self.from) + 1) as f64 / self.steps.max(1) as f64).min(1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ramp_rises_linearly_to_one() {
        let r = Rewarm { from: 1000, steps: 4 };
        let f: Vec<f64> = (1000..1006).map(|s| r.factor(s)).collect();
        assert_eq!(f, vec![0.25, 0.5, 0.75, 1.0, 1.0, 1.0]);
        assert_eq!(Rewarm { from: 0, steps: 0 }.factor(0), 1.0);
    }
}
