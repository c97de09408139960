//! The fusion server's books, sans-IO: fates and link messages in, assembled
//! frames (with the detector run on what arrived by each frame's deadline)
//! and the fusion report out. The `v2x-fusion` process only moves messages
//! from the transport into [`FusionServer`] and answers the orchestrator.

use crate::arrival_forecast::ArrivalForecast;
use crate::assembler::FrameAssembler;
use crate::compute_reserve::ComputeReserve;
use crate::detection::{DetectionError, FrameDetector};
use crate::report::{FrameRecord, FusionReport, SenderInFrame, SharedMap};
use channel_emulator::fate::{Fate, Outcome};
use channel_emulator::ledger::{DuplicateFate, Ledger};
use sim::scenario::Scenario;
use std::collections::BTreeMap;
use wire::auth::{Rejection, RejectionCounts};
use wire::{CodecId, DType, Header, Message};

/// A tensor's dims and decoded bytes; None when the message lacks it.
type DecodedTensor = Option<(Vec<u32>, Vec<u8>)>;

/// Counts decoded payload content (BEV occupancy and points) of a message.
/// `known_points`: the point count when the detector already decoded the
/// message (its points are not decoded a second time).
fn measure(m: &Message, known_points: Option<Option<u64>>, max_raw: u64) -> Result<(Option<u64>, Option<u64>), String> {
    let decode = |name: &str| -> Result<DecodedTensor, String> {
        let Some((desc, bytes)) = m.tensor(name) else {
            return Ok(None);
        };
        let stages: Vec<CodecId> = desc.codec_stages();
        let dtype = DType::from_u8(desc.dtype).ok_or("bad dtype")?;
        let raw = wire::codec::decode_within(bytes, &stages, dtype, desc.dims(), max_raw)
            .map_err(|e| format!("{name}: {e}"))?;
        Ok(Some((desc.dims().to_vec(), raw)))
    };
    // The first plane of a [C, H, W] raster; any other shape holds no occupancy to count.
    let bev = decode("bev")?.and_then(|(dims, raw)| {
        let [_, h, w] = dims[..] else { return None };
        let plane = (h as usize).checked_mul(w as usize)?.checked_mul(4)?;
        let first = raw.get(..plane)?;
        Some(
            first
                .chunks_exact(4)
                .filter(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) > 0.0)
                .count() as u64,
        )
    });
    let points = match known_points {
        Some(n) => n,
        None => decode("points")?.map(|(dims, _)| dims[0] as u64),
    };
    Ok((bev, points))
}

/// The detector failed on an assembled frame.
#[derive(Debug, thiserror::Error)]
#[error("detection on frame {frame}: {error}")]
pub struct FrameError {
    pub frame: u64,
    /// Boxed: a detection error is large next to the `Ok` unit.
    pub error: Box<DetectionError>,
}

/// Why a realtime server did not detect on a frame that has no data of the ego's own.
pub const NO_OWN_DATA: &str = "no data of the ego's own";

/// A realtime server's clock: run time in microseconds (since the run's epoch).
pub type RunClock = Box<dyn FnMut() -> u64 + Send>;

/// The fusion server of one run: ledger, frame assembler, the messages
/// waiting for their frame, and the detector.
pub struct FusionServer {
    /// Realtime: the clock that stamps each output; with it, the server
    /// detects only on the newest complete frame (older ones are skipped).
    clock: Option<RunClock>,
    /// Added to every detected frame's work (scenario `compute.fusion_delay_ms`).
    extra_compute: std::time::Duration,
    deadline_us: u64,
    frame_period_us: f64,
    total_frames: u64,
    /// Decoding, fusion and detection per detected frame, microseconds.
    detect_us: Vec<u64>,
    /// Realtime: how long before a frame is due partners stop being waited for.
    reserve: ComputeReserve,
    /// Realtime: how soon after capture each partner's messages lately
    /// arrived (one not expected by the cut-off is not waited for).
    arrivals: ArrivalForecast,
    ledger: Ledger,
    assembler: FrameAssembler,
    messages: BTreeMap<(usize, u64), Message>,
    links: u64,
    frames: Vec<FrameRecord>,
    names: Vec<String>,
    detector: Option<FrameDetector>,
    /// Delivered messages the detector could not decode, with the reason.
    undecodable: Vec<String>,
    /// Messages on `link` and `fate` that failed authentication.
    rejected: RejectionCounts,
    /// `model.max_staleness_ms` in microseconds (0: no stale data is fused).
    max_staleness_us: u64,
    /// Per sender, its most recent messages (frame order, oldest first, at
    /// most [`KEPT_PER_SENDER`]), kept after their frames were assembled to
    /// stand in for later frames (staleness on only).
    latest: Vec<std::collections::VecDeque<Message>>,
    /// A stale partner's boxes are moved on with their velocity
    /// (`model.box_extrapolation`; late fusion).
    extrapolate_boxes: bool,
    /// Stale data is moved into the ego's current frame with both sides'
    /// poses (`model.stale_pose_compensation`, default); off, it stays
    /// where it lay relative to the ego when captured.
    compensate_poses: bool,
    /// The ego's pose per frame while stale data may stand in (kept apart
    /// from `latest`, which holds only the newest few messages).
    ego_poses: BTreeMap<u64, wire::Pose>,
    /// Second fates for a (sender, frame), not recorded (the first stands):
    /// the first few, and how many.
    duplicate_fates: Vec<String>,
    duplicates_seen: u64,
    /// Largest decoded tensor a sender can have sent, bytes: a shape that
    /// implies more is refused before anything is inflated.
    max_tensor_bytes: u64,
}

/// Messages kept per sender for stale fusion at most: the one that stands
/// in, the one before it (the objects' velocities) and newer ones that
/// arrived too late to stand in yet (older ones go first, by age).
const KEPT_PER_SENDER: usize = 16;

