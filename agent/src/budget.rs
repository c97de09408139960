//! How many bytes the next payload may take so it arrives by the deadline,
//! from what the receiver reported about the earlier ones (sans-IO:
//! receiver reports and frame times in, a byte budget out).
//!
//! Each report (`wire::report`) tells, for one message, its fate, how long
//! it waited in the sender's queue, how long its transmission took and its
//! latency to the receiver. The controller keeps an estimate of the rate
//! the link gives this sender (bytes over transmission time of the last
//! message, smoothed only when it rises, so a drop is believed at once) and
//! of the fixed part of the latency (latency minus queueing and
//! transmission), and sizes the next payload so what it sent and has no
//! report of yet (still queued or travelling, ahead of the next payload) +
//! the payload's transmission + the fixed latency fit a margin of the
//! deadline. A late or lost message halves the budget it was sent with, so
//! a wrong estimate cannot keep the queue full. Before the first report it
//! sends a small first payload: a large one on a slow link could block it
//! for seconds. A message already on a link that suddenly slows blocks it
//! until it is through (links are first in, first out) unless the link
//! discards late messages (`channel.*.discard_after_ms`); the controller
//! sends the smallest payload meanwhile and sizes to the new rate from the
//! report of that message on.
//!
//! [`CellBudget`] turns the budget on the air into the bytes of BEV cells
//! a sender of sparse features may select (`model.budget_bytes = "auto"`).

use std::collections::BTreeMap;
pub use wire::report::ReceiverReport;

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
    /// The budget before any report, bytes.
    pub first_bytes: u64,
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
    /// Starts at the first budget: the first reports say what the link gives.
    pub fn new(cfg: BudgetConfig) -> BudgetController {
        BudgetController {
            cfg,
            rate: None,
            fixed_latency_us: 0.0,
            unreported: std::collections::VecDeque::new(),
            budget: cfg.first_bytes.clamp(cfg.min_bytes, cfg.max_bytes.max(cfg.min_bytes)),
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
        // A sender whose reports stopped coming keeps a bounded memory.
        while self.unreported.len() > UNREPORTED_FRAMES {
            self.unreported.pop_front();
        }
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
        // This message is through (fates need not come in frame order:
        // a newer message dropped at submission, reordering, rejections).
        let sent_with = match self.unreported.iter().position(|&(f, _)| f == r.frame) {
            Some(at) => self.unreported.remove(at).map_or(r.bytes_on_air, |(_, b)| b),
            None => r.bytes_on_air,
        };
        let planned = match self.rate {
            Some(rate) => ((self.cfg.margin * self.cfg.deadline_us - self.fixed_latency_us).max(0.0) * rate) as u64,
            None => self.budget,
        };
        // A message that missed (late, lost, dropped) halves what it was sent with.
        let capped = if r.on_time { planned } else { planned.min(sent_with / 2) };
        self.budget = capped.clamp(self.cfg.min_bytes, self.cfg.max_bytes.max(self.cfg.min_bytes));
    }
}

/// Most frames a [`BudgetController`] and a [`CellBudget`] remember
/// without a report (a sender whose reports stopped coming does not grow
/// its memory).
const UNREPORTED_FRAMES: usize = 256;

/// The bytes of BEV cells a sender may select so its whole message fits
/// the controller's budget on the air: the budget less the message's other
/// bytes (header, calibration, camera features, fragment headers), which it
/// learns from reports of messages that arrived (bytes on the air less the
/// cells' bytes it selected for that frame), and bounds from below with
/// reports of messages discarded mid-transmission (the bytes that went out
/// before the discard less the cells'). Cell bytes are counted at the
/// lossy stage (the link's, or the one the sender picked itself with
/// `model.auto_codecs`: `select::CellSelector::bytes`), so a lossless stage
/// after it only leaves room to spare.
///
/// A sender whose messages also carry camera features (coscoco, prgaf)
/// may leave them out of a frame whose budget they would mostly take
/// ([`CellBudget::plan`]): the bytes beside the cells are learned apart for
/// messages with and without them, so the decision does not flip with the
/// last message's form.
#[derive(Debug, Clone, PartialEq)]
pub struct CellBudget {
    controller: BudgetController,
    /// Cell bytes selected per frame sent and not yet reported, and
    /// whether the message carried the camera features.
    selected: BTreeMap<u64, (u64, bool)>,
    /// The message's bytes on the air besides its cells, as last seen,
    /// without and with the camera features.
    overhead: [u64; 2],
}

