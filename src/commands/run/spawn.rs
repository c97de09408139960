//! Starting a run's processes: the binaries beside `v2x`, each child with
//! piped stdin/stdout for the control protocol (a thread turns its stdout
//! into events), its stderr in `DIR/logs`, its own process group, and the
//! zenoh endpoints that join them.

use anyhow::{Context, Result, bail};
use std::io::BufReader;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command as Proc, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use wire::auth::{Keys, Stream};
use wire::control::{Command, Event, send_line};

/// How long a child may take to answer one command.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(120);

/// Time the zenoh sessions get to exchange their subscriptions before the
/// first frame (a publication before that is not routed).
pub const ZENOH_SETTLE: Duration = Duration::from_millis(1500);

/// A free loopback TCP endpoint for zenoh.
pub fn free_endpoint() -> Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// How long a child may stay silent (no event, not even its heartbeat)
/// before it counts as stopped or hung, unless `--liveness-timeout` says otherwise.
pub const LIVENESS_TIMEOUT: Duration = Duration::from_secs(5);

/// A child the orchestrator cannot go on with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChildFault {
    /// It reported a fatal error.
    #[error("{process} failed: {message}")]
    Failed { process: String, message: String },
    /// No event, not even a heartbeat, for the liveness timeout: stopped
    /// (SIGSTOP) or hung.
    #[error("{process}: no sign of life for {silent:?} (stopped or hung)")]
    Silent { process: String, silent: Duration },
    /// Alive, but no answer to a command for [`ANSWER_TIMEOUT`].
    #[error("{process}: no answer within {waited:?}")]
    NoAnswer { process: String, waited: Duration },
    /// Its output ended (it exited or was killed).
    #[error("{process}: exited while we waited for {what}")]
    Exited { process: String, what: String },
}

impl ChildFault {
    /// The process it is about.
    pub fn process(&self) -> &str {
        match self {
            ChildFault::Failed { process, .. }
            | ChildFault::Silent { process, .. }
            | ChildFault::NoAnswer { process, .. }
            | ChildFault::Exited { process, .. } => process,
        }
    }
}

/// One spawned process and its control pipes.
pub struct ChildProc {
    pub name: String,
    pub child: Child,
    stdin: Option<ChildStdin>,
    events: mpsc::Receiver<Option<Event>>,
    /// Silence longer than this is a fault.
    pub liveness: Duration,
    last_heard: Instant,
}

impl ChildProc {
    /// Starts `bin`, through `launcher` (a command and its arguments) when
    /// given, with `threads_env` set in its environment (see
    /// [`thread_env`]); its stderr goes to `log` (failures also arrive as
    /// `failed` events, which the orchestrator reports in one line).
    pub fn spawn(
        bin: &Path,
        name: &str,
        args: &[String],
        log: &Path,
        launcher: &[String],
        threads_env: &[(&str, String)],
    ) -> Result<ChildProc> {
        let log_file = std::fs::File::create(log).with_context(|| format!("{}: cannot create log", log.display()))?;
        let mut command = match launcher.split_first() {
            None => {
                let mut c = Proc::new(bin);
                c.envs(threads_env.iter().cloned());
                c
            }
            Some((program, rest)) => {
                // Through `env` after the launcher: ssh, sudo and the like
                // do not pass the launcher's environment on.
                let mut c = Proc::new(program);
                c.args(rest).arg("env");
                c.args(threads_env.iter().map(|(v, n)| format!("{v}={n}")));
                c.arg(bin);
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
            liveness: LIVENESS_TIMEOUT,
            last_heard: Instant::now(),
        })
    }

    pub fn send(&mut self, cmd: &Command) -> Result<()> {
        let stdin = self
            .stdin
            .as_mut()
            .with_context(|| format!("{}: already finished", self.name))?;
        send_line(stdin, cmd).with_context(|| format!("{}: cannot send {cmd:?} (process gone?)", self.name))
    }

    /// The next event (heartbeats are taken in passing); `Ok(None)` when
    /// the process closed its output. Silence beyond the liveness timeout
    /// and a reported failure are [`ChildFault`]s.
    pub fn next_event(&mut self) -> Result<Option<Event>, ChildFault> {
        let asked = Instant::now();
        loop {
            match self.events.recv_timeout(self.liveness) {
                Ok(Some(Event::Alive)) => {
                    self.last_heard = Instant::now();
                    if asked.elapsed() > ANSWER_TIMEOUT {
                        return Err(ChildFault::NoAnswer {
                            process: self.name.clone(),
                            waited: ANSWER_TIMEOUT,
                        });
                    }
                }
                Ok(e) => return self.heard(e),
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    return Err(ChildFault::Silent {
                        process: self.name.clone(),
                        silent: self.last_heard.elapsed(),
                    });
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(None),
            }
        }
    }

