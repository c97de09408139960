//! Driving a run's processes frame by frame: readiness, ticking in virtual
//! time (tick, wait for every agent, let the channel run the frame, tell the
//! fusion server the time) or on the wall clock, agents going down, and the
//! closing handshake that collects the fusion server's report.

use super::spawn::{ChildFault, ChildProc, Processes};
use anyhow::{Result, bail};
use fusion_server::compute::AgentTimes;
use fusion_server::report::{FusionReport, TimeMode};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use wire::control::{Command, Event};

/// What the driver tells its caller while a run goes on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RunEvent<'a> {
    /// Frame `frame` of `frames` was ticked; `line` describes it (realtime:
    /// every tenth frame only).
    Frame {
        frame: u64,
        frames: u64,
        line: Option<&'a str>,
    },
    /// Something worth a line of its own (an agent went down).
    Note(&'a str),
}

/// The caller's ear for [`RunEvent`]s.
pub type Progress<'p> = dyn FnMut(RunEvent) + 'p;

/// A process the run could not go on with, and what happened: the run
/// stops ticking, still collects what the others know and writes its
/// report with this as its `error`.
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    pub process: String,
    pub message: String,
}

impl Fault {
    fn of(process: &str) -> impl Fn(anyhow::Error) -> Fault + '_ {
        move |e| Fault {
            process: process.to_string(),
            message: format!("{e:#}"),
        }
    }
}

impl From<ChildFault> for Fault {
    fn from(f: ChildFault) -> Fault {
        Fault {
            process: f.process().to_string(),
            message: f.to_string(),
        }
    }
}

/// What driving the processes produced.
pub struct Driven {
    /// Frames ticked and run to the end by the channel.
    pub frames_ticked: u64,
    /// (agent, first frame down, exit status).
    pub down: Vec<(usize, u64, String)>,
    pub interrupted: bool,
    pub shm_bytes: u64,
    pub channel_peak_rss: u64,
    /// Agent messages the channel rejected (bad MAC, replay, wrong sender).
    pub channel_rejected: wire::auth::RejectionCounts,
    /// Receiver reports the agents rejected, all agents together.
    pub agents_rejected: wire::auth::RejectionCounts,
    pub fusion_report: FusionReport,
    /// Per agent: what each frame cost it, and the frames it skipped.
    pub agent_times: Vec<AgentTimes>,
    /// The process that stopped the run early, if one did.
    pub fault: Option<Fault>,
}

/// What the channel said when it drained.
struct Drained {
    fates: u64,
    links: u64,
    peak_rss: u64,
    rejected: wire::auth::RejectionCounts,
    outcomes: Vec<channel_emulator::fate::Outcome>,
}

