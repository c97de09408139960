//! Fragment loss: Bernoulli or Gilbert-Elliott (a two-state Markov chain,
//! stepping once per fragment). The model's parameters are scenario data
//! (`sim::scenario::channel::LossModel`); this is its behaviour.

use rand::Rng;
pub use sim::scenario::channel::LossModel;

/// Long-run fragment loss rate of a model.
pub fn stationary_loss(model: &LossModel) -> f64 {
    match *model {
        LossModel::None => 0.0,
        LossModel::Bernoulli { p } => p,
        LossModel::GilbertElliott {
            p_gb,
            p_bg,
            loss_good,
            loss_bad,
        } => {
            let bad = if p_gb + p_bg > 0.0 { p_gb / (p_gb + p_bg) } else { 0.0 };
            (1.0 - bad) * loss_good + bad * loss_bad
        }
    }
}

/// The evolving state of a link's loss process.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LossState {
    bad: bool,
}

impl LossState {
    /// Draws whether the next fragment is lost.
    pub fn next_lost<R: Rng>(&mut self, model: &LossModel, rng: &mut R) -> bool {
        match *model {
            LossModel::None => false,
            LossModel::Bernoulli { p } => rng.random::<f64>() < p,
            LossModel::GilbertElliott {
                p_gb,
                p_bg,
                loss_good,
                loss_bad,
            } => {
                let flip = rng.random::<f64>() < if self.bad { p_bg } else { p_gb };
                if flip {
                    self.bad = !self.bad;
                }
                rng.random::<f64>() < if self.bad { loss_bad } else { loss_good }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn gilbert_elliott_long_run_rate_matches_stationary_within_one_percent() {
        let m = LossModel::GilbertElliott {
            p_gb: 0.02,
            p_bg: 0.25,
            loss_good: 0.005,
            loss_bad: 0.6,
        };
        let expected = stationary_loss(&m);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut s = LossState::default();
        let n = 100_000;
        let lost = (0..n).filter(|_| s.next_lost(&m, &mut rng)).count() as f64 / n as f64;
        // Within one percentage point of the stationary rate (4.9% here). A
        // relative 1% would be below the sampling error of a bursty process
        // over 1e5 fragments (about 0.2 points).
        assert!((lost - expected).abs() < 0.01, "lost {lost} vs stationary {expected}");
    }

    #[test]
    fn bernoulli_rate() {
        let m = LossModel::Bernoulli { p: 0.1 };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut s = LossState::default();
        let lost = (0..100_000).filter(|_| s.next_lost(&m, &mut rng)).count() as f64 / 1e5;
        assert!((lost - 0.1).abs() < 0.003, "{lost}");
        assert_eq!(stationary_loss(&m), 0.1);
    }
}
