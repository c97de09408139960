//! 95% confidence intervals for AP, and for the difference in AP between
//! two detectors scored on the same frames, by a bootstrap that resamples
//! worlds: the frames of one world share its traffic and its layout, so
//! they are not independent draws, and resampling frames would give
//! intervals far too narrow (on three unseen worlds one model scored
//! 0.67-0.81 AP50). Each resample draws as many worlds as were scored,
//! with replacement, pools their frames (a world drawn twice counts twice)
//! and computes AP as the field does (`ap::average_precision`, global
//! sort); the interval is the 2.5th to 97.5th percentile of the resampled
//! APs. A paired difference draws the same worlds for both detectors.
//! Seeded: the same frames give the same interval.

use crate::ap::{THRESHOLDS, match_frame, rank, ranked_average_precision};
use crate::eval::FrameDetections;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Resamples per interval (the trust issue's 1000).
pub const RESAMPLES: usize = 1000;

/// The bootstrap's seed unless a caller names one.
pub const SEED: u64 = 2026;

/// A percentile interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    /// Whether 0 lies outside it (a difference the data supports).
    pub fn excludes_zero(&self) -> bool {
        self.lo > 0.0 || self.hi < 0.0
    }
}

/// A value with its interval as tables print it: "0.883 [0.861, 0.902]".
pub fn with_interval(value: f64, ci: Interval) -> String {
    format!("{value:.3} [{:.3}, {:.3}]", ci.lo, ci.hi)
}

/// AP at 0.3 / 0.5 / 0.7 with their intervals (or the difference in AP
/// between two detectors, `a - b`, with its interval).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ApWithIntervals {
    pub ap30: f64,
    pub ap50: f64,
    pub ap70: f64,
    pub ap30_ci: Interval,
    pub ap50_ci: Interval,
    pub ap70_ci: Interval,
    /// Worlds resampled (distinct `FrameDetections::seed`s).
    pub worlds: usize,
    pub resamples: usize,
}

impl ApWithIntervals {
    /// AP30, AP50 and AP70 each with its interval, as three cells of a
    /// markdown row: "0.883 [0.861, 0.902] | ... | ...".
    pub fn cells(&self) -> String {
        format!(
            "{} | {} | {}",
            with_interval(self.ap30, self.ap30_ci),
            with_interval(self.ap50, self.ap50_ci),
            with_interval(self.ap70, self.ap70_ci)
        )
    }

    /// For a difference: "above" / "below" where the AP50 interval lies
    /// above / below 0, else "inconclusive" (the only claims the data makes).
    pub fn ap50_verdict(&self) -> &'static str {
        if self.ap50_ci.lo > 0.0 {
            "above"
        } else if self.ap50_ci.hi < 0.0 {
            "below"
        } else {
            "inconclusive"
        }
    }
}

/// Why two sets of frames cannot be compared pairwise.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PairingError {
    #[error("no frames to score")]
    Empty,
    #[error(
        "the two detectors were scored on different frames (world {seed}: {a} frames against {b}, or other frame numbers); a paired difference needs the same ones"
    )]
    Unpaired { seed: u64, a: usize, b: usize },
}

/// One world's detections matched at one threshold: (score, is_tp) of
/// its frames in frame order, [`rank`]ed, and its ground-truth count.
#[derive(Debug, Clone, Default)]
struct Ranked {
    scored: Vec<(f64, bool)>,
    num_gt: usize,
}

/// Each world's frame numbers (in order) and its detections at the three thresholds.
type WorldMatches = BTreeMap<u64, (Vec<u64>, [Ranked; 3])>;

fn by_world(frames: &[FrameDetections]) -> WorldMatches {
    let mut sorted: Vec<&FrameDetections> = frames.iter().collect();
    sorted.sort_by_key(|f| (f.seed, f.frame));
    let mut worlds: WorldMatches = BTreeMap::new();
    for f in sorted {
        let (numbers, matches) = worlds.entry(f.seed).or_default();
        numbers.push(f.frame);
        for (k, t) in THRESHOLDS.iter().enumerate() {
            let m = match_frame(&f.detections, &f.gt, *t);
            matches[k].scored.extend(m.scored);
            matches[k].num_gt += m.num_gt;
        }
    }
    for (_, matches) in worlds.values_mut() {
        for m in matches.iter_mut() {
            rank(&mut m.scored);
        }
    }
    worlds
}

