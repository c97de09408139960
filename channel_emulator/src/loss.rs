//! Fragment loss: Bernoulli or Gilbert-Elliott (a two-state Markov chain,
//! stepping once per fragment).

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Loss model of a link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LossModel {
    #[default]
    None,
    /// Each fragment lost independently with probability `p`.
    Bernoulli { p: f64 },
    /// Good/bad states: p_gb = P(good -> bad), p_bg = P(bad -> good) per fragment;
    /// a fragment is lost with `loss_good` in the good state and `loss_bad` in the bad one.
    GilbertElliott {
        p_gb: f64,
        p_bg: f64,
        loss_good: f64,
        loss_bad: f64,
    },
}

impl LossModel {
    /// Long-run fragment loss rate.
    pub fn stationary_loss(&self) -> f64 {
        match *self {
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

    /// Checks probabilities are in 0..=1; returns the offending field.
    pub fn check(&self) -> Result<(), &'static str> {
        let ok = |p: f64| (0.0..=1.0).contains(&p);
        match *self {
            LossModel::None => Ok(()),
            LossModel::Bernoulli { p } => ok(p).then_some(()).ok_or("p"),
            LossModel::GilbertElliott {
                p_gb,
                p_bg,
                loss_good,
                loss_bad,
            } => {
                for (name, v) in [
                    ("p_gb", p_gb),
                    ("p_bg", p_bg),
                    ("loss_good", loss_good),
                    ("loss_bad", loss_bad),
                ] {
                    if !ok(v) {
                        return Err(name);
                    }
                }
                Ok(())
            }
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
        let expected = m.stationary_loss();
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
        assert_eq!(LossModel::Bernoulli { p: 1.5 }.check(), Err("p"));
    }
}
