//! `v2x run`: spawn one agent process per scenario agent, one channel
//! emulator and one fusion server, tick frames in virtual time, and write the
//! run's report.
//!
//! The orchestrator only orchestrates (JSON lines on each child's
//! stdin/stdout); payloads travel between the children over the transport.
//! Children run in their own process group, so Ctrl-C reaches only the
//! orchestrator, which then stops ticking, lets the children finish and still
//! writes the report. An agent that dies mid-run is recorded as down: its
//! remaining frames are lost with reason "sender down" and the run goes on.

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use std::io::{BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command as Proc, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};
use wire::control::{Command, Event, send_line};

/// How long a child may take to answer one command.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(120);

/// Time modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeMode {
    /// The orchestrator ticks frames; arrival times are simulated; reproducible.
    Virtual,
    /// Agents are ticked on the wall clock and the emulator holds messages
    /// until their arrival time.
    Realtime,
}

impl TimeMode {
    pub fn parse(s: &str) -> Result<TimeMode> {
        match s {
            "virtual" => Ok(TimeMode::Virtual),
            "realtime" => Ok(TimeMode::Realtime),
            other => bail!("unknown time mode '{other}': expected virtual or realtime"),
        }
    }
}

/// Arguments of `v2x run`.
#[derive(Debug, Clone)]
pub struct RunArgs {
    pub scenario: PathBuf,
    pub overrides: Vec<String>,
    pub transport: String,
    pub time: String,
    pub out: PathBuf,
    /// `sim` or `replay:DIR`, for every agent.
    pub source: String,
    /// Record every agent's published messages under `DIR/payloads`.
    pub record: bool,
    /// Fault injection: SIGKILL agent NAME just before it would send frame F (`NAME:F`).
    pub kill_agent: Option<String>,
    /// zenoh: endpoint the channel emulator listens on (default: a free loopback port),
    /// so agents on other machines can connect to it.
    pub listen: Option<String>,
    /// zenoh: extra endpoints every process connects to.
    pub connect: Vec<String>,
    /// zenoh: a command every agent process is started through (`ssh host`,
    /// `ip netns exec ns`), split on whitespace; the agents then run on
    /// another host and connect to `listen`.
    pub agent_launcher: Option<String>,
}

/// Time the zenoh sessions get to exchange their subscriptions before the
/// first frame (a publication before that is not routed).
const ZENOH_SETTLE: Duration = Duration::from_millis(1500);

/// A free loopback TCP endpoint for zenoh.
fn free_endpoint() -> Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// What a finished run tells its caller.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    pub report_path: PathBuf,
    pub agents_down: usize,
    pub interrupted: bool,
}

struct ChildProc {
    name: String,
    child: Child,
    stdin: Option<ChildStdin>,
    events: mpsc::Receiver<Option<Event>>,
}

impl ChildProc {
    /// Starts `bin`, through `launcher` (a command and its arguments) when
    /// given; its stderr goes to `log` (failures also arrive as `failed`
    /// events, which the orchestrator reports in one line).
    fn spawn(bin: &Path, name: &str, args: &[String], log: &Path, launcher: &[String]) -> Result<ChildProc> {
        let log_file = std::fs::File::create(log).with_context(|| format!("{}: cannot create log", log.display()))?;
        let mut command = match launcher.split_first() {
            None => Proc::new(bin),
            Some((program, rest)) => {
                let mut c = Proc::new(program);
                c.args(rest).arg(bin);
                c
            }
        };
        let mut child = command
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(log_file))
            .process_group(0)
            .spawn()
            .with_context(|| match launcher.first() {
                None => format!("cannot start {}", bin.display()),
                Some(l) => format!("--agent-launcher: cannot start {l} (for {})", bin.display()),
            })?;
        let stdout = child.stdout.take().expect("piped");
        let (tx, rx) = mpsc::channel();
        let who = name.to_string();
        std::thread::spawn(move || {
            let mut r = BufReader::new(stdout);
            loop {
                match wire::control::read_line::<Event, _>(&mut r) {
                    Ok(Some(e)) => {
                        if tx.send(Some(e)).is_err() {
                            return;
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        eprintln!("{who}: {e}");
                        break;
                    }
                }
            }
            let _ = tx.send(None);
        });
        Ok(ChildProc {
            name: name.to_string(),
            stdin: child.stdin.take(),
            child,
            events: rx,
        })
    }

