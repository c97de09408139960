//! Delayed partners: training cooperative models on partner data that is a
//! few frames old, as the fusion server fuses it with
//! `model.max_staleness_ms` (V2X-ViT's delay-aware training).
//!
//! A dataset built with delayed partners stores, beside every sample of
//! frame f, every agent's capture of frame f - d (d drawn per sample from
//! 1..=max frames, seeded by the world and frame). A training step may then
//! put each partner's older capture, at its pose of that time, in place of
//! its fresh one; the ego, and the ground truth (the objects at frame f),
//! stay as they are, exactly what a receiver fusing a stale message sees.

use crate::sample::{AgentSample, Sample};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Every agent's capture some frames before a sample's frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DelayedPartners {
    /// How many frames before the sample's frame these were captured.
    pub frames_before: u64,
    /// The same in seconds (frames_before / the scenario's frame rate): the
    /// staleness the fusion sees.
    pub staleness_s: f64,
    /// Every agent at that frame (the ego included; only partners are used).
    pub agents: Vec<AgentSample>,
}

/// The delay, in frames, of the older capture stored for frame `frame` of
/// world `seed`: uniform in 1..=`max_frames`, capped at the frames before
/// `frame` (0: frame 0, or `max_frames` 0, has none).
pub fn draw_delay(seed: u64, frame: u64, max_frames: u64) -> u64 {
    if max_frames == 0 || frame == 0 {
        return 0;
    }
    let mut rng =
        rand_chacha::ChaCha8Rng::seed_from_u64(sim::rng::mix64(seed ^ frame.wrapping_mul(0xD1B5_4A32_D192_ED03)));
    rng.random_range(1..=max_frames).min(frame)
}

/// Puts every partner's delayed capture in place of its fresh one (matched
/// by name; a partner the delayed capture lacks keeps its fresh data). The
/// ego is the sample's ([`Sample::ego`]) and is never replaced. Returns the
/// names of the partners that are now `delayed.staleness_s` old.
pub fn use_delayed_partners(s: &mut Sample, delayed: &DelayedPartners) -> Vec<String> {
    let ego = s.ego();
    let mut stale = Vec::new();
    for (i, a) in s.agents.iter_mut().enumerate() {
        if i == ego {
            continue;
        }
        if let Some(old) = delayed.agents.iter().find(|d| d.name == a.name) {
            *a = old.clone();
            a.ego = false;
            stale.push(a.name.clone());
        }
    }
    stale
}

/// Whether a training step's sample `k` fuses delayed partners: true with
/// probability `fraction`, from a stream of its own (seed, step, k).
pub fn draw_use(fraction: f64, seed: u64, step: u64, k: usize) -> bool {
    if fraction <= 0.0 {
        return false;
    }
    let mut rng = crate::train::augment_rng(seed ^ 0xDE1A_7ED0, step, k);
    rng.random_bool(fraction.min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::fixtures::{agent, gt};

    #[test]
    fn delays_are_within_the_range_and_the_frames_before() {
        let mut seen = std::collections::BTreeSet::new();
        for f in 0..200 {
            let d = draw_delay(42, f, 3);
            if f == 0 {
                assert_eq!(d, 0);
                continue;
            }
            assert!((1..=3.min(f)).contains(&d), "frame {f}: delay {d}");
            seen.insert(d);
        }
        assert_eq!(
            seen.into_iter().collect::<Vec<_>>(),
            vec![1, 2, 3],
            "every delay occurs"
        );
        assert_eq!(draw_delay(42, 17, 3), draw_delay(42, 17, 3), "seeded");
        assert_eq!(draw_delay(42, 17, 0), 0);
    }

    #[test]
    fn partners_take_their_older_capture_and_the_ego_keeps_its_own() {
        let mut s = Sample {
            seed: 1,
            frame: 5,
            agents: vec![
                agent("ego", true, [0.0; 4], vec![gt(1, 10.0, 50, true)]),
                agent("rsu", false, [30.0, 0.0, 0.0, 0.0], vec![gt(1, -20.0, 40, true)]),
            ],
        };
        let delayed = DelayedPartners {
            frames_before: 2,
            staleness_s: 0.2,
            agents: vec![
                agent("ego", true, [-3.0, 0.0, 0.0, 0.0], vec![gt(1, 8.0, 50, true)]),
                agent("rsu", false, [30.0, 1.0, 0.0, 0.5], vec![gt(1, -22.0, 40, true)]),
            ],
        };
        let fresh_ego = s.agents[0].clone();
        assert_eq!(use_delayed_partners(&mut s, &delayed), vec!["rsu".to_string()]);
        assert_eq!(s.agents[0], fresh_ego, "the ego is the present");
        assert_eq!(s.agents[1], delayed.agents[1], "the partner as it was, pose included");
        assert_eq!(s.ego(), 0);
    }

    #[test]
    fn only_partners_the_older_capture_holds_are_stale_and_an_unflagged_ego_stays() {
        // No agent flagged: agent 0 is the ego (Sample::ego) and keeps its data.
        let mut s = Sample {
            seed: 1,
            frame: 5,
            agents: vec![
                agent("car", false, [0.0; 4], vec![]),
                agent("rsu", false, [30.0, 0.0, 0.0, 0.0], vec![]),
                agent("bus", false, [0.0, 20.0, 0.0, 0.0], vec![]),
            ],
        };
        let delayed = DelayedPartners {
            frames_before: 1,
            staleness_s: 0.1,
            agents: vec![
                agent("car", false, [-1.0, 0.0, 0.0, 0.0], vec![]),
                agent("rsu", false, [30.0, 2.0, 0.0, 0.0], vec![]),
            ],
        };
        let (car, bus) = (s.agents[0].clone(), s.agents[2].clone());
        assert_eq!(use_delayed_partners(&mut s, &delayed), vec!["rsu".to_string()]);
        assert_eq!(s.agents[0], car, "the implicit ego is the present");
        assert_eq!(s.agents[1], delayed.agents[1]);
        assert_eq!(s.agents[2], bus, "a partner without an older capture stays fresh");
    }

    #[test]
    fn the_share_of_samples_with_delayed_partners_follows_the_fraction() {
        let n = 4000;
        let used = (0..n).filter(|&i| draw_use(0.25, 7, i / 2, (i % 2) as usize)).count();
        assert!((used as f64 / n as f64 - 0.25).abs() < 0.03, "{used} of {n}");
        assert!(!(0..100).any(|i| draw_use(0.0, 7, i, 0)));
        assert!((0..100).all(|i| draw_use(1.0, 7, i, 0)));
    }
}
