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
    Transport {
        /// Messages per size (large sizes use at most 100).
        #[arg(long, default_value_t = 300)]
        count: usize,
        /// Write the figures as JSON here too.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The channel emulator's own cost per 8 MB message (codec none and lz4).
    Emulator {
        #[arg(long, default_value_t = 30)]
        reps: usize,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The cpu detector's cost per frame and per training step (and the upsampling choice).
    Detector {
        #[arg(long, default_value = "scenarios/dair_like.toml")]
        scenario: PathBuf,
        #[arg(long, default_value_t = 10)]
        frames: u64,
        /// Trained weights (default: freshly initialised; cost does not depend on the values).
        #[arg(long)]
        weights: Option<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// RG-Attn vs naive cross-attention, and per-frame latency of every learned arch.
    Archs {
        #[arg(long, default_value = "scenarios/dair_like.toml")]
        scenario: PathBuf,
        #[arg(long, default_value_t = 7)]
        reps: usize,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Throughput and ratio of every codec chain on real BEV tensors and points.
    Codec {
        #[arg(long, default_value = "scenarios/dair_like.toml")]
        scenario: PathBuf,
        #[arg(long, default_value_t = 10)]
        frames: u64,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum DatasetWhat {
    /// Generate frames of a scenario into a dataset cache for training / validation.
    Build {
        /// Scenario file (TOML); its world seed is the base the split's seeds are derived from.
        scenario: PathBuf,
        #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
        overrides: Vec<String>,
        /// train or val (disjoint worlds).
        #[arg(long)]
        split: String,
        /// Samples to build.
        #[arg(long)]
        frames: usize,
        /// Samples taken from each world (evenly spaced over its frames).
        #[arg(long, default_value_t = 10)]
        per_world: usize,
        /// Keep camera images and per-column labels (large).
        #[arg(long)]
        images: bool,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum Command {
    /// Dataset caches for training and validation.
    Dataset {
        #[command(subcommand)]
        what: DatasetWhat,
    },
    /// Train a detector; writes the weights, a checkpoint, a log and a model card.
    Train {
        /// Architecture: single_lidar, early (the single-agent detector on
        /// every agent's merged cloud), single_lc, pyramid_lidar, ptp,
        /// coscoco, prgaf.
        #[arg(long)]
        arch: String,
        /// Start weights: a single_lidar file (a cooperative arch takes its
        /// encoder and head; single_lidar and early fine-tune it) or a trained model of
        /// the same arch (fine-tuning, e.g. on another family); `none`: from
        /// scratch. Default for cooperative archs: the family's single_lidar,
        /// else models/single_lidar.safetensors.
        #[arg(long)]
        init: Option<String>,
        /// Cooperative archs and early: at most K agents per training sample (the ego
        /// plus partners drawn per step), for large fleets on small machines.
        #[arg(long)]
        max_agents: Option<usize>,
        /// Cooperative archs: softmax temperature of the pyramid fusion's
        /// agent weights (HEAL: 1.0, at most e / (e + n - 1) of a cell's
        /// weight for an agent that alone sees it).
        #[arg(long)]
        fusion_temperature: Option<f64>,
        /// RG-Attn positional encoding: none, learnable, depth_height.
        #[arg(long, default_value = "learnable")]
        pe: String,
        /// Train the learned channel codec at this ratio (2, 4, 8, 16, 32) on
        /// a trained model (--base), the model frozen.
        #[arg(long)]
        autoencoder: Option<usize>,
        /// The trained model the codec is added to (default models/<family>/<arch>.safetensors).
        #[arg(long)]
        base: Option<PathBuf>,
        /// Scenario whose family the data comes from.
        #[arg(long)]
        scenario: PathBuf,
        /// Model profile: cpu or paper.
        #[arg(long, default_value = "cpu")]
        profile: String,
        /// Optimizer steps (the shipped single_lidar used the default 2000).
        #[arg(long, default_value_t = 2000)]
        steps: u64,
        #[arg(long, default_value_t = 4)]
        batch: usize,
        #[arg(long, default_value_t = 2e-3)]
        lr: f64,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Resume from a checkpoint written by an earlier run (OUT with extension .ckpt.safetensors).
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Training dataset directory (default data/<family>/train, or train_img
        /// for camera archs; built when missing).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Validation dataset directory (default data/<family>/val, built when missing).
        #[arg(long)]
        val: Option<PathBuf>,
        /// Samples to build when the training set is missing.
        #[arg(long, default_value_t = 2000)]
        train_samples: usize,
        /// Validation samples (built when missing, and scored).
        #[arg(long, default_value_t = v2x::commands::train::DEFAULT_VAL_SAMPLES)]
        val_samples: usize,
        /// Validate every N steps.
        #[arg(long, default_value_t = 500)]
        val_every: u64,
        /// Output weights (.safetensors); the card goes beside it as .md.
        #[arg(long)]
        out: PathBuf,
    },
    /// Budget experiment: one `v2x run` per (variant, grid value); sweep.json, sweep.md, sweep_ap50.png.
    Sweep {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// The swept key and its values, e.g. channel.default.rate_mbps=2,6,27,100.
        #[arg(long, value_name = "KEY=V1,V2,...")]
        grid: String,
        /// A named set of overrides, `;`-separated, e.g. 'late:model.detector=late'
        /// (repeat for several; default one variant, the scenario as given).
        #[arg(long = "variant", value_name = "NAME:KEY=VALUE;...")]
        variants: Vec<String>,
        /// Override for every point.
        #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
        overrides: Vec<String>,
        /// Transport between the processes: iceoryx2, zenoh (network) or zenoh-shm.
        #[arg(long, default_value = "iceoryx2")]
        transport: String,
        /// Output directory (one run directory per point inside).
        #[arg(long)]
        out: PathBuf,
    },
    /// The paper's tables and figures on a family's val split: tables.md, results.json, fig5/fig6 PNGs.
    Tables {
        /// Scenario whose family's shipped weights and val split are used.
        #[arg(long)]
        scenario: PathBuf,
        /// Validation set with images (default data/<family>/val_img, built when missing).
        #[arg(long)]
        val: Option<PathBuf>,
        /// Validation frames used.
        #[arg(long, default_value_t = 100)]
        frames: usize,
        /// Pose-noise levels of Fig. 6, sigma_p (m) = sigma_r (deg).
        #[arg(long, value_delimiter = ',', default_value = "0,0.2,0.4,0.6")]
        noise: Vec<f64>,
        /// Use the shipped weights of this family (cross-family generalisation).
        #[arg(long)]
        models_from: Option<String>,
        /// Only these models, comma-separated (labels of Table 1).
        #[arg(long, value_delimiter = ',')]
        only: Option<Vec<String>>,
        /// Output directory (default out/tables/<family>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Evaluate a trained detector on a scenario's frames: report.json, detections.json, bev_*.png.
    Eval {
        #[arg(long)]
        arch: String,
        #[arg(long)]
        scenario: PathBuf,
        #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
        overrides: Vec<String>,
        /// Weight file (default models/<family>/<arch>.safetensors, family = the scenario's file stem).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Frames A..B with B excluded (default: all of world.frames).
        #[arg(long)]
        frames: Option<String>,
        /// BEV pictures to write.
        #[arg(long, default_value_t = 4)]
        pictures: usize,
        /// Sensor mix: the ego's modality, then every other agent's (LC, LC+L,
        /// LC+C, LC+LC, L+L, ...). Default: every agent with every sensor the arch uses.
        #[arg(long)]
        mix: Option<String>,
        /// Pose error of the other agents: sigma_p (m) = sigma_r (deg), Gaussian, seeded per frame.
        #[arg(long, default_value_t = 0.0)]
        pose_noise: f64,
        /// Diagnostic: drop every partner point outside that partner's own
        /// BEV grid before fusion, so early fusion covers only what a
        /// partner's feature map (intermediate) or detections (late) cover.
        #[arg(long)]
        crop_partners: bool,
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmarks of the harness itself (figures in docs/benchmarks.md).
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Receiving side of `v2x bench transport` (spawned by it).
    #[command(hide = true)]
    BenchPeer {
        #[arg(long)]
        transport: String,
        #[arg(long, value_parser = |s: &str| u64::from_str_radix(s, 16))]
        run_id: u64,
        #[arg(long)]
        size: usize,
        #[arg(long)]
        count: usize,
        #[arg(long)]
        listen: Option<String>,
    },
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
    /// Run a scenario as separate processes: agents -> channel emulator -> fusion server.
    Run {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Override a scenario field, e.g. --set channel.default.rate_mbps=6.
        #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
        overrides: Vec<String>,
        /// Transport between the processes: iceoryx2 (shared memory), zenoh (network) or zenoh-shm (zenoh with shared memory on one host).
        #[arg(long, default_value = "iceoryx2")]
        transport: String,
        /// virtual (frames ticked by the orchestrator, reproducible) or realtime.
        #[arg(long, default_value = "virtual")]
        time: String,
        /// Payload source of every agent: sim, or replay:DIR (recorded by --record).
        #[arg(long, default_value = "sim")]
        source: String,
        /// Record every agent's published messages under DIR/payloads.
        #[arg(long)]
        record: bool,
        /// Fault injection: kill agent NAME (SIGKILL) at frame F, as NAME:F.
        #[arg(long, value_name = "NAME:FRAME")]
        kill_agent: Option<String>,
        /// zenoh: endpoint the channel emulator listens on (e.g. tcp/0.0.0.0:7447), for agents elsewhere.
        #[arg(long)]
        listen: Option<String>,
        /// zenoh: extra endpoints every process connects to.
        #[arg(long)]
        connect: Vec<String>,
        /// zenoh: start every agent process through this command, e.g.
        /// "ssh host-b" or "ip netns exec host-b", so agents run on another
        /// host (they connect to --listen, which must be reachable from there).
        #[arg(long, value_name = "COMMAND")]
        agent_launcher: Option<String>,
        /// Output directory for report.json and friends.
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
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
            what:
                DatasetWhat::Build {
                    scenario,
                    overrides,
                    split,
                    frames,
                    per_world,
                    images,
                    out,
                },
        } => {
            let split = match split.as_str() {
                "train" => perception::dataset::Split::Train,
                "val" => perception::dataset::Split::Val,
                other => anyhow::bail!("--split {other}: must be train or val"),
            };
            let spec = perception::dataset::BuildSpec {
                split,
                samples: frames,
                per_world,
                images,
            };
            let ds = v2x::commands::train::build_dataset(&scenario, &overrides, &spec, &out)?;
            println!(
                "{}: {} samples from {} worlds",
                out.display(),
                ds.len(),
                ds.meta.seeds.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Tables {
            scenario,
            val,
            frames,
            noise,
            models_from,
            only,
            out,
        } => {
            let out = out.unwrap_or_else(|| v2x::commands::tables::default_out(&scenario));
            let args = v2x::commands::tables::TablesArgs {
                scenario,
                val,
                frames,
                noise,
                models_from,
                only,
                out: out.clone(),
            };
            v2x::commands::tables::tables(&args)?;
            println!("{}", std::fs::read_to_string(out.join("tables.md"))?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval {
            arch,
            scenario,
            overrides,
            weights,
            frames,
            pictures,
            mix,
            pose_noise,
            crop_partners,
            out,
        } => {
            let args = v2x::commands::eval::EvalArgs {
                mix,
                pose_noise,
                crop_partners,
                arch,
                scenario,
                overrides,
                weights,
                frames,
                pictures,
                out,
            };
            let report = v2x::commands::eval::eval(&args)?;
            println!("{}", serde_json::to_string_pretty(&report["ap"])?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Train {
            arch,
            init,
            max_agents,
            fusion_temperature,
            pe,
            autoencoder,
            base,
            scenario,
            profile,
            steps,
            batch,
            lr,
            seed,
            resume,
            data,
            val,
            train_samples,
            val_samples,
            val_every,
            out,
        } => {
            let init = v2x::commands::train::resolve_init(&arch, init.as_deref(), &scenario);
            let args = v2x::commands::train::TrainArgs {
                arch,
                init,
                max_agents,
                fusion_temperature,
                pe,
                autoencoder,
                base,
                scenario,
                profile,
                steps,
                batch,
                lr,
                seed,
                resume,
                data,
                val,
                train_samples,
                val_samples,
                val_every,
                out,
            };
            v2x::commands::train::train(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Transport { count, out },
        } => {
            write_json(&out, &v2x::commands::bench::transport(count)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Emulator { reps, out },
        } => {
            write_json(&out, &v2x::commands::bench::emulator(reps)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Archs { scenario, reps, out },
        } => {
            write_json(&out, &v2x::commands::bench_archs::archs(&scenario, reps)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what:
                BenchWhat::Detector {
                    scenario,
                    frames,
                    weights,
                    out,
                },
        } => {
            write_json(
                &out,
                &v2x::commands::bench_detector::detector(&scenario, frames, weights.as_deref())?,
            )?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            what: BenchWhat::Codec { scenario, frames, out },
        } => {
            write_json(&out, &v2x::commands::bench::codec(&scenario, frames)?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::BenchPeer {
            transport,
            run_id,
            size,
            count,
            listen,
        } => {
            v2x::commands::bench::peer(&transport, run_id, size, count, listen)?;
            Ok(ExitCode::SUCCESS)
        }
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
            Ok(ExitCode::SUCCESS)
        }
        Command::Sweep {
            scenario,
            grid,
            variants,
            overrides,
            transport,
            out,
        } => {
            let interrupted = Arc::new(AtomicBool::new(false));
            let flag = interrupted.clone();
            ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))?;
            let args = v2x::commands::sweep::SweepArgs {
                scenario,
                grid: v2x::commands::sweep::Grid::parse(&grid)?,
                variants: variants
                    .iter()
                    .map(|v| v2x::commands::sweep::Variant::parse(v))
                    .collect::<anyhow::Result<_>>()?,
                overrides,
                transport,
                out: out.clone(),
            };
            v2x::commands::sweep::sweep(&args, interrupted, v2x::commands::run::eprint_line)?;
            println!("sweep: {}", out.join("sweep.md").display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Run {
            scenario,
            overrides,
            transport,
            time,
            source,
            record,
            kill_agent,
            listen,
            connect,
            agent_launcher,
            out,
        } => {
            let interrupted = Arc::new(AtomicBool::new(false));
            let flag = interrupted.clone();
            ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))?;
            let args = v2x::commands::run::RunArgs {
                scenario,
                overrides,
                transport,
                time,
                out,
                source,
                record,
                kill_agent,
                listen,
                connect,
                agent_launcher,
            };
            let outcome = v2x::commands::run::run(&args, interrupted, v2x::commands::run::eprint_line)?;
            println!("report: {}", outcome.report_path.display());
            Ok(if outcome.interrupted {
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
