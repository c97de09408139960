//! Pose noise on the transmitted sender pose: x, y in metres and yaw in
//! degrees, Gaussian N(0, sigma^2) or Laplace with the same standard
//! deviation. Each (link, frame) draws from its own seeded stream, so the
//! noise is independent across links and frames and the same whatever order
//! messages are processed in (OpenCOOD, by contrast, re-seeds every call and
//! so applies one constant bias).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Noise distribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NoiseDistribution {
    #[default]
    Gaussian,
    Laplace,
}

/// Pose-noise settings of a link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PoseNoise {
    /// Standard deviation on x and y, metres.
    #[serde(default)]
    pub sigma_p_m: f64,
    /// Standard deviation on yaw, degrees.
    #[serde(default)]
    pub sigma_r_deg: f64,
    #[serde(default)]
    pub distribution: NoiseDistribution,
}

/// One draw: offsets added to the sender's x, y (m) and yaw (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseOffset {
    pub dx: f64,
    pub dy: f64,
    pub dyaw: f64,
}

impl PoseNoise {
    /// The offset for `sender`'s message of `frame` under run seed `seed`.
    pub fn draw(&self, seed: u64, sender: usize, frame: u64) -> PoseOffset {
        let mut rng = ChaCha8Rng::seed_from_u64(
            seed ^ 0x7053_4e4f_4953_4500 ^ (sender as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ frame.rotate_left(32),
        );
        let mut sample = |sigma: f64| -> f64 {
            if sigma <= 0.0 {
                return 0.0;
            }
            match self.distribution {
                NoiseDistribution::Gaussian => Normal::new(0.0, sigma).expect("sigma > 0").sample(&mut rng),
                NoiseDistribution::Laplace => {
                    // Laplace with scale b = sigma / sqrt(2) has standard deviation sigma.
                    let b = sigma / std::f64::consts::SQRT_2;
                    let u: f64 = rand::Rng::random_range(&mut rng, -0.5..0.5);
                    -b * u.signum() * (1.0 - 2.0 * u.abs()).max(1e-300).ln()
                }
            }
        };
        PoseOffset {
            dx: sample(self.sigma_p_m),
            dy: sample(self.sigma_p_m),
            dyaw: sample(self.sigma_r_deg).to_radians(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(v: &[f64]) -> (f64, f64) {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (
            m,
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt(),
        )
    }

    #[test]
    fn sample_statistics_match_sigma_for_both_distributions() {
        for distribution in [NoiseDistribution::Gaussian, NoiseDistribution::Laplace] {
            let n = PoseNoise {
                sigma_p_m: 0.4,
                sigma_r_deg: 0.4,
                distribution,
            };
            let draws: Vec<PoseOffset> = (0..20_000).map(|f| n.draw(11, (f % 3) as usize, f / 3)).collect();
            let (mx, sx) = stats(&draws.iter().map(|d| d.dx).collect::<Vec<_>>());
            let (my, sy) = stats(&draws.iter().map(|d| d.dy).collect::<Vec<_>>());
            let (mr, sr) = stats(&draws.iter().map(|d| d.dyaw.to_degrees()).collect::<Vec<_>>());
            for (m, s) in [(mx, sx), (my, sy), (mr, sr)] {
                assert!(m.abs() < 0.015, "{distribution:?} mean {m}");
                assert!((s - 0.4).abs() < 0.02, "{distribution:?} sigma {s}");
            }
        }
    }

    #[test]
    fn draws_are_independent_per_link_and_frame_and_reproducible() {
        let n = PoseNoise {
            sigma_p_m: 0.2,
            sigma_r_deg: 0.2,
            distribution: NoiseDistribution::Gaussian,
        };
        assert_eq!(n.draw(1, 0, 5), n.draw(1, 0, 5));
        assert_ne!(n.draw(1, 0, 5), n.draw(1, 0, 6));
        assert_ne!(n.draw(1, 0, 5), n.draw(1, 1, 5));
        assert_ne!(n.draw(1, 0, 5), n.draw(2, 0, 5));
        let zero = PoseNoise::default().draw(1, 0, 5);
        assert_eq!((zero.dx, zero.dy, zero.dyaw), (0.0, 0.0, 0.0));
    }
}