    fn send(&mut self, cmd: &Command) -> Result<()> {
        let stdin = self
            .stdin
            .as_mut()
            .with_context(|| format!("{}: already finished", self.name))?;
        send_line(stdin, cmd).with_context(|| format!("{}: cannot send {cmd:?} (process gone?)", self.name))
    }

    /// The next event; `Ok(None)` when the process closed its output.
    fn next(&mut self) -> Result<Option<Event>> {
        match self.events.recv_timeout(ANSWER_TIMEOUT) {
            Ok(Some(Event::Failed { message })) => bail!("{} failed: {message}", self.name),
            Ok(e) => Ok(e),
            Err(_) => bail!("{}: no answer within {ANSWER_TIMEOUT:?}", self.name),
        }
    }

    /// An event if one is waiting; `Ok(Some(None))` when the process closed its output.
    fn try_next(&mut self) -> Result<Option<Option<Event>>> {
        match self.events.try_recv() {
            Ok(Some(Event::Failed { message })) => bail!("{} failed: {message}", self.name),
            Ok(e) => Ok(Some(e)),
            Err(mpsc::TryRecvError::Empty) => Ok(None),
            Err(mpsc::TryRecvError::Disconnected) => Ok(Some(None)),
        }
    }

    fn expect(&mut self, what: &str) -> Result<Event> {
        self.next()?
            .with_context(|| format!("{}: exited while we waited for {what}", self.name))
    }

    fn close_and_wait(&mut self, grace: Duration) -> String {
        self.stdin = None;
        let start = Instant::now();
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => return status.to_string(),
                Ok(None) if start.elapsed() < grace => std::thread::sleep(Duration::from_millis(20)),
                _ => {
                    let _ = self.child.kill();
                    return self
                        .child
                        .wait()
                        .map(|s| format!("{s} (killed after {grace:?})"))
                        .unwrap_or_default();
                }
            }
        }
    }
}

/// The directory holding the process binaries (next to this executable).
fn bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot locate the v2x executable")?;
    Ok(exe.parent().context("executable has no directory")?.to_path_buf())
}

fn find_bin(dir: &Path, name: &str) -> Result<PathBuf> {
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        bail!(
            "cannot find {name} in {} (build the whole workspace: cargo build --release)",
            dir.display()
        )
    }
}