/// What the next frame's message carries: the bytes its cells may take and
/// whether the camera features go with them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FramePlan {
    pub cell_bytes: u64,
    pub cameras: bool,
}

impl CellBudget {
    /// A budget with the controller's settings `cfg` and a first guess of
    /// the bytes beside the cells (`overhead`, e.g. their size before any
    /// codec).
    pub fn new(cfg: BudgetConfig, overhead: u64) -> CellBudget {
        CellBudget {
            controller: BudgetController::new(cfg),
            selected: BTreeMap::new(),
            overhead: [0, overhead],
        }
    }

    /// Bytes the next frame's cells may take with everything else the
    /// message carries (at least 1: a sender always sends its most
    /// confident cell).
    pub fn cell_bytes(&self) -> u64 {
        self.cell_bytes_for(true)
    }

    fn cell_bytes_for(&self, cameras: bool) -> u64 {
        self.controller
            .budget()
            .saturating_sub(self.overhead[cameras as usize])
            .max(1)
    }

    /// The next frame's plan: the camera features go along unless
    /// `camera_share_max` is set and they (the learned difference between
    /// the bytes beside the cells with and without them) would take more
    /// than that share of the frame's budget.
    pub fn plan(&self, camera_share_max: Option<f64>) -> FramePlan {
        let cameras = match camera_share_max {
            None => true,
            Some(share) => {
                let camera_bytes = self.overhead[1].saturating_sub(self.overhead[0]);
                camera_bytes as f64 <= share * self.controller.budget() as f64
            }
        };
        FramePlan {
            cell_bytes: self.cell_bytes_for(cameras),
            cameras,
        }
    }

    /// The message of `frame` went out with `cell_bytes` of cells and
    /// everything else the message carries.
    pub fn on_sent(&mut self, frame: u64, cell_bytes: u64) {
        self.on_sent_plan(frame, cell_bytes, true);
    }

    /// The message of `frame` went out with `cell_bytes` of cells, with or
    /// without the camera features.
    pub fn on_sent_plan(&mut self, frame: u64, cell_bytes: u64, cameras: bool) {
        self.selected.insert(frame, (cell_bytes, cameras));
        while self.selected.len() > UNREPORTED_FRAMES {
            self.selected.pop_first();
        }
        self.controller
            .on_sent(frame, cell_bytes + self.overhead[cameras as usize]);
    }

