//! What a finished run writes into its directory: `report.json` (the typed
//! [`RunReport`]), `frames.json` (every assembled frame), `outcomes.json`
//! (every message's fate), `detections.json` (per-frame detections and
//! ground truth, with a detector) and `run.json` (run id, wall time,
//! shared memory, exit statuses).

use super::drive::Driven;
use anyhow::{Context, Result};
use fusion_server::report::{RunReport, to_sorted_json};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Facts about the run itself, for run.json.
pub struct RunInfo {
    pub run_id: u64,
    pub wall_time_s: f64,
    /// (process, exit status).
    pub statuses: Vec<(String, String)>,
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("{}: cannot write", path.display()))
}

/// Writes every output file into `out`; returns their paths, report first.
pub fn write(
    out: &Path,
    _scenario: &sim::Scenario,
    report: &RunReport,
    driven: &Driven,
    info: &RunInfo,
) -> Result<Vec<PathBuf>> {
    let fusion = &driven.fusion_report;
    let mut written = Vec::new();
    let mut put = |name: &str, bytes: Vec<u8>| -> Result<()> {
        let path = out.join(name);
        write_file(&path, &bytes)?;
        written.push(path);
        Ok(())
    };
    put("report.json", to_sorted_json(report)?)?;
    put("frames.json", to_sorted_json(&fusion.frames)?)?;
    put("outcomes.json", to_sorted_json(&fusion.outcomes)?)?;
    if let Some(d) = &fusion.detection {
        put("detections.json", to_sorted_json(&d.frames)?)?;
    }
    let run_info = json!({
        "run_id": format!("{:016x}", info.run_id),
        "wall_time_s": info.wall_time_s,
        "shm_reserved_bytes": driven.shm_bytes,
        "channel_peak_rss_bytes": driven.channel_peak_rss,
        "exit_status": info.statuses.iter().map(|(n, s)| json!({"process": n, "status": s})).collect::<Vec<_>>(),
    });
    put("run.json", serde_json::to_vec_pretty(&run_info)?)?;
    Ok(written)
}
