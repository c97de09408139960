//! Every fault leaves a report: a process killed or stopped mid-run, and
//! the run still writes report.json with the ledger of every frame it ran
//! and an `error` block (or, for an agent, handles it as down).

mod common;
use common::{HARNESS_ONLY, json};
use serde_json::Value;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// Starts a harness-only dair_like run of `frames` frames into `out`, sends
/// `signal` to its child `bin` (with `--agent 1` for an agent) after
/// `after`, and returns the run's exit code and report.
fn run_and_signal(out: &Path, frames: u64, extra: &[&str], bin: &str, signal: &str, after: Duration) -> (i32, Value) {
    let mut run = Command::new(env!("CARGO_BIN_EXE_v2x"))
        .args(["run", common::DAIR])
        .args(HARNESS_ONLY)
        .args([
            "--set",
            &format!("world.frames={frames}"),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(extra)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(after);
    let pattern = format!("{bin} --scenario {}.*", out.join("scenario.toml").display());
    let pattern = if bin == "v2x-agent" {
        format!("{pattern}--agent 1")
    } else {
        pattern
    };
    let sent = Command::new("pkill").args([signal, "-f", &pattern]).status().unwrap();
    assert!(sent.success(), "no {bin} child to signal (the run ended too soon?)");
    let status = run.wait().unwrap();
    (status.code().unwrap_or(-1), json(&out.join("report.json")))
}

fn assert_every_ran_frame_accounted(r: &Value) {
    let frames = r["frames"].as_u64().unwrap();
    assert!(frames > 0, "some frames ran");
    assert_eq!(r["ledger"]["total"].as_u64().unwrap(), 2 * frames, "{}", r["ledger"]);
}

#[test]
fn the_channel_killed_mid_run_leaves_a_report_with_every_frame_it_ran() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("channel");
    let (code, r) = run_and_signal(&out, 100_000, &[], "v2x-channel", "-KILL", Duration::from_millis(2500));
    assert_eq!(code, 1);
    assert_eq!(r["error"]["process"], "v2x-channel", "{}", r["error"]);
    assert_every_ran_frame_accounted(&r);
    // The fusion server was alive: it assembled exactly the frames that ran.
    assert_eq!(r["frames_assembled"], r["frames"]);
    assert_eq!(
        json(&out.join("frames.json")).as_array().unwrap().len() as u64,
        r["frames"].as_u64().unwrap()
    );
}

#[test]
fn the_fusion_server_killed_mid_run_leaves_the_channels_ledger() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("fusion");
    let (code, r) = run_and_signal(&out, 100_000, &[], "v2x-fusion", "-KILL", Duration::from_millis(2500));
    assert_eq!(code, 1);
    assert_eq!(r["error"]["process"], "v2x-fusion");
    assert!(
        r["error"]["message"].as_str().unwrap().contains("SIGKILL"),
        "{}",
        r["error"]
    );
    // Its ledger died with it: the channel's fates stand in.
    assert_every_ran_frame_accounted(&r);
    assert_eq!(r["frames_assembled"], 0);
}

#[test]
fn a_stopped_agent_is_handled_as_down_after_the_liveness_timeout() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("stopped");
    let (code, r) = run_and_signal(
        &out,
        1_500,
        &["--liveness-timeout", "1"],
        "v2x-agent",
        "-STOP",
        Duration::from_millis(1500),
    );
    assert_eq!(code, 3, "agents down, run completed");
    assert!(r.get("error").is_none());
    assert_eq!(r["frames"], 1_500);
    assert_every_ran_frame_accounted(&r);
    let down = &r["agents_down"][0];
    assert_eq!(down["agent"], "rsu");
    assert!(down["status"].as_str().unwrap().contains("no sign of life"), "{down}");
    let from = down["from_frame"].as_u64().unwrap();
    assert_eq!(r["ledger"]["per_link"]["rsu"]["lost"].as_u64().unwrap(), 1_500 - from);
}