    /// Takes the receiver's report of one message.
    pub fn on_report(&mut self, r: &ReceiverReport) {
        if let Some(&(cells, cameras)) = self.selected.get(&r.frame) {
            let beside = r.bytes_on_air.saturating_sub(cells);
            let learned = &mut self.overhead[cameras as usize];
            if r.latency_us.is_some() {
                // It arrived whole: its bytes beside the cells, exactly.
                *learned = beside;
            } else {
                // Discarded mid-transmission (or never sent: 0 bytes): what
                // went out is a lower bound of the whole message, so of
                // what goes beside the cells too. Without it a sender whose
                // messages with cameras never arrive (a slow link that
                // discards late data) never learns their size and never
                // leaves them out.
                *learned = (*learned).max(beside);
            }
        }
        self.selected.remove(&r.frame);
        self.controller.on_report(r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::report::ReportTotals;

    /// A report of one message (its index and totals are not the controller's concern).
    fn report(
        frame: u64,
        on_time: bool,
        bytes: u64,
        queue_us: u64,
        transmit_us: u64,
        latency_us: Option<u64>,
    ) -> ReceiverReport {
        ReceiverReport {
            index: frame + 1,
            frame,
            on_time,
            bytes_on_air: bytes,
            queue_delay_us: queue_us,
            transmit_us,
            latency_us,
            totals: ReportTotals::default(),
        }
    }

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
                report(
                    f,
                    latency <= deadline_us,
                    bytes,
                    (start - capture) as u64,
                    tx as u64,
                    Some(latency as u64),
                ),
            )
        }
    }

    #[test]
    fn on_a_fifo_link_without_a_discard_timer_the_budget_settles_to_each_rate() {
        let deadline_us = 100_000.0;
        let cfg = BudgetConfig {
            deadline_us,
            margin: 0.8,
            min_bytes: 2_000,
            max_bytes: 1_090_000,
            first_bytes: 1_090_000,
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
        let mut budgets = Vec::new();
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
            budgets.push(budget);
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
        // Once settled, each rate's budget is what (80 ms - 10 ms) of it carries.
        // (A rise is believed half-way per report: the 27 Mb/s budget takes ~10 frames.)
        for (frames, rate_bytes_per_us) in [(5..30, 12.5), (50..60, 0.75), (70..90, 3.375)] {
            for f in frames {
                let want = 70_000.0 * rate_bytes_per_us;
                assert!(
                    (budgets[f] as f64 - want).abs() < 0.01 * want,
                    "frame {f}: {}",
                    budgets[f]
                );
            }
        }
    }

    #[test]
    fn a_miss_halves_the_budget_and_bounds_hold() {
        let cfg = BudgetConfig {
            deadline_us: 100_000.0,
            margin: 0.8,
            min_bytes: 1_000,
            max_bytes: 500_000,
            first_bytes: 20_000,
        };
        let mut c = BudgetController::new(cfg);
        assert_eq!(c.budget(), 20_000, "starts at the first budget");
        // A fast link: the budget is the largest payload.
        c.on_report(&report(0, true, 500_000, 0, 4_000, Some(14_000)));
        assert_eq!(c.budget(), 500_000);
        // Late: never more than half of what was sent, whatever the rate says.
        c.on_report(&report(1, false, 400_000, 0, 4_000, Some(140_000)));
        assert!(c.budget() <= 200_000, "{}", c.budget());
        // Lost on a link that gives nothing: the smallest payload.
        c.on_report(&report(2, false, 1_500, 200_000, 1_000_000, None));
        assert_eq!(c.budget(), 1_000);
    }

    #[test]
    fn cells_get_the_budget_less_what_else_the_message_carries() {
        let cfg = BudgetConfig {
            deadline_us: 100_000.0,
            margin: 0.8,
            min_bytes: 1_000,
            max_bytes: 2_000_000,
            first_bytes: 20_000,
        };
        // A first guess of 5 000 bytes beside the cells.
        let mut b = CellBudget::new(cfg, 5_000);
        assert_eq!(b.cell_bytes(), 15_000);
        b.on_sent(0, 15_000);
        // It arrived with 16 000 bytes on the air: 1 000 beside the cells.
        // 16 000 bytes in 21 333 us is 6 Mb/s, 10 ms of fixed latency: the
        // next message may take (80 ms - 10 ms) x 0.75 bytes/us = 52 500.
        b.on_report(&report(0, true, 16_000, 0, 21_333, Some(31_333)));
        assert_eq!(b.cell_bytes(), 52_500 - 1_000);
        // Sent and not yet reported counts against the next.
        b.on_sent(1, 20_000);
        assert_eq!(b.cell_bytes(), 52_500 - 21_000 - 1_000);
        // A message that never arrived leaves the overhead as it was.
        b.on_report(&report(1, false, 3_000, 0, 4_000, None));
        assert_eq!(b.overhead[1], 1_000);
        assert_eq!(
            b.cell_bytes(),
            21_000 / 2 - 1_000,
            "a miss halves what it was sent with"
        );
        // A sender without reports remembers a bounded number of frames.
        for f in 2..1_000 {
            b.on_sent(f, 10);
        }
        assert_eq!(b.selected.len(), UNREPORTED_FRAMES);
    }

    /// The whole loop, sans-IO: the channel's link model (with its discard
    /// timer) and report book, the sender's cell budget, one frame per 100
    /// ms; reports reach the sender at the next frame boundary, as in a
    /// virtual-time run. The link steps 100 -> 6 -> 27 Mb/s.
    #[test]
    fn on_the_emulators_stepped_link_the_loop_converges_within_three_frames_and_never_exceeds_its_budget() {
        use channel_emulator::fate::Fate;
        use channel_emulator::link::{Change, LinkModel, Submission};
        use channel_emulator::report::ReportBook;
        use sim::scenario::channel::{Jitter, LinkSpec, LossModel};

        let link = LinkSpec {
            rate_mbps: Some(100.0),
            latency_ms: Some(10.0),
            discard_after_ms: Some(100.0),
            ..Default::default()
        }
        .resolve();
        let step = |frame: u64, rate_mbps: f64| {
            let change = Change::Link {
                sender: 1,
                rate_mbps,
                latency_ms: 10.0,
                jitter: Jitter::None,
                loss: LossModel::None,
            };
            (frame as f64 * 100_000.0, change)
        };
        let mut model =
            LinkModel::new(vec![link.clone(), link], None, 7).with_schedule(vec![step(30, 6.0), step(60, 27.0)]);
        let (dense, overhead) = (1_090_000u64, 3_000u64);
        let cfg = BudgetConfig {
            deadline_us: 100_000.0,
            margin: 0.8,
            min_bytes: 300,
            max_bytes: 2 * dense,
            first_bytes: dense / 64,
        };
        let mut budget = CellBudget::new(cfg, 0);
        let mut book = ReportBook::new(2);
        let mut fates = std::collections::BTreeMap::new();
        let mut sent = Vec::new();
        let mut given = Vec::new();
        for f in 0..91u64 {
            let now = f as f64 * 100_000.0;
            model.advance_to(now);
            while let Some(o) = model.poll_output() {
                budget.on_report(&book.report(&o).unwrap());
                fates.insert(o.frame, o.fate);
            }
            if f == 90 {
                break;
            }
            let cells = budget.cell_bytes().min(dense);
            // What the controller allowed on the air for this frame, and what went.
            given.push(budget.controller.budget());
            let sub = Submission {
                sender: 1,
                frame: f,
                capture_time_us: now as u64,
                message_bytes: cells + overhead,
            };
            model.submit(now, sub);
            budget.on_sent(f, cells);
            sent.push(cells);
        }
        let on_time = |from: u64, to: u64| (from..to).filter(|f| fates[f] == Fate::Delivered).count() as u64;
        for (from, to) in [(3, 30), (33, 60), (63, 90)] {
            assert!(
                on_time(from, to) * 10 >= (to - from) * 9,
                "frames {from}..{to}: {} of {} on time",
                on_time(from, to),
                to - from
            );
        }
        // Every frame was reported; each segment sends what its rate carries.
        assert!(budget.selected.is_empty());
        let mean = |r: std::ops::Range<usize>| sent[r.clone()].iter().sum::<u64>() / r.len() as u64;
        let (fast, slow, mid) = (mean(3..30), mean(33..60), mean(63..90));
        assert!(fast > 3 * mid && mid > 3 * slow, "{fast} {slow} {mid}");
        // 6 Mb/s x (80 - 10) ms = 52 500 bytes on the air.
        assert!((40_000..52_500).contains(&(slow + overhead)), "{slow}");
        // Never more on the air than the budget given, once the first
        // report taught the bytes beside the cells (frame 0 guessed 0).
        for f in 1..90 {
            assert!(
                sent[f] + overhead <= given[f],
                "frame {f}: {} > {}",
                sent[f] + overhead,
                given[f]
            );
        }
        // Converged from 3 frames after each step: every frame's budget
        // is within [0.6, 1] of what (80 - 10) ms of the link's rate
        // carries (at most the dense map + its overhead at 100 Mb/s).
        for (frames, rate_mbps) in [(3..30, 100.0), (33..60, 6.0), (63..90, 27.0)] {
            let carries = (rate_mbps / 8.0 * 70_000.0f64).min((dense + overhead) as f64);
            for f in frames {
                let b = (sent[f] + overhead) as f64;
                assert!(
                    (0.6 * carries..=carries).contains(&b),
                    "frame {f}: {b} bytes on the air, the link carries {carries}"
                );
            }
        }
    }

    #[test]
    fn camera_features_are_left_out_when_they_would_take_most_of_the_budget() {
        let cfg = BudgetConfig {
            deadline_us: 100_000.0,
            margin: 0.8,
            min_bytes: 1_000,
            max_bytes: 1_000_000,
            first_bytes: 20_000,
        };
        let mut b = CellBudget::new(cfg, 0);
        // Without a share the camera features always go.
        assert!(b.plan(None).cameras);
        // Frame 0 goes with cameras: 12 000 bytes beside its 5 000 of cells.
        let p = b.plan(Some(0.5));
        assert!(p.cameras, "nothing learned yet: the features go");
        b.on_sent_plan(0, 5_000, true);
        // A 2.27 Mb/s link: 17 000 bytes take 60 ms.
        let rep = |frame, bytes: u64| {
            let us = bytes * 60_000 / 17_000;
            ReceiverReport {
                index: frame + 1,
                frame,
                on_time: true,
                bytes_on_air: bytes,
                queue_delay_us: 0,
                transmit_us: us,
                latency_us: Some(us),
                totals: wire::report::ReportTotals::default(),
            }
        };
        // A budget of 0.8 x 100 ms at 2.27 Mb/s = 22 667 bytes.
        b.on_report(&rep(0, 17_000));
        let budget = b.controller.budget();
        assert!((22_000..23_500).contains(&budget), "{budget}");
        // 12 000 of camera bytes are more than half of it: left out, all of
        // the budget for cells (nothing learned yet without them).
        let p = b.plan(Some(0.5));
        assert_eq!(
            p,
            FramePlan {
                cell_bytes: budget,
                cameras: false
            }
        );
        // With them the cells would get budget - 12 000.
        assert_eq!(b.plan(None).cell_bytes, budget - 12_000);
        // A message without them teaches its own overhead (300 bytes); the
        // decision stays (the camera bytes are 11 700 now), no flip-flop.
        b.on_sent_plan(1, p.cell_bytes, false);
        b.on_report(&rep(1, p.cell_bytes + 300));
        let p = b.plan(Some(0.5));
        assert!(!p.cameras);
        assert_eq!(p.cell_bytes, b.controller.budget() - 300);
        // A larger share keeps them.
        assert!(b.plan(Some(0.6)).cameras);
        // On a fast link (a budget many times the camera bytes) they go again.
        for f in 2..6 {
            b.on_sent_plan(f, 5_000, false);
            let mut r = rep(f, 5_300);
            r.transmit_us = 2_000;
            r.latency_us = Some(2_000);
            b.on_report(&r);
        }
        assert!(b.controller.budget() > 100_000, "{}", b.controller.budget());
        assert!(b.plan(Some(0.5)).cameras);
    }

    #[test]
    fn camera_features_that_never_arrive_are_left_out_once_discards_bound_their_size() {
        // A 1 Mb/s link that discards what is not through by the deadline:
        // 100 ms carry 12 500 bytes; every message with 40 000 bytes of
        // camera features beside its cells is cut off there.
        let cfg = BudgetConfig {
            deadline_us: 100_000.0,
            margin: 0.8,
            min_bytes: 500,
            max_bytes: 1_000_000,
            first_bytes: 4_000,
        };
        let mut b = CellBudget::new(cfg, 0);
        let (camera_bytes, header_bytes) = (40_000u64, 300u64);
        let bytes_per_us = 1e6 / 8.0 / 1e6;
        let mut sent_with_cameras = Vec::new();
        for frame in 0..12u64 {
            let p = b.plan(Some(0.5));
            sent_with_cameras.push(p.cameras);
            b.on_sent_plan(frame, p.cell_bytes, p.cameras);
            let whole = p.cell_bytes + header_bytes + if p.cameras { camera_bytes } else { 0 };
            let transmit_us = (whole as f64 / bytes_per_us) as u64;
            let report = if transmit_us <= 100_000 {
                ReceiverReport {
                    index: frame + 1,
                    frame,
                    on_time: true,
                    bytes_on_air: whole,
                    queue_delay_us: 0,
                    transmit_us,
                    latency_us: Some(transmit_us),
                    totals: wire::report::ReportTotals::default(),
                }
            } else {
                ReceiverReport {
                    index: frame + 1,
                    frame,
                    on_time: false,
                    bytes_on_air: (100_000.0 * bytes_per_us) as u64,
                    queue_delay_us: 0,
                    transmit_us: 100_000,
                    latency_us: None,
                    totals: wire::report::ReportTotals::default(),
                }
            };
            b.on_report(&report);
        }
        // The first message goes with them (nothing known); its discard
        // bounds the bytes beside the cells at 12 500 - 4 000 = 8 500, more
        // than half the halved budget: from then on they stay home and the
        // cells arrive.
        assert!(sent_with_cameras[0]);
        assert!(sent_with_cameras[2..].iter().all(|&c| !c), "{sent_with_cameras:?}");
        let p = b.plan(Some(0.5));
        assert!(!p.cameras);
        // The budget recovered to the link's 0.8 x 12 500 bytes, less the
        // header learned from the messages that arrived.
        assert_eq!(b.controller.budget(), 10_000);
        assert_eq!(p.cell_bytes, 10_000 - header_bytes);
    }
}
