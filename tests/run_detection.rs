//! `v2x run` with a detector at the fusion server: AP computed from what
//! actually crossed the channel, equal to the single-process `v2x eval` when
//! the link is clean, and reduced to the ego alone when the link carries
//! nothing.

mod common;
use common::{eval_dair, json, run_dair, stderr, v2x};

fn run(out: &std::path::Path, detector: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["run", common::DAIR];
    args.extend(common::HARNESS_ONLY);
    args.extend(["--set", "world.frames=4", "--set", r#"model.share=["raw_points"]"#]);
    let d = format!("model.detector={detector}");
    args.extend(["--set", &d]);
    args.extend(extra);
    args.extend(["--out", out.to_str().unwrap()]);
    let o = v2x(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    json(&out.join("report.json"))
}

#[test]
fn fusion_server_detects_on_received_points_and_scores_them() {
    let tmp = tempfile::tempdir().unwrap();
    let single = run(&tmp.path().join("single"), "single_lidar", &[]);
    let early = run(&tmp.path().join("early"), "early", &[]);
    for r in [&single, &early] {
        let ap = &r["detection"]["ap"];
        assert!(ap["ap50"].as_f64().unwrap() > 0.3, "{ap}");
        assert_eq!(ap["frames"], 4);
    }
    assert_eq!(early["detection"]["arch"], "early");
    // The single-process evaluation of the same frames gives the same AP.
    let e = eval_dair(&tmp.path().join("eval"), "single_lidar", "0..4", &[]);
    assert_eq!(e["ap"]["ap50"], single["detection"]["ap"]["ap50"]);
    assert_eq!(e["ap"]["num_gt"], single["detection"]["ap"]["num_gt"]);
    let dets = json(&tmp.path().join("early/detections.json"));
    assert_eq!(dets.as_array().unwrap().len(), 4);
    // At the default 27 Mb/s the RSU's ~0.5 MB clouds miss the 100 ms deadline, so
    // they are not fused: early fusion's weights run on the ego's cloud alone,
    // exactly the single-process evaluation of the ego-only mix.
    assert_eq!(early["ledger"]["per_link"]["rsu"]["late"], 4);
    let mut early_alone =
        eval_dair(&tmp.path().join("eval_early_alone"), "early", "0..4", &["--mix", "L"])["ap"].clone();
    // A run scores one world and carries no interval; the eval's is the AP itself.
    early_alone.as_object_mut().unwrap().remove("ci95");
    assert_eq!(early["detection"]["ap"], early_alone);
    // A fast link delivers them in time: early fusion then sees the RSU's
    // points and matches the single-process early evaluation.
    let fast = run(
        &tmp.path().join("fast"),
        "early",
        &["--set", "channel.default.rate_mbps=2000"],
    );
    assert_eq!(fast["ledger"]["per_link"]["rsu"]["delivered"], 4);
    let e = eval_dair(&tmp.path().join("eval_early"), "early", "0..4", &[]);
    let (a, b) = (
        e["ap"]["ap50"].as_f64().unwrap(),
        fast["detection"]["ap"]["ap50"].as_f64().unwrap(),
    );
    assert!((a - b).abs() < 0.02, "eval {a} vs run {b}");
    assert_ne!(
        fast["detection"]["ap"], single["detection"]["ap"],
        "the RSU's points changed the result"
    );

    // A link that loses everything: early fusion runs on the ego's own points;
    // with model.fallback on the single-agent weights, so it scores exactly
    // what single_lidar does.
    let lose_all = r#"channel.links.rsu.loss={ kind = "bernoulli", p = 1.0 }"#;
    let cut = run(&tmp.path().join("cut"), "early", &["--set", lose_all]);
    assert_eq!(cut["ledger"]["per_link"]["rsu"]["lost"], 4);
    assert_eq!(cut["detection"]["ap"], early_alone);
    let cut = run(
        &tmp.path().join("cut_fallback"),
        "early",
        &["--set", lose_all, "--set", r#"model.fallback="single_lidar""#],
    );
    assert_eq!(cut["detection"]["fallback_frames"], 4);
    assert_eq!(cut["detection"]["ap"]["ap50"], single["detection"]["ap"]["ap50"]);
}

#[test]
fn a_detector_without_points_to_run_on_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let o = run_dair(&[
        "--set",
        r#"model.share=["lidar_bev"]"#,
        "--set",
        "model.detector=early",
        "--out",
        tmp.path().to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(err.contains("model.detector") && err.contains("raw_points"), "{err}");
    let o = run_dair(&[
        "--set",
        r#"model.share=["raw_points"]"#,
        "--set",
        "model.detector=early",
        "--set",
        r#"model.weights="models/missing.safetensors""#,
        "--set",
        "world.frames=2",
        "--out",
        tmp.path().to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("missing.safetensors"), "{}", stderr(&o));
}

/// `v2x eval --seeds`: each world evaluated as `world.seed`, pooled, with
/// intervals from resampling the worlds; one world alone gives what a
/// plain `--set world.seed` evaluation gives.
#[test]
fn eval_over_several_worlds_pools_them_with_an_interval() {
    let tmp = tempfile::tempdir().unwrap();
    let pooled = eval_dair(
        &tmp.path().join("pooled"),
        "single_lidar",
        "0..2",
        &["--seeds", "7001,7002"],
    );
    assert_eq!(pooled["seeds"], serde_json::json!([7001, 7002]));
    assert_eq!(pooled["ap"]["frames"], 4);
    let ci = &pooled["ap"]["ci95"];
    assert_eq!((ci["worlds"].as_u64(), ci["resamples"].as_u64()), (Some(2), Some(1000)));
    for t in ["ap30", "ap50", "ap70"] {
        let (lo, hi) = (ci[t]["lo"].as_f64().unwrap(), ci[t]["hi"].as_f64().unwrap());
        let ap = pooled["ap"][t].as_f64().unwrap();
        assert!(lo <= ap && ap <= hi, "{t}: {ci}");
    }
    assert!(
        ci["ap50"]["lo"].as_f64() < ci["ap50"]["hi"].as_f64(),
        "two worlds spread: {ci}"
    );
    let alone = eval_dair(
        &tmp.path().join("alone"),
        "single_lidar",
        "0..2",
        &["--set", "world.seed=7002"],
    );
    assert_eq!(pooled["per_world"][1]["seed"], 7002);
    // One world: the same AP, and an interval that is the AP itself.
    let mut alone_ap = alone["ap"].clone();
    let one = alone_ap.as_object_mut().unwrap().remove("ci95").unwrap();
    assert_eq!(pooled["per_world"][1]["ap"], alone_ap);
    assert_eq!(one["worlds"], 1);
    assert_eq!(one["ap50"]["lo"], alone["ap"]["ap50"]);
    assert_eq!(one["ap50"]["hi"], alone["ap"]["ap50"]);
    let seeds: Vec<u64> = json(&tmp.path().join("pooled/detections.json"))
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds.len(), 4);
    assert!(seeds.iter().filter(|&&s| s == seeds[0]).count() == 2 && seeds[0] != seeds[3]);
}