impl FusionServer {
    /// The server of `scenario`'s run; frames are due at the ego link's deadline.
    pub fn new(scenario: &Scenario, detector: Option<FrameDetector>) -> FusionServer {
        let names: Vec<String> = scenario.agents.iter().map(|a| a.name.clone()).collect();
        let channel = scenario.resolved_channel();
        let period_us = 1e6 / scenario.world.frame_rate_hz;
        let deadline_us = channel.links[channel.ego].deadline_us();
        FusionServer {
            clock: None,
            extra_compute: std::time::Duration::from_secs_f64(scenario.compute.fusion_delay_ms / 1e3),
            deadline_us,
            frame_period_us: period_us,
            total_frames: scenario.world.frames,
            detect_us: Vec::new(),
            reserve: ComputeReserve::from_config(scenario.compute.fusion_reserve_ms),
            arrivals: ArrivalForecast::new(scenario.agents.len()),
            ledger: Ledger::new(),
            assembler: FrameAssembler::new(
                names.len(),
                scenario.ego_index(),
                scenario.world.frames,
                period_us,
                deadline_us,
            ),
            messages: BTreeMap::new(),
            links: 0,
            frames: Vec::new(),
            names,
            detector,
            undecodable: Vec::new(),
            rejected: RejectionCounts::default(),
            max_tensor_bytes: wire::MAX_PAYLOAD_BYTES,
            duplicate_fates: Vec::new(),
            duplicates_seen: 0,
            max_staleness_us: (scenario.model.staleness_ms() * 1e3).round() as u64,
            latest: vec![std::collections::VecDeque::new(); scenario.agents.len()],
            extrapolate_boxes: scenario.model.box_extrapolation.unwrap_or(true),
            compensate_poses: scenario.model.stale_pose_compensation.unwrap_or(true),
            ego_poses: BTreeMap::new(),
        }
    }

    /// The realtime server: like a car's computer it never queues frames.
    /// When it is free it detects on the newest complete frame and records
    /// the older complete ones as skipped ("compute busy"); `clock` stamps
    /// when each output is ready, for the streaming AP. It does not measure
    /// the ego alone (that would take its time).
    /// A detector that uses the ego's data alone (single_lidar) does not
    /// wait for partners' messages either.
    pub fn set_realtime(&mut self, clock: RunClock) {
        self.clock = Some(clock);
        if let Some(d) = self.detector.as_mut() {
            d.skip_ego_alone();
            if d.arch() == sim::scenario::DetectorArch::SingleLidar {
                self.assembler.ego_only();
            }
        }
        if self.finishes_by_due() {
            self.assembler.set_reserve(self.reserve.reserve_us());
        }
    }

    /// Realtime with a detector that waits for partners: the server
    /// reserves time before each deadline for its own work and does not
    /// wait for partners it does not expect by then (without a detector it
    /// has no work of its own, and single_lidar waits for no partner).
    fn finishes_by_due(&self) -> bool {
        self.clock.is_some()
            && self
                .detector
                .as_ref()
                .is_some_and(|d| d.arch() != sim::scenario::DetectorArch::SingleLidar)
    }

    /// Realtime: the channel publishes a message before its fate, on
    /// another topic, so the ego's fate may come first; the next frame to
    /// assemble waits for the ego's own message while its fate says
    /// delivered, until the frame's deadline.
    fn egos_message_pending(&self, now_us: u64) -> bool {
        let (ego, next) = (self.assembler.ego(), self.assembler.assembled());
        self.clock.is_some()
            && now_us != u64::MAX
            && next < self.total_frames
            && now_us < self.capture_us(next) + self.deadline_us
            && self.ledger.get(ego, next).is_some_and(|o| o.fate == Fate::Delivered)
            && !self.messages.contains_key(&(ego, next))
    }

    /// Sender `s`'s most recent message of a frame before `frame` that had
    /// arrived by `frame`'s deadline and was captured at most
    /// `model.max_staleness_ms` before it, decoded (its own pose moves it
    /// into the ego's frame, as any message's does; both sides' motion is
    /// thereby compensated, unless `model.stale_pose_compensation = false`
    /// places it as it lay relative to the ego then). Its boxes (late fusion) are moved on to
    /// `frame`'s capture time with each object's velocity between this
    /// message and the sender's one before it (`motion::extrapolate`)
    /// unless `model.box_extrapolation = false`.
    fn stale_stand_in(&self, s: usize, frame: u64) -> Option<(u64, crate::received::Received)> {
        if self.max_staleness_us == 0 {
            return None;
        }
        let capture = |f: u64| self.capture_us(f);
        let due = capture(frame) + self.deadline_us;
        let arrived_by_due = |m: &&Message| {
            self.ledger
                .get(s, m.header.frame)
                .and_then(|o| o.arrival_time_us)
                .is_some_and(|t| t <= due)
        };
        let mut usable = self
            .latest
            .get(s)?
            .iter()
            .rev()
            .filter(|m| m.header.frame < frame)
            .filter(arrived_by_due);
        let m = usable.next()?;
        let g = m.header.frame;
        if capture(frame) - capture(g) > self.max_staleness_us {
            return None;
        }
        let mut r = self.decode_for_detector(m).ok()?;
        if self.extrapolate_boxes
            && let Some(boxes) = &r.boxes
        {
            // The sender's box set before this one, for the objects' velocities.
            let before = usable
                .next()
                .and_then(|p| Some((p.header.frame, crate::received::decode(p, self.max_tensor_bytes).ok()?)));
            let prev = before.as_ref().and_then(|(f, p)| {
                Some(crate::motion::BoxSet {
                    capture_us: capture(*f),
                    pose: &p.pose,
                    boxes: p.boxes.as_deref()?,
                })
            });
            let last = crate::motion::BoxSet {
                capture_us: capture(g),
                pose: &r.pose,
                boxes,
            };
            r.boxes = Some(crate::motion::extrapolate(prev.as_ref(), &last, capture(frame)));
        }
        // Placed after the boxes moved on: their velocity is the world's, from the poses the messages carried.
        if !self.compensate_poses {
            r.pose = self.as_if_the_ego_stood_still(&r.pose, g, frame)?;
        }
        r.staleness_us = capture(frame) - capture(g);
        Some((g, r))
    }

