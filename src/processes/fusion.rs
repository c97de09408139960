//! The `v2x-fusion` process loop: a receiving thread takes `link` messages
//! and `fate` outcomes off the transport; the loop feeds them to
//! [`FusionServer`] (ledger, assembler, detector) as the orchestrator's
//! `time` commands say how many to wait for, and sends its report at
//! `finish`. In realtime (`start` first) the wall clock paces it instead:
//! it takes every fate and message as it comes and assembles what is
//! complete at once (`FusionServer` never queues frames).

use super::ProcessError;
use super::shell::{CommandQueue, ProcessArgs, Waiting};
use crate::topology;
use channel_emulator::fate::Outcome;
use fusion_server::detection::FrameDetector;
use fusion_server::ego_alone_cache::EgoAloneCache;
use fusion_server::server::FusionServer;
use fusion_server::truth_cache::TruthCache;
use sim::scenario::Scenario;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::Duration;
use wire::auth::{Keys, Rejection, Stream, Verifier};
use wire::control::{Command, Event, send_line};
use wire::{Header, Message};

const PUMP_TIMEOUT: Duration = Duration::from_secs(30);

enum Incoming {
    /// Boxed: a message header is large next to an outcome.
    Link(Box<Message>),
    Fate(Outcome),
    /// A message on `stream` that failed authentication (counted, not used).
    Rejected {
        stream: Stream,
        header: Box<Header>,
        why: Rejection,
    },
}

fn rejected(server: &mut FusionServer, stream: Stream, header: &Header, why: &Rejection) -> Result<(), ProcessError> {
    server
        .on_rejected(&stream.name(), header, why)
        .map_err(ProcessError::Protocol)
}

fn take(server: &mut FusionServer, item: Result<Incoming, String>) -> Result<(), ProcessError> {
    match item.map_err(ProcessError::Protocol)? {
        Incoming::Fate(o) => {
            server.take_fate(o);
            Ok(())
        }
        Incoming::Link(m) => {
            server.on_link(*m);
            Ok(())
        }
        Incoming::Rejected { stream, header, why } => rejected(server, stream, &header, &why),
    }
}

/// Virtual time: takes exactly the fates and link messages the channel had
/// published when it reported its counts, in their order on each topic.
/// Whatever arrived beyond them is held for the next count: taking it now
/// would let what a frame is assembled with depend on how fast the
/// processes ran (a late fate known or not), and virtual-time runs are
/// reproducible.
#[derive(Default)]
struct Pump {
    fates: std::collections::VecDeque<Outcome>,
    links: std::collections::VecDeque<Message>,
}

impl Pump {
    /// Blocks until the server has `fates` fates and `links` link messages.
    fn to(
        &mut self,
        server: &mut FusionServer,
        rx: &mpsc::Receiver<Result<Incoming, String>>,
        fates: u64,
        links: u64,
    ) -> Result<(), ProcessError> {
        loop {
            while server.fates() < fates
                && let Some(o) = self.fates.pop_front()
            {
                server.take_fate(o);
            }
            while server.links() < links
                && let Some(m) = self.links.pop_front()
            {
                server.on_link(m);
            }
            if server.fates() >= fates && server.links() >= links {
                return Ok(());
            }
            let item = rx.recv_timeout(PUMP_TIMEOUT).map_err(|_| {
                ProcessError::Protocol(format!(
                    "waited {PUMP_TIMEOUT:?} for {fates} fates / {links} links, have {} / {}",
                    server.fates(),
                    server.links()
                ))
            })?;
            match item.map_err(ProcessError::Protocol)? {
                Incoming::Fate(o) => self.fates.push_back(o),
                Incoming::Link(m) => self.links.push_back(*m),
                // Counts only: taken at once, they decide nothing a frame is assembled with.
                Incoming::Rejected { stream, header, why } => rejected(server, stream, &header, &why)?,
            }
        }
    }
}

