//! `v2x run`: spawn one agent process per scenario agent, one channel
//! emulator and one fusion server, tick frames, and write the run's report.
//!
//! - [`spawn`]: the processes and their control pipes;
//! - [`drive`]: readiness, ticking (virtual or realtime), agents going down,
//!   the closing handshake;
//! - [`output`]: report.json and friends, the picture;
//! - [`console`]: the progress bar and the end-of-run summary.
//!
//! The orchestrator only orchestrates (JSON lines on each child's
//! stdin/stdout); payloads travel between the children over the transport.
//! Children run in their own process group, so Ctrl-C reaches only the
//! orchestrator, which then stops ticking, lets the children finish and still
//! writes the report. An agent that dies mid-run is recorded as down: its
//! remaining frames are lost with reason "sender down" and the run goes on.

pub mod console;
pub mod drive;
pub mod observer;
pub mod output;
pub mod resources;
pub mod spawn;

use agent::recording::Source;
use anyhow::{Context, Result, bail};
use drive::Progress;
use fusion_server::compute::ComputeBlock;
use fusion_server::report::{AgentDown, RunFacts, RunReport, SensorTiming, TimeMode};
use spawn::{Processes, SpawnPlan, ZENOH_SETTLE};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// Arguments of `v2x run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario file (TOML).
    pub scenario: PathBuf,
    /// Override a scenario field, e.g. --set channel.default.rate_mbps=6.
    #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
    pub overrides: Vec<String>,
    /// Transport between the processes: iceoryx2 (shared memory), zenoh (network) or zenoh-shm (zenoh with shared memory on one host).
    #[arg(long, default_value = "iceoryx2")]
    pub transport: String,
    /// virtual (frames ticked by the orchestrator, reproducible) or realtime.
    #[arg(long, default_value = "virtual")]
    pub time: TimeMode,
    /// When the agents simulate their sensors: `ahead` (every frame before
    /// the clock starts, held in memory, so the cores carry only the
    /// perception, as a car's computer does: a real sensor's data is ready
    /// at capture) or `inline` (at each capture, on the same cores).
    /// Realtime only; default ahead there. Virtual time waits for the
    /// sensors either way.
    #[arg(long, value_name = "WHEN")]
    pub sensors: Option<SensorTiming>,
    /// Payload source of every agent: sim, or replay:DIR (recorded by --record).
    #[arg(long, default_value = "sim")]
    pub source: Source,
    /// Record every agent's published messages under DIR/payloads.
    #[arg(long)]
    pub record: bool,
    /// Fault injection: kill agent NAME (SIGKILL) at frame F, as NAME:F.
    #[arg(long, value_name = "NAME:FRAME")]
    pub kill_agent: Option<String>,
    /// zenoh: endpoint the channel emulator listens on (e.g. tcp/0.0.0.0:7447), for agents elsewhere.
    #[arg(long)]
    pub listen: Option<String>,
    /// zenoh: extra endpoints every process connects to.
    #[arg(long)]
    pub connect: Vec<String>,
    /// zenoh: start every agent process through this command, e.g.
    /// "ssh host-b" or "ip netns exec host-b", so agents run on another
    /// host (they connect to --listen, which must be reachable from there).
    #[arg(long, value_name = "COMMAND")]
    pub agent_launcher: Option<String>,
    /// zenoh without TLS: any process that reaches the endpoints can then
    /// connect and read (messages stay authenticated: forgeries are
    /// rejected). Default: TLS with a certificate authority of the run's own.
    #[arg(long)]
    pub insecure_zenoh: bool,
    /// zenoh: write credentials to DIR with which an outside tool can watch
    /// the run read-only (it may subscribe, not publish; see README).
    #[arg(long, value_name = "DIR")]
    pub observer: Option<PathBuf>,
    /// One line per frame instead of a progress bar.
    #[arg(long)]
    pub verbose: bool,
    /// Seconds a process may stay silent (it sends a heartbeat twice a
    /// second) before it counts as stopped or hung: an agent is then
    /// handled as dead, the channel or fusion server ends the run with a
    /// report that says so.
    #[arg(long, default_value_t = 5.0, value_name = "SECONDS")]
    pub liveness_timeout: f64,
    /// Keep each frame's ground truth in DIR and read it from there on the
    /// next run of the same world (same program, world and agents): the
    /// fusion server then skips simulating every sensor again to score a
    /// frame (and, with a fallback, its detections on the ego's points are
    /// kept there too). The report is the same with or without; `v2x sweep` passes
    /// one to every run (`--sim-cache`, default its output directory).
    #[arg(long, value_name = "DIR")]
    pub truth_cache: Option<PathBuf>,
    /// Keep every agent's sensor captures (points, images, calibration) in
    /// DIR and read them from there on the next run of the same world: the
    /// agents then skip simulating their sensors again. What they publish
    /// is the same with or without; `v2x sweep` passes one to every run
    /// (about 0.6 MB per agent and frame with one camera, lz4). Virtual
    /// time only.
    #[arg(long, value_name = "DIR")]
    pub capture_cache: Option<PathBuf>,
    /// Keep what every agent's model stage makes of its captures (a learned
    /// arch's level-0 BEV map and the camera features the receiver needs,
    /// before selection and codec; late fusion's boxes) in DIR, keyed by
    /// the weights and the capture, and read it from there on the next run:
    /// the agents then skip the model's encoder. What they
    /// publish is the same with or without; `v2x sweep` passes one to
    /// every run (about 1 MB per agent and frame for dair_like's ptp, lz4).
    /// Virtual time only.
    #[arg(long, value_name = "DIR")]
    pub feature_cache: Option<PathBuf>,
    /// Output directory for report.json and friends.
    #[arg(long)]
    pub out: PathBuf,
}

