//! The channel's receiver reports, sans-IO: each fate of a message a
//! sender submitted becomes one report to that sender, numbered and with
//! the sender's running totals by fate (`wire::report`). Fates of messages that
//! were never submitted (the sender was down, or skipped the frame) are not
//! reported: there was no message to learn from.

use crate::fate::{Fate, Outcome};
use wire::report::{ReceiverReport, ReportTotals};

/// The reports made so far, per sender.
#[derive(Debug, Clone, Default)]
pub struct ReportBook {
    totals: Vec<ReportTotals>,
}

impl ReportBook {
    /// A book for `senders` senders (agent indices).
    pub fn new(senders: usize) -> ReportBook {
        ReportBook {
            totals: vec![ReportTotals::default(); senders],
        }
    }

    /// Reports made to `sender` so far.
    pub fn count(&self, sender: usize) -> u64 {
        self.totals.get(sender).and_then(|t| t.sum()).unwrap_or(0)
    }

    /// Reports made to each sender so far, in sender order.
    pub fn counts(&self) -> Vec<u64> {
        (0..self.totals.len()).map(|s| self.count(s)).collect()
    }

    /// The report of `o` to its sender, or `None` when `o` is not the fate
    /// of a message the sender submitted.
    pub fn report(&mut self, o: &Outcome) -> Option<ReceiverReport> {
        let totals = self.totals.get_mut(o.sender).filter(|_| o.was_submitted())?;
        match o.fate {
            Fate::Delivered => totals.on_time += 1,
            Fate::Late => totals.late += 1,
            Fate::Lost => totals.lost += 1,
            Fate::Dropped => totals.dropped += 1,
            Fate::Rejected => totals.rejected += 1,
            // Never submitted: `was_submitted` left it out above.
            Fate::Skipped => return None,
        }
        let transmit_us = match (o.tx_start_us, o.tx_end_us) {
            (Some(a), Some(b)) => b.saturating_sub(a),
            _ => 0,
        };
        Some(ReceiverReport {
            index: totals.sum().unwrap_or(u64::MAX),
            frame: o.frame,
            on_time: o.fate == Fate::Delivered,
            bytes_on_air: o.bytes_on_air,
            queue_delay_us: o.queue_delay_us,
            transmit_us,
            latency_us: o.total_latency_us,
            totals: *totals,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fates_of_submitted_messages_are_reported_in_order_with_totals() {
        let mut book = ReportBook::new(2);
        let mut delivered = Outcome::unsent(0, 1, 5, Fate::Delivered, "", 500_000, 500_000);
        delivered.reason = None;
        delivered.bytes_on_air = 60_000;
        delivered.queue_delay_us = 300;
        delivered.tx_start_us = Some(500_300);
        delivered.tx_end_us = Some(520_300);
        delivered.total_latency_us = Some(30_300);
        let r = book.report(&delivered).unwrap();
        assert_eq!(
            (r.index, r.frame, r.on_time, r.transmit_us, r.latency_us),
            (1, 5, true, 20_000, Some(30_300))
        );
        let dropped = Outcome::unsent(1, 1, 6, Fate::Dropped, "queue overflow", 600_000, 600_000);
        let r = book.report(&dropped).unwrap();
        assert_eq!((r.index, r.on_time, r.transmit_us, r.latency_us), (2, false, 0, None));
        assert_eq!(
            r.totals,
            ReportTotals {
                on_time: 1,
                dropped: 1,
                ..Default::default()
            }
        );
        // Nothing was submitted: no report, and the count stays.
        for o in [
            Outcome::unsent(2, 1, 7, Fate::Lost, "sender down", 700_000, 700_000),
            Outcome::unsent(3, 1, 8, Fate::Skipped, "compute busy", 800_000, 800_000),
            Outcome::unsent(4, 9, 8, Fate::Dropped, "not a sender", 800_000, 800_000),
        ] {
            assert_eq!(book.report(&o), None);
        }
        assert_eq!(book.counts(), [0, 2]);
        // Every report this book makes passes the wire's checks.
        let m = r.to_message(7, 1, 600_000);
        assert_eq!(ReceiverReport::from_message(&m.header, &m.payload, 7), Ok(r));
    }
}