    fn heard(&mut self, e: Option<Event>) -> Result<Option<Event>, ChildFault> {
        self.last_heard = Instant::now();
        match e {
            Some(Event::Failed { message }) => Err(ChildFault::Failed {
                process: self.name.clone(),
                message,
            }),
            e => Ok(e),
        }
    }

    /// An event if one is waiting (heartbeats are taken in passing);
    /// `Ok(Some(None))` when the process closed its output. A process
    /// silent beyond the liveness timeout is a [`ChildFault::Silent`].
    pub fn try_next(&mut self) -> Result<Option<Option<Event>>, ChildFault> {
        loop {
            match self.events.try_recv() {
                Ok(Some(Event::Alive)) => self.last_heard = Instant::now(),
                Ok(e) => return self.heard(e).map(Some),
                Err(mpsc::TryRecvError::Empty) => {
                    if self.last_heard.elapsed() > self.liveness {
                        return Err(ChildFault::Silent {
                            process: self.name.clone(),
                            silent: self.last_heard.elapsed(),
                        });
                    }
                    return Ok(None);
                }
                Err(mpsc::TryRecvError::Disconnected) => return Ok(Some(None)),
            }
        }
    }

    pub fn expect(&mut self, what: &str) -> Result<Event, ChildFault> {
        self.next_event()?.ok_or_else(|| ChildFault::Exited {
            process: self.name.clone(),
            what: what.to_string(),
        })
    }

    pub fn close_and_wait(&mut self, grace: Duration) -> String {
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
pub fn bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot locate the v2x executable")?;
    Ok(exe.parent().context("executable has no directory")?.to_path_buf())
}

pub fn find_bin(dir: &Path, name: &str) -> Result<PathBuf> {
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

/// The CPU threads a run's processes compute with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProcessThreads {
    /// Each agent's (and the channel's).
    pub agent: usize,
    /// The fusion server's.
    pub fusion: usize,
}

/// The CPU threads of a run's processes: `configured` for every one (the
/// scenario's `compute.threads_per_process`), else the machine's `cores`
/// shared out among the `agents` and the fusion server, at least one each.
/// In virtual time a run's processes compute at the same time (the agents
/// together, then the fusion server beside the agents' next frame), so
/// more threads than their share of the cores only contend: candle's
/// element-wise workers spin after every op, on cores another process
/// needs. In realtime the work is staged: the agents encode at capture,
/// and the fusion server fuses once the ego's map is in and is done by the
/// frame's due time (it stops waiting for partners early enough,
/// `compute.fusion_reserve_ms`), while the agents wait for their next
/// capture; so there the fusion server gets every core (docs/benchmarks.md,
/// "The fusion server's reserve") where each agent has a core of its own.
/// With more agents than cores the agents' encoding already overruns into
/// the fusion server's time, and it keeps its share. That holds while the
/// deadline is at most the frame period; a longer one overlaps the next
/// frame's encoding, and `threads_per_process` is the way to share the
/// cores then.
pub fn process_threads(configured: Option<u64>, cores: usize, agents: usize, realtime: bool) -> ProcessThreads {
    match configured {
        Some(t) => {
            let t = usize::try_from(t).unwrap_or(usize::MAX).max(1);
            ProcessThreads { agent: t, fusion: t }
        }
        None => {
            let share = (cores / (agents + 1)).max(1);
            ProcessThreads {
                agent: share,
                fusion: if realtime && cores >= agents {
                    cores.max(1)
                } else {
                    share
                },
            }
        }
    }
}

/// The variables that size candle's CPU pool (`CANDLE_NUM_THREADS`, which
/// falls back to `RAYON_NUM_THREADS`) and rayon's (used by candle's matmul).
const THREAD_VARS: [&str; 2] = ["CANDLE_NUM_THREADS", "RAYON_NUM_THREADS"];

/// The environment that gives a child `threads` compute threads; nothing
/// when the caller's environment already sets either variable (`is_set`):
/// that is the user's choice, and it passes through as it is (setting the
/// other one would override candle's fallback to it).
pub fn thread_env(threads: usize, is_set: impl Fn(&str) -> bool) -> Vec<(&'static str, String)> {
    if THREAD_VARS.iter().any(|v| is_set(v)) {
        return Vec::new();
    }
    THREAD_VARS.into_iter().map(|v| (v, threads.to_string())).collect()
}

/// How to start a run's processes.
pub struct SpawnPlan<'a> {
    pub scenario: &'a sim::Scenario,
    /// The resolved scenario file every process reads.
    pub resolved: &'a Path,
    pub run_id: u64,
    /// The run's secret: each child gets the keys of its streams from it,
    /// over its stdin, as its first command.
    pub secret: &'a wire::auth::RunSecret,
    /// zenoh over TLS: the run's certificate authority, which issues each
    /// child its certificate (sent with its keys).
    pub tls: Option<&'a transport::tls::RunCa>,
    /// Where to write credentials for a read-only outside observer (zenoh TLS).
    pub observer: Option<&'a Path>,
    pub transport: transport::TransportKind,
    pub time: fusion_server::report::TimeMode,
    /// When the agents simulate their sensors (`v2x run --sensors`).
    pub sensors: fusion_server::report::SensorTiming,
    /// `sim` or `replay:DIR`, for every agent.
    pub source: &'a str,
    /// Where agents record their messages, if they do.
    pub record: Option<PathBuf>,
    /// zenoh: the endpoint the channel listens on for agents (default a free loopback port).
    pub listen: Option<&'a str>,
    /// zenoh: extra endpoints every process connects to.
    pub connect: &'a [String],
    /// The command every agent is started through (empty: directly).
    pub launcher: &'a [String],
    /// `DIR/logs`, one stderr log per process.
    pub logs: &'a Path,
    /// The thread variables the agents and the channel get ([`thread_env`]).
    pub threads_env: &'a [(&'static str, String)],
    /// The thread variables the fusion server gets.
    pub fusion_threads_env: &'a [(&'static str, String)],
    /// The fusion server's ground-truth cache (`v2x run --truth-cache`).
    pub truth_cache: Option<&'a Path>,
    /// The agents' capture cache (`v2x run --capture-cache`).
    pub capture_cache: Option<&'a Path>,
    /// The agents' feature cache (`v2x run --feature-cache`).
    pub feature_cache: Option<&'a Path>,
}

