//! What every spawned process shares: its command-line arguments, the
//! queue its commands arrive on, and how it reports a fatal error to the
//! orchestrator.

use clap::Args;
use std::path::PathBuf;
use std::sync::mpsc;
use wire::auth::Keys;
use wire::control::{Command, Event, read_line, send_line};

/// The orchestrator's commands, read from the process's stdin by a thread
/// of their own so a loop can look at what is waiting without blocking (a
/// realtime loop takes the newest frame, and the channel keeps receiving).
pub struct CommandQueue {
    rx: mpsc::Receiver<std::io::Result<Command>>,
}

impl CommandQueue {
    /// Reads `input` line by line on a new thread until it ends or fails.
    pub fn spawn<R: std::io::BufRead + Send + 'static>(mut input: R) -> CommandQueue {
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            loop {
                let line = read_line::<Command, _>(&mut input);
                let end = !matches!(line, Ok(Some(_)));
                if let Some(item) = line.transpose()
                    && tx.send(item).is_err()
                {
                    return;
                }
                if end {
                    return;
                }
            }
        });
        CommandQueue { rx }
    }

    /// The next command, waiting for it; `None` once the input has ended.
    pub fn recv(&self) -> std::io::Result<Option<Command>> {
        self.rx.recv().ok().transpose()
    }

    /// What is waiting within `timeout`: a command, nothing yet, or the end of input.
    pub fn wait(&self, timeout: std::time::Duration) -> std::io::Result<Waiting> {
        match self.rx.recv_timeout(timeout) {
            Ok(line) => Ok(Waiting::Command(line?)),
            Err(mpsc::RecvTimeoutError::Timeout) => Ok(Waiting::Nothing),
            Err(mpsc::RecvTimeoutError::Disconnected) => Ok(Waiting::Ended),
        }
    }

    /// The next command if one is waiting (`None` when none is, or the input
    /// has ended: the next [`CommandQueue::recv`] tells which).
    pub fn try_recv(&self) -> std::io::Result<Option<Command>> {
        Ok(match self.poll()? {
            Waiting::Command(c) => Some(c),
            Waiting::Nothing | Waiting::Ended => None,
        })
    }

    /// What is waiting, without blocking: a command, nothing yet, or the end of input.
    pub fn poll(&self) -> std::io::Result<Waiting> {
        match self.rx.try_recv() {
            Ok(line) => Ok(Waiting::Command(line?)),
            Err(mpsc::TryRecvError::Empty) => Ok(Waiting::Nothing),
            Err(mpsc::TryRecvError::Disconnected) => Ok(Waiting::Ended),
        }
    }
}

/// What [`CommandQueue::poll`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum Waiting {
    Command(Command),
    Nothing,
    Ended,
}

/// Arguments every process takes from `v2x run`.
#[derive(Debug, Clone, Args)]
pub struct ProcessArgs {
    /// The resolved scenario the orchestrator wrote.
    #[arg(long)]
    pub scenario: PathBuf,
    /// Run id (hex), namespacing every topic of this run.
    #[arg(long, value_parser = parse_hex)]
    pub run_id: u64,
    /// Transport backend: iceoryx2, zenoh or zenoh-shm.
    #[arg(long, default_value = "iceoryx2")]
    pub transport: String,
    /// zenoh: endpoints to listen on (e.g. tcp/0.0.0.0:7447).
    #[arg(long)]
    pub listen: Vec<String>,
    /// zenoh: endpoints to connect to.
    #[arg(long)]
    pub connect: Vec<String>,
    /// virtual (ticked by the orchestrator) or realtime (on the wall clock;
    /// the models are warmed up before readiness).
    #[arg(long, default_value = "virtual")]
    pub time: fusion_server::report::TimeMode,
}

impl ProcessArgs {
    /// Opens the transport these arguments name; zenoh over TLS with the
    /// credentials the run sent over stdin, when it sent some.
    pub fn node(&self, name: &str, keys: &Keys) -> Result<transport::Node, String> {
        let kind = transport::TransportKind::parse(&self.transport)?;
        let endpoints = transport::zenoh_peer::Endpoints {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            tls: keys.tls.clone(),
        };
        transport::Node::open(kind, name, &endpoints).map_err(|e| e.to_string())
    }
}

fn parse_hex(s: &str) -> Result<u64, String> {
    u64::from_str_radix(s, 16).map_err(|e| format!("run id {s:?}: {e}"))
}

/// The run's keys, which the orchestrator sends as the first command (the
/// secret never travels on the command line or in the environment).
pub fn receive_keys(commands: &CommandQueue) -> Result<Keys, String> {
    match commands.recv().map_err(|e| e.to_string())? {
        Some(Command::Keys { keys }) => Ok(keys),
        Some(other) => Err(format!("expected the run's keys as the first command, got {other:?}")),
        None => Err("the control pipe closed before the run's keys came".into()),
    }
}

/// Library log lines (zenoh's refused handshakes, closed transports) go
/// to stderr, the process's log file: stdout carries the control events
/// alone. `RUST_LOG` picks the level (warnings by default).
fn init_log() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .try_init();
}

/// Loads the scenario, checks the transport and takes the run's keys, then
/// runs `body` on the commands of stdin and stdout. A failure is reported
/// as a `failed` event and on stderr, with exit status 1.
pub fn main_with(
    args: &ProcessArgs,
    body: impl FnOnce(&sim::Scenario, &Keys, &CommandQueue, &mut dyn std::io::Write) -> Result<(), String>,
) -> std::process::ExitCode {
    perception::allocator::keep_freed_memory();
    init_log();
    let commands = CommandQueue::spawn(std::io::BufReader::new(std::io::stdin()));
    let mut output = std::io::stdout();
    // Alive while the process runs (a line at a time, so it never splits an event).
    std::thread::spawn(|| {
        while send_line(&mut std::io::stdout(), &Event::Alive).is_ok() {
            std::thread::sleep(wire::control::HEARTBEAT);
        }
    });
    let result = (|| -> Result<(), String> {
        transport::TransportKind::parse(&args.transport)?;
        let scenario = sim::scenario::load(&args.scenario, &[]).map_err(|e| e.to_string())?;
        let keys = receive_keys(&commands)?;
        body(&scenario, &keys, &commands, &mut output)
    })();
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(message) => {
            let _ = send_line(
                &mut output,
                &Event::Failed {
                    message: message.clone(),
                },
            );
            eprintln!("error: {message}");
            std::process::ExitCode::FAILURE
        }
    }
}