/// Runs the fusion server until `finish`; with `truth_cache`, every
/// frame's ground truth comes from that directory where an earlier run of
/// the same world stored it ([`TruthCache`]).
pub fn run<W: Write + ?Sized>(
    scenario: &Scenario,
    args: &ProcessArgs,
    truth_cache: Option<&std::path::Path>,
    keys: &Keys,
    commands: &CommandQueue,
    output: &mut W,
) -> Result<(), ProcessError> {
    let run_id = args.run_id;
    // Before readiness: a bad weight file fails the handshake, not frame 0.
    let mut detector = FrameDetector::new(scenario).map_err(|e| ProcessError::Protocol(e.to_string()))?;
    if let (Some(dir), true) = (truth_cache, detector.is_some()) {
        let program = super::program_identity("--truth-cache")?;
        let fail = |e: sim::cache_dir::CacheDirError| ProcessError::Protocol(format!("--truth-cache: {e}"));
        // One directory for the world's truth and ego-alone detections.
        let entries = sim::cache_dir::CacheDir::open(dir, scenario, program).map_err(fail)?;
        // With a fallback, its ego-alone detections are kept beside the truth;
        // not in realtime, where a stand-in read back instead of detected
        // would shorten the server's frame and change what it skips.
        let realtime = args.time == fusion_server::report::TimeMode::Realtime;
        let alone = match scenario.model.fallback {
            Some(_) if !realtime => {
                let weights = perception::zoo::fallback_weights(&scenario.model);
                let bytes = std::fs::read(&weights).map_err(|e| {
                    ProcessError::Protocol(format!(
                        "model.fallback_weights = {}: cannot read: {e}",
                        weights.display()
                    ))
                })?;
                Some(EgoAloneCache::new(entries.clone(), &bytes))
            }
            _ => None,
        };
        detector = detector.map(|d| {
            let d = d.with_truth_cache(TruthCache::new(entries));
            match alone {
                Some(a) => d.with_ego_alone_cache(a),
                None => d,
            }
        });
    }
    if args.time == fusion_server::report::TimeMode::Realtime
        && let Some(d) = &detector
    {
        // The first inference pays for first use (allocation, caches): not on frame 0's clock.
        d.warm_up()
            .map_err(|e| ProcessError::Protocol(format!("warming the detector up: {e}")))?;
    }
    let (link_topic, link_qos) = topology::link_topic(scenario, run_id);
    let (fate_topic, fate_qos) = topology::fate_topic(scenario, run_id);
    // In the subscriber's topic order.
    let mut verifiers = topology::fusion_streams()
        .into_iter()
        .map(|s| Ok(Verifier::new(s, keys.get(s)?, run_id)))
        .collect::<Result<Vec<_>, wire::auth::AuthError>>()
        .map_err(|e| ProcessError::Protocol(e.to_string()))?;
    // The receiving thread owns its iceoryx2 ports (they are single-threaded)
    // and drains them continuously, so the channel never waits on us.
    let (tx, rx) = mpsc::channel::<Result<Incoming, String>>();
    let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
    let stop = Arc::new(AtomicBool::new(false));
    let stop_rx = stop.clone();
    let thread_args = args.clone();
    let thread_keys = keys.clone();
    let receiver = std::thread::spawn(move || {
        let setup = || -> Result<_, String> {
            let node = thread_args.node("v2x-fusion", &thread_keys)?;
            let sub = node
                .subscriber(&[(link_topic.clone(), link_qos), (fate_topic.clone(), fate_qos)])
                .map_err(|e| e.to_string())?;
            Ok((node, sub))
        };
        let (_node, mut sub) = match setup() {
            Ok(x) => {
                let _ = ready_tx.send(Ok(()));
                x
            }
            Err(e) => {
                let _ = ready_tx.send(Err(e));
                return;
            }
        };
        while !stop_rx.load(Ordering::Relaxed) {
            // Authenticated in place: nothing is copied out of a message that fails.
            let mut got: Option<Result<(Stream, Message), Incoming>> = None;
            let received = sub.receive_with(Duration::from_millis(50), &mut |topic, h, p| {
                let Some(v) = verifiers.get_mut(topic) else { return };
                got = Some(match v.check(h, p) {
                    Ok(()) => Ok((
                        v.stream(),
                        Message {
                            header: *h,
                            payload: p.to_vec(),
                        },
                    )),
                    Err(why) => Err(Incoming::Rejected {
                        stream: v.stream(),
                        header: Box::new(*h),
                        why,
                    }),
                });
            });
            if let Err(e) = received {
                let _ = tx.send(Err(e.to_string()));
                return;
            }
            let item = match got {
                None => continue,
                Some(Err(rejected)) => Ok(rejected),
                Some(Ok((Stream::Fate, m))) => match Outcome::from_message(&m) {
                    Some(outcome) => outcome.map(Incoming::Fate),
                    None => Err("a fate-topic message without an outcome".to_string()),
                },
                Some(Ok((_, m))) => Ok(Incoming::Link(Box::new(m))),
            };
            if tx.send(item).is_err() {
                return;
            }
        }
    });
    ready_rx
        .recv()
        .map_err(|_| ProcessError::Protocol("receiver thread died".into()))?
        .map_err(ProcessError::Protocol)?;
    send_line(output, &Event::Ready { shm_bytes: 0 })?;

    // No agent of the run produces a tensor larger than its largest payload.
    let largest = (0..scenario.agents.len())
        .map(|a| agent::sizing::max_payload_bytes(scenario, a) as u64)
        .max()
        .unwrap_or(0);
    let mut server = FusionServer::new(scenario, detector).with_tensor_limit(largest);
    let mut pump = Pump::default();
    let result = (|| -> Result<(), ProcessError> {
        // Virtual time: every command in order (what is assembled must not
        // depend on how fast this process is); `start` switches to realtime.
        while let Some(cmd) = commands.recv()? {
            match cmd {
                Command::Start { epoch_unix_us } => {
                    return realtime_loop(&mut server, &mut pump, &rx, commands, output, epoch_unix_us);
                }
                Command::Time { now_us, fates, links } => {
                    pump.to(&mut server, &rx, fates, links)?;
                    assemble(&mut server, now_us)?;
                }
                Command::Finish {
                    fates,
                    links,
                    frames,
                    missing,
                    ..
                } => {
                    server.stop_at(frames);
                    return finish(&mut server, &mut pump, &rx, (fates, links), missing, false, output);
                }
                other => return Err(unexpected(&other)),
            }
        }
        Ok(())
    })();
    stop.store(true, Ordering::Relaxed);
    let _ = receiver.join();
    result
}

