//! `v2x`: the command-line entry point. Parses arguments and hands over to
//! `v2x::commands`.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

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
enum BenchWhat {
    /// Cross-process publish -> receive latency by payload size (iceoryx2, zenoh, memcpy).
    Transport(v2x::commands::bench::TransportBenchArgs),
    /// The keyed BLAKE3 MAC of a message against the xxh3 checksum it replaced, and memcpy.
    Mac(v2x::commands::bench::MacBenchArgs),
    /// The channel emulator's own cost per 8 MB message (codec none and lz4).
    Emulator(v2x::commands::bench::EmulatorBenchArgs),
    /// The cpu detector's cost per frame and per training step (and the upsampling choice).
    Detector(v2x::commands::bench_detector::DetectorBenchArgs),
    /// RG-Attn vs naive cross-attention, and per-frame latency of every learned arch.
    Archs(v2x::commands::bench_archs::ArchsBenchArgs),
    /// Throughput and ratio of every codec chain on real BEV tensors and points.
    Codec(v2x::commands::bench::CodecBenchArgs),
    /// One model's inference or training step repeated for a sampling profiler.
    Profile(v2x::commands::bench_profile::ProfileBenchArgs),
    /// candle's matmul peak and the backbone's 3x3 convolutions, in one run.
    Kernels(v2x::commands::bench_profile::KernelsBenchArgs),
}

#[derive(Subcommand)]
enum DatasetWhat {
    /// Generate frames of a scenario into a dataset cache for training / validation.
    Build(v2x::commands::train::BuildArgs),
}

#[derive(Subcommand)]
enum Command {
    /// Dataset caches for training and validation.
    Dataset {
        #[command(subcommand)]
        what: DatasetWhat,
    },
    /// Train a detector; writes the weights, a checkpoint, a log and a model card.
    Train(v2x::commands::train::TrainArgs),
    /// Budget experiment: one `v2x run` per (variant, grid value); sweep.json, sweep.md, sweep_ap50.png, sweep_ap50_bytes.png.
    Sweep(v2x::commands::sweep::SweepArgs),
    /// The paper's tables and figures on a family's val split: tables.md, results.json, fig5/fig6 PNGs.
    Tables(v2x::commands::tables::TablesArgs),
    /// Refresh a document's generated blocks (docs/results.md) from the command outputs they name; `--check` only compares.
    Docs(v2x::commands::docs::DocsArgs),
    /// Evaluate a trained detector on a scenario's frames: report.json, detections.json, bev_*.png.
    Eval(v2x::commands::eval::EvalArgs),
    /// Benchmarks of the harness itself (figures in docs/benchmarks.md).
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Receiving side of `v2x bench transport` (spawned by it).
    #[command(hide = true)]
    BenchPeer(v2x::commands::bench::PeerArgs),
    /// Simulate frames of a scenario: camera PNGs, a BEV PNG and gt.json per frame.
    Sim(v2x::commands::sim::SimArgs),
    /// Run a scenario as separate processes: agents -> channel emulator -> fusion server.
    Run(v2x::commands::run::RunArgs),
    /// Structured hostile messages through authentication, the emulator and the fusion server's decoding.
    Fuzz(v2x::commands::fuzz::FuzzArgs),
}

fn main() -> ExitCode {
    perception::allocator::keep_freed_memory();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", describe(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes joined by ": ", leaving out a cause that the
/// message before it already ends with (library errors such as "{file}:
/// cannot read: {source}" quote their source themselves; `{:#}` would
/// print it twice).
fn describe(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let part = cause.to_string();
        if !part.is_empty() && text.ends_with(&part) {
            continue;
        }
        if !text.is_empty() {
            text.push_str(": ");
        }
        text.push_str(&part);
    }
    text
}

/// Exit status of a run that completed with agents down.
const EXIT_AGENTS_DOWN: u8 = 3;
/// Exit status of a run stopped by Ctrl-C (report still written).
const EXIT_INTERRUPTED: u8 = 130;