/// Every process of a run.
pub struct Processes {
    pub fusion: ChildProc,
    pub channel: ChildProc,
    pub agents: Vec<ChildProc>,
}

impl Processes {
    /// Starts the fusion server, the channel emulator and one agent per
    /// scenario agent. zenoh: the fusion server listens, the channel
    /// connects to it and listens for the agents, which connect to the channel.
    pub fn spawn(plan: &SpawnPlan) -> Result<Processes> {
        let dir = bin_dir()?;
        let (agent_bin, channel_bin, fusion_bin) = (
            find_bin(&dir, "v2x-agent")?,
            find_bin(&dir, "v2x-channel")?,
            find_bin(&dir, "v2x-fusion")?,
        );
        let common = vec![
            "--scenario".to_string(),
            plan.resolved.display().to_string(),
            "--run-id".into(),
            format!("{:x}", plan.run_id),
            "--transport".into(),
            plan.transport.name().to_string(),
            "--time".into(),
            plan.time.name().to_string(),
        ];
        let (mut fusion_args, mut channel_args, mut agent_extra) = (common.clone(), common.clone(), Vec::new());
        if plan.transport.is_zenoh() {
            let fusion_ep = free_endpoint()?;
            let channel_ep = match plan.listen {
                Some(ep) => ep.to_string(),
                None => free_endpoint()?,
            };
            if let (Some(dir), Some(ca)) = (plan.observer, plan.tls) {
                let peers = [channel_ep.replace("0.0.0.0", "127.0.0.1"), fusion_ep.clone()];
                super::observer::write(dir, ca, plan.run_id, &peers)?;
            }
            let agent_ep = channel_ep.replace("0.0.0.0", "127.0.0.1");
            fusion_args.extend(["--listen".into(), fusion_ep.clone()]);
            channel_args.extend(["--listen".into(), channel_ep, "--connect".into(), fusion_ep]);
            agent_extra.extend(["--connect".into(), agent_ep]);
            for ep in plan.connect {
                for list in [&mut fusion_args, &mut channel_args, &mut agent_extra] {
                    list.extend(["--connect".into(), ep.clone()]);
                }
            }
        }
        if let Some(dir) = plan.truth_cache {
            fusion_args.extend(["--truth-cache".into(), dir.display().to_string()]);
        }
        std::fs::create_dir_all(plan.logs).with_context(|| format!("{}: cannot create", plan.logs.display()))?;
        let keys = |streams: &[Stream], peer: &str| -> Result<Command> {
            let mut keys = Keys::of(plan.secret, plan.run_id, streams);
            if let Some(ca) = plan.tls {
                keys.tls = Some(ca.issue(peer)?);
            }
            Ok(Command::Keys { keys })
        };
        let mut fusion = ChildProc::spawn(
            &fusion_bin,
            "v2x-fusion",
            &fusion_args,
            &plan.logs.join("fusion.log"),
            &[],
            plan.fusion_threads_env,
        )?;
        fusion.send(&keys(&crate::topology::fusion_streams(), "v2x-fusion")?)?;
        let mut channel = ChildProc::spawn(
            &channel_bin,
            "v2x-channel",
            &channel_args,
            &plan.logs.join("channel.log"),
            &[],
            plan.threads_env,
        )?;
        channel.send(&keys(&crate::topology::channel_streams(plan.scenario), "v2x-channel")?)?;
        let mut agents = Vec::new();
        for (i, a) in plan.scenario.agents.iter().enumerate() {
            let mut argv = common.clone();
            argv.extend([
                "--agent".into(),
                i.to_string(),
                "--source".into(),
                plan.source.to_string(),
            ]);
            argv.extend(agent_extra.iter().cloned());
            if let Some(dir) = &plan.record {
                argv.extend(["--record".into(), dir.display().to_string()]);
            }
            if let Some(dir) = plan.capture_cache {
                argv.extend(["--capture-cache".into(), dir.display().to_string()]);
            }
            argv.extend(["--sensors".into(), plan.sensors.name().into()]);
            if let Some(dir) = plan.feature_cache {
                argv.extend(["--feature-cache".into(), dir.display().to_string()]);
            }
            let log = plan.logs.join(format!("agent-{}.log", a.name));
            let mut agent = ChildProc::spawn(
                &agent_bin,
                &format!("v2x-agent[{}]", a.name),
                &argv,
                &log,
                plan.launcher,
                plan.threads_env,
            )?;
            agent.send(&keys(
                &crate::topology::agent_streams(plan.scenario, i),
                &format!("v2x-agent-{}", a.name),
            )?)?;
            agents.push(agent);
        }
        Ok(Processes {
            fusion,
            channel,
            agents,
        })
    }