/// Runs the scenario; `progress` gets one line per frame.
pub fn run(args: &RunArgs, interrupted: Arc<AtomicBool>, mut progress: impl FnMut(&str)) -> Result<RunOutcome> {
    let transport = wire::transport::TransportKind::parse(&args.transport).map_err(anyhow::Error::msg)?;
    let mode = TimeMode::parse(&args.time)?;
    let mut scenario = sim::scenario::load(&args.scenario, &args.overrides)?;
    // Without model.weights (model.fallback_weights) the detector (its
    // fallback) uses the shipped weights of the scenario's family; the
    // resolved scenario the processes read names them.
    let fam = crate::commands::train::family(&args.scenario);
    let shipped = |arch: sim::scenario::DetectorArch| {
        Some(
            perception::zoo::default_weights(arch.name(), &fam)
                .to_string_lossy()
                .into_owned(),
        )
    };
    if scenario.model.detector != sim::scenario::DetectorArch::None && scenario.model.weights.is_none() {
        scenario.model.weights = shipped(scenario.model.detector);
    }
    if let Some(f) = scenario.model.fallback
        && scenario.model.fallback_weights.is_none()
    {
        scenario.model.fallback_weights = shipped(f);
    }
    let kill = match &args.kill_agent {
        None => None,
        Some(spec) => {
            let (name, frame) = spec
                .rsplit_once(':')
                .with_context(|| format!("--kill-agent {spec}: expected NAME:FRAME"))?;
            let idx = scenario
                .agent_index(name)
                .with_context(|| format!("--kill-agent {spec}: no agent named {name}"))?;
            let frame: u64 = frame
                .parse()
                .with_context(|| format!("--kill-agent {spec}: bad frame"))?;
            Some((idx, frame))
        }
    };
    // The fusion server loads the detector; check its weights here so a bad
    // file is one clear error before any process starts.
    fusion_server::detection::FrameDetector::new(
        &scenario,
        std::path::Path::new(crate::processes::fusion::DEFAULT_WEIGHTS),
    )?;
    // The agents load the same file; what can fail only for them is an
    // autoencoder link on a model without a codec, checked here once.
    if let Some(a) = (0..scenario.agents.len()).find(|&a| agent::encoder::link_autoencodes(&scenario, a)) {
        agent::encoder::AgentEncoder::load(&scenario, a, &crate::processes::agent::weights_of(&scenario))?;
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create output directory", args.out.display()))?;
    let resolved = args.out.join("scenario.toml");
    std::fs::write(&resolved, toml::to_string_pretty(&scenario)?)
        .with_context(|| format!("{}: cannot write", resolved.display()))?;
    let run_id = {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_nanos() as u64;
        t ^ ((std::process::id() as u64) << 32)
    };
    // Shared-memory leftovers of crashed runs go first.
    wire::transport::remove_shm_leftovers("v2x-run")?;
    if transport.uses_shm()
        && let Some(free) = crate::topology::shm_available_bytes()
    {
        crate::topology::check_shm(crate::topology::shm_needed_bytes(&scenario, run_id), free)
            .map_err(anyhow::Error::msg)?;
    }
    let launcher: Vec<String> = args
        .agent_launcher
        .as_deref()
        .map(|l| l.split_whitespace().map(String::from).collect())
        .unwrap_or_default();
    if args.agent_launcher.is_some() && (launcher.is_empty() || !transport.is_zenoh()) {
        bail!(
            "--agent-launcher {:?}: needs a command and --transport zenoh or zenoh-shm (agents started elsewhere reach the channel over the network)",
            args.agent_launcher.as_deref().unwrap_or_default()
        );
    }
    let dir = bin_dir()?;
    let (agent_bin, channel_bin, fusion_bin) = (
        find_bin(&dir, "v2x-agent")?,
        find_bin(&dir, "v2x-channel")?,
        find_bin(&dir, "v2x-fusion")?,
    );
    let common = vec![
        "--scenario".to_string(),
        resolved.display().to_string(),
        "--run-id".into(),
        format!("{run_id:x}"),
        "--transport".into(),
        args.transport.clone(),
    ];
    // zenoh: the fusion server listens, the channel connects to it and
    // listens for the agents, which connect to the channel.
    let (mut fusion_args, mut channel_args, mut agent_extra) = (common.clone(), common.clone(), Vec::new());
    if transport.is_zenoh() {
        let fusion_ep = free_endpoint()?;
        let channel_ep = match &args.listen {
            Some(ep) => ep.clone(),
            None => free_endpoint()?,
        };
        let agent_ep = channel_ep.replace("0.0.0.0", "127.0.0.1");
        fusion_args.extend(["--listen".into(), fusion_ep.clone()]);
        channel_args.extend(["--listen".into(), channel_ep, "--connect".into(), fusion_ep]);
        agent_extra.extend(["--connect".into(), agent_ep]);
        for ep in &args.connect {
            for list in [&mut fusion_args, &mut channel_args, &mut agent_extra] {
                list.extend(["--connect".into(), ep.clone()]);
            }
        }
    }
    channel_args.extend(["--time".into(), args.time.clone()]);
    let started = Instant::now();
    let logs = args.out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("{}: cannot create", logs.display()))?;
    let mut fusion = ChildProc::spawn(&fusion_bin, "v2x-fusion", &fusion_args, &logs.join("fusion.log"), &[])?;
    let mut channel = ChildProc::spawn(
        &channel_bin,
        "v2x-channel",
        &channel_args,
        &logs.join("channel.log"),
        &[],
    )?;
    let mut agents = Vec::new();
    for (i, a) in scenario.agents.iter().enumerate() {
        let mut argv = common.clone();
        argv.extend(["--agent".into(), i.to_string(), "--source".into(), args.source.clone()]);
        argv.extend(agent_extra.iter().cloned());
        if args.record {
            argv.extend(["--record".into(), args.out.join("payloads").display().to_string()]);
        }
        let log = logs.join(format!("agent-{}.log", a.name));
        agents.push(ChildProc::spawn(
            &agent_bin,
            &format!("v2x-agent[{}]", a.name),
            &argv,
            &log,
            &launcher,
        )?);
    }
    let settle = if transport.is_zenoh() {
        ZENOH_SETTLE
    } else {
        Duration::ZERO
    };
    let result = drive(
        &scenario,
        mode,
        kill,
        settle,
        &mut fusion,
        &mut channel,
        &mut agents,
        &interrupted,
        &mut progress,
    );
    // Whatever happened, every child is stopped before we return.
    let mut statuses = vec![("v2x-fusion".to_string(), fusion.close_and_wait(Duration::from_secs(10)))];
    statuses.push(("v2x-channel".into(), channel.close_and_wait(Duration::from_secs(10))));
    for a in &mut agents {
        statuses.push((a.name.clone(), a.close_and_wait(Duration::from_secs(10))));
    }
    // What killed (or exited) children left in shared memory goes too.
    wire::transport::remove_shm_leftovers("v2x-run")?;
    let driven = result?;
    let names: Vec<String> = scenario.agents.iter().map(|a| a.name.clone()).collect();
    let report = build_report(&scenario, transport.name(), mode, &driven, &names)?;
    let report_path = args.out.join("report.json");
    std::fs::write(&report_path, serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("{}: cannot write", report_path.display()))?;
    std::fs::write(
        args.out.join("frames.json"),
        serde_json::to_vec_pretty(&driven.fusion_report["frames"])?,
    )?;
    std::fs::write(
        args.out.join("outcomes.json"),
        serde_json::to_vec_pretty(&driven.fusion_report["outcomes"])?,
    )?;
    if let Some(frames) = driven.fusion_report["detection"].get("frames") {
        std::fs::write(args.out.join("detections.json"), serde_json::to_vec_pretty(frames)?)?;
    }
    let run_info = json!({
        "run_id": format!("{run_id:016x}"),
        "wall_time_s": started.elapsed().as_secs_f64(),
        "shm_reserved_bytes": driven.shm_bytes,
        "channel_peak_rss_bytes": driven.channel_peak_rss,
        "exit_status": statuses.iter().map(|(n, s)| json!({"process": n, "status": s})).collect::<Vec<_>>(),
    });
    std::fs::write(args.out.join("run.json"), serde_json::to_vec_pretty(&run_info)?)?;
    Ok(RunOutcome {
        report_path,
        agents_down: driven.down.len(),
        interrupted: driven.interrupted,
    })
}

