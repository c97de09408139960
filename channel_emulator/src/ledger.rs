//! The ledger: exactly one fate per (sender, frame), with bytes on air and
//! latency, summed per link and in total for the report.

use crate::fate::{Fate, Outcome};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A fate was recorded twice for the same message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("sender {sender} frame {frame} already has fate {existing}, cannot record {new}")]
pub struct DuplicateFate {
    pub sender: usize,
    pub frame: u64,
    pub existing: &'static str,
    pub new: &'static str,
}

/// Fate counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct FateCounts {
    pub delivered: u64,
    pub late: u64,
    pub lost: u64,
    pub dropped: u64,
    pub rejected: u64,
    /// Frames a busy sender never produced (realtime).
    #[serde(default)]
    pub skipped: u64,
}

impl FateCounts {
    fn add(&mut self, f: &Fate) {
        match f {
            Fate::Delivered => self.delivered += 1,
            Fate::Late => self.late += 1,
            Fate::Lost => self.lost += 1,
            Fate::Dropped => self.dropped += 1,
            Fate::Rejected => self.rejected += 1,
            Fate::Skipped => self.skipped += 1,
        }
    }

    /// All fates together.
    pub fn total(&self) -> u64 {
        self.delivered + self.late + self.lost + self.dropped + self.rejected + self.skipped
    }
}

/// The nearest-rank percentile `p` (0..=1) of ascending, non-empty `sorted`.
pub fn nearest_rank(sorted: &[u64], p: f64) -> u64 {
    sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

/// Latency statistics of arrived (delivered or late) messages, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LatencyStats {
    pub count: u64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub max_ms: f64,
    pub mean_queue_ms: f64,
}

/// One link's (or the total's) figures.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LinkSummary {
    pub ledger: FateCounts,
    pub bytes_on_air: u64,
    pub latency: LatencyStats,
}

/// The ledger's report block.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LedgerSummary {
    pub total: LinkSummary,
    /// Keyed by sender name.
    pub per_link: BTreeMap<String, LinkSummary>,
}

/// Every outcome of a run.
#[derive(Debug, Clone, Default)]
pub struct Ledger {
    entries: BTreeMap<(usize, u64), Outcome>,
}

impl Ledger {
    pub fn new() -> Ledger {
        Ledger::default()
    }

    /// Records a fate; a second fate for the same (sender, frame) is an error.
    pub fn record(&mut self, o: Outcome) -> Result<(), DuplicateFate> {
        if let Some(e) = self.entries.get(&(o.sender, o.frame)) {
            return Err(DuplicateFate {
                sender: o.sender,
                frame: o.frame,
                existing: e.fate.name(),
                new: o.fate.name(),
            });
        }
        self.entries.insert((o.sender, o.frame), o);
        Ok(())
    }

    /// Forgets every fate of a frame from `frames` on (the run stopped after
    /// ticking that many: what was never captured has no fate).
    pub fn truncate(&mut self, frames: u64) {
        self.entries.retain(|&(_, f), _| f < frames);
    }

    /// The fate of one message, if recorded.
    pub fn get(&self, sender: usize, frame: u64) -> Option<&Outcome> {
        self.entries.get(&(sender, frame))
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// All outcomes in (sender, frame) order.
    pub fn outcomes(&self) -> impl Iterator<Item = &Outcome> {
        self.entries.values()
    }

    /// (sender, frame) pairs of `senders` x `frames` with no fate yet.
    pub fn missing(&self, senders: usize, frames: std::ops::Range<u64>) -> Vec<(usize, u64)> {
        (0..senders)
            .flat_map(|s| frames.clone().map(move |f| (s, f)))
            .filter(|k| !self.entries.contains_key(k))
            .collect()
    }

    /// Totals and per-link figures; `names[sender]` labels the links.
    pub fn summary(&self, names: &[String]) -> LedgerSummary {
        let summarise = |items: Vec<&Outcome>| {
            let mut s = LinkSummary::default();
            let mut lat: Vec<u64> = Vec::new();
            let mut queue_sum = 0u64;
            for o in &items {
                s.ledger.add(&o.fate);
                s.bytes_on_air += o.bytes_on_air;
                if let Some(l) = o.total_latency_us {
                    lat.push(l);
                    queue_sum += o.queue_delay_us;
                }
            }
            lat.sort_unstable();
            if !lat.is_empty() {
                let pct = |p: f64| nearest_rank(&lat, p) as f64 / 1e3;
                s.latency = LatencyStats {
                    count: lat.len() as u64,
                    p50_ms: pct(0.50),
                    p95_ms: pct(0.95),
                    max_ms: *lat.last().unwrap() as f64 / 1e3,
                    mean_queue_ms: queue_sum as f64 / lat.len() as f64 / 1e3,
                };
            }
            s
        };
        let mut per_link = BTreeMap::new();
        for (i, name) in names.iter().enumerate() {
            per_link.insert(
                name.clone(),
                summarise(self.entries.values().filter(|o| o.sender == i).collect()),
            );
        }
        LedgerSummary {
            total: summarise(self.entries.values().collect()),
            per_link,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(sender: usize, frame: u64, fate: Fate, bytes: u64, latency_us: Option<u64>) -> Outcome {
        Outcome {
            seq: frame * 10 + sender as u64,
            sender,
            frame,
            fate,
            reason: None,
            capture_time_us: frame * 100_000,
            submit_time_us: frame * 100_000,
            bytes_on_air: bytes,
            queue_delay_us: 1_000,
            arrival_time_us: latency_us.map(|l| frame * 100_000 + l),
            total_latency_us: latency_us,
            partial: false,
            tx_start_us: None,
            tx_end_us: None,
            lost_fragments: Vec::new(),
        }
    }

    #[test]
    fn summaries_add_up_and_duplicates_are_refused() {
        let mut l = Ledger::new();
        for f in 0..10 {
            l.record(outcome(0, f, Fate::Delivered, 1000, Some((f + 1) * 1000)))
                .unwrap();
        }
        l.record(outcome(1, 0, Fate::Lost, 500, None)).unwrap();
        l.record(outcome(1, 1, Fate::Dropped, 0, None)).unwrap();
        l.record(outcome(1, 2, Fate::Late, 700, Some(250_000))).unwrap();
        let err = l.record(outcome(1, 2, Fate::Delivered, 700, Some(1))).unwrap_err();
        assert_eq!(err.existing, "late");
        let s = l.summary(&["car".into(), "rsu".into()]);
        assert_eq!(s.total.ledger.total(), 13);
        assert_eq!(
            s.total.ledger.total(),
            s.per_link.values().map(|p| p.ledger.total()).sum::<u64>()
        );
        assert_eq!(s.total.bytes_on_air, 10 * 1000 + 500 + 700);
        assert_eq!(
            s.per_link["rsu"].ledger,
            FateCounts {
                delivered: 0,
                late: 1,
                lost: 1,
                dropped: 1,
                rejected: 0,
                skipped: 0
            }
        );
        // Car latencies 1..=10 ms: p50 = 5 ms, p95 = 10 ms.
        assert_eq!(
            (s.per_link["car"].latency.p50_ms, s.per_link["car"].latency.p95_ms),
            (5.0, 10.0)
        );
        assert_eq!(s.total.latency.max_ms, 250.0);
        assert_eq!(l.missing(2, 0..10).len(), 7);
    }
}