fn write_json(out: &Option<PathBuf>, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    println!("{text}");
    if let Some(p) = out {
        std::fs::write(p, &text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    Ok(())
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Dataset {
            what: DatasetWhat::Build(args),
        } => {
            let ds = v2x::commands::train::build(&args)?;
            println!(
                "{}: {} samples from {} worlds",
                args.out.display(),
                ds.len(),
                ds.meta.seeds.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Tables(args) => {
            let out = (args.out.clone()).unwrap_or_else(|| v2x::commands::tables::default_out(&args.scenario));
            v2x::commands::tables::tables(&args)?;
            println!("{}", std::fs::read_to_string(out.join("tables.md"))?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Docs(args) => {
            let outcome = v2x::commands::docs::docs(&args)?;
            for difference in &outcome.differences {
                println!("{difference}");
            }
            let n = outcome.differences.len();
            if args.check {
                println!("{n} differ from their sources, {} match", outcome.unchanged);
                return Ok(if n == 0 { ExitCode::SUCCESS } else { ExitCode::FAILURE });
            }
            println!("{n} refreshed, {} already matched", outcome.unchanged);
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval(args) => {
            let report = v2x::commands::eval::eval(&args)?;
            // `ap.ci95`: the intervals over the resampled worlds.
            println!("{}", serde_json::to_string_pretty(&report["ap"])?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Fuzz(args) => {
            v2x::commands::fuzz::fuzz(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Train(args) => {
            v2x::commands::train::train(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Transport(args),
        } => {
            write_json(&args.out, &v2x::commands::bench::transport(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Mac(args),
        } => {
            write_json(&args.out, &v2x::commands::bench::mac(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Emulator(args),
        } => {
            write_json(&args.out, &v2x::commands::bench::emulator(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Archs(args),
        } => {
            write_json(&args.out, &v2x::commands::bench_archs::archs(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Detector(args),
        } => {
            write_json(&args.out, &v2x::commands::bench_detector::detector(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Codec(args),
        } => {
            write_json(&args.out, &v2x::commands::bench::codec(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Profile(args),
        } => {
            write_json(&args.out, &v2x::commands::bench_profile::profile(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Kernels(args),
        } => {
            write_json(&args.out, &v2x::commands::bench_profile::kernels(&args)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::BenchPeer(args) => {
            v2x::commands::bench::peer(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Sim(args) => {
            v2x::commands::sim::run(&args, |s| println!("{s}"))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Sweep(args) => {
            let interrupted = Arc::new(AtomicBool::new(false));
            let flag = interrupted.clone();
            ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))?;
            v2x::commands::sweep::sweep(&args, interrupted, |line| eprintln!("{line}"))?;
            println!("sweep: {}", args.out.join("sweep.md").display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Run(args) => {
            let interrupted = Arc::new(AtomicBool::new(false));
            let flag = interrupted.clone();
            ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))?;
            let mut console = v2x::commands::run::console::Console::new(args.verbose);
            let outcome = v2x::commands::run::run(&args, interrupted, &mut |e| console.on_event(e));
            console.finish();
            let outcome = outcome?;
            print!("{}", v2x::commands::run::console::summary(&outcome));
            Ok(if let Some(f) = &outcome.fault {
                eprintln!(
                    "error: {} stopped the run: {}; the report covers the frames run until then",
                    f.process, f.message
                );
                ExitCode::FAILURE
            } else if outcome.interrupted {
                eprintln!("interrupted: the report covers the frames run so far");
                ExitCode::from(EXIT_INTERRUPTED)
            } else if outcome.agents_down > 0 {
                eprintln!(
                    "{} agent(s) went down during the run; see agents_down in the report",
                    outcome.agents_down
                );
                ExitCode::from(EXIT_AGENTS_DOWN)
            } else {
                ExitCode::SUCCESS
            })
        }
    }
}