/// Waits for every process's readiness, ticks every frame, then finishes the
/// agents, drains the channel and takes the fusion server's report. A
/// fault of a process once ticking began (it died, reported a failure or
/// fell silent) stops the ticking but not the report: the channel's and
/// the fusion server's books are collected from whichever is still up.
#[allow(clippy::too_many_arguments)]
pub fn drive(
    scenario: &sim::Scenario,
    mode: TimeMode,
    kill: Option<(usize, u64)>,
    settle: Duration,
    procs: &mut Processes,
    interrupted: &AtomicBool,
    progress: &mut Progress,
) -> Result<Driven> {
    let Processes {
        fusion,
        channel,
        agents,
    } = procs;
    let (fusion, channel, agents) = (fusion, channel, agents.as_mut_slice());
    let mut shm_bytes = 0;
    for p in std::iter::once(&mut *fusion)
        .chain(std::iter::once(&mut *channel))
        .chain(agents.iter_mut())
    {
        match p.expect("readiness")? {
            Event::Ready { shm_bytes: b } => shm_bytes += b,
            other => bail!("{}: expected ready, got {other:?}", p.name),
        }
    }
    std::thread::sleep(settle);
    let mut state = Ticking {
        alive: vec![true; agents.len()],
        sent: vec![0; agents.len()],
        reported: vec![0; agents.len()],
        times: vec![AgentTimes::default(); agents.len()],
        agents_rejected: vec![Default::default(); agents.len()],
        down: Vec::new(),
        frames_ticked: 0,
        channel_totals: (0, 0),
        interrupted: false,
    };
    let ticked = match mode {
        TimeMode::Virtual => tick_virtual(
            scenario,
            kill,
            channel,
            fusion,
            agents,
            interrupted,
            progress,
            &mut state,
        ),
        TimeMode::Realtime => tick_realtime(
            scenario,
            kill,
            channel,
            fusion,
            agents,
            interrupted,
            progress,
            &mut state,
        ),
    };
    let (finish_sent, mut fault) = match ticked {
        Ok(n) => (n, None),
        Err(f) => {
            progress(RunEvent::Note(&format!("stopping the run: {}", f.message)));
            (state.sent.iter().sum(), Some(f))
        }
    };
    let frames = state.frames_ticked;
    for (i, a) in agents.iter_mut().enumerate() {
        if state.alive[i] {
            let _ = a.send(&Command::Finish {
                fates: 0,
                links: 0,
                frames,
                missing: None,
                outcomes: false,
            });
        }
    }
    let down = |f: &Option<Fault>, p: &ChildProc| f.as_ref().is_some_and(|f| f.process == p.name);
    let fusion_down = down(&fault, fusion);
    let drained = match down(&fault, channel) {
        true => None,
        // The channel's fates always come back: should the fusion server die
        // during its own finish, they are the ledger.
        false => match finish_channel(channel, finish_sent, frames, true) {
            Ok(d) => Some(d),
            Err(f) => {
                fault.get_or_insert(f);
                None
            }
        },
    };
    // The channel's totals: as drained, or as of its last completed frame.
    let (fates, links) = drained.as_ref().map_or(state.channel_totals, |d| (d.fates, d.links));
    let missing = drained.is_none().then(|| {
        format!(
            "no fate: v2x-channel stopped ({})",
            fault.as_ref().map_or("-", |f| f.message.as_str())
        )
    });
    let names: Vec<String> = scenario.agents.iter().map(|a| a.name.clone()).collect();
    let fusion_report = match fusion_down {
        true => None,
        false => match finish_fusion(fusion, (fates, links), frames, missing) {
            Ok(r) => Some(r),
            Err(f) => {
                fault.get_or_insert(f);
                None
            }
        },
    };
    // Without the fusion server's books, the channel's list of fates is the ledger.
    let fusion_report = fusion_report.unwrap_or_else(|| {
        let outcomes = drained.as_ref().map(|d| d.outcomes.clone()).unwrap_or_default();
        FusionReport::of_outcomes(outcomes, &names)
    });
    let (channel_peak_rss, channel_rejected) = drained.map_or((0, Default::default()), |d| (d.peak_rss, d.rejected));
    Ok(Driven {
        frames_ticked: frames,
        down: state.down,
        interrupted: state.interrupted,
        shm_bytes,
        channel_peak_rss,
        channel_rejected,
        agents_rejected: state.agents_rejected.iter().fold(Default::default(), |mut all, r| {
            all.merge(r);
            all
        }),
        fusion_report,
        agent_times: state.times,
        fault,
    })
}

/// Drains the channel (every fate it published too, when the fusion server is gone).
fn finish_channel(channel: &mut ChildProc, sent: u64, frames: u64, with_outcomes: bool) -> Result<Drained, Fault> {
    channel
        .send(&Command::Finish {
            fates: sent,
            links: 0,
            frames,
            missing: None,
            outcomes: with_outcomes,
        })
        .map_err(Fault::of(&channel.name))?;
    match channel.expect("drained")? {
        Event::Drained {
            fates,
            links,
            peak_rss_bytes,
            rejected,
            outcomes,
        } => Ok(Drained {
            fates,
            links,
            peak_rss: peak_rss_bytes,
            rejected,
            outcomes: outcomes
                .into_iter()
                .map(serde_json::from_value)
                .collect::<Result<_, _>>()
                .map_err(|e| Fault::of(&channel.name)(anyhow::anyhow!("a drained fate does not parse: {e}")))?,
        }),
        other => Err(Fault::of(&channel.name)(anyhow::anyhow!(
            "expected drained, got {other:?}"
        ))),
    }
}

