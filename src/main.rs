//! `v2x`: the command-line entry point. Parses arguments and hands over to
//! `v2x::commands`.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "v2x",
    version,
    about = "Multi-agent cooperative perception under emulated V2X links"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate frames of a scenario: camera PNGs, a BEV PNG and gt.json per frame.
    Sim {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Override a scenario field, e.g. --set world.seed=7 --set agents[1].lidar.beams=64.
        #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
        overrides: Vec<String>,
        /// Frames to simulate, A..B with B excluded (default: all of world.frames).
        #[arg(long)]
        frames: Option<String>,
        /// Output directory; frame f goes to DIR/frame_{f:06}/.
        #[arg(long)]
        out: PathBuf,
        /// Half the side of the BEV picture, metres.
        #[arg(long, default_value_t = 60.0)]
        bev_range: f64,
        /// Also write 16-bit depth PNGs (millimetres).
        #[arg(long)]
        depth: bool,
        /// Worker threads (default: available cores).
        #[arg(long)]
        threads: Option<usize>,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sim {
            scenario,
            overrides,
            frames,
            out,
            bev_range,
            depth,
            threads,
        } => {
            if !(bev_range > 0.0 && bev_range <= 500.0) {
                anyhow::bail!("--bev-range {bev_range}: must be > 0 and <= 500 metres");
            }
            let args = v2x::commands::sim::SimArgs {
                scenario: &scenario,
                overrides: &overrides,
                frames: frames.as_deref(),
                out: &out,
                options: sim::export::ExportOptions {
                    bev_half_extent_m: bev_range,
                    depth,
                },
                threads: threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
            };
            v2x::commands::sim::run(&args, |s| println!("{s}"))?;
            Ok(())
        }
    }
}