    /// A stale partner pose (`partner`, captured at frame `then`) as the
    /// uncompensated fusion uses it at frame `now`: the pose that puts the
    /// partner where it was relative to the ego at `then`, in the ego's
    /// frame of `now` (ego_now * ego_then^-1 * partner_then), as if the ego
    /// had not moved since. `None` without the ego's poses of both frames
    /// (its messages of both arrived: in realtime an ego agent that skipped
    /// `then` leaves that frame's partners without a stand-in).
    fn as_if_the_ego_stood_still(&self, partner: &wire::Pose, then: u64, now: u64) -> Option<wire::Pose> {
        let pose_at = |f: u64| self.ego_poses.get(&f).map(wire::Pose::to_isometry);
        let moved = pose_at(now)? * pose_at(then)?.inverse() * partner.to_isometry();
        Some(wire::Pose::from_isometry(&moved))
    }

    /// When frame `frame` is captured, microseconds of run time.
    fn capture_us(&self, frame: u64) -> u64 {
        (frame as f64 * self.frame_period_us).round() as u64
    }

    /// A message decoded and checked against the detector's inputs
    /// (`FrameDetector::accepts`), or why it cannot be fused.
    fn decode_for_detector(&self, m: &Message) -> Result<crate::received::Received, String> {
        let r = crate::received::decode(m, self.max_tensor_bytes).map_err(|e| e.to_string())?;
        match &self.detector {
            Some(d) => d.accepts(&r).map(|()| r),
            None => Ok(r),
        }
    }

    /// The channel died: every (sender, frame) of the run's frames without
    /// a fate gets "lost" with `reason`, so the ledger still accounts each.
    pub fn record_missing(&mut self, reason: &str) -> Result<(), DuplicateFate> {
        let missing = self.ledger.missing(self.names.len(), 0..self.total_frames);
        for (k, (sender, frame)) in missing.into_iter().enumerate() {
            let t = self.capture_us(frame);
            self.on_fate(Outcome::unsent(
                (1 << 63) + k as u64,
                sender,
                frame,
                Fate::Lost,
                reason,
                t,
                t,
            ))?;
        }
        Ok(())
    }

    /// The run ended after `frames` ticked frames: nothing beyond them is
    /// assembled (a stopped run reports the frames it ran, not empty ones).
    pub fn stop_at(&mut self, frames: u64) {
        self.assembler.stop_at(frames);
        self.total_frames = self.total_frames.min(frames.max(self.assembler.assembled()));
        let end = self.total_frames;
        self.messages.retain(|&(_, f), _| f < end);
        self.ledger.truncate(end);
    }

    /// Refuses to decode a tensor of more than `bytes` (the largest an
    /// agent of the run produces; the default is the wire's payload limit).
    pub fn with_tensor_limit(mut self, bytes: u64) -> FusionServer {
        self.max_tensor_bytes = bytes;
        self
    }

    /// A message on `stream` failed authentication: counted, not used. Past
    /// `auth::MAX_REJECTED` the error to stop the run with.
    pub fn on_rejected(&mut self, stream: &str, header: &Header, why: &Rejection) -> Result<(), String> {
        self.rejected.reject(stream, header, why)
    }

    /// A message's fate, from the channel's fate topic.
    pub fn on_fate(&mut self, o: Outcome) -> Result<(), DuplicateFate> {
        self.assembler.on_outcome(&o);
        let (sender, capture, arrival) = (o.sender, o.capture_time_us, o.arrival_time_us);
        self.ledger.record(o)?;
        self.arrivals.on_fate(sender, capture, arrival);
        Ok(())
    }

    /// [`FusionServer::on_fate`] for the process loop: a second fate for a
    /// (sender, frame) keeps the first and is reported in `duplicate_fates`
    /// (a channel bug or a race, not a reason to lose the run).
    pub fn take_fate(&mut self, o: Outcome) {
        match self.ledger.get(o.sender, o.frame) {
            Some(first) => {
                self.duplicates_seen += 1;
                if self.duplicate_fates.len() < 16 {
                    self.duplicate_fates.push(format!(
                        "sender {} frame {}: {} after {}",
                        o.sender,
                        o.frame,
                        o.fate.name(),
                        first.fate.name()
                    ));
                }
            }
            None => {
                let _ = self.on_fate(o);
            }
        }
    }

    /// A message as received at the ego, from the channel's link topic.
    /// Only a message that can still be fused is kept: one for a frame not
    /// yet assembled, of the run's frames and senders (a late one is in the
    /// ledger; anything else was never sent by the run), so the waiting
    /// messages never outgrow the frames in flight.
    pub fn on_link(&mut self, m: Message) {
        self.links += 1;
        let (sender, frame) = (m.header.sender as usize, m.header.frame);
        if self.max_staleness_us > 0
            && frame < self.total_frames
            && let Some(kept) = self.latest.get_mut(sender)
            && kept.iter().all(|old| old.header.frame != frame)
        {
            // Messages may arrive out of frame order: kept in frame order;
            // those too old to stand in for the next frame to assemble (or
            // to give its stand-in a velocity) go, and never more than a few.
            let at = kept.partition_point(|old| old.header.frame < frame);
            kept.insert(at, m.clone());
            // The oldest frame that can still stand in; the one before it
            // may still give it a velocity.
            let reach = (self.max_staleness_us as f64 / self.frame_period_us).ceil() as u64;
            let oldest_stand_in = self.assembler.assembled().saturating_sub(reach);
            while kept.len() > 1 && kept[1].header.frame < oldest_stand_in {
                kept.pop_front();
            }
            while kept.len() > KEPT_PER_SENDER {
                kept.pop_front();
            }
            if sender == self.assembler.ego() && !self.compensate_poses {
                self.ego_poses.insert(frame, m.header.pose);
                self.ego_poses.retain(|&f, _| f >= oldest_stand_in);
            }
        }
        if sender < self.names.len() && frame >= self.assembler.assembled() && frame < self.total_frames {
            self.messages.insert((sender, frame), m);
        }
    }