impl RunArgs {
    /// The arguments of a plain virtual-time run of `scenario` with `overrides` into `out`.
    pub fn new(scenario: PathBuf, overrides: Vec<String>, transport: String, out: PathBuf) -> RunArgs {
        RunArgs {
            scenario,
            overrides,
            transport,
            time: TimeMode::Virtual,
            sensors: None,
            source: Source::Sim,
            record: false,
            kill_agent: None,
            listen: None,
            connect: Vec::new(),
            agent_launcher: None,
            insecure_zenoh: false,
            observer: None,
            verbose: false,
            liveness_timeout: 5.0,
            truth_cache: None,
            capture_cache: None,
            feature_cache: None,
            out,
        }
    }
}

/// What a finished run tells its caller.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    pub report_path: PathBuf,
    pub report: RunReport,
    /// Where compute time went (in report.json for realtime runs, run.json always).
    pub compute: ComputeBlock,
    /// Every file the run wrote, in the order the summary lists them.
    pub written: Vec<PathBuf>,
    pub agents_down: usize,
    pub interrupted: bool,
    /// The process that stopped the run early (its report still written).
    pub fault: Option<drive::Fault>,
}

/// Parses `--kill-agent NAME:FRAME` against the scenario's agents.
fn kill_spec(spec: &str, scenario: &sim::Scenario) -> Result<(usize, u64)> {
    let (name, frame) = spec
        .rsplit_once(':')
        .with_context(|| format!("--kill-agent {spec}: expected NAME:FRAME"))?;
    let idx = scenario
        .agent_index(name)
        .with_context(|| format!("--kill-agent {spec}: no agent named {name}"))?;
    let frame: u64 = frame
        .parse()
        .with_context(|| format!("--kill-agent {spec}: bad frame"))?;
    Ok((idx, frame))
}

/// A run id no other run on this machine has (time and process id).
fn new_run_id() -> u64 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_nanos() as u64;
    t ^ ((std::process::id() as u64) << 32)
}

/// The scenario a run of `path` with `sets` uses, as its report.json
/// records it: loaded, validated, and the detector's and the fallback's
/// weights resolved (the processes read them from it).
pub fn resolved_scenario(path: &std::path::Path, sets: &[String]) -> Result<sim::Scenario> {
    let mut scenario = sim::scenario::load(path, sets)?;
    perception::zoo::resolve_scenario_weights(&mut scenario, &perception::zoo::family(path));
    Ok(scenario)
}

/// The options that change how stale data is fused, against the
/// staleness a run of `mode` uses (`scenario` as `run` resolves it: in
/// realtime `max_staleness_ms` is set by then): asking for what a run that
/// fuses no stale data cannot do is an error, before any process starts.
pub fn check_stale_options(scenario: &sim::Scenario, mode: TimeMode) -> Result<()> {
    let m = &scenario.model;
    let staleness = match mode {
        TimeMode::Realtime => m.realtime_staleness_ms(1e3 / scenario.world.frame_rate_hz),
        TimeMode::Virtual => m.staleness_ms(),
    };
    if staleness > 0.0 {
        return Ok(());
    }
    if m.box_extrapolation == Some(true) {
        bail!(
            "model.box_extrapolation = true: applies to stale boxes, and this {} run fuses none: set model.max_staleness_ms > 0",
            mode.name()
        );
    }
    if m.stale_pose_compensation == Some(false) {
        bail!(
            "model.stale_pose_compensation = false: applies to stale data, and this {} run fuses none: set model.max_staleness_ms > 0",
            mode.name()
        );
    }
    Ok(())
}

