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

/// Parses a JSON file, naming it when it is missing.
pub fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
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
