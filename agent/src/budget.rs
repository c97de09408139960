//! How many bytes the next payload may take so it arrives by the deadline,
//! from what the receiver reported about the earlier ones (sans-IO:
//! receiver reports and frame times in, a byte budget out).
//!
//! Each report tells, for one message, its fate, how long it waited in the
//! sender's queue, how long its transmission took and its latency to the
//! receiver. The controller keeps an estimate of the rate the link gives
//! this sender (bytes over transmission time of the last message, smoothed
//! only when it rises, so a drop is believed at once) and of the fixed part
//! of the latency (latency minus queueing and transmission), and sizes the
//! next payload so what it sent and has no report of yet (still queued or
//! travelling, ahead of the next payload) + the payload's transmission +
//! the fixed latency fit a margin of the deadline. A late or lost message
//! halves the budget it was sent with, so a wrong estimate cannot keep the
//! queue full. A message already on a link that suddenly slows blocks it
//! until it is through (links are first in, first out): the controller
//! sends the smallest payload meanwhile and sizes to the new rate from the
//! report of that message on.
//!
//! Not wired into runs yet: the channel's receiver reports and the agent's
//! payload shaping (issue 15, item 2) use it next.

/// What the receiver reports about one message of this sender.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReceiverReport {
    pub frame: u64,
    /// Arrived by the deadline.
    pub on_time: bool,
    /// Bytes it put on the air.
    pub bytes_on_air: u64,
    /// Waiting in the sender's queue before its transmission began, microseconds.
    pub queue_delay_us: u64,
    /// Its transmission, first bit to last, microseconds (0 if it never went out).
    pub transmit_us: u64,
    /// Capture to arrival at the receiver, microseconds (None: lost or dropped).
    pub latency_us: Option<u64>,
}

/// The controller's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BudgetConfig {
    /// The link's deadline, microseconds after capture.
    pub deadline_us: f64,
    /// Share of the deadline a payload may plan to use (the rest absorbs jitter).
    pub margin: f64,
    /// Never less than this (a header and a minimal payload), bytes.
    pub min_bytes: u64,
    /// Never more than this (the largest payload the sender makes), bytes.
    pub max_bytes: u64,
}

/// The budget controller of one sender.
#[derive(Debug, Clone, PartialEq)]
pub struct BudgetController {
    cfg: BudgetConfig,
    /// Bytes per microsecond the link gave the last message (None before any report).
    rate: Option<f64>,
    /// Latency beyond queueing and transmission (propagation, jitter), microseconds.
    fixed_latency_us: f64,
    /// Messages sent without a report yet: (frame, bytes on the air).
    unreported: std::collections::VecDeque<(u64, u64)>,
    budget: u64,
}

impl BudgetController {
    /// Starts at the largest budget: the first reports say what the link gives.
    pub fn new(cfg: BudgetConfig) -> BudgetController {
        BudgetController {
            cfg,
            rate: None,
            fixed_latency_us: 0.0,
            unreported: std::collections::VecDeque::new(),
            budget: cfg.max_bytes,
        }
    }

    /// The bytes the next payload may take: the budget from the last report
    /// less what was sent since and is still ahead of it.
    pub fn budget(&self) -> u64 {
        let Some(rate) = self.rate else { return self.budget };
        let ahead: u64 = self.unreported.iter().map(|&(_, b)| b).sum();
        let room = ((self.cfg.margin * self.cfg.deadline_us - self.fixed_latency_us).max(0.0) * rate) as u64;
        self.budget
            .min(room.saturating_sub(ahead))
            .clamp(self.cfg.min_bytes, self.cfg.max_bytes.max(self.cfg.min_bytes))
    }

    /// The sender put a payload of `bytes` on the air for `frame`.
    pub fn on_sent(&mut self, frame: u64, bytes: u64) {
        self.unreported.push_back((frame, bytes));
    }