/// AP at threshold `k` over `picked` worlds (indices into `worlds`), as
/// `ap::average_precision` gives it on their frames in that order: each
/// world is ranked already, so the stable sort only merges the runs.
fn pooled_ap(worlds: &[&[Ranked; 3]], picked: &[usize], k: usize) -> f64 {
    let mut all: Vec<(f64, bool)> = Vec::with_capacity(picked.iter().map(|&i| worlds[i][k].scored.len()).sum());
    let mut num_gt = 0;
    for &i in picked {
        all.extend_from_slice(&worlds[i][k].scored);
        num_gt += worlds[i][k].num_gt;
    }
    rank(&mut all);
    ranked_average_precision(&all, num_gt)
}

/// The 2.5th and 97.5th percentiles of `values` (linear between ranks).
fn percentiles(mut values: Vec<f64>) -> Interval {
    values.sort_by(f64::total_cmp);
    let at = |q: f64| {
        let x = q * (values.len() - 1) as f64;
        let (i, frac) = (x.floor() as usize, x - x.floor());
        let next = values[(i + 1).min(values.len() - 1)];
        values[i] + frac * (next - values[i])
    };
    Interval {
        lo: at(0.025),
        hi: at(0.975),
    }
}

/// Statistic `stat(picked, k)` over `resamples` draws of `n` worlds, and
/// on every world once, as AP at 0.3 / 0.5 / 0.7 with intervals.
fn bootstrap(n: usize, resamples: usize, seed: u64, stat: impl Fn(&[usize], usize) -> f64) -> ApWithIntervals {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut draws: [Vec<f64>; 3] = Default::default();
    for _ in 0..resamples.max(1) {
        let picked: Vec<usize> = (0..n).map(|_| rng.random_range(0..n)).collect();
        for (k, d) in draws.iter_mut().enumerate() {
            d.push(stat(&picked, k));
        }
    }
    let all: Vec<usize> = (0..n).collect();
    let [d30, d50, d70] = draws;
    ApWithIntervals {
        ap30: stat(&all, 0),
        ap50: stat(&all, 1),
        ap70: stat(&all, 2),
        ap30_ci: percentiles(d30),
        ap50_ci: percentiles(d50),
        ap70_ci: percentiles(d70),
        worlds: n,
        resamples: resamples.max(1),
    }
}

/// AP of `frames` pooled over their worlds, with 95% intervals from
/// `resamples` world resamples. One world gives the degenerate interval
/// [AP, AP]: nothing to resample.
pub fn ap_intervals(frames: &[FrameDetections], resamples: usize, seed: u64) -> Result<ApWithIntervals, PairingError> {
    if frames.is_empty() {
        return Err(PairingError::Empty);
    }
    let worlds = by_world(frames);
    let w: Vec<&[Ranked; 3]> = worlds.values().map(|(_, m)| m).collect();
    Ok(bootstrap(w.len(), resamples, seed, |picked, k| {
        pooled_ap(&w, picked, k)
    }))
}

