//! The frame assembler, sans-IO: fates and time in, complete frames out.
//!
//! Frame f is complete when every live sender has a fate for it, or once its
//! deadline (capture time + deadline) has passed and the ego's own message
//! has its fate: a partner's message still travelling then is not waited
//! for (it will be late and may serve a later frame as stale data), but the
//! ego's own data is (a car fuses once its own sensors are processed; in
//! realtime that can take longer than the deadline). At the end of a run
//! (`now_us = u64::MAX`) every frame completes. A detector that uses the
//! ego's data alone does not wait for partners at all
//! ([`FrameAssembler::ego_only`]; realtime only: virtual-time frames keep
//! recording every fate due by then). A realtime server that needs time of
//! its own to finish a frame by its due time stops waiting for partners that
//! much earlier ([`FrameAssembler::set_reserve`]), and not at all for a
//! partner it does not expect by then ([`FrameAssembler::wait_for`]). A
//! sender declared down gets a "lost" fate, reason
//! "sender down", for every frame from then on, so its absence never stalls
//! assembly. Frames complete in order.

use channel_emulator::fate::{Fate, Outcome};
use std::collections::BTreeMap;

/// A complete frame: one entry per sender, `None` where the message was
/// still travelling when the frame completed (its deadline less the
/// reserve passed, or the sender was not waited for).
#[derive(Debug, Clone, PartialEq)]
pub struct AssembledFrame {
    pub frame: u64,
    pub fates: Vec<Option<Fate>>,
    /// Whether the frame completed without every sender's fate, by its
    /// deadline (less the reserve) or without a partner not waited for;
    /// `false` for an ego-only assembler's frames, which wait for no
    /// partner by design.
    pub by_deadline: bool,
}

#[derive(Debug, Clone)]
struct Slot {
    capture_time_us: u64,
    fates: Vec<Option<Fate>>,
}

/// Assembles frames `0..frames` from `senders` senders.
#[derive(Debug, Clone)]
pub struct FrameAssembler {
    senders: usize,
    ego: usize,
    /// Complete once the ego's own fate is known (partners not waited for).
    ego_only: bool,
    frames: u64,
    deadline_us: u64,
    /// Partners are waited for until this long before the deadline.
    reserve_us: u64,
    /// Per sender, whether a frame waits for its fate (the ego's always).
    waited_for: Vec<bool>,
    frame_period_us: f64,
    next: u64,
    slots: BTreeMap<u64, Slot>,
    down_from: Vec<Option<u64>>,
}

impl FrameAssembler {
    /// Sender `ego` is the ego agent (its own data is waited for).
    pub fn new(senders: usize, ego: usize, frames: u64, frame_period_us: f64, deadline_us: u64) -> FrameAssembler {
        FrameAssembler {
            senders,
            ego,
            ego_only: false,
            frames,
            deadline_us,
            reserve_us: 0,
            waited_for: vec![true; senders],
            frame_period_us,
            next: 0,
            slots: BTreeMap::new(),
            down_from: vec![None; senders],
        }
    }

    fn slot(&mut self, frame: u64) -> &mut Slot {
        let (senders, period) = (self.senders, self.frame_period_us);
        self.slots.entry(frame).or_insert_with(|| Slot {
            capture_time_us: (frame as f64 * period).round() as u64,
            fates: vec![None; senders],
        })
    }

    /// Records a message's fate (late fates of already assembled frames are ignored here).
    pub fn on_outcome(&mut self, o: &Outcome) {
        if o.frame >= self.next && o.sender < self.senders {
            self.slot(o.frame).fates[o.sender] = Some(o.fate.clone());
        }
    }

    /// Declares `sender` down from `frame` on; returns the synthesised
    /// "sender down" fates the ledger must record (frames without a fate).
    pub fn sender_down(&mut self, sender: usize, frame: u64) -> Vec<u64> {
        self.down_from[sender] = Some(frame);
        let mut synthesised = Vec::new();
        for f in frame.max(self.next)..self.frames {
            let slot = self.slot(f);
            if slot.fates[sender].is_none() {
                slot.fates[sender] = Some(Fate::Lost);
                synthesised.push(f);
            }
        }
        synthesised
    }