/// Takes the fusion server's report once it has the channel's totals.
fn finish_fusion(
    fusion: &mut ChildProc,
    (fates, links): (u64, u64),
    frames: u64,
    missing: Option<String>,
) -> Result<FusionReport, Fault> {
    fusion
        .send(&Command::Finish {
            fates,
            links,
            frames,
            missing,
            outcomes: false,
        })
        .map_err(Fault::of(&fusion.name))?;
    match fusion.expect("report")? {
        Event::Report { report } => serde_json::from_value(report)
            .map_err(|e| Fault::of(&fusion.name)(anyhow::anyhow!("the report does not parse: {e}"))),
        other => Err(Fault::of(&fusion.name)(anyhow::anyhow!(
            "expected report, got {other:?}"
        ))),
    }
}

/// What the ticking loops track.
struct Ticking {
    alive: Vec<bool>,
    /// Frames each agent reported as sent.
    sent: Vec<u64>,
    /// Frames each agent reported as sent or skipped.
    reported: Vec<u64>,
    times: Vec<AgentTimes>,
    /// Each agent's rejections as of its last `sent` (counts so far).
    agents_rejected: Vec<wire::auth::RejectionCounts>,
    down: Vec<(usize, u64, String)>,
    /// Frames ticked (virtual time: and run to the end by the channel).
    frames_ticked: u64,
    /// The channel's published (fates, links) as of its last completed frame.
    channel_totals: (u64, u64),
    interrupted: bool,
}

impl Ticking {
    /// Agent `i` published a frame.
    fn on_sent(&mut self, i: usize, capture_us: u64, encode_us: u64, rejected: wire::auth::RejectionCounts) {
        self.agents_rejected[i] = rejected;
        self.sent[i] += 1;
        self.reported[i] += 1;
        self.times[i].capture_us.push(capture_us);
        self.times[i].encode_us.push(encode_us);
    }

    /// Fault injection: SIGKILL the chosen agent when frame `f` comes.
    fn inject_kill(&self, kill: Option<(usize, u64)>, f: u64, agents: &mut [ChildProc]) {
        if let Some((k, kf)) = kill
            && kf == f
            && self.alive[k]
        {
            let _ = agents[k].child.kill();
        }
    }

    fn mark_down(&mut self, i: usize, frame: u64, a: &mut ChildProc, progress: &mut Progress) {
        self.alive[i] = false;
        // Its output ended, so it is exiting; a process that lingers is killed.
        let status = a.close_and_wait(Duration::from_secs(5));
        self.record_down(i, frame, a, status, progress);
    }

    /// An agent that fell silent (stopped or hung) is killed and handled as dead.
    fn mark_silent(&mut self, i: usize, frame: u64, a: &mut ChildProc, fault: &ChildFault, progress: &mut Progress) {
        self.alive[i] = false;
        let _ = a.child.kill();
        let status = format!("{fault}; killed: {}", a.close_and_wait(Duration::from_secs(5)));
        self.record_down(i, frame, a, status, progress);
    }

    fn record_down(&mut self, i: usize, frame: u64, a: &ChildProc, status: String, progress: &mut Progress) {
        progress(RunEvent::Note(&format!(
            "agent {} went down at frame {frame}: {status}",
            a.name
        )));
        self.down.push((i, frame, status));
    }
}