struct Driven {
    frames_ticked: u64,
    down: Vec<(usize, u64, String)>,
    interrupted: bool,
    shm_bytes: u64,
    channel_peak_rss: u64,
    fusion_report: Value,
}

#[allow(clippy::too_many_arguments)]
fn drive(
    scenario: &sim::Scenario,
    mode: TimeMode,
    kill: Option<(usize, u64)>,
    settle: Duration,
    fusion: &mut ChildProc,
    channel: &mut ChildProc,
    agents: &mut [ChildProc],
    interrupted: &AtomicBool,
    progress: &mut impl FnMut(&str),
) -> Result<Driven> {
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
            let _ = a.send(&Command::Finish { fates: 0, links: 0 });
        }
    }
    channel.send(&Command::Finish {
        fates: finish_sent,
        links: 0,
    })?;
    let (fates, links, channel_peak_rss) = match channel.expect("drained")? {
        Event::Drained {
            fates,
            links,
            peak_rss_bytes,
        } => (fates, links, peak_rss_bytes),
        other => bail!("v2x-channel: expected drained, got {other:?}"),
    };
    fusion.send(&Command::Finish { fates, links })?;
    let fusion_report = match fusion.expect("report")? {
        Event::Report { report } => report,
        other => bail!("v2x-fusion: expected report, got {other:?}"),
    };
    Ok(Driven {
        frames_ticked: state.frames_ticked,
        down: state.down,
        interrupted: state.interrupted,
        shm_bytes,
        channel_peak_rss,
        fusion_report,
    })
}

