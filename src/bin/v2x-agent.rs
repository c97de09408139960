//! `v2x-agent`: one vehicle or roadside unit. Spawned by `v2x run`.

use agent::recording::Source;
use clap::Parser;
use v2x::processes::agent::{AgentConfig, run};
use v2x::processes::shell::{ProcessArgs, main_with};

#[derive(Parser)]
#[command(name = "v2x-agent", about = "One agent process of a v2x run (spawned by `v2x run`)")]
struct Cli {
    #[command(flatten)]
    common: ProcessArgs,
    /// Index of this agent in the scenario.
    #[arg(long)]
    agent: usize,
    /// `sim` (sense the world) or `replay:DIR` (publish recorded payloads).
    #[arg(long, default_value = "sim")]
    source: Source,
    /// Record every published message under this directory.
    #[arg(long)]
    record: Option<std::path::PathBuf>,
    /// Directory of sensor captures per world, agent and frame, shared by
    /// the runs of a sweep (simulated once instead of once per run).
    #[arg(long, value_name = "DIR")]
    capture_cache: Option<std::path::PathBuf>,
    /// Directory of the learned model's agent features per world, weights
    /// and capture, shared by the runs of a sweep (encoded once instead of
    /// once per run).
    #[arg(long, value_name = "DIR")]
    feature_cache: Option<std::path::PathBuf>,
    /// When to simulate the sensors: inline (at each capture) or ahead
    /// (every frame before readiness, held in memory; realtime).
    #[arg(long, default_value = "inline", value_name = "WHEN")]
    sensors: fusion_server::report::SensorTiming,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(&cli.common, |scenario, keys, commands, output| {
        if cli.agent >= scenario.agents.len() {
            return Err(format!(
                "--agent {}: the scenario has {} agents",
                cli.agent,
                scenario.agents.len()
            ));
        }
        let cfg = AgentConfig {
            scenario: scenario.clone(),
            agent: cli.agent,
            run_id: cli.common.run_id,
            source: cli.source.clone(),
            record: cli.record.clone(),
            capture_cache: cli.capture_cache.clone(),
            feature_cache: cli.feature_cache.clone(),
            sensors: cli.sensors,
        };
        run(&cfg, &cli.common, keys, commands, output).map_err(|e| e.to_string())
    })
}