    /// The next complete frame at time `now_us`, if any.
    pub fn poll_complete(&mut self, now_us: u64) -> Option<AssembledFrame> {
        if self.next >= self.frames {
            return None;
        }
        let f = self.next;
        let deadline = self.cutoff_us();
        let slot = self.slot(f).clone();
        let own = slot.fates.get(self.ego).is_none_or(|x| x.is_some());
        let every_fate = slot.fates.iter().all(|x| x.is_some());
        let all = every_fate || (self.ego_only && own);
        // Every sender waited for has its fate (the ego's own included).
        let expected_in = own
            && slot
                .fates
                .iter()
                .zip(&self.waited_for)
                .enumerate()
                .all(|(s, (fate, &wait))| fate.is_some() || (s != self.ego && !wait));
        let expired = now_us >= slot.capture_time_us + deadline && (own || now_us == u64::MAX);
        if !(all || expired || expected_in) {
            return None;
        }
        self.slots.remove(&f);
        self.next += 1;
        Some(AssembledFrame {
            frame: f,
            fates: slot.fates,
            by_deadline: !all,
        })
    }

    /// Completes frames once the ego's own data has its fate, without
    /// waiting for partners (for a detector that never uses theirs).
    pub fn ego_only(&mut self) {
        self.ego_only = true;
    }

    /// Stops waiting for partners `reserve_us` before each frame's deadline
    /// (the time the server's own work on the frame takes; see
    /// [`crate::compute_reserve`]). The ego's own data is still waited for.
    pub fn set_reserve(&mut self, reserve_us: u64) {
        self.reserve_us = reserve_us;
    }

    /// How long after its capture a frame stops waiting for partners: the
    /// deadline less the reserve.
    pub fn cutoff_us(&self) -> u64 {
        self.deadline_us.saturating_sub(self.reserve_us)
    }

    /// Whether frames wait for `sender`'s fate (until the deadline less the
    /// reserve; by default every sender is waited for): a realtime server
    /// does not wait for a partner whose messages lately all came after the
    /// cut-off ([`crate::arrival_forecast`]). The ego's own data is always
    /// waited for.
    pub fn wait_for(&mut self, sender: usize, wait: bool) {
        if let Some(w) = self.waited_for.get_mut(sender) {
            *w = wait || sender == self.ego;
        }
    }

    /// The ego's sender index.
    pub fn ego(&self) -> usize {
        self.ego
    }

    /// Assembles no frame from `frames` on (the run was stopped after
    /// ticking that many): what was never captured is no frame.
    pub fn stop_at(&mut self, frames: u64) {
        self.frames = self.frames.min(frames.max(self.next));
        let end = self.frames;
        self.slots.retain(|&f, _| f < end);
    }

