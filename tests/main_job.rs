//! The README's main job as shipped: `v2x run scenarios/dair_like.toml` runs
//! ptp over the int8 + lz4 link with the single-agent fallback, prints the
//! summary and writes the report and the BEV picture.

mod common;
use common::{DAIR, json, stderr, v2x};

#[test]
fn the_shipped_scenario_fuses_with_ptp_and_summarises_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("main");
    let o = v2x(&["run", DAIR, "--set", "world.frames=3", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = json(&out.join("report.json"));
    let d = &r["detection"];
    assert_eq!(d["arch"], "ptp");
    // The quantised map fits the 27 Mb/s link: every RSU message arrives and no frame falls back.
    assert_eq!(r["ledger"]["per_link"]["rsu"]["delivered"], 3);
    assert_eq!(d["fallback_frames"], 0);
    let per_frame = r["bytes_on_air"]["per_frame"].as_f64().unwrap();
    assert!(
        (50_000.0..200_000.0).contains(&per_frame),
        "int8 + lz4 map: {per_frame} bytes"
    );
    // The ego alone is scored on the same frames and ground truth.
    let alone = &d["ego_alone"];
    assert_eq!(alone["frames"], 3);
    assert_eq!(alone["num_gt"], d["ap"]["num_gt"]);
    let summary = String::from_utf8_lossy(&o.stdout);
    let ap50 = |v: &serde_json::Value| format!("AP50 {:.3}", v["ap50"].as_f64().unwrap());
    let lines: Vec<&str> = summary.lines().collect();
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("ptp ") && l.contains(&ap50(&d["ap"]))),
        "{summary}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("ego alone") && l.contains(&ap50(alone))),
        "{summary}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("link rsu") && l.contains("3 delivered, 0 late")),
        "{summary}"
    );
    // One picture, named in the summary with its legend.
    let pictures: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    assert_eq!(pictures.len(), 1, "{pictures:?}");
    assert!(std::fs::metadata(&pictures[0]).unwrap().len() > 1000);
    let name = pictures[0].file_name().unwrap().to_str().unwrap();
    assert!(name.starts_with("bev_frame_00000"), "{name}");
    assert!(
        summary.contains(name) && summary.contains("green ground truth, blue the ego alone, red ptp"),
        "{summary}"
    );
}