/// Virtual time: tick, wait for every agent, let the channel run the frame,
/// tell the fusion server the time. Returns the number of messages sent.
#[allow(clippy::too_many_arguments)]
fn tick_virtual(
    scenario: &sim::Scenario,
    kill: Option<(usize, u64)>,
    channel: &mut ChildProc,
    fusion: &mut ChildProc,
    agents: &mut [ChildProc],
    interrupted: &AtomicBool,
    progress: &mut Progress,
    st: &mut Ticking,
) -> Result<u64, Fault> {
    let n = agents.len();
    // Receiver reports published to each agent by the last frame's end.
    let mut reports = vec![0u64; n];
    let auto = scenario.model.budget_is_auto();
    for f in 0..scenario.world.frames {
        if interrupted.load(Ordering::Relaxed) {
            st.interrupted = true;
            break;
        }
        st.inject_kill(kill, f, agents);
        for (i, a) in agents.iter_mut().enumerate() {
            let tick = Command::Tick {
                frame: f,
                reports: auto.then(|| reports[i]),
            };
            if st.alive[i] && a.send(&tick).is_err() {
                st.mark_down(i, f, a, progress);
            }
        }
        let mut senders = Vec::new();
        for (i, a) in agents.iter_mut().enumerate() {
            if !st.alive[i] {
                continue;
            }
            match a.next_event() {
                Ok(Some(Event::Sent {
                    frame,
                    capture_us,
                    encode_us,
                    rejected,
                    ..
                })) if frame == f => {
                    senders.push(i);
                    st.on_sent(i, capture_us, encode_us, rejected);
                }
                Ok(Some(other)) => {
                    return Err(Fault::of(&a.name)(anyhow::anyhow!("expected sent {f}, got {other:?}")));
                }
                // Output ended without a `failed` event: the process crashed or was killed.
                Ok(None) => st.mark_down(i, f, a, progress),
                // Stopped, or hung past the answer timeout: as good as dead, and made so.
                Err(silent @ (ChildFault::Silent { .. } | ChildFault::NoAnswer { .. })) => {
                    st.mark_silent(i, f, a, &silent, progress)
                }
                // A reported failure (bad input such as a missing recording) ends the run.
                Err(e) => return Err(e.into()),
            }
        }
        let dead: Vec<usize> = (0..n).filter(|&i| !st.alive[i]).collect();
        let until = scenario.frame_time_us(f + 1);
        channel
            .send(&Command::Frame {
                frame: f,
                senders: senders.clone(),
                down: dead,
                until_us: until,
            })
            .map_err(Fault::of(&channel.name))?;
        let (fates, links) = match channel.expect("frame_done")? {
            Event::FrameDone {
                frame,
                fates,
                links,
                reports: published,
            } if frame == f && (!auto || published.len() == n) => {
                reports = published;
                (fates, links)
            }
            other => {
                return Err(Fault::of(&channel.name)(anyhow::anyhow!(
                    "expected frame_done {f}, got {other:?}"
                )));
            }
        };
        st.channel_totals = (fates, links);
        st.frames_ticked = f + 1;
        check_alive(fusion)?;
        fusion
            .send(&Command::Time {
                now_us: until,
                fates,
                links,
            })
            .map_err(Fault::of(&fusion.name))?;
        progress(RunEvent::Frame {
            frame: f,
            frames: scenario.world.frames,
            line: Some(&format!(
                "frame {f:>5}: {}/{} senders, {fates} fates, {links} messages delivered so far",
                senders.len(),
                n
            )),
        });
    }
    Ok(st.sent.iter().sum())
}