    /// Messages waiting for their frame.
    pub fn waiting(&self) -> usize {
        self.messages.len()
    }

    /// Fates taken so far (recorded, and duplicates left out).
    pub fn fates(&self) -> u64 {
        self.ledger.len() as u64 + self.duplicates_seen
    }

    /// Link messages received so far.
    pub fn links(&self) -> u64 {
        self.links
    }

    /// Assembles and detects every frame complete at `now_us` (realtime:
    /// only the newest; the others are skipped).
    pub fn assemble(&mut self, now_us: u64) -> Result<(), FrameError> {
        if self.finishes_by_due() {
            // A partner not expected by the cut-off is not waited for.
            let (cutoff, ego) = (self.assembler.cutoff_us(), self.assembler.ego());
            for s in (0..self.names.len()).filter(|&s| s != ego) {
                self.assembler.wait_for(s, self.arrivals.may_arrive_by(s, cutoff));
            }
        }
        if self.egos_message_pending(now_us) {
            return Ok(());
        }
        let mut complete = Vec::new();
        while let Some(done) = self.assembler.poll_complete(now_us) {
            complete.push(done);
        }
        let ego = self.assembler.ego();
        let own = |d: &crate::assembler::AssembledFrame| d.fates[ego].as_ref().is_some_and(Fate::arrives);
        // Realtime: detect on the newest complete frame with the ego's own data.
        let newest = complete.iter().rposition(own).unwrap_or(0);
        for (k, done) in complete.into_iter().enumerate() {
            // Realtime: a frame without the ego's own data is no frame to
            // detect on (its agent skipped or lost it); the last output stands.
            let own_data = own(&done);
            let realtime = self.clock.is_some() && self.detector.is_some();
            let why_skipped = match (realtime, own_data, k < newest) {
                (false, _, _) => None,
                (true, false, _) => Some(NO_OWN_DATA),
                (true, true, true) => Some(channel_emulator::fate::COMPUTE_BUSY),
                (true, true, false) => None,
            };
            let skip = why_skipped.is_some();
            let started = std::time::Instant::now();
            // Realtime: when the frame was assembled, and the reserve it was assembled by.
            let reserving = self.finishes_by_due();
            let (assembled_us, reserve_us) = match self.clock.as_mut() {
                Some(clock) if !skip => (
                    Some(clock()),
                    Some(self.reserve.reserve_us()).filter(|&r| reserving && r != u64::MAX),
                ),
                _ => (None, None),
            };
            let mut senders = Vec::new();
            let mut received = Vec::new();
            let mut measured = Vec::new();
            let mut unusable: Vec<Option<String>> = vec![None; done.fates.len()];
            for (s, fate) in done.fates.iter().enumerate() {
                let mut known_points = None;
                let message = self.messages.remove(&(s, done.frame));
                // Only messages that arrived by the deadline are fused: late
                // ones are in the ledger but came after the frame was due.
                let arrived = message.filter(|_| fate.as_ref().is_some_and(Fate::arrives));
                if let Some(m) = &arrived
                    && !skip
                    && self.detector.is_some()
                    && fate == &Some(Fate::Delivered)
                {
                    // A message whose tensors cannot be decoded is not fused, and the report says why.
                    match self.decode_for_detector(m) {
                        Ok(r) => {
                            known_points = Some(r.points.as_ref().map(|p| p.len() as u64));
                            received.push(r);
                        }
                        Err(e) => {
                            self.undecodable.push(e.clone());
                            unusable[s] = Some(e);
                        }
                    }
                }
                let fused_own = fate == &Some(Fate::Delivered) && arrived.is_some();
                measured.push((arrived.filter(|_| !skip), known_points));
                let stale = match (fused_own, skip, self.detector.is_some()) {
                    (false, false, true) if s != ego => self.stale_stand_in(s, done.frame),
                    _ => None,
                };
                let stale_from_frame = stale.as_ref().map(|(g, _)| *g);
                let staleness_ms = stale.as_ref().map(|(_, r)| r.staleness_us as f64 / 1e3);
                if let Some((_, r)) = stale {
                    received.push(r);
                }
                senders.push(SenderInFrame {
                    agent: self.names[s].clone(),
                    fate: fate.clone(),
                    bev_cells: None,
                    points: None,
                    undecodable: unusable[s].take(),
                    stale_from_frame,
                    staleness_ms,
                    bev_map: None,
                    camera_features: false,
                });
            }
            let mut compute_us = None;
            let mut finished_us = None;
            if !skip && let Some(d) = self.detector.as_mut() {
                if let Err(first) = d.on_frame(done.frame, &received) {
                    // Inputs the detector refuses are the senders' fault, not a
                    // reason to stop the run: the frame is fused without the
                    // partners, then (the ego's own data refused too) without
                    // anything, and the report says why.
                    let frame = done.frame;
                    self.undecodable.push(format!(
                        "frame {frame}: the detector refused the inputs ({first}); fused without the partners"
                    ));
                    let ego_only: Vec<_> = received.iter().filter(|r| r.sender == ego).cloned().collect();
                    if let Err(again) = d.on_frame(frame, &ego_only) {
                        self.undecodable.push(format!(
                            "frame {frame}: the detector refused the ego's own data too ({again})"
                        ));
                        d.on_frame(frame, &[]).map_err(|error| FrameError {
                            frame,
                            error: Box::new(error),
                        })?;
                    }
                }
                if self.clock.is_some() {
                    std::thread::sleep(self.extra_compute);
                }
                let took = started.elapsed().as_micros() as u64;
                self.detect_us.push(took);
                // Wall-clock facts stay out of a virtual-time run's frames, which are reproducible.
                if let Some(clock) = self.clock.as_mut() {
                    (compute_us, finished_us) = (Some(took), Some(clock()));
                    self.reserve.on_compute(took);
                    if reserving {
                        self.assembler.set_reserve(self.reserve.reserve_us());
                    }
                }
            }
            // Counting what arrived is the report's work, after the output is out.
            for (sender, (m, known_points)) in senders.iter_mut().zip(measured) {
                if let Some(m) = m {
                    // A partial tensor whose codec cannot decode the zeroed bytes is unusable, not fatal.
                    (sender.bev_cells, sender.points) =
                        measure(&m, known_points, self.max_tensor_bytes).unwrap_or((None, None));
                    sender.bev_map = SharedMap::of(&m);
                    sender.camera_features = m.tensor("camera_features").is_some();
                }
            }
            self.frames.push(FrameRecord {
                frame: done.frame,
                by_deadline: done.by_deadline,
                senders,
                skipped: why_skipped.map(str::to_string),
                compute_us,
                finished_us,
                assembled_us,
                reserve_us,
            });
        }
        // Messages of frames assembled by now cannot be fused any more.
        let next = self.assembler.assembled();
        self.messages.retain(|&(_, f), _| f >= next);
        Ok(())
    }

