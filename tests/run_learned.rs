//! `v2x run` with the learned architectures and late fusion over the wire:
//! agents run their model stage (level-0 maps, camera features, boxes),
//! the channel carries the tensors (the learned autoencoder at the sender,
//! lossless stages in the emulator), the fusion server fuses what arrived.
//! On a clean, fast link the result equals the single-process `v2x eval`
//! of the same frames, bit for bit in AP.

mod common;
use common::{eval_dair, json, run_dair, stderr, v2x};

const FRAMES: &str = "3";

fn run(out: &std::path::Path, sets: &[&str]) -> serde_json::Value {
    let frames = format!("world.frames={FRAMES}");
    let mut args = vec!["run", common::DAIR];
    args.extend(common::HARNESS_ONLY);
    args.extend(["--set", &frames]);
    for s in sets {
        args.extend(["--set", s]);
    }
    args.extend(["--out", out.to_str().unwrap()]);
    let o = v2x(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    json(&out.join("report.json"))
}

fn eval(out: &std::path::Path, arch: &str, weights: Option<&str>) -> serde_json::Value {
    let frames = format!("0..{FRAMES}");
    let extra: Vec<&str> = weights.map(|w| vec!["--weights", w]).unwrap_or_default();
    eval_dair(out, arch, &frames, &extra)
}

#[test]
fn learned_archs_over_the_wire_score_what_the_single_process_eval_scores() {
    let tmp = tempfile::tempdir().unwrap();
    let fast = "channel.default.rate_mbps=2000";
    for arch in ["ptp", "coscoco", "late"] {
        let d = format!("model.detector={arch}");
        let r = run(&tmp.path().join(arch), &[&d, fast]);
        assert_eq!(r["detection"]["arch"], arch);
        assert_eq!(
            r["ledger"]["per_link"]["rsu"]["delivered"], 3,
            "{arch}: {}",
            r["ledger"]
        );
        assert_eq!(r["detection"]["undecodable"], serde_json::json!([]));
        let e = eval(&tmp.path().join(format!("eval_{arch}")), arch, None);
        assert_eq!(r["detection"]["ap"]["ap50"], e["ap"]["ap50"], "{arch}");
        assert_eq!(r["detection"]["ap"]["ap70"], e["ap"]["ap70"], "{arch}");
        assert_eq!(r["detection"]["ap"]["num_gt"], e["ap"]["num_gt"], "{arch}");
        // What crossed the channel: ptp's painted map, coscoco's map plus camera features, late's boxes.
        let msgs = json(&tmp.path().join(arch).join("outcomes.json"));
        let rsu_bytes: u64 = msgs
            .as_array()
            .unwrap()
            .iter()
            .filter(|o| o["sender"] == 1)
            .map(|o| o["bytes_on_air"].as_u64().unwrap())
            .sum();
        match arch {
            // [32, 64, 128] f32 = 1 MiB per frame.
            "ptp" => assert!(rsu_bytes > 3 * (1 << 20), "{rsu_bytes}"),
            "coscoco" => assert!(rsu_bytes > 3 * (1 << 20) + 3 * 4096, "{rsu_bytes}"),
            _ => assert!(rsu_bytes < 3 * 8192, "late sends boxes only: {rsu_bytes}"),
        }
    }
    // The learned autoencoder on the RSU's link (lz4 after it) at the default
    // 27 Mb/s: the latent makes the deadline the full map misses, and the AP is
    // that of the single-process eval of the same codec model.
    let ae = run(
        &tmp.path().join("ae"),
        &[
            "model.detector=ptp",
            r#"model.weights="models/dair_like/ptp_ae32.safetensors""#,
            r#"channel.links.rsu.codec=["autoencoder", "lz4"]"#,
        ],
    );
    assert_eq!(ae["ledger"]["per_link"]["rsu"]["delivered"], 3, "{}", ae["ledger"]);
    assert!(ae["bytes_on_air"]["per_link"]["rsu"].as_u64().unwrap() < 3 * 40_000);
    let e = eval(
        &tmp.path().join("eval_ae"),
        "ptp",
        Some("models/dair_like/ptp_ae32.safetensors"),
    );
    assert_eq!(ae["detection"]["ap"]["ap50"], e["ap"]["ap50"]);
    let plain = run(&tmp.path().join("plain"), &["model.detector=ptp"]);
    assert_eq!(
        plain["ledger"]["per_link"]["rsu"]["late"], 3,
        "1 MiB at 27 Mb/s misses 100 ms"
    );
}

#[test]
fn a_coop_detector_falls_back_to_the_single_agent_weights_when_no_partner_arrives() {
    let tmp = tempfile::tempdir().unwrap();
    // 1 MiB maps at the default 27 Mb/s miss the 100 ms deadline every frame.
    let r = run(
        &tmp.path().join("fb"),
        &["model.detector=ptp", r#"model.fallback="single_lidar""#],
    );
    assert_eq!(r["ledger"]["per_link"]["rsu"]["late"], 3, "{}", r["ledger"]);
    assert_eq!(r["detection"]["fallback_frames"], 3);
    // The ego's points travel over its local link only: nothing more on the air.
    assert_eq!(r["bytes_on_air"]["per_link"]["vehicle"], 0);
    let e = eval(&tmp.path().join("eval_single"), "single_lidar", None);
    assert_eq!(r["detection"]["ap"]["ap50"], e["ap"]["ap50"]);
    assert_eq!(r["detection"]["ap"]["ap70"], e["ap"]["ap70"]);
    // Where the maps arrive, the fallback stays out of the way.
    let fast = run(
        &tmp.path().join("fast"),
        &[
            "model.detector=ptp",
            r#"model.fallback="single_lidar""#,
            "channel.default.rate_mbps=2000",
        ],
    );
    assert_eq!(fast["detection"]["fallback_frames"], 0);
    // Early fusion likewise: 496 KB of raw points miss 100 ms at 27 Mb/s.
    let early = run(
        &tmp.path().join("early_fb"),
        &["model.detector=early", r#"model.fallback="single_lidar""#],
    );
    assert_eq!(early["detection"]["fallback_frames"], 3);
    assert_eq!(early["detection"]["ap"]["ap50"], e["ap"]["ap50"]);
    let o = run_dair(&[
        "--set",
        "model.detector=late",
        "--set",
        r#"model.fallback="single_lidar""#,
        "--out",
        tmp.path().join("bad").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("model.fallback"), "{}", stderr(&o));
}

#[test]
fn an_autoencoder_link_without_a_trained_codec_is_one_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let o = run_dair(&[
        "--set",
        "model.detector=ptp",
        "--set",
        r#"channel.links.rsu.codec=["autoencoder"]"#,
        "--set",
        "world.frames=2",
        "--out",
        tmp.path().to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("autoencoder") && err.contains("ptp.safetensors") && err.contains("no trained codec"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn a_confidence_selected_sparse_map_crosses_a_link_the_dense_one_misses() {
    let tmp = tempfile::tempdir().unwrap();
    // 1/64 of ptp's 64 x 128 level-0 cells: 128 cells of a 4-byte index and
    // 32 f32 values (no codec): 16 896 bytes a frame, with the 1 336-byte
    // header and the per-fragment framing on the air.
    let r = run(
        &tmp.path().join("sparse"),
        &[
            "model.detector=ptp",
            "model.select=confidence",
            "model.select_fraction=0.015625",
        ],
    );
    assert_eq!(r["ledger"]["per_link"]["rsu"]["delivered"], 3, "{}", r["ledger"]);
    assert_eq!(r["detection"]["undecodable"], serde_json::json!([]));
    let per_frame = r["bytes_on_air"]["per_link"]["rsu"].as_u64().unwrap() / 3;
    let least = 16_896 + wire::HEADER_BYTES as u64;
    assert!((least..least + 1_000).contains(&per_frame), "{per_frame} bytes a frame");
    let frames = json(&tmp.path().join("sparse").join("frames.json"));
    for f in frames.as_array().unwrap() {
        let rsu = &f["senders"][1];
        assert!(rsu["undecodable"].is_null(), "{rsu}");
        assert_eq!(rsu["bev_map"]["cells"], 128, "{rsu}");
        assert_eq!(rsu["bev_map"]["sparse"], true, "{rsu}");
    }
    assert!(r["detection"]["ap"]["ap50"].as_f64().unwrap() > 0.0);
}

/// ptp with `model.budget_bytes = "auto"` over a link that drops from 27
/// to 2 Mb/s at frame 3 and recovers at frame 6, with a 100 ms discard
/// timer: the frame-3 map, sized for 27 Mb/s, is cut off; from frame 4 the
/// reports size the maps to the slow link, from frame 7 to the fast one
/// again. Every message is accounted, and the run is reproducible.
#[test]
fn an_auto_budget_follows_a_stepped_link_reproducibly() {
    let tmp = tempfile::tempdir().unwrap();
    let sets = [
        "world.frames=8",
        "model.detector=ptp",
        "model.select=confidence",
        "model.budget_bytes=\"auto\"",
        "channel.default.discard_after_ms=100",
        "channel.default.schedule=[{from_frame=3, rate_mbps=2}, {from_frame=6, rate_mbps=27}]",
    ];
    let runs: Vec<_> = ["a", "b"]
        .iter()
        .map(|d| (run(&tmp.path().join(d), &sets), tmp.path().join(d)))
        .collect();
    let (r, dir) = &runs[0];
    let rsu = &r["ledger"]["per_link"]["rsu"];
    assert_eq!(
        (rsu["delivered"].as_u64(), rsu["dropped"].as_u64()),
        (Some(7), Some(1)),
        "{rsu}"
    );
    let outcomes = json(&dir.join("outcomes.json"));
    let rsu: Vec<&serde_json::Value> = outcomes
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["sender"] == 1)
        .collect();
    let bytes = |f: usize| rsu[f]["bytes_on_air"].as_u64().unwrap();
    assert!(
        rsu[3]["reason"]
            .as_str()
            .unwrap()
            .starts_with("discarded mid-transmission"),
        "{}",
        rsu[3]
    );
    // 2 Mb/s carries 25 000 bytes in a 100 ms deadline.
    for f in [4, 5] {
        assert!(bytes(f) < 25_000 && rsu[f]["fate"] == "delivered", "{}", rsu[f]);
    }
    assert!(bytes(2) > 4 * bytes(5) && bytes(7) > 4 * bytes(5), "{rsu:?}");
    for file in ["outcomes.json", "frames.json"] {
        assert_eq!(json(&runs[0].1.join(file)), json(&runs[1].1.join(file)), "{file}");
    }
    assert_eq!(runs[0].0["detection"]["ap"], runs[1].0["detection"]["ap"]);
}

/// ptp with the auto budget choosing the lossy stage itself
/// (`model.auto_codecs = ["f16", "int8"]`) on a link that steps from 1000
/// to 100 Mb/s at frame 3 and to 6 Mb/s at frame 5 (lz4 on the link): the
/// first, small budget buys the most cells as int8; 1000 Mb/s carries the
/// dense f32 map; 100 Mb/s (875 KB in 70 ms) no longer the 1.09 MB f32 map
/// but its f16 half; 6 Mb/s only selected cells, as int8. The receiver
/// decodes every form, and report.json counts them.
#[test]
fn an_auto_budget_with_auto_codecs_picks_the_lossy_stage_per_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("codecs");
    let r = run(
        &dir,
        &[
            "world.frames=8",
            "model.detector=ptp",
            "model.select=confidence",
            "model.budget_bytes=\"auto\"",
            r#"model.auto_codecs=["f16", "int8"]"#,
            r#"channel.default.codec=["lz4"]"#,
            "channel.default.rate_mbps=1000",
            "channel.default.discard_after_ms=100",
            "channel.default.schedule=[{from_frame=3, rate_mbps=100}, {from_frame=5, rate_mbps=6}]",
        ],
    );
    assert_eq!(r["detection"]["undecodable"], serde_json::json!([]));
    let frames = json(&dir.join("frames.json"));
    let form = |f: usize| {
        let m = &frames[f]["senders"][1]["bev_map"];
        (
            m["codecs"][0].as_str().unwrap_or("-").to_string(),
            m["sparse"].as_bool(),
        )
    };
    let (int8_sparse, f32_dense, f16_dense) = (
        ("int8".to_string(), Some(true)),
        ("lz4".to_string(), Some(false)),
        ("f16".to_string(), Some(false)),
    );
    assert_eq!(form(0), int8_sparse);
    assert_eq!((form(1), form(2)), (f32_dense.clone(), f32_dense));
    assert_eq!(form(4), f16_dense);
    assert_eq!((form(6), form(7)), (int8_sparse.clone(), int8_sparse));
    // More int8 cells than the first budget's 1/64 of the map at f32.
    let cells0 = frames[0]["senders"][1]["bev_map"]["cells"].as_u64().unwrap();
    assert!(cells0 > 8192 / 64, "{cells0}");
    let counts = &r["shared_maps"]["rsu"];
    let counted: u64 = counts.as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(
        counted,
        r["ledger"]["per_link"]["rsu"]["delivered"].as_u64().unwrap(),
        "{counts}"
    );
    assert!(
        counts["f16 dense"].as_u64() >= Some(1) && counts["int8 sparse"].as_u64() >= Some(3),
        "{counts}"
    );
    assert!(r["detection"]["ap"]["ap50"].as_f64().unwrap() > 0.0);
}

/// The learned codec as one of the auto budget's forms: refused with
/// weights that hold none; with ptp_ae32's, a 6 Mb/s link (52 KB in 70 ms)
/// gets the whole map as its 32 KB latent rather than a share of its cells.
#[test]
fn the_auto_budget_sends_the_learned_codecs_latent_where_it_fits() {
    let tmp = tempfile::tempdir().unwrap();
    let sets = |weights: &'static str| {
        vec![
            "world.frames=4",
            "model.detector=ptp",
            weights,
            "model.select=confidence",
            "model.budget_bytes=\"auto\"",
            r#"model.auto_codecs=["int8", "autoencoder"]"#,
            r#"channel.default.codec=["lz4"]"#,
            "channel.default.rate_mbps=6",
        ]
    };
    let mut args = vec!["--out", tmp.path().to_str().unwrap()];
    for s in sets(r#"model.weights="models/dair_like/ptp.safetensors""#) {
        args.extend(["--set", s]);
    }
    let o = run_dair(&args);
    let err = stderr(&o);
    assert!(
        !o.status.success() && err.contains("model.auto_codecs") && err.contains("no trained codec"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    let dir = tmp.path().join("latent");
    let r = run(&dir, &sets(r#"model.weights="models/dair_like/ptp_ae32.safetensors""#));
    assert_eq!(r["detection"]["undecodable"], serde_json::json!([]));
    let frames = json(&dir.join("frames.json"));
    for f in 1..4 {
        let m = &frames[f]["senders"][1]["bev_map"];
        assert_eq!(m["codecs"], serde_json::json!(["autoencoder", "lz4"]), "frame {f}: {m}");
        assert_eq!(frames[f]["senders"][1]["fate"], "delivered");
    }
    assert!(r["detection"]["ap"]["ap50"].as_f64().unwrap() > 0.0);
}

/// A near-outage without a discard timer: the frame-2 map, sized for 27
/// Mb/s, holds a 0.2 Mb/s link until it recovers at frame 24, and the
/// small maps queued behind it all get their fates in that frame: more
/// reports at once than the report topic buffers, which the agent reads
/// while it waits for its next tick. The run completes with every message
/// accounted.
#[test]
fn a_burst_of_receiver_reports_after_an_outage_does_not_stall_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let r = run(
        &tmp.path().join("burst"),
        &[
            "world.frames=28",
            "model.detector=ptp",
            "model.select=confidence",
            "model.budget_bytes=\"auto\"",
            "channel.default.schedule=[{from_frame=2, rate_mbps=0.2}, {from_frame=24, rate_mbps=27}]",
        ],
    );
    let rsu = &r["ledger"]["per_link"]["rsu"];
    let count = |k: &str| rsu[k].as_u64().unwrap();
    let fates: u64 = ["delivered", "late", "lost", "dropped", "rejected", "skipped"]
        .iter()
        .map(|k| count(k))
        .sum();
    assert_eq!(fates, 28, "one fate per frame: {rsu}");
    assert!(
        rsu["late"].as_u64().unwrap() >= 17,
        "the outage's frames arrive late: {rsu}"
    );
}
