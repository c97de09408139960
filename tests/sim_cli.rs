//! `v2x sim` end to end: files written, determinism, and the exact error
//! messages and exit status for bad scenarios and overrides.

mod common;
use common::{stderr, v2x};
use std::path::{Path, PathBuf};

/// Writes a broken copy of dair_like.toml and returns its path.
fn broken_scenario(dir: &Path, from: &str, to: &str) -> PathBuf {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/dair_like.toml")).unwrap();
    assert!(text.contains(from), "fixture text {from:?} not in dair_like.toml");
    let path = dir.join("x.toml");
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    path
}

#[test]
fn sim_writes_pictures_and_ground_truth_deterministically() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let out = tmp.path().join(name);
        let o = v2x(&[
            "sim",
            "scenarios/dair_like.toml",
            "--frames",
            "3..5",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let stdout = String::from_utf8(o.stdout).unwrap();
        let lines: Vec<&str> = stdout.lines().collect();
        assert_eq!(lines.len(), 2, "one summary line per frame: {stdout}");
        assert!(
            lines[0].starts_with("frame     3:") && lines[1].starts_with("frame     4:"),
            "{stdout}"
        );
        out
    };
    let a = run("a");
    for f in ["bev.png", "vehicle_front.png", "rsu_front.png", "gt.json"] {
        let p = a.join("frame_000003").join(f);
        assert!(
            std::fs::metadata(&p).map(|m| m.len() > 100).unwrap_or(false),
            "{} missing",
            p.display()
        );
    }
    let gt: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("frame_000004/gt.json")).unwrap()).unwrap();
    assert_eq!(gt["frame"], 4);
    assert_eq!(gt["time_us"], 400_000);
    assert!(gt["objects"].as_array().unwrap().iter().any(|o| o["evaluable"] == true));
    assert!(gt["boxes_by_agent"]["rsu"].as_array().unwrap().len() > 10);
    let b = run("b");
    for f in ["gt.json", "bev.png", "vehicle_front.png"] {
        let (x, y) = (a.join("frame_000004").join(f), b.join("frame_000004").join(f));
        assert_eq!(
            std::fs::read(x).unwrap(),
            std::fs::read(y).unwrap(),
            "{f} differs between runs"
        );
    }
    assert!(a.join("scenario.toml").exists(), "resolved scenario is saved");
}

#[test]
fn unknown_key_is_an_error_naming_file_and_field() {
    let tmp = tempfile::tempdir().unwrap();
    let file = broken_scenario(tmp.path(), "frames = 100", "frames = 100\nframez = 3");
    let o = v2x(&[
        "sim",
        file.to_str().unwrap(),
        "--frames",
        "0..1",
        "--out",
        tmp.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.starts_with(&format!(
            "error: {}: world.framez: unknown field `framez`, expected one of",
            file.display()
        )),
        "{err}"
    );
    assert!(!tmp.path().join("o").exists(), "nothing written for a bad scenario");
}

#[test]
fn out_of_range_value_is_an_error_with_the_rule() {
    let tmp = tempfile::tempdir().unwrap();
    let file = broken_scenario(tmp.path(), "beams = 64", "beams = 0");
    let o = v2x(&[
        "sim",
        file.to_str().unwrap(),
        "--out",
        tmp.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o).trim(),
        format!("error: {}: agents[1].lidar.beams = 0: must be 1..=512", file.display())
    );
}

#[test]
fn bad_set_arguments_are_errors() {
    let out = tempfile::tempdir().unwrap();
    let out = out.path().to_str().unwrap();
    let cases = [
        (
            "agents[1].lidar.beams=0",
            "error: scenarios/dair_like.toml: agents[1].lidar.beams = 0: must be 1..=512 (set by --set)",
        ),
        (
            "agents[7].lane=1",
            "error: --set agents[7].lane=1: agents[7]: index out of range (agents has 2 entries)",
        ),
        ("world.seed", "error: --set world.seed: expected key.path=value"),
        (
            "world.layout=moon",
            "error: scenarios/dair_like.toml: world.layout: unknown variant `moon`, expected one of `intersection`, `straight`, `grid_town` (set by --set)",
        ),
    ];
    for (set, expected) in cases {
        let o = v2x(&[
            "sim",
            "scenarios/dair_like.toml",
            "--set",
            set,
            "--frames",
            "0..1",
            "--out",
            out,
        ]);
        assert_eq!(o.status.code(), Some(1), "--set {set}");
        assert_eq!(stderr(&o).trim(), expected);
    }
    let o = v2x(&["sim", "scenarios/dair_like.toml", "--frames", "0..500", "--out", out]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--frames 0..500: beyond the scenario's world.frames = 100"),
        "{}",
        stderr(&o)
    );
    let o = v2x(&["sim", "scenarios/missing.toml", "--out", out]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).starts_with("error: scenarios/missing.toml: cannot read:"),
        "{}",
        stderr(&o)
    );
    // The reason once, not once per level of the error chain.
    let text = stderr(&o);
    assert_eq!(text.matches("No such file or directory").count(), 1, "{text}");
}

#[test]
fn set_overrides_reach_the_world() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o");
    let o = v2x(&[
        "sim",
        "scenarios/dair_like.toml",
        "--set",
        "world.seed=77",
        "--set",
        "world.frames=2",
        "--set",
        "agents[0].cameras[0].width=64",
        "--set",
        "agents[0].cameras[0].height=48",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        String::from_utf8_lossy(&o.stdout).lines().count(),
        2,
        "world.frames=2 gives two frames"
    );
    let gt: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("frame_000000/gt.json")).unwrap()).unwrap();
    assert_eq!(gt["seed"], 77);
    let png = std::fs::read(out.join("frame_000000/vehicle_front.png")).unwrap();
    // IHDR width and height, big-endian at bytes 16..24.
    assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 64);
    assert_eq!(u32::from_be_bytes(png[20..24].try_into().unwrap()), 48);
}

#[test]
fn an_endless_or_huge_scenario_file_is_a_clear_error_not_a_memory_blowup() {
    let tmp = tempfile::tempdir().unwrap();
    let o = v2x(&["sim", "/dev/zero", "--out", tmp.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("/dev/zero: cannot read: larger than the 4 MiB such a file may be"),
        "{}",
        stderr(&o)
    );
}