fn unexpected(cmd: &Command) -> ProcessError {
    ProcessError::Protocol(format!("the fusion server does not take {cmd:?}"))
}

fn assemble(server: &mut FusionServer, now_us: u64) -> Result<(), ProcessError> {
    server
        .assemble(now_us)
        .map_err(|e| ProcessError::Protocol(e.to_string()))
}

/// Waits for the run's last fates and messages, assembles what is left and reports.
/// `missing`: the channel died; every fate that never came is recorded lost
/// with this reason (realtime: after taking what it did publish, `drain`).
#[allow(clippy::too_many_arguments)]
fn finish<W: Write + ?Sized>(
    server: &mut FusionServer,
    pump: &mut Pump,
    rx: &mpsc::Receiver<Result<Incoming, String>>,
    (fates, links): (u64, u64),
    missing: Option<String>,
    drain: bool,
    output: &mut W,
) -> Result<(), ProcessError> {
    pump.to(server, rx, fates, links)?;
    if let Some(reason) = missing {
        // What the dead channel published before it died is still on its way.
        while drain && let Ok(item) = rx.recv_timeout(Duration::from_millis(200)) {
            take(server, item)?;
        }
        server
            .record_missing(&reason)
            .map_err(|e| ProcessError::Protocol(e.to_string()))?;
    }
    assemble(server, u64::MAX)?;
    let report = serde_json::to_value(server.report()).map_err(|e| ProcessError::Protocol(e.to_string()))?;
    for failure in server.cache_failures() {
        eprintln!("warning: {failure} (the entry is computed again by the next run)");
    }
    if let Some((hits, asked)) = server.truth_cache_hits() {
        eprintln!("truth cache: {hits} of {asked} frames read back");
    }
    if let Some((hits, asked)) = server.ego_alone_cache_hits() {
        eprintln!("ego-alone cache: {hits} of {asked} frames read back");
    }
    send_line(output, &Event::Report { report })?;
    Ok(())
}

/// Longest wait for a message before the realtime loop looks at the clock again.
const REALTIME_POLL: Duration = Duration::from_millis(2);

/// Realtime: the wall clock paces the server, not the orchestrator's `time`
/// commands. Every fate and message is taken as it comes and the frames
/// complete by then are assembled at once, so an output is ready as soon
/// as its frame's data and the detector allow.
fn realtime_loop<W: Write + ?Sized>(
    server: &mut FusionServer,
    pump: &mut Pump,
    rx: &mpsc::Receiver<Result<Incoming, String>>,
    commands: &CommandQueue,
    output: &mut W,
    epoch_unix_us: u64,
) -> Result<(), ProcessError> {
    let clock = move || super::host::unix_us().saturating_sub(epoch_unix_us);
    server.set_realtime(Box::new(clock));
    loop {
        loop {
            match commands.poll()? {
                Waiting::Nothing => break,
                Waiting::Ended => return Ok(()),
                Waiting::Command(Command::Time { .. }) => {}
                Waiting::Command(Command::Finish {
                    fates,
                    links,
                    frames,
                    missing,
                    ..
                }) => {
                    server.stop_at(frames);
                    return finish(server, pump, rx, (fates, links), missing, true, output);
                }
                Waiting::Command(other) => return Err(unexpected(&other)),
            }
        }
        match rx.recv_timeout(REALTIME_POLL) {
            Ok(item) => {
                take(server, item)?;
                while let Ok(item) = rx.try_recv() {
                    take(server, item)?;
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                return Err(ProcessError::Protocol("receiver thread died".into()));
            }
        }
        assemble(server, clock())?;
    }
}
