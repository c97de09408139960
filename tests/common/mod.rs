//! Helpers shared by the CLI and multi-process tests.
#![allow(dead_code)]

use serde_json::Value;
use std::path::Path;
use std::process::{Command, Output};

/// Runs the `v2x` binary from the repository root.
pub fn v2x(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_v2x"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("v2x runs")
}

/// The shipped dair_like scenario.
pub const DAIR: &str = "scenarios/dair_like.toml";

/// Overrides that turn off the shipped scenarios' main-job settings (a
/// cooperative detector, its single-agent fallback, an int8 + lz4 link), so
/// a test of the harness itself runs raw links and no detector.
pub const HARNESS_ONLY: [&str; 6] = [
    "--set",
    "model.detector=none",
    "--set",
    "model.fallback=none",
    "--set",
    "channel.default.codec=[]",
];

/// `v2x run` of the shipped dair_like scenario with [`HARNESS_ONLY`], then `args`.
pub fn run_dair(args: &[&str]) -> Output {
    let mut all = vec!["run", DAIR];
    all.extend(HARNESS_ONLY);
    all.extend(args);
    v2x(&all)
}

/// Parses a JSON file, naming it when it is missing.
pub fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failed run's stderr, then the last lines of each child's log in
/// `out/logs` (zenoh's own warnings among them), for the failure message.
pub fn stderr_and_logs(o: &Output, out: &Path) -> String {
    let mut text = stderr(o);
    let Ok(dir) = std::fs::read_dir(out.join("logs")) else {
        return text;
    };
    let mut logs: Vec<_> = dir.flatten().map(|e| e.path()).collect();
    logs.sort();
    for log in logs {
        let body = std::fs::read_to_string(&log).unwrap_or_default();
        let lines: Vec<&str> = body.lines().collect();
        text += &format!("\n--- {} (last 40 lines) ---\n", log.display());
        text += &lines[lines.len().saturating_sub(40)..].join("\n");
    }
    text
}

/// `v2x eval` of `arch` on `frames` (A..B) of dair_like without pictures,
/// plus `extra` arguments; asserts success and returns its report.json.
pub fn eval_dair(out: &Path, arch: &str, frames: &str, extra: &[&str]) -> Value {
    let mut args = vec![
        "eval",
        "--arch",
        arch,
        "--scenario",
        "scenarios/dair_like.toml",
        "--frames",
        frames,
        "--pictures",
        "0",
    ];
    args.extend(extra);
    args.extend(["--out", out.to_str().unwrap()]);
    let o = v2x(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    json(&out.join("report.json"))
}