/// When a run's agents simulate their sensors: `--sensors` where given
/// (ahead only in realtime), else ahead in realtime and inline in virtual time.
fn sensor_timing(mode: TimeMode, asked: Option<SensorTiming>) -> Result<SensorTiming> {
    match (mode, asked) {
        (TimeMode::Virtual, Some(SensorTiming::Ahead)) => bail!(
            "--sensors ahead: realtime only (in virtual time the clock waits for the sensors, so when \
             they are simulated changes nothing)"
        ),
        (_, Some(t)) => Ok(t),
        (TimeMode::Realtime, None) => Ok(SensorTiming::Ahead),
        (TimeMode::Virtual, None) => Ok(SensorTiming::Inline),
    }
}

/// Runs the scenario; `progress` hears of every frame.
pub fn run(args: &RunArgs, interrupted: Arc<AtomicBool>, progress: &mut Progress) -> Result<RunOutcome> {
    let transport = transport::TransportKind::parse(&args.transport).map_err(anyhow::Error::msg)?;
    let mode = args.time;
    if mode == TimeMode::Realtime && args.capture_cache.is_some() {
        bail!(
            "--capture-cache: virtual time only (a capture read back instead of simulated shortens the agents' \
             frames, which changes what a realtime run skips)"
        );
    }
    if mode == TimeMode::Realtime && args.feature_cache.is_some() {
        bail!(
            "--feature-cache: virtual time only (features read back instead of encoded shorten the agents' \
             frames, which changes what a realtime run skips)"
        );
    }
    let sensors = sensor_timing(mode, args.sensors)?;
    let mut scenario = resolved_scenario(&args.scenario, &args.overrides)?;
    if mode == TimeMode::Realtime {
        // Written into the run's scenario.toml, so report.json says what was fused.
        let period_ms = 1e3 / scenario.world.frame_rate_hz;
        scenario.model.max_staleness_ms = Some(scenario.model.realtime_staleness_ms(period_ms));
    }
    check_stale_options(&scenario, mode)?;
    let kill = args
        .kill_agent
        .as_deref()
        .map(|k| kill_spec(k, &scenario))
        .transpose()?;
    // The fusion server loads the detector; check its weights here so a bad
    // file is one clear error before any process starts.
    fusion_server::detection::FrameDetector::new(&scenario)?;
    // The agents load the same file; what can fail only for them is the
    // learned codec on a model without one (an autoencoder link, or
    // `model.auto_codecs` naming it), checked here once.
    let auto_latent = scenario.model.auto_codecs.contains(&wire::CodecId::Autoencoder);
    if let Some(a) = (0..scenario.agents.len())
        .find(|&a| agent::encoder::link_autoencodes(&scenario, a) || (auto_latent && !scenario.agents[a].ego))
    {
        agent::encoder::AgentEncoder::load(&scenario, a)?;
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
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create output directory", args.out.display()))?;
    let resolved = args.out.join("scenario.toml");
    std::fs::write(&resolved, toml::to_string_pretty(&scenario)?)
        .with_context(|| format!("{}: cannot write", resolved.display()))?;
    let run_id = new_run_id();
    if !(args.liveness_timeout > 0.0 && args.liveness_timeout <= 3600.0) {
        anyhow::bail!(
            "--liveness-timeout {}: must be more than 0 and at most 3600 seconds",
            args.liveness_timeout
        );
    }
    let liveness = Duration::from_secs_f64(args.liveness_timeout);
    let secret = wire::auth::RunSecret::generate()?;
    let tls = match (transport.is_zenoh(), args.insecure_zenoh) {
        (true, false) => Some(transport::tls::RunCa::generate(run_id)?),
        _ => None,
    };
    if args.observer.is_some() && tls.is_none() {
        anyhow::bail!("--observer needs --transport zenoh or zenoh-shm without --insecure-zenoh");
    }
    // Shared-memory leftovers of crashed runs go first.
    transport::remove_shm_leftovers("v2x-run")?;
    if transport.uses_shm()
        && let Some(free) = crate::topology::shm_available_bytes()
    {
        crate::topology::check_shm(crate::topology::shm_needed_bytes(&scenario, run_id), free)
            .map_err(anyhow::Error::msg)?;
    }
    let threads = spawn::process_threads(
        scenario.compute.threads_per_process,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        scenario.agents.len(),
        mode == TimeMode::Realtime,
    );
    let user_set = |v: &str| std::env::var_os(v).is_some();
    let threads_env = spawn::thread_env(threads.agent, user_set);
    let fusion_threads_env = spawn::thread_env(threads.fusion, user_set);
    let started = Instant::now();
    let mut procs = Processes::spawn(&SpawnPlan {
        scenario: &scenario,
        resolved: &resolved,
        run_id,
        secret: &secret,
        tls: tls.as_ref(),
        observer: args.observer.as_deref(),
        transport,
        time: mode,
        sensors,
        source: &args.source.to_string(),
        record: args.record.then(|| args.out.join("payloads")),
        listen: args.listen.as_deref(),
        connect: &args.connect,
        launcher: &launcher,
        logs: &args.out.join("logs"),
        threads_env: &threads_env,
        fusion_threads_env: &fusion_threads_env,
        truth_cache: args.truth_cache.as_deref(),
        capture_cache: args.capture_cache.as_deref(),
        feature_cache: args.feature_cache.as_deref(),
    })?;
    for p in std::iter::once(&mut procs.fusion)
        .chain(std::iter::once(&mut procs.channel))
        .chain(procs.agents.iter_mut())
    {
        p.liveness = liveness;
    }
    let settle = if transport.is_zenoh() {
        ZENOH_SETTLE
    } else {
        Duration::ZERO
    };
    let processes = std::iter::once(&procs.fusion)
        .chain(std::iter::once(&procs.channel))
        .chain(procs.agents.iter())
        .map(|p| (p.name.clone(), p.child.id()))
        .collect();
    let sampler = resources::Sampler::start(processes);
    let result = drive::drive(&scenario, mode, kill, settle, &mut procs, &interrupted, progress);
    let resources = sampler.finish();
    // Whatever happened, every child is stopped before we return.
    let statuses = procs.close_all();
    // What killed (or exited) children left in shared memory goes too.
    transport::remove_shm_leftovers("v2x-run")?;
    let driven = result?;
    let compute = ComputeBlock::of_run(&scenario, sensors, &driven.agent_times, &driven.fusion_report);
    let report = RunReport::new(
        &driven.fusion_report,
        RunFacts {
            frames_ticked: driven.frames_ticked,
            transport: transport.name().to_string(),
            time_mode: mode,
            agents_down: driven
                .down
                .iter()
                .map(|(i, f, status)| AgentDown {
                    agent: scenario.agents[*i].name.clone(),
                    from_frame: *f,
                    reason: "sender down".into(),
                    status: status.clone(),
                })
                .collect(),
            interrupted: driven.interrupted,
            scenario: scenario.clone(),
            compute: compute.clone(),
            channel_rejected: {
                let mut all = driven.channel_rejected.clone();
                all.merge(&driven.agents_rejected);
                all
            },
            transport_access: match (transport.is_zenoh(), tls.is_some()) {
                (false, _) => "iceoryx2 shared memory of the run's user only (services 0600)".into(),
                (true, true) => "zenoh over mutual TLS, certificate authority of the run's own".into(),
                (true, false) => "zenoh without TLS (--insecure-zenoh): any peer can connect and read".into(),
            },
            error: driven.fault.as_ref().map(|f| fusion_server::report::ErrorBlock {
                process: f.process.clone(),
                message: f.message.clone(),
            }),
        },
    );
    let written = output::write(
        &args.out,
        &scenario,
        &report,
        &driven,
        &output::RunInfo {
            compute: compute.clone(),
            run_id,
            wall_time_s: started.elapsed().as_secs_f64(),
            threads: (!threads_env.is_empty()).then_some(threads),
            statuses,
            resources,
        },
    )?;
    Ok(RunOutcome {
        report_path: args.out.join("report.json"),
        report,
        compute,
        written,
        agents_down: driven.down.len(),
        interrupted: driven.interrupted,
        fault: driven.fault.clone(),
    })
}