/// AP of `a` minus AP of `b` (two detectors on the same frames), with
/// 95% intervals from resampling the same worlds for both.
pub fn paired_difference(
    a: &[FrameDetections],
    b: &[FrameDetections],
    resamples: usize,
    seed: u64,
) -> Result<ApWithIntervals, PairingError> {
    if a.is_empty() || b.is_empty() {
        return Err(PairingError::Empty);
    }
    let (wa, wb) = (by_world(a), by_world(b));
    for seed in wa.keys().chain(wb.keys()) {
        let numbers = |w: &WorldMatches| w.get(seed).map(|(n, _)| n.clone()).unwrap_or_default();
        let (na, nb) = (numbers(&wa), numbers(&wb));
        if na != nb {
            return Err(PairingError::Unpaired {
                seed: *seed,
                a: na.len(),
                b: nb.len(),
            });
        }
    }
    let (va, vb): (Vec<_>, Vec<_>) = (
        wa.values().map(|(_, m)| m).collect(),
        wb.values().map(|(_, m)| m).collect(),
    );
    Ok(bootstrap(va.len(), resamples, seed, |picked, k| {
        pooled_ap(&va, picked, k) - pooled_ap(&vb, picked, k)
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boxes::Detection;
    use crate::test_support::car_at as bx;

    /// A frame of world `seed` with two cars, of which the detector finds
    /// `found` (at score 0.9), plus one false positive at score 0.5.
    fn frame(seed: u64, frame: u64, found: usize) -> FrameDetections {
        let gt = vec![bx(0.0), bx(10.0)];
        let mut detections: Vec<Detection> = gt[..found].iter().map(|b| Detection { bbox: *b, score: 0.9 }).collect();
        detections.push(Detection {
            bbox: bx(40.0),
            score: 0.5,
        });
        FrameDetections {
            seed,
            frame,
            agent: "ego".into(),
            detections,
            gt,
        }
    }

    #[test]
    fn one_world_has_nothing_to_resample() {
        let frames = vec![frame(1, 0, 1), frame(1, 1, 2)];
        let r = ap_intervals(&frames, 200, SEED).unwrap();
        // 3 of 4 cars found, each above the false positives: AP = 0.75.
        assert!((r.ap50 - 0.75).abs() < 1e-12, "{}", r.ap50);
        assert_eq!((r.ap50_ci.lo, r.ap50_ci.hi), (r.ap50, r.ap50));
        assert_eq!(r.worlds, 1);
    }

    #[test]
    fn worlds_that_differ_give_an_interval_around_the_pooled_ap_and_the_seed_repeats_it() {
        // Worlds 1-3 find every car, worlds 4-6 one of two: pooled AP 0.75,
        // resamples range from mostly-bad to mostly-good worlds.
        let frames: Vec<FrameDetections> = (1..=6)
            .flat_map(|w| (0..3).map(move |f| frame(w, f, if w <= 3 { 2 } else { 1 })))
            .collect();
        let r = ap_intervals(&frames, 1000, SEED).unwrap();
        assert!((r.ap50 - 0.75).abs() < 1e-12);
        assert!(
            r.ap50_ci.lo < 0.70 && r.ap50_ci.hi > 0.80 && r.ap50_ci.lo >= 0.5 && r.ap50_ci.hi <= 1.0,
            "{:?}",
            r.ap50_ci
        );
        assert_eq!(r, ap_intervals(&frames, 1000, SEED).unwrap());
    }

    #[test]
    fn a_detector_better_on_every_world_has_a_paired_difference_above_zero() {
        // World quality varies (worlds 1-3 easy, 4-6 hard), and b misses
        // more cars than a on every world (2 of 8 more on worlds 1-3, 3 on
        // 4-6): the pairing compares them world by world.
        let a: Vec<FrameDetections> = (1..=6)
            .flat_map(|w| (0..4).map(move |f| frame(w, f, if w <= 3 || f > 0 { 2 } else { 1 })))
            .collect();
        let b: Vec<FrameDetections> = (1..=6)
            .flat_map(|w| (0..4).map(move |f| frame(w, f, if w <= 3 && f > 1 { 2 } else { 1 })))
            .collect();
        let d = paired_difference(&a, &b, 1000, SEED).unwrap();
        assert!(d.ap50 > 0.0 && d.ap50_ci.excludes_zero() && d.ap50_ci.lo > 0.0, "{d:?}");
        assert_eq!(d.ap50_verdict(), "above");
        assert_eq!(paired_difference(&b, &a, 1000, SEED).unwrap().ap50_verdict(), "below");
        // A detector against itself: exactly zero, every resample.
        let same = paired_difference(&a, &a, 1000, SEED).unwrap();
        assert_eq!((same.ap50, same.ap50_ci.lo, same.ap50_ci.hi), (0.0, 0.0, 0.0));
        assert!(!same.ap50_ci.excludes_zero());
        assert_eq!(same.ap50_verdict(), "inconclusive");
    }

    #[test]
    fn the_pooled_ap_is_the_fields_ap_of_every_frame_ties_included() {
        // Every detection scores 0.9 or 0.5: ties across frames and worlds.
        let frames: Vec<FrameDetections> = (1..=4)
            .flat_map(|w| (0..3).map(move |f| frame(w, f, ((w + f) % 3) as usize)))
            .collect();
        let r = ap_intervals(&frames, 10, SEED).unwrap();
        let e = crate::eval::score(&frames);
        assert_eq!((r.ap30, r.ap50, r.ap70), (e.ap30, e.ap50, e.ap70));
    }

    #[test]
    fn frames_that_do_not_pair_are_refused() {
        let a = vec![frame(1, 0, 2), frame(2, 0, 2)];
        let b = vec![frame(1, 0, 2)];
        assert_eq!(
            paired_difference(&a, &b, 10, SEED),
            Err(PairingError::Unpaired { seed: 2, a: 1, b: 0 })
        );
        // As many frames, but not the same ones (a realtime run skipped others).
        let c = vec![frame(1, 0, 2), frame(2, 5, 2)];
        assert_eq!(
            paired_difference(&a, &c, 10, SEED),
            Err(PairingError::Unpaired { seed: 2, a: 1, b: 1 })
        );
        assert_eq!(ap_intervals(&[], 10, SEED), Err(PairingError::Empty));
    }
}
