//! How long before a frame is due a realtime fusion server stops waiting
//! for partners, sans-IO: its own compute times in, a reserve out.
//!
//! A frame is due at capture + the ego link's deadline, and its output is
//! worth its full score only if it is ready by then (streaming AP). A
//! server that waits for a late partner until the due time itself finishes
//! every such frame a whole compute time late, and the frame is scored
//! with the previous output. So, like a car's computer with a deadline,
//! the realtime server assembles a frame by `due - reserve`, where the
//! reserve is what its own work on a frame takes: fixed
//! (`compute.fusion_reserve_ms`), or estimated from its recent frames (the
//! longest of the last few compute times, plus a margin for waking up and
//! publishing; before its first frame it knows no time of its own
//! and waits for no partner). A partner's message that comes later is not lost:
//! with `model.max_staleness_ms` it stands in for the next frame.

use std::collections::VecDeque;

/// Frames the automatic estimate looks back over: long enough that one
/// quick frame after slow ones does not shrink the reserve, short enough
/// that a run's first frames (cold caches) stop counting soon.
pub const WINDOW: usize = 20;
/// Added to the estimate: the server's poll interval and the output's
/// publication, microseconds.
pub const MARGIN_US: u64 = 5_000;

/// The reserve: a fixed one, or one estimated from the last frames.
#[derive(Debug, Clone, PartialEq)]
pub enum ComputeReserve {
    /// Always this many microseconds (0: wait until the due time).
    Fixed(u64),
    /// The longest of the last [`WINDOW`] compute times plus
    /// [`MARGIN_US`]; before the first frame was computed, unbounded (a
    /// server that does not know its own time waits for no partner).
    Auto(VecDeque<u64>),
}

impl ComputeReserve {
    /// From the scenario's `compute.fusion_reserve_ms` (left out: automatic).
    pub fn from_config(fusion_reserve_ms: Option<f64>) -> ComputeReserve {
        match fusion_reserve_ms {
            Some(ms) => ComputeReserve::Fixed((ms.max(0.0) * 1e3).round() as u64),
            None => ComputeReserve::Auto(VecDeque::with_capacity(WINDOW)),
        }
    }

    /// Records the server's compute time of one frame, microseconds.
    pub fn on_compute(&mut self, us: u64) {
        if let ComputeReserve::Auto(recent) = self {
            if recent.len() == WINDOW {
                recent.pop_front();
            }
            recent.push_back(us);
        }
    }

    /// The reserve now, microseconds.
    pub fn reserve_us(&self) -> u64 {
        match self {
            ComputeReserve::Fixed(us) => *us,
            ComputeReserve::Auto(recent) if recent.is_empty() => u64::MAX,
            ComputeReserve::Auto(recent) => recent.iter().max().map_or(u64::MAX, |&m| m + MARGIN_US),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fixed_reserve_ignores_compute_times() {
        let mut r = ComputeReserve::from_config(Some(12.5));
        assert_eq!(r.reserve_us(), 12_500);
        r.on_compute(80_000);
        assert_eq!(r.reserve_us(), 12_500);
        assert_eq!(ComputeReserve::from_config(Some(-3.0)).reserve_us(), 0);
    }

    #[test]
    fn the_automatic_reserve_is_the_longest_of_the_last_20_frames_plus_the_margin() {
        let mut r = ComputeReserve::from_config(None);
        assert_eq!(r.reserve_us(), u64::MAX, "nothing computed yet: wait for no partner");
        r.on_compute(40_000);
        assert_eq!(r.reserve_us(), 40_000 + MARGIN_US);
        r.on_compute(90_000);
        for _ in 0..19 {
            r.on_compute(10_000);
        }
        assert_eq!(
            r.reserve_us(),
            90_000 + MARGIN_US,
            "the slow frame is one of the last 20"
        );
        r.on_compute(10_000);
        assert_eq!(r.reserve_us(), 10_000 + MARGIN_US, "and now it is not");
    }
}