    /// Cache entries (ground truth, ego-alone detections) the run could not
    /// store (see [`FrameDetector::cache_failures`]).
    pub fn cache_failures(&self) -> Vec<String> {
        self.detector.as_ref().map_or_else(Vec::new, |d| d.cache_failures())
    }

    /// With a truth cache: frames whose truth was read back, of all scored.
    pub fn truth_cache_hits(&self) -> Option<(usize, usize)> {
        self.detector.as_ref().and_then(|d| d.truth_cache_hits())
    }

    /// With an ego-alone cache: detections read back, of all asked for.
    pub fn ego_alone_cache_hits(&self) -> Option<(usize, usize)> {
        self.detector.as_ref().and_then(|d| d.ego_alone_cache_hits())
    }

    /// Everything the server knows, for the run report.
    pub fn report(&self) -> FusionReport {
        FusionReport {
            detection: self.detector.as_ref().map(|d| {
                d.report(
                    &self.frames,
                    self.deadline_us,
                    self.clock.is_some(),
                    self.undecodable.clone(),
                )
            }),
            ledger: self.ledger.summary(&self.names),
            frames_assembled: self.assembler.assembled(),
            detect_us: self.detect_us.clone(),
            frames: self.frames.clone(),
            outcomes: self.ledger.outcomes().cloned().collect(),
            rejected: self.rejected.clone(),
            duplicate_fates: self.duplicate_fates.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::{Pose, TensorSpec};

    fn message(shape: &[u32], values: &[f32]) -> Message {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let spec = TensorSpec::raw("bev", DType::F32, shape);
        Message::build(Header::new(1, 1, 0, 0, Pose::IDENTITY), 0, &[(spec, &bytes)]).unwrap()
    }

    #[test]
    fn messages_that_can_never_be_fused_are_not_kept() {
        let s = sim::scenario::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
            &["world.frames=3".to_string()],
        )
        .unwrap();
        let mut server = FusionServer::new(&s, None);
        let at =
            |sender: u32, frame: u64| Message::build(Header::new(1, sender, frame, 0, Pose::IDENTITY), 0, &[]).unwrap();
        server.on_link(at(1, 0));
        // Beyond the run's frames, an unknown sender: counted, not kept.
        server.on_link(at(1, 3));
        server.on_link(at(1 << 20, 1));
        assert_eq!((server.links(), server.waiting()), (3, 1));
        // Frame 0 completes by its deadline (the ego's own data in, the RSU's
        // still travelling); its message and any later one for it go.
        server
            .on_fate(Outcome::unsent(0, 0, 0, Fate::Delivered, "local (ego)", 0, 0))
            .unwrap();
        server.assemble(100_000).unwrap();
        assert_eq!(server.frames.len(), 1);
        server.on_link(at(1, 0));
        assert_eq!(server.waiting(), 0);
    }

    fn dair(frames: u64) -> Scenario {
        sim::scenario::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
            &[format!("world.frames={frames}")],
        )
        .unwrap()
    }

