//! `v2x sim`: simulate frames of a scenario and write what the sensors see.

use crate::frame_range::parse_frames;
use anyhow::{Context, Result};
use sim::Simulator;
use sim::export::{ExportOptions, FrameSummary, export_frame};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;

/// Arguments of `v2x sim`.
#[derive(Debug, Clone, clap::Args)]
pub struct SimArgs {
    /// Scenario file (TOML).
    pub scenario: PathBuf,
    /// Override a scenario field, e.g. --set world.seed=7 --set agents[1].lidar.beams=64.
    #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
    pub overrides: Vec<String>,
    /// Frames to simulate, A..B with B excluded (default: all of world.frames).
    #[arg(long)]
    pub frames: Option<String>,
    /// Output directory; frame f goes to DIR/frame_{f:06}/.
    #[arg(long)]
    pub out: PathBuf,
    /// Half the side of the BEV picture, metres.
    #[arg(long, default_value_t = 60.0)]
    pub bev_range: f64,
    /// Also write 16-bit depth PNGs (millimetres).
    #[arg(long)]
    pub depth: bool,
    /// Worker threads (default: available cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Runs the command, printing one summary line per frame in frame order.
pub fn run(args: &SimArgs, mut print: impl FnMut(&FrameSummary)) -> Result<Vec<FrameSummary>> {
    if !(args.bev_range > 0.0 && args.bev_range <= 500.0) {
        anyhow::bail!("--bev-range {}: must be > 0 and <= 500 metres", args.bev_range);
    }
    let options = ExportOptions {
        bev_half_extent_m: args.bev_range,
        depth: args.depth,
    };
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let scenario = sim::scenario::load(&args.scenario, &args.overrides)?;
    let range = match args.frames.as_deref() {
        Some(text) => parse_frames(text, scenario.world.frames).map_err(anyhow::Error::msg)?,
        None => 0..scenario.world.frames,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create output directory", args.out.display()))?;
    let resolved = toml::to_string_pretty(&scenario).context("serialising the resolved scenario")?;
    std::fs::write(args.out.join("scenario.toml"), resolved)
        .with_context(|| format!("{}: cannot write scenario.toml", args.out.display()))?;
    let simulator = Simulator::new(&scenario);
    let next = AtomicU64::new(range.start);
    let (tx, rx) = mpsc::channel();
    let mut summaries = Vec::new();
    std::thread::scope(|s| -> Result<()> {
        for _ in 0..threads.max(1) {
            let tx = tx.clone();
            let (simulator, next, end) = (&simulator, &next, range.end);
            s.spawn(move || {
                loop {
                    let f = next.fetch_add(1, Ordering::Relaxed);
                    if f >= end || tx.send((f, export_frame(simulator, f, &args.out, &options))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        // Print in frame order even though workers finish out of order.
        let mut pending = BTreeMap::new();
        let mut want = range.start;
        for (f, result) in rx {
            pending.insert(f, result);
            while let Some(r) = pending.remove(&want) {
                let summary = r?;
                print(&summary);
                summaries.push(summary);
                want += 1;
            }
        }
        Ok(())
    })?;
    Ok(summaries)
}