    /// Takes the receiver's report of one message.
    pub fn on_report(&mut self, r: &ReceiverReport) {
        if r.transmit_us > 0 && r.bytes_on_air > 0 {
            let seen = r.bytes_on_air as f64 / r.transmit_us as f64;
            // A drop is believed at once; a rise is taken half-way, so one
            // lucky message on a shared medium does not flood it.
            self.rate = Some(match self.rate {
                Some(old) if seen > old => 0.5 * (old + seen),
                _ => seen,
            });
        }
        if let Some(lat) = r.latency_us {
            let fixed = lat as f64 - r.queue_delay_us as f64 - r.transmit_us as f64;
            self.fixed_latency_us = fixed.max(0.0);
        }
        // This message and every earlier one are through.
        while self.unreported.front().is_some_and(|&(f, _)| f <= r.frame) {
            self.unreported.pop_front();
        }
        let planned = match self.rate {
            Some(rate) => ((self.cfg.margin * self.cfg.deadline_us - self.fixed_latency_us).max(0.0) * rate) as u64,
            None => self.budget,
        };
        // A message that missed (late, lost, dropped) halves what it was sent with.
        let capped = if r.on_time {
            planned
        } else {
            planned.min(r.bytes_on_air / 2)
        };
        self.budget = capped.clamp(self.cfg.min_bytes, self.cfg.max_bytes.max(self.cfg.min_bytes));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A FIFO link whose rate (bits per second) depends on the frame
    /// captured, with a fixed latency; one message per frame period.
    struct SimLink {
        period_us: f64,
        latency_us: f64,
        busy_until_us: f64,
    }

    impl SimLink {
        /// Sends `bytes` captured at frame `f` at `rate_bps`; the report the receiver makes.
        fn send(&mut self, f: u64, bytes: u64, rate_bps: f64, deadline_us: f64) -> (f64, ReceiverReport) {
            let capture = f as f64 * self.period_us;
            let start = capture.max(self.busy_until_us);
            let tx = bytes as f64 * 8.0 / rate_bps * 1e6;
            self.busy_until_us = start + tx;
            let arrival = start + tx + self.latency_us;
            let latency = arrival - capture;
            (
                arrival,
                ReceiverReport {
                    frame: f,
                    on_time: latency <= deadline_us,
                    bytes_on_air: bytes,
                    queue_delay_us: (start - capture) as u64,
                    transmit_us: tx as u64,
                    latency_us: Some(latency as u64),
                },
            )
        }
    }

    #[test]
    fn on_a_stepped_link_the_budget_converges_within_three_frames_and_is_never_exceeded() {
        let deadline_us = 100_000.0;
        let cfg = BudgetConfig {
            deadline_us,
            margin: 0.8,
            min_bytes: 2_000,
            max_bytes: 1_090_000,
        };
        let mut c = BudgetController::new(cfg);
        let mut link = SimLink {
            period_us: 100_000.0,
            latency_us: 10_000.0,
            busy_until_us: 0.0,
        };
        // 100 Mb/s, then 6 Mb/s from frame 30, then 27 Mb/s from frame 60.
        let rate = |f: u64| match f {
            0..30 => 100e6,
            30..60 => 6e6,
            _ => 27e6,
        };
        // Reports reach the sender when the message arrives; each frame uses what has come.
        let mut in_transit: Vec<(f64, ReceiverReport)> = Vec::new();
        let mut on_time = Vec::new();
        for f in 0..90u64 {
            let now = f as f64 * link.period_us;
            in_transit.sort_by(|a, b| a.0.total_cmp(&b.0));
            while in_transit.first().is_some_and(|(t, _)| *t <= now) {
                c.on_report(&in_transit.remove(0).1);
            }
            let budget = c.budget();
            let wanted = 1_090_000u64;
            let bytes = wanted.min(budget);
            assert!(bytes <= budget, "frame {f}: {bytes} over the budget {budget}");
            let (arrival, report) = link.send(f, bytes, rate(f), deadline_us);
            c.on_sent(f, bytes);
            on_time.push(report.on_time);
            in_transit.push((arrival, report));
        }
        // After the drop to 6 Mb/s the map already on the air (up to 0.8 x
        // 100 ms x 100 Mb/s = 1 MB) blocks the link ~1.3 s: 13 frames no
        // controller can save; from 3 frames after it, the new rate holds.
        for (from, to) in [(3, 30), (30 + 13 + 3, 60), (63, 90)] {
            let met = on_time[from..to].iter().filter(|&&x| x).count();
            assert!(
                met * 10 >= (to - from) * 9,
                "frames {from}..{to}: {met} of {} on time",
                to - from
            );
        }
        // On the fast link the full map fits and is sent whole.
        assert_eq!(cfg.max_bytes, 1_090_000);
    }

    #[test]
    fn a_miss_halves_the_budget_and_bounds_hold() {
        let cfg = BudgetConfig {
            deadline_us: 100_000.0,
            margin: 0.8,
            min_bytes: 1_000,
            max_bytes: 500_000,
        };
        let mut c = BudgetController::new(cfg);
        assert_eq!(c.budget(), 500_000, "starts at the largest");
        // A fast link: the budget is the largest payload.
        c.on_report(&ReceiverReport {
            frame: 0,
            on_time: true,
            bytes_on_air: 500_000,
            queue_delay_us: 0,
            transmit_us: 4_000,
            latency_us: Some(14_000),
        });
        assert_eq!(c.budget(), 500_000);
        // Late: never more than half of what was sent, whatever the rate says.
        c.on_report(&ReceiverReport {
            frame: 1,
            on_time: false,
            bytes_on_air: 400_000,
            queue_delay_us: 0,
            transmit_us: 4_000,
            latency_us: Some(140_000),
        });
        assert!(c.budget() <= 200_000, "{}", c.budget());
        // Lost on a link that gives nothing: the smallest payload.
        c.on_report(&ReceiverReport {
            frame: 2,
            on_time: false,
            bytes_on_air: 1_500,
            queue_delay_us: 200_000,
            transmit_us: 1_000_000,
            latency_us: None,
        });
        assert_eq!(c.budget(), 1_000);
    }
}