    /// dair_like with `frames` frames, `detector` on the weight file
    /// `weights` (relative to the repository), no fallback, and `extra`.
    fn stale_scenario(frames: u64, detector: &str, weights: &str, extra: &[String]) -> Scenario {
        let mut sets = vec![
            format!("world.frames={frames}"),
            format!("model.detector={detector}"),
            "model.fallback=none".to_string(),
            format!("model.weights=\"{}/../{weights}\"", env!("CARGO_MANIFEST_DIR")),
        ];
        sets.extend_from_slice(extra);
        sim::scenario::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
            &sets,
        )
        .unwrap()
    }

    /// Message `seq` of `sender` for `frame`, captured at the frame's
    /// time and delivered 30 ms later (within the 100 ms deadline).
    fn arrived(seq: u64, sender: usize, frame: u64) -> Outcome {
        Outcome {
            arrival_time_us: Some(frame * 100_000 + 30_000),
            ..Outcome::unsent(
                seq,
                sender,
                frame,
                Fate::Delivered,
                "",
                frame * 100_000,
                frame * 100_000,
            )
        }
    }

    fn header_only(sender: u32, frame: u64) -> Message {
        Message::build(Header::new(1, sender, frame, 0, Pose::IDENTITY), 0, &[]).unwrap()
    }

    #[test]
    fn a_realtime_server_without_a_detector_waits_for_partners_until_the_deadline() {
        // No work of its own to reserve time for: the partners are waited
        // for until the deadline, as in virtual time.
        let mut server = FusionServer::new(&dair(2), None);
        server.set_realtime(Box::new(|| 0));
        server.on_link(header_only(0, 0));
        server
            .on_fate(Outcome::unsent(0, 0, 0, Fate::Delivered, "local (ego)", 0, 0))
            .unwrap();
        server.assemble(50_000).unwrap();
        assert_eq!(server.frames.len(), 0, "the RSU may still come");
        server.assemble(100_000).unwrap();
        assert_eq!(server.frames.len(), 1);
        assert!(server.frames[0].by_deadline && server.frames[0].reserve_us.is_none());
    }

    #[test]
    fn a_realtime_frame_waits_for_the_egos_message_its_fate_came_before() {
        let mut server = FusionServer::new(&dair(2), None);
        server.set_realtime(Box::new(|| 0));
        server.on_link(header_only(1, 0));
        for sender in [0, 1] {
            server
                .on_fate(Outcome::unsent(0, sender, 0, Fate::Delivered, "", 0, 0))
                .unwrap();
        }
        server.assemble(40_000).unwrap();
        assert_eq!(server.frames.len(), 0, "every fate is in, the ego's message is not");
        server.on_link(header_only(0, 0));
        server.assemble(41_000).unwrap();
        assert_eq!(server.frames.len(), 1);
        assert!(!server.frames[0].by_deadline);
        // Never longer than the frame's deadline.
        server.on_link(header_only(1, 1));
        for sender in [0, 1] {
            server
                .on_fate(Outcome::unsent(0, sender, 1, Fate::Delivered, "", 100_000, 0))
                .unwrap();
        }
        server.assemble(199_999).unwrap();
        assert_eq!(server.frames.len(), 1);
        server.assemble(200_000).unwrap();
        assert_eq!(server.frames.len(), 2);
    }

    /// Early fusion over two frames; the partner's frame-1 message is lost.
    /// Returns which frame stood in for the partner on frame 1.
    fn stale_case(staleness_ms: f64) -> Option<u64> {
        let s = stale_scenario(
            2,
            "early",
            "models/dair_like/early.safetensors",
            &[format!("model.max_staleness_ms={staleness_ms}")],
        );
        let ego = s.ego_index();
        let partner = 1 - ego;
        let mut server = FusionServer::new(&s, FrameDetector::new(&s).unwrap());
        let points = |sender: usize, frame: u64| {
            let pts: Vec<u8> = [5.0f32, 1.0, 0.5, 0.3, 6.0, -1.0, 0.4, 0.2]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            let h = Header::new(1, sender as u32, frame, frame * 100_000, Pose::IDENTITY);
            Message::build(h, 0, &[(TensorSpec::raw("points", DType::F32, &[2, 4]), &pts)]).unwrap()
        };
        server.on_link(points(ego, 0));
        server.on_link(points(partner, 0));
        server.on_link(points(ego, 1));
        server.on_fate(arrived(0, ego, 0)).unwrap();
        server.on_fate(arrived(1, partner, 0)).unwrap();
        server.on_fate(arrived(2, ego, 1)).unwrap();
        server
            .on_fate(Outcome::unsent(
                3,
                partner,
                1,
                Fate::Lost,
                "fragment 1 of 9 lost",
                100_000,
                100_000,
            ))
            .unwrap();
        server.assemble(u64::MAX).unwrap();
        assert_eq!(
            server.frames[0].senders[partner].stale_from_frame, None,
            "its own message arrived"
        );
        let used = &server.frames[1].senders[partner];
        assert_eq!(used.staleness_ms, used.stale_from_frame.map(|g| (1 - g) as f64 * 100.0));
        used.stale_from_frame
    }

    #[test]
    fn a_partners_last_message_stands_in_while_it_is_fresh_enough() {
        assert_eq!(stale_case(0.0), None, "staleness 0: today's behaviour");
        assert_eq!(stale_case(50.0), None, "frame 0 is 100 ms older than frame 1");
        assert_eq!(stale_case(150.0), Some(0));
    }

    /// Late fusion: the partner (pose `pose(frame)`) sends one box at
    /// `box_x(frame)` in its frame for frames 0 and 1; its frame-3 message is
    /// lost. Returns the box that stands in for frame 3, in the partner's
    /// frame-1 frame (x; y is 2 throughout).
    fn stale_box(extrapolate: bool, pose: impl Fn(u64) -> Pose, box_x: impl Fn(u64) -> f32) -> f64 {
        let s = stale_scenario(
            4,
            "late",
            "models/single_lidar.safetensors",
            &[
                "model.max_staleness_ms=300".to_string(),
                format!("model.box_extrapolation={extrapolate}"),
            ],
        );
        let partner = 1 - s.ego_index();
        let mut server = FusionServer::new(&s, FrameDetector::new(&s).unwrap());
        for frame in [0u64, 1] {
            let row: Vec<u8> = [box_x(frame), 2.0, 0.8, 4.5, 1.9, 1.6, 0.0, 0.9]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            let h = Header::new(1, partner as u32, frame, frame * 100_000, pose(frame));
            server.on_link(Message::build(h, 0, &[(TensorSpec::raw("boxes", DType::F32, &[1, 8]), &row)]).unwrap());
            server.on_fate(arrived(frame, partner, frame)).unwrap();
        }
        let (_, r) = server
            .stale_stand_in(partner, 3)
            .expect("frame 1 stands in for frame 3");
        let b = r.boxes.unwrap()[0].bbox;
        assert!((b.y - 2.0).abs() < 1e-6, "{b:?}");
        b.x
    }

    #[test]
    fn stale_late_boxes_move_on_with_their_objects_velocity() {
        let still = |_| Pose::IDENTITY;
        // 1 m per 100 ms, 200 ms ahead: 2 m further.
        let x = stale_box(true, still, |f| 10.0 + f as f32);
        assert!((x - 13.0).abs() < 1e-5, "{x}");
        let x = stale_box(false, still, |f| 10.0 + f as f32);
        assert!((x - 11.0).abs() < 1e-5, "without extrapolation the box stays: {x}");
        // A partner driving 1 m per frame past a parked car: the box moves
        // in its frame by exactly the pose change, and the car stays put.
        let driving = |f: u64| Pose([f as f64, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let x = stale_box(true, driving, |f| 10.0 - f as f32);
        assert!((x - 9.0).abs() < 1e-5, "{x}");
    }

    /// Late fusion through the whole server, both sides driving and
    /// turning: the ego (empty box sets) and the partner (one car) send
    /// frames 0-3; the partner's frames 2 and 3 are lost, so its frame 1
    /// stands in for frame 3 (200 ms old). `car(f)` is the car's world
    /// position at frame f. Returns the fused box of frame 3 in the ego's
    /// frame-3 frame.
    fn fused_stale_box(car: impl Fn(u64) -> [f64; 2], compensate: bool) -> [f64; 2] {
        use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
        let s = stale_scenario(
            4,
            "late",
            "models/single_lidar.safetensors",
            &[
                "model.max_staleness_ms=300".to_string(),
                format!("model.stale_pose_compensation={compensate}"),
            ],
        );
        let ego = s.ego_index();
        let partner = 1 - ego;
        let pose = |x: f64, y: f64, yaw: f64| {
            Isometry3::from_parts(
                Translation3::new(x, y, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            )
        };
        // The ego drives 2 m per frame turning 0.1 rad per frame; the partner 1.5 m and -0.05 rad.
        let ego_pose = |f: u64| pose(2.0 * f as f64, 0.0, 0.1 * f as f64);
        let partner_pose = |f: u64| pose(5.0 + 1.5 * f as f64, -4.0, 0.3 - 0.05 * f as f64);
        let mut server = FusionServer::new(&s, FrameDetector::new(&s).unwrap());
        let send = |server: &mut FusionServer, sender: usize, frame: u64, at: &Isometry3<f64>, boxes: &[[f64; 2]]| {
            let rows: Vec<u8> = boxes
                .iter()
                .flat_map(|c| {
                    let p = at.inverse() * Point3::new(c[0], c[1], 0.8);
                    [p.x as f32, p.y as f32, p.z as f32, 4.5, 1.9, 1.6, 0.0, 0.9]
                })
                .flat_map(|v| v.to_le_bytes())
                .collect();
            let h = Header::new(1, sender as u32, frame, frame * 100_000, Pose::from_isometry(at));
            let spec = TensorSpec::raw("boxes", DType::F32, &[boxes.len() as u32, 8]);
            server.on_link(Message::build(h, 0, &[(spec, &rows)]).unwrap());
            server
                .on_fate(arrived(frame * 2 + sender as u64, sender, frame))
                .unwrap();
        };
        for f in 0..4u64 {
            send(&mut server, ego, f, &ego_pose(f), &[]);
            if f < 2 {
                send(&mut server, partner, f, &partner_pose(f), &[car(f)]);
            } else {
                let lost = Outcome::unsent(
                    100 + f,
                    partner,
                    f,
                    Fate::Lost,
                    "fragment 1 of 9 lost",
                    f * 100_000,
                    f * 100_000,
                );
                server.on_fate(lost).unwrap();
            }
        }
        server.assemble(u64::MAX).unwrap();
        assert_eq!(server.frames[3].senders[partner].stale_from_frame, Some(1));
        let out = server.detector.as_ref().unwrap().last_detections().unwrap();
        assert_eq!(out.len(), 1, "{out:?}");
        [out[0].bbox.x, out[0].bbox.y]
    }

    #[test]
    fn a_stale_partner_box_lands_where_its_object_is_now_in_the_egos_current_frame() {
        // The ego's frame at frame f (2 m and 0.1 rad per frame).
        let in_ego_frame = |f: f64, w: [f64; 2]| {
            use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
            let ego = Isometry3::from_parts(
                Translation3::new(2.0 * f, 0.0, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.1 * f),
            );
            let p = ego.inverse() * Point3::new(w[0], w[1], 0.0);
            [p.x, p.y]
        };
        let close = |got: [f64; 2], want: [f64; 2]| {
            assert!(
                (got[0] - want[0]).abs() < 1e-4 && (got[1] - want[1]).abs() < 1e-4,
                "{got:?} vs {want:?}"
            );
        };
        // A parked car: both sides' motion compensated, it stays put in the world.
        let parked = |_| [20.0, 6.0];
        // A car driving 1 m and 0.5 m per frame: moved on to where it is at frame 3.
        let driving = |f: u64| [12.0 + f as f64, 3.0 + 0.5 * f as f64];
        for (car, at) in [
            (&parked as &dyn Fn(u64) -> [f64; 2], [20.0, 6.0]),
            (&driving, [15.0, 4.5]),
        ] {
            close(fused_stale_box(car, true), in_ego_frame(3.0, at));
        }
        // Without pose compensation the parked car stays where it lay
        // relative to the ego at frame 1, 200 ms and 4 m of driving ago.
        let uncompensated = fused_stale_box(parked, false);
        close(uncompensated, in_ego_frame(1.0, [20.0, 6.0]));
        assert!((uncompensated[0] - in_ego_frame(3.0, [20.0, 6.0])[0]).abs() > 3.0);
    }

    #[test]
    fn a_second_fate_is_left_out_and_reported_and_a_stop_drops_fates_past_it() {
        let s = sim::scenario::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
            &["world.frames=10".to_string()],
        )
        .unwrap();
        let mut server = FusionServer::new(&s, None);
        server.take_fate(Outcome::unsent(0, 1, 2, Fate::Delivered, "x", 0, 0));
        server.take_fate(Outcome::unsent(1, 1, 2, Fate::Lost, "sender down", 0, 0));
        server.take_fate(Outcome::unsent(2, 1, 7, Fate::Lost, "sender down", 0, 0));
        assert_eq!(server.fates(), 3, "the duplicate counts as taken");
        let r = server.report();
        assert_eq!(
            r.duplicate_fates,
            vec!["sender 1 frame 2: lost after delivered".to_string()]
        );
        assert_eq!(r.ledger.total.ledger.total(), 2, "the first fate stands");
        server.stop_at(5);
        assert_eq!(
            server.report().ledger.total.ledger.total(),
            1,
            "frame 7 was never ticked"
        );
    }

    #[test]
    fn bev_occupancy_counts_the_first_plane_and_other_shapes_count_nothing() {
        let m = message(&[2, 2, 2], &[1.0, 0.0, 2.0, 0.0, 9.0, 9.0, 9.0, 9.0]);
        assert_eq!(measure(&m, None, 1 << 20), Ok((Some(2), None)));
        // Regression: an f32 [4] "bev" indexed dims[1] and panicked the fusion server.
        let m = message(&[4], &[1.0, 1.0, 1.0, 1.0]);
        assert_eq!(measure(&m, None, 1 << 20), Ok((None, None)));
        assert_eq!(measure(&m, Some(Some(7)), 1 << 20), Ok((None, Some(7))));
    }

    #[test]
    fn hostile_payloads_are_recorded_undecodable_or_detected_on_never_fatal() {
        let s = sim::scenario::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
            &[
                "world.frames=4".to_string(),
                "model.detector=single_lidar".to_string(),
                "model.fallback=none".to_string(),
                format!(
                    "model.weights=\"{}/../models/single_lidar.safetensors\"",
                    env!("CARGO_MANIFEST_DIR")
                ),
            ],
        )
        .unwrap();
        let ego = s.ego_index() as u32;
        let mut server = FusionServer::new(&s, FrameDetector::new(&s).unwrap()).with_tensor_limit(1 << 20);
        let points = |frame: u64, spec: TensorSpec, bytes: &[u8]| {
            Message::build(
                Header::new(1, ego, frame, frame * 100_000, Pose::IDENTITY),
                0,
                &[(spec, bytes)],
            )
            .unwrap()
        };
        let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        // 0: not finite and far out of range; 1: a zlib bomb claiming 64 MiB of points;
        // 2: points of the wrong width; 3: an lz4 stream whose size prefix lies.
        let wild = f32s(&[
            f32::NAN,
            f32::INFINITY,
            -1e30,
            1.0,
            1e30,
            f32::NEG_INFINITY,
            0.0,
            f32::MAX,
        ]);
        let bomb = wire::codec::Chain {
            stages: vec![CodecId::Zlib],
            zlib_level: 9,
        }
        .encode(&vec![0u8; 64 << 20], DType::U8, &[64 << 20])
        .unwrap();
        let zlib = |shape: &[u32], len: usize| TensorSpec {
            name: "points".into(),
            dtype: DType::F32,
            shape: shape.to_vec(),
            codecs: vec![CodecId::Zlib],
            len: len as u64,
            partial: false,
        };
        let mut lying = wire::codec::Chain {
            stages: vec![CodecId::Lz4],
            zlib_level: 0,
        }
        .encode(&f32s(&[1.0; 8]), DType::F32, &[2, 4])
        .unwrap();
        lying[..4].copy_from_slice(&u32::MAX.to_le_bytes());
        let messages = [
            points(0, TensorSpec::raw("points", DType::F32, &[2, 4]), &wild),
            points(1, zlib(&[1 << 22, 4], bomb.len()), &bomb),
            points(2, TensorSpec::raw("points", DType::F32, &[2, 3]), &wild[..24]),
            points(
                3,
                TensorSpec {
                    codecs: vec![CodecId::Lz4],
                    len: lying.len() as u64,
                    ..TensorSpec::raw("points", DType::F32, &[2, 4])
                },
                &lying,
            ),
        ];
        for (f, m) in messages.into_iter().enumerate() {
            server.on_link(m);
            let f = f as u64;
            let fate = Outcome::unsent(
                f,
                ego as usize,
                f,
                Fate::Delivered,
                "local (ego)",
                f * 100_000,
                f * 100_000,
            );
            server.on_fate(fate).unwrap();
            for partner in 0..2 {
                if partner != ego as usize {
                    server
                        .on_fate(Outcome::unsent(100 + f, partner, f, Fate::Lost, "sender down", 0, 0))
                        .unwrap();
                }
            }
        }
        server.assemble(u64::MAX).unwrap();
        let why = |f: usize| server.frames[f].senders[ego as usize].undecodable.clone();
        assert_eq!(server.frames.len(), 4);
        assert_eq!(
            why(0),
            None,
            "wild values decode; the detector takes them without a panic"
        );
        for f in 1..4 {
            assert!(why(f).is_some_and(|w| w.contains("points")), "frame {f}: {:?}", why(f));
        }
        assert!(
            why(1).unwrap().contains("shape"),
            "the bomb is refused by its shape: {:?}",
            why(1)
        );
    }
}