/// Takes the agents' `sent` and `skipped` events (realtime): what is
/// waiting, or with `until` = n, blocking until every live agent reported n
/// frames. A skipped frame is passed on to the channel, which gives it its
/// fate; an agent whose output ends is down from its first unreported
/// frame, and the channel is told.
fn collect_sent(
    st: &mut Ticking,
    agents: &mut [ChildProc],
    channel: &mut ChildProc,
    until: Option<u64>,
    progress: &mut Progress,
) -> Result<(), Fault> {
    for (i, a) in agents.iter_mut().enumerate() {
        while st.alive[i] {
            if until.is_some_and(|t| st.reported[i] >= t) {
                break;
            }
            let ev = match until {
                Some(_) => a.next_event().map(Some),
                None => a.try_next(),
            };
            let ev = match ev {
                Ok(ev) => ev,
                // Stopped or hung: handled as dead (killed, its frames "sender down").
                Err(silent @ (ChildFault::Silent { .. } | ChildFault::NoAnswer { .. })) => {
                    let from = st.reported[i];
                    st.mark_silent(i, from, a, &silent, progress);
                    channel
                        .send(&Command::Down {
                            sender: i,
                            from_frame: from,
                        })
                        .map_err(Fault::of(&channel.name))?;
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            match ev {
                None => break,
                Some(Some(Event::Sent {
                    capture_us,
                    encode_us,
                    rejected,
                    ..
                })) => st.on_sent(i, capture_us, encode_us, rejected),
                Some(Some(Event::Skipped { frame })) => {
                    st.reported[i] += 1;
                    st.times[i].skipped += 1;
                    channel
                        .send(&Command::Skipped { sender: i, frame })
                        .map_err(Fault::of(&channel.name))?;
                }
                Some(Some(other)) => return Err(Fault::of(&a.name)(anyhow::anyhow!("unexpected {other:?}"))),
                Some(None) => {
                    let from = st.reported[i];
                    st.mark_down(i, from, a, progress);
                    channel
                        .send(&Command::Down {
                            sender: i,
                            from_frame: from,
                        })
                        .map_err(Fault::of(&channel.name))?;
                }
            }
        }
    }
    Ok(())
}

/// Realtime: tick agents on the wall clock without waiting for them; the
/// channel runs on the same clock. Returns the number of messages sent.
#[allow(clippy::too_many_arguments)]
fn tick_realtime(
    scenario: &sim::Scenario,
    kill: Option<(usize, u64)>,
    channel: &mut ChildProc,
    fusion: &mut ChildProc,
    agents: &mut [ChildProc],
    interrupted: &AtomicBool,
    progress: &mut Progress,
    st: &mut Ticking,
) -> Result<u64, Fault> {
    let epoch = crate::processes::host::unix_us() + 300_000;
    channel
        .send(&Command::Start { epoch_unix_us: epoch })
        .map_err(Fault::of(&channel.name))?;
    fusion
        .send(&Command::Start { epoch_unix_us: epoch })
        .map_err(Fault::of(&fusion.name))?;
    for f in 0..scenario.world.frames {
        if interrupted.load(Ordering::Relaxed) {
            st.interrupted = true;
            break;
        }
        let due = epoch + scenario.frame_time_us(f);
        let now = crate::processes::host::unix_us();
        if due > now {
            std::thread::sleep(Duration::from_micros(due - now));
        }
        st.inject_kill(kill, f, agents);
        for (i, a) in agents.iter_mut().enumerate() {
            if st.alive[i]
                && a.send(&Command::Tick {
                    frame: f,
                    reports: None,
                })
                .is_err()
            {
                let from = st.reported[i];
                st.mark_down(i, from, a, progress);
                channel
                    .send(&Command::Down {
                        sender: i,
                        from_frame: from,
                    })
                    .map_err(Fault::of(&channel.name))?;
            }
        }
        st.frames_ticked = f + 1;
        collect_sent(st, agents, channel, None, progress)?;
        check_alive(channel)?;
        check_alive(fusion)?;
        fusion
            .send(&Command::Time {
                now_us: scenario.frame_time_us(f),
                fates: 0,
                links: 0,
            })
            .map_err(Fault::of(&fusion.name))?;
        let line = (f % 10 == 0).then(|| {
            format!(
                "frame {f:>5}: ticked at +{:.1} ms",
                (crate::processes::host::unix_us() - due) as f64 / 1e3
            )
        });
        progress(RunEvent::Frame {
            frame: f,
            frames: scenario.world.frames,
            line: line.as_deref(),
        });
    }
    // Wait for every live agent to report its last frame.
    let ticked = st.frames_ticked;
    collect_sent(st, agents, channel, Some(ticked), progress)?;
    Ok(st.sent.iter().sum())
}

/// Takes the heartbeats `p` sent meanwhile: a process that exited, failed
/// or fell silent is a fault (the channel and the fusion server send
/// nothing else while frames are ticked).
fn check_alive(p: &mut ChildProc) -> Result<(), Fault> {
    match p.try_next()? {
        None => Ok(()),
        Some(None) => {
            // Its output ends a moment before the kernel has its exit
            // status: wait for it (a process that closed its output and
            // lives on is killed after the grace).
            let status = p.close_and_wait(Duration::from_secs(5));
            Err(Fault::of(&p.name)(anyhow::anyhow!("exited during the run: {status}")))
        }
        Some(Some(other)) => Err(Fault::of(&p.name)(anyhow::anyhow!("unexpected {other:?}"))),
    }
}
