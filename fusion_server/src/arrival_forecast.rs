//! Whether a partner's message can still make a frame's cut-off, sans-IO:
//! fates in, per partner the earliest it has lately arrived after capture.
//!
//! A realtime fusion server stops waiting for partners a reserve before
//! each frame's deadline ([`crate::compute_reserve`]). Waiting until that
//! cut-off for a partner whose messages lately all came later (a slow link,
//! a slow encoder) only takes the server's time from the frame: the output
//! is later for nothing. So a partner whose last [`WINDOW`] messages all
//! arrived later after their capture than the cut-off is, or never
//! arrived, is not waited for; as soon as one comes in time, it is again.
//! Its fates keep coming either way (the ledger records every arrival), so
//! the forecast follows a link that gets faster.

use std::collections::VecDeque;

/// Messages per partner the forecast looks back over.
pub const WINDOW: usize = 20;

/// Per sender, the capture-to-arrival delays of its last messages
/// (`None`: the message never arrived).
#[derive(Debug, Clone, Default)]
pub struct ArrivalForecast {
    recent: Vec<VecDeque<Option<u64>>>,
}

impl ArrivalForecast {
    pub fn new(senders: usize) -> ArrivalForecast {
        ArrivalForecast {
            recent: vec![VecDeque::with_capacity(WINDOW); senders],
        }
    }

    /// Records a fate of `sender`'s message captured at `capture_us`: when
    /// it arrived (`None`: lost, dropped or otherwise never at the ego).
    pub fn on_fate(&mut self, sender: usize, capture_us: u64, arrival_us: Option<u64>) {
        let Some(recent) = self.recent.get_mut(sender) else {
            return;
        };
        if recent.len() == WINDOW {
            recent.pop_front();
        }
        recent.push_back(arrival_us.map(|a| a.saturating_sub(capture_us)));
    }

    /// The earliest `sender`'s messages lately arrived after capture,
    /// microseconds: `None` before any fate (nothing known), `u64::MAX`
    /// when none of the last arrived at all.
    pub fn earliest_delay_us(&self, sender: usize) -> Option<u64> {
        let recent = self.recent.get(sender).filter(|r| !r.is_empty())?;
        Some(recent.iter().map(|d| d.unwrap_or(u64::MAX)).min().unwrap_or(u64::MAX))
    }

    /// Whether a frame should wait for `sender` until `cutoff_us` after its
    /// capture: yes unless its recent messages all came later (or never).
    pub fn may_arrive_by(&self, sender: usize, cutoff_us: u64) -> bool {
        self.earliest_delay_us(sender).is_none_or(|d| d <= cutoff_us)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partner_is_waited_for_until_its_last_messages_all_came_after_the_cutoff() {
        let mut f = ArrivalForecast::new(2);
        assert!(f.may_arrive_by(1, 50_000), "nothing known yet: wait");
        assert_eq!(f.earliest_delay_us(1), None);
        f.on_fate(1, 0, Some(80_000));
        f.on_fate(1, 100_000, Some(190_000));
        assert_eq!(f.earliest_delay_us(1), Some(80_000));
        assert!(
            !f.may_arrive_by(1, 50_000),
            "80 and 90 ms after capture: past a 50 ms cut-off"
        );
        assert!(f.may_arrive_by(1, 80_000));
        // One message in time is enough to be waited for again.
        f.on_fate(1, 200_000, Some(240_000));
        assert!(f.may_arrive_by(1, 50_000));
        // Sender 0 is unaffected; an unknown sender is ignored.
        assert!(f.may_arrive_by(0, 0));
        f.on_fate(7, 0, Some(1));
    }

    #[test]
    fn only_the_last_20_messages_count_and_lost_ones_never_arrive() {
        let mut f = ArrivalForecast::new(2);
        f.on_fate(1, 0, Some(10_000));
        for k in 1..=19 {
            f.on_fate(1, k * 100_000, None);
        }
        assert_eq!(
            f.earliest_delay_us(1),
            Some(10_000),
            "the quick one is one of the last 20"
        );
        f.on_fate(1, 2_000_000, None);
        assert_eq!(f.earliest_delay_us(1), Some(u64::MAX), "lost, all of them");
        assert!(!f.may_arrive_by(1, 100_000));
    }
}