    /// Stops every child (closing its stdin, killing it after a grace
    /// period) and returns each one's exit status.
    pub fn close_all(&mut self) -> Vec<(String, String)> {
        let grace = Duration::from_secs(10);
        let mut statuses = vec![("v2x-fusion".to_string(), self.fusion.close_and_wait(grace))];
        statuses.push(("v2x-channel".into(), self.channel.close_and_wait(grace)));
        for a in &mut self.agents {
            statuses.push((a.name.clone(), a.close_and_wait(grace)));
        }
        statuses
    }
}

#[cfg(test)]
mod thread_tests {
    use super::*;

    fn each(agent: usize, fusion: usize) -> ProcessThreads {
        ProcessThreads { agent, fusion }
    }

    #[test]
    fn the_cores_are_shared_among_the_agents_and_the_fusion_server() {
        // Two agents and the server on two cores: one thread each.
        assert_eq!(process_threads(None, 2, 2, false), each(1, 1));
        // Sixteen cores, three agents: four each; one agent: eight.
        assert_eq!(process_threads(None, 16, 3, false), each(4, 4));
        assert_eq!(process_threads(None, 16, 1, false), each(8, 8));
        // More processes than cores still compute.
        assert_eq!(process_threads(None, 2, 16, false), each(1, 1));
        // The scenario's setting wins, and is never 0.
        assert_eq!(process_threads(Some(3), 2, 2, false), each(3, 3));
        assert_eq!(process_threads(Some(0), 2, 2, false), each(1, 1));
    }

    #[test]
    fn a_realtime_fusion_server_gets_every_core_where_each_agent_has_one() {
        assert_eq!(process_threads(None, 2, 2, true), each(1, 2));
        assert_eq!(process_threads(None, 16, 3, true), each(4, 16));
        // Four agents on two cores already overrun into the server's time: its share only.
        assert_eq!(process_threads(None, 2, 4, true), each(1, 1));
        assert_eq!(process_threads(Some(3), 2, 2, true), each(3, 3));
    }

    #[test]
    fn a_thread_count_the_user_set_passes_through() {
        let all = thread_env(2, |_| false);
        assert_eq!(
            all,
            vec![
                ("CANDLE_NUM_THREADS", "2".to_string()),
                ("RAYON_NUM_THREADS", "2".to_string())
            ]
        );
        // Either variable set: both left to the user (candle falls back to
        // RAYON_NUM_THREADS when CANDLE_NUM_THREADS is unset).
        assert!(thread_env(1, |v| v == "CANDLE_NUM_THREADS").is_empty());
        assert!(thread_env(1, |v| v == "RAYON_NUM_THREADS").is_empty());
    }
}