    /// Frames assembled so far.
    pub fn assembled(&self) -> u64 {
        self.next
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn o(sender: usize, frame: u64, fate: Fate) -> Outcome {
        Outcome {
            reason: None,
            ..Outcome::unsent(0, sender, frame, fate, "", frame * 100_000, 0)
        }
    }

    #[test]
    fn frames_complete_in_order_on_all_fates_or_deadline() {
        let mut a = FrameAssembler::new(2, 0, 3, 100_000.0, 100_000);
        a.on_outcome(&o(0, 1, Fate::Delivered));
        a.on_outcome(&o(1, 1, Fate::Lost));
        assert_eq!(
            a.poll_complete(50_000),
            None,
            "frame 0 is missing fates and not expired"
        );
        a.on_outcome(&o(0, 0, Fate::Delivered));
        assert_eq!(a.poll_complete(60_000), None);
        let f0 = a.poll_complete(100_000).unwrap();
        assert_eq!((f0.frame, f0.by_deadline), (0, true));
        assert_eq!(f0.fates, vec![Some(Fate::Delivered), None]);
        let f1 = a.poll_complete(100_000).unwrap();
        assert_eq!((f1.frame, f1.by_deadline), (1, false));
        assert_eq!(a.poll_complete(100_000), None);
    }

    #[test]
    fn the_deadline_waits_for_the_egos_own_data_until_the_run_ends() {
        let mut a = FrameAssembler::new(2, 0, 2, 100_000.0, 100_000);
        a.on_outcome(&o(1, 0, Fate::Delivered));
        assert_eq!(
            a.poll_complete(250_000),
            None,
            "the ego's frame 0 is still being computed"
        );
        a.on_outcome(&o(0, 0, Fate::Delivered));
        let f0 = a.poll_complete(260_000).unwrap();
        assert_eq!((f0.frame, f0.by_deadline), (0, false));
        // Frame 1 never gets the ego's data: it completes when the run ends.
        assert_eq!(a.poll_complete(1_000_000), None);
        let f1 = a.poll_complete(u64::MAX).unwrap();
        assert_eq!((f1.frame, f1.by_deadline, f1.fates), (1, true, vec![None, None]));
    }

    #[test]
    fn an_ego_only_assembler_does_not_wait_for_partners() {
        let mut a = FrameAssembler::new(2, 0, 2, 100_000.0, 100_000);
        a.ego_only();
        a.on_outcome(&o(0, 0, Fate::Delivered));
        let f0 = a.poll_complete(10_000).unwrap();
        assert_eq!(
            (f0.frame, f0.by_deadline, f0.fates),
            (0, false, vec![Some(Fate::Delivered), None])
        );
        assert_eq!(a.poll_complete(150_000), None, "frame 1 waits for the ego's data");
    }

    #[test]
    fn a_reserve_stops_waiting_for_partners_that_much_before_the_deadline() {
        let mut a = FrameAssembler::new(2, 0, 3, 100_000.0, 100_000);
        a.set_reserve(40_000);
        a.on_outcome(&o(0, 0, Fate::Delivered));
        assert_eq!(a.poll_complete(59_999), None, "the partner may still come");
        let f0 = a.poll_complete(60_000).unwrap();
        assert_eq!((f0.frame, f0.by_deadline), (0, true));
        assert_eq!(f0.fates, vec![Some(Fate::Delivered), None]);
        // The ego's own data is waited for past the cut-off.
        assert_eq!(a.poll_complete(170_000), None);
        a.on_outcome(&o(0, 1, Fate::Delivered));
        assert_eq!(a.poll_complete(170_000).unwrap().frame, 1);
        // A reserve longer than the deadline completes a frame as soon as the
        // ego's data is in (at its capture at the earliest).
        a.set_reserve(500_000);
        a.on_outcome(&o(0, 2, Fate::Delivered));
        assert_eq!(a.poll_complete(200_000).unwrap().frame, 2);
    }

    #[test]
    fn a_partner_not_waited_for_does_not_hold_a_frame_past_the_egos_data() {
        let mut a = FrameAssembler::new(3, 0, 2, 100_000.0, 100_000);
        a.wait_for(2, false);
        a.wait_for(0, false);
        a.on_outcome(&o(1, 0, Fate::Delivered));
        assert_eq!(a.poll_complete(30_000), None, "the ego's own data is always waited for");
        a.on_outcome(&o(0, 0, Fate::Delivered));
        let f0 = a.poll_complete(30_000).unwrap();
        assert_eq!((f0.frame, f0.by_deadline), (0, true));
        assert_eq!(f0.fates, vec![Some(Fate::Delivered), Some(Fate::Delivered), None]);
        // Sender 1 is still waited for.
        a.on_outcome(&o(0, 1, Fate::Delivered));
        assert_eq!(a.poll_complete(130_000), None);
        a.wait_for(2, true);
        a.on_outcome(&o(1, 1, Fate::Delivered));
        assert_eq!(a.poll_complete(130_000), None, "sender 2 is waited for again");
        assert_eq!(a.poll_complete(200_000).unwrap().frame, 1);
    }

    #[test]
    fn a_dead_sender_never_stalls_assembly() {
        let mut a = FrameAssembler::new(2, 0, 4, 100_000.0, 1_000_000);
        a.on_outcome(&o(0, 0, Fate::Delivered));
        a.on_outcome(&o(1, 0, Fate::Delivered));
        assert_eq!(a.poll_complete(0).unwrap().frame, 0);
        a.on_outcome(&o(1, 1, Fate::Delivered));
        assert_eq!(
            a.sender_down(1, 1),
            vec![2, 3],
            "frame 1 already has a fate from sender 1"
        );
        for f in 1..4 {
            a.on_outcome(&o(0, f, Fate::Delivered));
            let done = a.poll_complete(f * 100_000).unwrap();
            assert_eq!(done.frame, f);
            assert!(!done.by_deadline);
        }
        assert_eq!(a.assembled(), 4);
    }
}
