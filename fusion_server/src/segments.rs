//! A run whose links change (the scenario's `schedule`s) scored per
//! segment: between consecutive steps, how many partner messages met the
//! deadline (all of them, and from [`SETTLE_FRAMES`] frames after the
//! step, once a sender that adapts has had time to) and the detector's and
//! the ego-alone AP on the segment's frames.

use crate::report::DetectionReport;
use channel_emulator::fate::{Fate, Outcome};
use perception::ap::{ApBlock, FrameResult, ap_block};
use perception::eval::FrameDetections;
use serde::{Deserialize, Serialize};

/// Frames after a step before a segment's messages count as settled.
pub const SETTLE_FRAMES: u64 = 3;

/// One segment of a run: frames `from_frame..to_frame` (end excluded).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentBlock {
    pub from_frame: u64,
    pub to_frame: u64,
    /// Messages the partners (every agent but the ego) submitted for these
    /// frames (frames a partner was down for or skipped are not messages).
    pub partner_messages: u64,
    /// Of them, delivered by the deadline.
    pub on_time: u64,
    pub on_time_share: f64,
    /// The share from `from_frame + SETTLE_FRAMES` on (`None`: the
    /// segment is shorter).
    pub on_time_share_settled: Option<f64>,
    /// The detector's AP on the segment's frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ap: Option<ApBlock>,
    /// The ego alone's AP on the same frames (with a fallback).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ego_alone: Option<ApBlock>,
}

/// Where the partners' links or the medium change: the sorted distinct
/// step frames inside the run (empty: no schedule, no segments; the ego's
/// own link never goes on the air).
pub fn boundaries(scenario: &sim::Scenario) -> Vec<u64> {
    let channel = scenario.resolved_channel();
    let ego = scenario.ego_index();
    let mut steps: Vec<u64> = channel
        .links
        .iter()
        .enumerate()
        .filter(|&(i, _)| i != ego)
        .flat_map(|(_, l)| l.schedule.iter().map(|s| s.from_frame))
        .chain(channel.medium_schedule.iter().map(|s| s.from_frame))
        .filter(|&f| f > 0 && f < scenario.world.frames)
        .collect();
    steps.sort_unstable();
    steps.dedup();
    steps
}

/// The segments between `steps` (as [`boundaries`] gives them) of a run of
/// `frames` frames whose ego is `ego`, from its fates and detections.
pub fn segments(
    steps: &[u64],
    frames: u64,
    ego: usize,
    outcomes: &[Outcome],
    detection: Option<&DetectionReport>,
) -> Vec<SegmentBlock> {
    // A run stopped early has no frames past its last tick.
    let steps: Vec<u64> = steps.iter().copied().filter(|&s| s > 0 && s < frames).collect();
    if steps.is_empty() {
        return Vec::new();
    }
    let starts: Vec<u64> = std::iter::once(0).chain(steps.iter().copied()).collect();
    let ends: Vec<u64> = steps.iter().copied().chain(std::iter::once(frames)).collect();
    let block = |of: &[FrameDetections], range: &std::ops::Range<u64>| {
        let inside: Vec<FrameResult> = of
            .iter()
            .filter(|f| range.contains(&f.frame))
            .map(|f| FrameResult {
                detections: f.detections.clone(),
                gt: f.gt.clone(),
            })
            .collect();
        (!inside.is_empty()).then(|| ap_block(&inside))
    };
    starts
        .into_iter()
        .zip(ends)
        .map(|(from, to)| {
            let share = |range: std::ops::Range<u64>| {
                let partner: Vec<&Outcome> = outcomes
                    .iter()
                    .filter(|o| o.sender != ego && o.was_submitted() && range.contains(&o.frame))
                    .collect();
                let on_time = partner.iter().filter(|o| o.fate == Fate::Delivered).count() as u64;
                (partner.len() as u64, on_time)
            };
            let (partner_messages, on_time) = share(from..to);
            let settled = share((from + SETTLE_FRAMES).min(to)..to);
            SegmentBlock {
                from_frame: from,
                to_frame: to,
                partner_messages,
                on_time,
                on_time_share: ratio(on_time, partner_messages),
                on_time_share_settled: (settled.0 > 0).then(|| ratio(settled.1, settled.0)),
                ap: detection.and_then(|d| block(&d.frames, &(from..to))),
                ego_alone: detection.and_then(|d| block(&d.ego_alone_frames, &(from..to))),
            }
        })
        .collect()
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(sender: usize, frame: u64, fate: Fate) -> Outcome {
        Outcome::unsent(frame, sender, frame, fate, "", frame * 100_000, frame * 100_000)
    }

    #[test]
    fn segments_count_partner_messages_on_time_all_and_settled() {
        // Frames 0..4 then 4..10; the ego (0) is not counted. Partner 1 misses
        // frames 4 and 5 (right after the step) and 8.
        let mut outcomes: Vec<Outcome> = (0..10).map(|f| outcome(0, f, Fate::Delivered)).collect();
        for f in 0..10 {
            let fate = if [4, 5, 8].contains(&f) {
                Fate::Dropped
            } else {
                Fate::Delivered
            };
            outcomes.push(outcome(1, f, fate));
        }
        let s = segments(&[4], 10, 0, &outcomes, None);
        assert_eq!(s.len(), 2);
        assert_eq!(
            (s[0].from_frame, s[0].to_frame, s[0].partner_messages, s[0].on_time),
            (0, 4, 4, 4)
        );
        assert_eq!(s[0].on_time_share_settled, Some(1.0));
        assert_eq!(
            (s[1].from_frame, s[1].to_frame, s[1].partner_messages, s[1].on_time),
            (4, 10, 6, 3)
        );
        assert_eq!(s[1].on_time_share, 0.5);
        // From frame 7: 7, 8, 9, of which 8 missed.
        assert_eq!(s[1].on_time_share_settled, Some(2.0 / 3.0));
        assert!(s[1].ap.is_none());
        assert!(segments(&[], 10, 0, &outcomes, None).is_empty());
        assert_eq!(
            segments(&[4, 30], 10, 0, &outcomes, None).len(),
            2,
            "a step past the run's end"
        );
    }
}