/// What the ticking loops track.
struct Ticking {
    alive: Vec<bool>,
    /// Frames each agent reported as sent.
    sent: Vec<u64>,
    down: Vec<(usize, u64, String)>,
    frames_ticked: u64,
    interrupted: bool,
}

impl Ticking {
    /// Fault injection: SIGKILL the chosen agent when frame `f` comes.
    fn inject_kill(&self, kill: Option<(usize, u64)>, f: u64, agents: &mut [ChildProc]) {
        if let Some((k, kf)) = kill
            && kf == f
            && self.alive[k]
        {
            let _ = agents[k].child.kill();
        }
    }

    fn mark_down(&mut self, i: usize, frame: u64, a: &mut ChildProc, progress: &mut impl FnMut(&str)) {
        self.alive[i] = false;
        // Its output ended, so it is exiting; a process that lingers is killed.
        let status = a.close_and_wait(Duration::from_secs(5));
        progress(&format!("agent {} went down at frame {frame}: {status}", a.name));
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
    progress: &mut impl FnMut(&str),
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
            match a.next() {
                Ok(Some(Event::Sent { frame, .. })) if frame == f => {
                    senders.push(i);
                    st.sent[i] += 1;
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
        progress(&format!(
            "frame {f:>5}: {}/{} senders, {fates} fates, {links} messages delivered so far",
            senders.len(),
            n
        ));
    }
    Ok(st.sent.iter().sum())
}

/// Takes the agents' `sent` events (realtime): what is waiting, or with
/// `until` = n, blocking until every live agent reported n frames. An agent
/// whose output ends is down from its first unsent frame; the channel is told.
fn collect_sent(
    st: &mut Ticking,
    agents: &mut [ChildProc],
    channel: &mut ChildProc,
    until: Option<u64>,
    progress: &mut impl FnMut(&str),
) -> Result<()> {
    for (i, a) in agents.iter_mut().enumerate() {
        while st.alive[i] {
            if until.is_some_and(|t| st.sent[i] >= t) {
                break;
            }
            let ev = match until {
                Some(_) => Some(a.next()?),
                None => a.try_next()?,
            };
            match ev {
                None => break,
                Some(Some(Event::Sent { .. })) => st.sent[i] += 1,
                Some(Some(other)) => bail!("{}: unexpected {other:?}", a.name),
                Some(None) => {
                    let from = st.sent[i];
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
    progress: &mut impl FnMut(&str),
    st: &mut Ticking,
) -> Result<u64> {
    let epoch = crate::processes::channel::unix_us() + 300_000;
    channel.send(&Command::Start { epoch_unix_us: epoch })?;
    for f in 0..scenario.world.frames {
        if interrupted.load(Ordering::Relaxed) {
            st.interrupted = true;
            break;
        }
        let due = epoch + scenario.frame_time_us(f);
        let now = crate::processes::channel::unix_us();
        if due > now {
            std::thread::sleep(Duration::from_micros(due - now));
        }
        st.inject_kill(kill, f, agents);
        for (i, a) in agents.iter_mut().enumerate() {
            if st.alive[i] && a.send(&Command::Tick { frame: f }).is_err() {
                let from = st.sent[i];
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
        if f % 10 == 0 {
            progress(&format!(
                "frame {f:>5}: ticked at +{:.1} ms",
                (crate::processes::channel::unix_us() - due) as f64 / 1e3
            ));
        }
    }
    // Wait for every live agent to report its last frame.
    let ticked = st.frames_ticked;
    collect_sent(st, agents, channel, Some(ticked), progress)?;
    Ok(st.sent.iter().sum())
}

fn build_report(
    scenario: &sim::Scenario,
    transport: &str,
    mode: TimeMode,
    d: &Driven,
    names: &[String],
) -> Result<Value> {
    let ledger = &d.fusion_report["ledger"];
    let total = &ledger["total"];
    let per_link = ledger["per_link"].as_object().cloned().unwrap_or_default();
    let frames = d.frames_ticked.max(1) as f64;
    let bytes_total = total["bytes_on_air"].as_u64().unwrap_or(0);
    let per_link_bytes: serde_json::Map<String, Value> = per_link
        .iter()
        .map(|(k, v)| (k.clone(), v["bytes_on_air"].clone()))
        .collect();
    let per_link_ledger: serde_json::Map<String, Value> =
        per_link.iter().map(|(k, v)| (k.clone(), v["ledger"].clone())).collect();
    let per_link_latency: serde_json::Map<String, Value> = per_link
        .iter()
        .map(|(k, v)| (k.clone(), v["latency"].clone()))
        .collect();
    let mut ledger_block = total["ledger"].clone();
    ledger_block["total"] = json!(
        total["ledger"]
            .as_object()
            .map_or(0, |m| m.values().filter_map(Value::as_u64).sum::<u64>())
    );
    ledger_block["per_link"] = Value::Object(per_link_ledger);
    let per_frame = bytes_total as f64 / frames;
    // Achieved throughput on the air: bytes sent over the span from the first
    // transmission start to the last transmission end.
    let outcomes = d.fusion_report["outcomes"].as_array().cloned().unwrap_or_default();
    let sent: Vec<(u64, u64, u64)> = outcomes
        .iter()
        .filter_map(|o| {
            Some((
                o["tx_start_us"].as_u64()?,
                o["tx_end_us"].as_u64()?,
                o["bytes_on_air"].as_u64()?,
            ))
        })
        .collect();
    let throughput_mbps = match (sent.iter().map(|s| s.0).min(), sent.iter().map(|s| s.1).max()) {
        (Some(a), Some(b)) if b > a => sent.iter().map(|s| s.2).sum::<u64>() as f64 * 8.0 / (b - a) as f64,
        _ => 0.0,
    };
    Ok(json!({
        "frames": d.frames_ticked,
        "transport": transport,
        "time_mode": match mode { TimeMode::Virtual => "virtual", TimeMode::Realtime => "realtime" },
        "ledger": ledger_block,
        "bytes_on_air": {
            "total": bytes_total,
            "per_link": per_link_bytes,
            "per_frame": per_frame,
            "mbit_per_frame": per_frame * 8.0 / 1e6,
            "log2_bytes_per_frame": if per_frame > 0.0 { per_frame.log2() } else { 0.0 },
            "throughput_mbps": throughput_mbps,
        },
        "latency_ms": {
            "p50": total["latency"]["p50_ms"],
            "p95": total["latency"]["p95_ms"],
            "max": total["latency"]["max_ms"],
            "per_link": per_link_latency,
        },
        "frames_assembled": d.fusion_report["frames_assembled"],
        "detection": match &d.fusion_report["detection"] {
            Value::Null => Value::Null,
            v => json!({"arch": v["arch"], "ap": v["ap"], "undecodable": v["undecodable"], "fallback_frames": v["fallback_frames"]}),
        },
        "agents_down": d.down.iter().map(|(i, f, status)| json!({"agent": names[*i], "from_frame": f, "reason": "sender down", "status": status})).collect::<Vec<_>>(),
        "interrupted": d.interrupted,
        "scenario": serde_json::to_value(scenario)?,
        "versions": { "v2x": env!("CARGO_PKG_VERSION"), "wire": wire::VERSION },
    }))
}

/// Writes `line` to stderr (progress goes to stderr, results to files).
pub fn eprint_line(line: &str) {
    let _ = writeln!(std::io::stderr(), "{line}");
}
