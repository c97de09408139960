//! Pose noise on the transmitted sender pose: x, y in metres and yaw in
//! degrees, Gaussian N(0, sigma^2) or Laplace with the same standard
//! deviation. Each (link, frame) draws from its own seeded stream, so the
//! noise is independent across links and frames and the same whatever order
//! messages are processed in (OpenCOOD, by contrast, re-seeds every call and
//! so applies one constant bias).

use rand_distr::{Distribution, Normal};
use sim::rng::{Stream, stream_rng};
pub use sim::scenario::channel::{NoiseDistribution, PoseNoise};

/// One draw: offsets added to the sender's x, y (m) and yaw (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseOffset {
    pub dx: f64,
    pub dy: f64,
    pub dyaw: f64,
}

/// The offset for `sender`'s message of `frame` under run seed `seed`.
pub fn draw(noise: &PoseNoise, seed: u64, sender: usize, frame: u64) -> PoseOffset {
    let mut rng = stream_rng(
        seed,
        Stream::PoseNoise {
            sender: sender as u32,
            frame,
        },
    );
    {
        let mut sample = |sigma: f64| -> f64 {
            if sigma <= 0.0 {
                return 0.0;
            }
            match noise.distribution {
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
            dx: sample(noise.sigma_p_m),
            dy: sample(noise.sigma_p_m),
            dyaw: sample(noise.sigma_r_deg).to_radians(),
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
            let draws: Vec<PoseOffset> = (0..20_000).map(|f| draw(&n, 11, (f % 3) as usize, f / 3)).collect();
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
        assert_eq!(draw(&n, 1, 0, 5), draw(&n, 1, 0, 5));
        assert_ne!(draw(&n, 1, 0, 5), draw(&n, 1, 0, 6));
        assert_ne!(draw(&n, 1, 0, 5), draw(&n, 1, 1, 5));
        assert_ne!(draw(&n, 1, 0, 5), draw(&n, 2, 0, 5));
        let zero = draw(&PoseNoise::default(), 1, 0, 5);
        assert_eq!((zero.dx, zero.dy, zero.dyaw), (0.0, 0.0, 0.0));
    }
}
