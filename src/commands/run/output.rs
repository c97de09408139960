//! What a finished run writes into its directory: `report.json` (the typed
//! [`RunReport`]), `frames.json` (every assembled frame), `outcomes.json`
//! (every message's fate), `detections.json` (per-frame detections and
//! ground truth, with a detector; `ego_alone.json` the same for the
//! single-agent fallback on the ego's own points), `bev_frame_NNNNNN.png` (the picture of
//! the frame where cooperation gained most: ground truth, the fused
//! detections and the ego alone) and `run.json` (run id, wall time, shared
//! memory, exit statuses, where compute time went).

use super::drive::Driven;
use anyhow::{Context, Result};
use fusion_server::report::{DetectionReport, RunReport, to_sorted_json};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Facts about the run itself, for run.json.
pub struct RunInfo {
    /// Where compute time went (wall-clock measurements).
    pub compute: fusion_server::compute::ComputeBlock,
    pub run_id: u64,
    pub wall_time_s: f64,
    /// CPU threads the processes computed with (`spawn::process_threads`);
    /// `None` where the caller's environment set them (`spawn::thread_env`).
    pub threads: Option<super::spawn::ProcessThreads>,
    /// (process, exit status).
    pub statuses: Vec<(String, String)>,
    /// Resident memory and open descriptors of each process, once a second.
    pub resources: Vec<super::resources::ProcessResources>,
}

/// True positives at IoU 0.5 of one frame's detections.
fn true_positives(d: &perception::eval::FrameDetections) -> usize {
    perception::ap::match_frame(&d.detections, &d.gt, 0.5)
        .scored
        .iter()
        .filter(|x| x.1)
        .count()
}

/// The index of the frame to draw: where the fused detections found the
/// most true positives (IoU 0.5) beyond the ego alone, or, without an
/// ego-alone run, the most true positives; the earliest such frame.
fn picture_frame(d: &DetectionReport) -> Option<usize> {
    let gain = |i: usize| {
        let alone = d.ego_alone_frames.get(i).map_or(0, true_positives) as i64;
        true_positives(&d.frames[i]) as i64 - alone
    };
    (0..d.frames.len()).rev().max_by_key(|&i| gain(i))
}

/// Draws frame index `f`: the points every LiDAR agent saw, moved into the
/// ego frame (regenerated from the scenario, as the fusion server's ground
/// truth is), the ground truth, the ego alone (blue) and the fused
/// detections (red).
fn draw_frame(scenario: &sim::Scenario, d: &DetectionReport, f: usize, path: &Path) -> Result<()> {
    use crate::commands::bev_picture::{COMPARISON_COLOUR, DETECTION_COLOUR, Layer, draw};
    let cfg = perception::config::ModelConfig::by_name(scenario.model.profile.name())
        .context("the scenario's model profile has no configuration")?;
    let fd = &d.frames[f];
    let sample = perception::sample::capture_sample(&sim::Simulator::new(scenario), fd.frame, false);
    let points = perception::coop::merged_points(&sample);
    let mut layers = Vec::new();
    if let Some(alone) = d.ego_alone_frames.get(f) {
        layers.push(Layer {
            detections: &alone.detections,
            colour: COMPARISON_COLOUR,
        });
    }
    layers.push(Layer {
        detections: &fd.detections,
        colour: DETECTION_COLOUR,
    });
    draw(&cfg.grid, &points, &fd.gt, &layers, path)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("{}: cannot write", path.display()))
}

/// Writes every output file into `out`; returns their paths, report first.
/// report.json is written last, whole or not at all (a temporary file
/// renamed), so a directory holding it holds a finished run's files
/// (`v2x sweep --reuse` relies on it); files an earlier run there wrote
/// and this one does not (detections without a detector, the ego alone
/// without a fallback) are removed.
pub fn write(
    out: &Path,
    scenario: &sim::Scenario,
    report: &RunReport,
    driven: &Driven,
    info: &RunInfo,
) -> Result<Vec<PathBuf>> {
    let fusion = &driven.fusion_report;
    let mut written = Vec::new();
    let put = |written: &mut Vec<PathBuf>, name: &str, bytes: Vec<u8>| -> Result<()> {
        let path = out.join(name);
        write_file(&path, &bytes)?;
        written.push(path);
        Ok(())
    };
    let stale = |name: &str| -> Result<()> {
        match std::fs::remove_file(out.join(name)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(e).with_context(|| format!("{}: cannot remove", out.join(name).display()))
            }
            _ => Ok(()),
        }
    };
    // A run that stops here leaves no report.json: not a finished run.
    stale("report.json")?;
    put(&mut written, "frames.json", to_sorted_json(&fusion.frames)?)?;
    put(&mut written, "outcomes.json", to_sorted_json(&fusion.outcomes)?)?;
    if fusion.detection.is_none() {
        stale("detections.json")?;
        stale("ego_alone.json")?;
    }
    if let Some(d) = &fusion.detection {
        put(&mut written, "detections.json", to_sorted_json(&d.frames)?)?;
        if d.ego_alone_frames.is_empty() {
            stale("ego_alone.json")?;
        } else {
            // The fallback on the ego's own points, every frame: what the
            // detector is compared against (`v2x sweep --seeds` pairs them).
            put(&mut written, "ego_alone.json", to_sorted_json(&d.ego_alone_frames)?)?;
        }
        if let Some(f) = picture_frame(d) {
            let path = out.join(format!("bev_frame_{:06}.png", d.frames[f].frame));
            draw_frame(scenario, d, f, &path)?;
            written.push(path);
        }
    }
    let run_info = json!({
        "run_id": format!("{:016x}", info.run_id),
        "wall_time_s": info.wall_time_s,
        "threads_per_process": info.threads.map(|t| t.agent),
        "fusion_threads": info.threads.map(|t| t.fusion),
        "shm_reserved_bytes": driven.shm_bytes,
        "channel_peak_rss_bytes": driven.channel_peak_rss,
        "compute": info.compute,
        "exit_status": info.statuses.iter().map(|(n, s)| json!({"process": n, "status": s})).collect::<Vec<_>>(),
        "resources": info.resources,
    });
    put(&mut written, "run.json", serde_json::to_vec_pretty(&run_info)?)?;
    let report_path = out.join("report.json");
    let partial = out.join("report.json.partial");
    write_file(&partial, &to_sorted_json(report)?)?;
    std::fs::rename(&partial, &report_path).with_context(|| format!("{}: cannot write", report_path.display()))?;
    written.insert(0, report_path);
    Ok(written)
}
