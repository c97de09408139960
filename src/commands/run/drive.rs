//! Driving a run's processes frame by frame: readiness, ticking in virtual
//! time (tick, wait for every agent, let the channel run the frame, tell the
//! fusion server the time) or on the wall clock, agents going down, and the
//! closing handshake that collects the fusion server's report.

use super::spawn::{ChildProc, Processes};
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

/// What driving the processes produced.
pub struct Driven {
    pub frames_ticked: u64,
    /// (agent, first frame down, exit status).
    pub down: Vec<(usize, u64, String)>,
    pub interrupted: bool,
    pub shm_bytes: u64,
    pub channel_peak_rss: u64,
    /// Agent messages the channel rejected (bad MAC, replay, wrong sender).
    pub channel_rejected: wire::auth::RejectionCounts,
    pub fusion_report: FusionReport,
    /// Per agent: what each frame cost it, and the frames it skipped.
    pub agent_times: Vec<AgentTimes>,
}

/// Waits for every process's readiness, ticks every frame, then finishes the
/// agents, drains the channel and takes the fusion server's report.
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
        down: Vec::new(),
        frames_ticked: 0,
        interrupted: false,
    };
    let finish_sent = match mode {
        TimeMode::Virtual => tick_virtual(
            scenario,
            kill,
            channel,
            fusion,
            agents,
            interrupted,
            progress,
            &mut state,
        )?,
        TimeMode::Realtime => tick_realtime(
            scenario,
            kill,
            channel,
            fusion,
            agents,
            interrupted,
            progress,
            &mut state,
        )?,
    };
    for (i, a) in agents.iter_mut().enumerate() {
        if state.alive[i] {
            let _ = a.send(&Command::Finish {
                fates: 0,
                links: 0,
                frames: state.frames_ticked,
            });
        }
    }
    channel.send(&Command::Finish {
        fates: finish_sent,
        links: 0,
        frames: state.frames_ticked,
    })?;
    let (fates, links, channel_peak_rss, channel_rejected) = match channel.expect("drained")? {
        Event::Drained {
            fates,
            links,
            peak_rss_bytes,
            rejected,
        } => (fates, links, peak_rss_bytes, rejected),
        other => bail!("v2x-channel: expected drained, got {other:?}"),
    };
    fusion.send(&Command::Finish {
        fates,
        links,
        frames: state.frames_ticked,
    })?;
    let fusion_report = match fusion.expect("report")? {
        Event::Report { report } => {
            serde_json::from_value(report).map_err(|e| anyhow::anyhow!("v2x-fusion: the report does not parse: {e}"))?
        }
        other => bail!("v2x-fusion: expected report, got {other:?}"),
    };
    Ok(Driven {
        frames_ticked: state.frames_ticked,
        down: state.down,
        interrupted: state.interrupted,
        shm_bytes,
        channel_peak_rss,
        channel_rejected,
        fusion_report,
        agent_times: state.times,
    })
}

/// What the ticking loops track.
struct Ticking {
    alive: Vec<bool>,
    /// Frames each agent reported as sent.
    sent: Vec<u64>,
    /// Frames each agent reported as sent or skipped.
    reported: Vec<u64>,
    times: Vec<AgentTimes>,
    down: Vec<(usize, u64, String)>,
    frames_ticked: u64,
    interrupted: bool,
}

impl Ticking {
    /// Agent `i` published a frame.
    fn on_sent(&mut self, i: usize, capture_us: u64, encode_us: u64) {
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
) -> Result<u64> {
    let n = agents.len();
    for f in 0..scenario.world.frames {
        if interrupted.load(Ordering::Relaxed) {
            st.interrupted = true;
            break;
        }
        st.inject_kill(kill, f, agents);
        for (i, a) in agents.iter_mut().enumerate() {
            if st.alive[i] && a.send(&Command::Tick { frame: f }).is_err() {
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
                    ..
                })) if frame == f => {
                    senders.push(i);
                    st.on_sent(i, capture_us, encode_us);
                }
                Ok(Some(other)) => bail!("{}: expected sent {f}, got {other:?}", a.name),
                // Output ended without a `failed` event: the process crashed or was killed.
                Ok(None) => st.mark_down(i, f, a, progress),
                // A reported failure (bad input such as a missing recording) is fatal.
                Err(e) => return Err(e),
            }
        }
        let dead: Vec<usize> = (0..n).filter(|&i| !st.alive[i]).collect();
        let until = scenario.frame_time_us(f + 1);
        channel.send(&Command::Frame {
            frame: f,
            senders: senders.clone(),
            down: dead,
            until_us: until,
        })?;
        let (fates, links) = match channel.expect("frame_done")? {
            Event::FrameDone { frame, fates, links } if frame == f => (fates, links),
            other => bail!("v2x-channel: expected frame_done {f}, got {other:?}"),
        };
        fusion.send(&Command::Time {
            now_us: until,
            fates,
            links,
        })?;
        st.frames_ticked = f + 1;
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
) -> Result<()> {
    for (i, a) in agents.iter_mut().enumerate() {
        while st.alive[i] {
            if until.is_some_and(|t| st.reported[i] >= t) {
                break;
            }
            let ev = match until {
                Some(_) => Some(a.next_event()?),
                None => a.try_next()?,
            };
            match ev {
                None => break,
                Some(Some(Event::Sent {
                    capture_us, encode_us, ..
                })) => st.on_sent(i, capture_us, encode_us),
                Some(Some(Event::Skipped { frame })) => {
                    st.reported[i] += 1;
                    st.times[i].skipped += 1;
                    channel.send(&Command::Skipped { sender: i, frame })?;
                }
                Some(Some(other)) => bail!("{}: unexpected {other:?}", a.name),
                Some(None) => {
                    let from = st.reported[i];
                    st.mark_down(i, from, a, progress);
                    channel.send(&Command::Down {
                        sender: i,
                        from_frame: from,
                    })?;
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
) -> Result<u64> {
    let epoch = crate::processes::host::unix_us() + 300_000;
    channel.send(&Command::Start { epoch_unix_us: epoch })?;
    fusion.send(&Command::Start { epoch_unix_us: epoch })?;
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
            if st.alive[i] && a.send(&Command::Tick { frame: f }).is_err() {
                let from = st.reported[i];
                st.mark_down(i, from, a, progress);
                channel.send(&Command::Down {
                    sender: i,
                    from_frame: from,
                })?;
            }
        }
        collect_sent(st, agents, channel, None, progress)?;
        fusion.send(&Command::Time {
            now_us: scenario.frame_time_us(f),
            fates: 0,
            links: 0,
        })?;
        st.frames_ticked = f + 1;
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
