//! `v2x sim`: simulate frames of a scenario and write what the sensors see.

use crate::frame_range::parse_frames;
use anyhow::{Context, Result};
use sim::Simulator;
use sim::export::{ExportOptions, FrameSummary, export_frame};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;

/// Arguments of `v2x sim`.
#[derive(Debug, Clone)]
pub struct SimArgs<'a> {
    pub scenario: &'a Path,
    pub overrides: &'a [String],
    pub frames: Option<&'a str>,
    pub out: &'a Path,
    pub options: ExportOptions,
    /// Worker threads (frames are independent).
    pub threads: usize,
}

/// Runs the command, printing one summary line per frame in frame order.
pub fn run(args: &SimArgs, mut print: impl FnMut(&FrameSummary)) -> Result<Vec<FrameSummary>> {
    let scenario = sim::scenario::load(args.scenario, args.overrides)?;
    let range = match args.frames {
        Some(text) => parse_frames(text, scenario.world.frames).map_err(anyhow::Error::msg)?,
        None => 0..scenario.world.frames,
    };
    std::fs::create_dir_all(args.out)
        .with_context(|| format!("{}: cannot create output directory", args.out.display()))?;
    let resolved = toml::to_string_pretty(&scenario).context("serialising the resolved scenario")?;
    std::fs::write(args.out.join("scenario.toml"), resolved)
        .with_context(|| format!("{}: cannot write scenario.toml", args.out.display()))?;
    let simulator = Simulator::new(&scenario);
    let next = AtomicU64::new(range.start);
    let (tx, rx) = mpsc::channel();
    let mut summaries = Vec::new();
    std::thread::scope(|s| -> Result<()> {
        for _ in 0..args.threads.max(1) {
            let tx = tx.clone();
            let (simulator, next, end) = (&simulator, &next, range.end);
            s.spawn(move || {
                loop {
                    let f = next.fetch_add(1, Ordering::Relaxed);
                    if f >= end
                        || tx
                            .send((f, export_frame(simulator, f, args.out, &args.options)))
                            .is_err()
                    {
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
