//! `v2x run` end to end: real agent, channel and fusion processes over
//! iceoryx2 in virtual time.

mod common;
use common::{json, run_dair, stderr, v2x};
use serde_json::Value;
use std::process::Command;

/// Bytes on air of one uncoded BEV message: header + 2 x 64 x 128 f32, plus
/// 52 header bytes per 1448-byte fragment (MTU 1500).
const BEV_MESSAGE_ON_AIR: u64 = {
    let message: u64 = 1336 + 2 * 64 * 128 * 4;
    message + message.div_ceil(1448) * 52
};

#[test]
fn four_agents_thirty_frames_every_message_accounted_and_reproducible() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let out = tmp.path().join(name);
        let o = v2x(&[
            "run",
            "scenarios/opv2v_like.toml",
            "--set",
            "world.frames=30",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    let a = run("a");
    let report = json(&a.join("report.json"));
    assert_eq!(report["frames"], 30);
    assert_eq!(report["transport"], "iceoryx2");
    assert_eq!(report["time_mode"], "virtual");
    let ledger = &report["ledger"];
    assert_eq!(ledger["total"], 4 * 30, "ledger total = agents x frames");
    let sum: u64 = ["delivered", "late", "lost", "dropped", "rejected"]
        .iter()
        .map(|k| ledger[k].as_u64().unwrap())
        .sum();
    assert_eq!(sum, 120);
    // Every outcome's bytes on air is what the link model says for the message sent.
    let outcomes = json(&a.join("outcomes.json"));
    let outcomes = outcomes.as_array().unwrap();
    assert_eq!(outcomes.len(), 120);
    for o in outcomes {
        let expected = if o["sender"] == 0 { 0 } else { BEV_MESSAGE_ON_AIR };
        assert_eq!(o["bytes_on_air"].as_u64().unwrap(), expected, "{o}");
    }
    assert_eq!(
        report["bytes_on_air"]["total"].as_u64().unwrap(),
        3 * 30 * BEV_MESSAGE_ON_AIR
    );
    for name in ["cav1", "cav2", "cav3"] {
        assert_eq!(
            report["bytes_on_air"]["per_link"][name].as_u64().unwrap(),
            30 * BEV_MESSAGE_ON_AIR
        );
        assert_eq!(ledger["per_link"][name]["delivered"], 30);
    }
    assert_eq!(report["frames_assembled"], 30);
    let frames = json(&a.join("frames.json"));
    assert!(
        frames[5]["senders"][1]["bev_cells"].as_u64().unwrap() > 500,
        "the fusion server decoded a real BEV"
    );
    // A second run gives the identical report.
    let b = run("b");
    assert_eq!(
        std::fs::read(a.join("report.json")).unwrap(),
        std::fs::read(b.join("report.json")).unwrap()
    );
}

#[test]
fn a_constrained_lossy_link_still_accounts_for_every_message() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("lossy");
    let o = run_dair(&[
        "--set",
        "world.frames=40",
        "--set",
        "channel.default.rate_mbps=3",
        "--set",
        "channel.default.queue_bytes=200000",
        "--set",
        r#"channel.default.loss={ kind = "bernoulli", p = 0.01 }"#,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report = json(&out.join("report.json"));
    let rsu = &report["ledger"]["per_link"]["rsu"];
    let total: u64 = ["delivered", "late", "lost", "dropped", "rejected"]
        .iter()
        .map(|k| rsu[k].as_u64().unwrap())
        .sum();
    assert_eq!(total, 40);
    // 69 kB at 3 Mb/s takes 185 ms per frame of 100 ms: the queue fills, so
    // some messages are late and some dropped; 1% fragment loss loses ~38%.
    assert!(rsu["late"].as_u64().unwrap() > 0, "{rsu}");
    assert!(rsu["dropped"].as_u64().unwrap() > 0, "{rsu}");
    assert!(rsu["lost"].as_u64().unwrap() > 0, "{rsu}");
    assert_eq!(report["ledger"]["per_link"]["vehicle"]["delivered"], 40);
}

#[test]
fn an_agent_killed_mid_run_is_reported_and_the_run_completes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("kill");
    let o = v2x(&[
        "run",
        "scenarios/opv2v_like.toml",
        "--set",
        "world.frames=20",
        "--kill-agent",
        "cav2:10",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "exit status says an agent went down: {}",
        stderr(&o)
    );
    assert!(
        stderr(&o).contains("agent v2x-agent[cav2] went down at frame 10"),
        "{}",
        stderr(&o)
    );
    let report = json(&out.join("report.json"));
    assert_eq!(report["ledger"]["total"], 80, "every (sender, frame) still has a fate");
    assert_eq!(report["agents_down"][0]["agent"], "cav2");
    assert_eq!(report["agents_down"][0]["from_frame"], 10);
    let cav2 = &report["ledger"]["per_link"]["cav2"];
    assert_eq!(
        (cav2["delivered"].as_u64().unwrap(), cav2["lost"].as_u64().unwrap()),
        (10, 10)
    );
    let outcomes = json(&out.join("outcomes.json"));
    let down: Vec<&Value> = outcomes
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["reason"] == "sender down")
        .collect();
    assert_eq!(down.len(), 10);
    assert!(down.iter().all(|o| o["sender"] == 2 && o["fate"] == "lost"));
}

#[test]
fn bad_run_arguments_fail_with_one_clear_line() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o");
    let out = out.to_str().unwrap();
    let o = run_dair(&["--transport", "carrier-pigeon", "--out", out]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o).trim(),
        "error: unknown transport 'carrier-pigeon': expected iceoryx2, zenoh or zenoh-shm"
    );
    let o = run_dair(&["--set", "channel.links.bus.rate_mbps=3", "--out", out]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o).trim(),
        "error: scenarios/dair_like.toml: channel.links.bus = table: names no agent (agents: vehicle, rsu)"
    );
    let o = run_dair(&[
        "--transport",
        "zenoh",
        "--connect",
        "tcp/127.0.0.1:9",
        "--set",
        "world.frames=2",
        "--out",
        out,
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert_eq!(err.trim().lines().count(), 1, "one error line: {err}");
    assert!(
        err.starts_with("error: v2x-") && err.contains("tcp/127.0.0.1:9"),
        "{err}"
    );
    let o = run_dair(&["--kill-agent", "bus:3", "--out", out]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no agent named bus"), "{}", stderr(&o));
}

/// The budget-aware keys' bad input: one error line naming the field,
/// exit 1, before any process starts (no run directory is made).
#[test]
fn bad_selection_schedule_and_staleness_keys_fail_before_any_process_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let step = |from: u64, rate: u64| format!("{{ from_frame = {from}, rate_mbps = {rate} }}");
    let out_of_order = format!("channel.links.rsu.schedule=[{}, {}]", step(30, 6), step(10, 27));
    let out_of_range = "channel.schedule=[{ from_frame = 200, shared_medium_mbps = 6 }]".to_string();
    let cases: [(&[&str], &str); 7] = [
        (
            &[
                "model.detector=late",
                r#"model.select="confidence""#,
                "model.select_fraction=0.25",
            ],
            "model.select = confidence: selects BEV feature cells",
        ),
        (
            &["model.detector=early", r#"model.budget_bytes="auto""#],
            "model.budget_bytes",
        ),
        (
            &[&out_of_order],
            "channel.links.rsu.schedule[1].from_frame = 10: must come after",
        ),
        (&[&out_of_range], "channel.schedule[0].from_frame = 200: "),
        (
            &["model.max_staleness_ms=-5"],
            "model.max_staleness_ms = -5: must be 0..=10000",
        ),
        (
            &["model.detector=late", "model.box_extrapolation=true"],
            "model.box_extrapolation = true: applies to stale boxes, and this virtual run fuses none",
        ),
        (
            &["model.detector=ptp", "model.stale_pose_compensation=false"],
            "model.stale_pose_compensation = false: applies to stale data, and this virtual run fuses none",
        ),
    ];
    for (k, (sets, want)) in cases.iter().enumerate() {
        let out = tmp.path().join(format!("case{k}"));
        let mut args = vec![
            "run",
            common::DAIR,
            "--set",
            "world.frames=100",
            "--set",
            "model.fallback=none",
        ];
        for s in *sets {
            args.extend(["--set", s]);
        }
        args.extend(["--out", out.to_str().unwrap()]);
        let o = v2x(&args);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{sets:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{sets:?}: one line: {err}");
        assert!(err.contains(want), "{sets:?}: {err}");
        assert!(!out.exists(), "{sets:?}: nothing started");
    }
}

#[test]
fn replaying_recorded_payloads_reproduces_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let lossy = r#"channel.default.loss={ kind = "gilbert_elliott", p_gb = 0.05, p_bg = 0.3, loss_good = 0.0, loss_bad = 0.3 }"#;
    let o = run_dair(&[
        "--set",
        "world.frames=12",
        "--set",
        lossy,
        "--record",
        "--out",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let replay = tmp.path().join("replay");
    let source = format!("replay:{}", rec.join("payloads").display());
    let o = run_dair(&[
        "--set",
        "world.frames=12",
        "--set",
        lossy,
        "--source",
        &source,
        "--out",
        replay.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(rec.join("report.json")).unwrap(),
        std::fs::read(replay.join("report.json")).unwrap()
    );
    assert_eq!(
        std::fs::read(rec.join("frames.json")).unwrap(),
        std::fs::read(replay.join("frames.json")).unwrap()
    );
    let o = run_dair(&[
        "--source",
        "replay:/nonexistent",
        "--set",
        "world.frames=2",
        "--out",
        tmp.path().join("x").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("/nonexistent/vehicle"), "{}", stderr(&o));
}

#[test]
fn zenoh_carries_the_same_bytes_and_gives_the_same_report() {
    let tmp = tempfile::tempdir().unwrap();
    let mut reports = Vec::new();
    for transport in ["iceoryx2", "zenoh", "zenoh-shm"] {
        let out = tmp.path().join(transport);
        let o = v2x(&[
            "run",
            "scenarios/opv2v_like.toml",
            "--set",
            "world.frames=8",
            "--transport",
            transport,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{transport}: {}", stderr(&o));
        let mut r = json(&out.join("report.json"));
        assert_eq!(r["transport"], transport);
        r["transport"] = Value::Null;
        // Who can reach the transport differs by transport (zenoh: TLS); nothing else may.
        let access = r["security"]["transport_access"].as_str().unwrap().to_string();
        assert_eq!(access.contains("TLS"), transport != "iceoryx2", "{access}");
        r["security"]["transport_access"] = Value::Null;
        reports.push(r);
    }
    assert_eq!(reports[0]["ledger"]["total"], 32);
    for r in &reports[1..] {
        assert_eq!(&reports[0], r, "the transport changes nothing the link model sees");
    }
}

#[test]
fn ctrl_c_stops_the_run_and_still_writes_the_report() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("int");
    let mut child = Command::new(env!("CARGO_BIN_EXE_v2x"))
        .args(["run", common::DAIR])
        .args(common::HARNESS_ONLY)
        .args(["--set", "world.frames=100000", "--out", out.to_str().unwrap()])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2500));
    // SIGINT, as Ctrl-C in a terminal delivers it.
    assert!(
        Command::new("kill")
            .args(["-INT", &child.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130));
    let r = json(&out.join("report.json"));
    assert_eq!(r["interrupted"], true);
    let frames = r["frames"].as_u64().unwrap();
    assert!(frames < 100_000, "stopped early");
    assert_eq!(
        r["ledger"]["total"].as_u64().unwrap(),
        2 * frames,
        "every ticked frame is accounted"
    );
    // Only the frames that ran are assembled: no empty frames for the rest of the scenario.
    assert_eq!(r["frames_assembled"].as_u64().unwrap(), frames);
    assert_eq!(json(&out.join("frames.json")).as_array().unwrap().len() as u64, frames);
}

#[test]
fn partial_delivery_delivers_masked_messages_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("partial");
    let o = run_dair(&[
        "--set",
        "world.frames=20",
        "--set",
        r#"channel.default.loss={ kind = "bernoulli", p = 0.05 }"#,
        "--set",
        "channel.default.partial_delivery=true",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let outcomes = json(&out.join("outcomes.json"));
    let partial: Vec<&Value> = outcomes
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["partial"] == true)
        .collect();
    // 47 fragments at 5% loss: most messages lose some fragment, ~5% lose the header.
    assert!(partial.len() > 8, "{} partial messages", partial.len());
    assert!(
        partial
            .iter()
            .all(|o| o["fate"] == "delivered" && !o["lost_fragments"].as_array().unwrap().is_empty())
    );
    let frames = json(&out.join("frames.json"));
    assert!(
        frames
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f["senders"][1]["bev_cells"].as_u64().is_some()),
        "masked BEVs decode"
    );
}

#[test]
fn a_scheduled_link_change_takes_effect_from_its_frame_and_runs_reproduce() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let out = tmp.path().join(name);
        let o = run_dair(&[
            "--set",
            "world.frames=8",
            "--set",
            "channel.links.rsu.schedule=[{ from_frame = 4, rate_mbps = 2.0 }]",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    let a = run("a");
    let outcomes = json(&a.join("outcomes.json"));
    let rsu: Vec<(u64, String)> = outcomes
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["sender"] == 1)
        .map(|o| (o["frame"].as_u64().unwrap(), o["fate"].as_str().unwrap().to_string()))
        .collect();
    for (frame, fate) in &rsu {
        // A 67 KB message takes ~0.27 s at 2 Mb/s: late from the step on, on time before it.
        let expected = if *frame < 4 { "delivered" } else { "late" };
        assert_eq!(fate, expected, "frame {frame}: {rsu:?}");
    }
    assert_eq!(rsu.len(), 8);
    let b = run("b");
    assert_eq!(
        json(&a.join("outcomes.json")),
        json(&b.join("outcomes.json")),
        "virtual time reproduces"
    );
}

#[test]
fn with_staleness_a_partners_late_boxes_stand_in_for_later_frames_and_without_none_do() {
    let tmp = tempfile::tempdir().unwrap();
    let run_with = |name: &str, sets: &[&str]| {
        let out = tmp.path().join(name);
        let mut args = vec![
            "run",
            common::DAIR,
            "--set",
            "world.frames=8",
            "--set",
            "model.detector=late",
            "--set",
            "model.fallback=none",
            "--set",
            "channel.default.latency_ms=200",
        ];
        for s in sets {
            args.extend(["--set", s]);
        }
        args.extend(["--out", out.to_str().unwrap()]);
        let o = v2x(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        (json(&out.join("report.json")), json(&out.join("frames.json")))
    };
    let run = |staleness: &str| run_with(staleness, &[&format!("model.max_staleness_ms={staleness}")]);
    let (plain, plain_frames) = run("0");
    // Staleness 0 is the behaviour before stale fusion: a late message
    // counts for nothing, exactly as if it had been lost (the same
    // detections on every frame), and leaving the key out is 0.
    let detections = |name: &str| json(&tmp.path().join(name).join("detections.json"));
    let (lost, _) = run_with(
        "lost",
        &[
            "model.max_staleness_ms=0",
            r#"channel.links.rsu.loss={ kind = "bernoulli", p = 1.0 }"#,
        ],
    );
    assert_eq!(lost["ledger"]["per_link"]["rsu"]["lost"], 8);
    assert_eq!(plain["ledger"]["per_link"]["rsu"]["late"], 8);
    assert_eq!(plain["detection"], lost["detection"], "late = lost at staleness 0");
    assert_eq!(detections("0"), detections("lost"));
    let (unset, _) = run_with("unset", &[]);
    assert_eq!(unset["detection"], plain["detection"]);
    assert_eq!(unset["ledger"], plain["ledger"]);
    assert!(plain.get("stale_stand_ins").is_none());
    assert!(
        plain_frames
            .as_array()
            .unwrap()
            .iter()
            .all(|f| f["senders"][1].get("stale_from_frame").is_none())
    );
    let (stale, frames) = run("300");
    // Every partner message arrives ~200 ms after its capture, after its
    // frame's 100 ms deadline: an earlier frame's, captured at most 300 ms
    // before and arrived by the deadline, stands in.
    let used: Vec<(u64, u64)> = frames
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|f| Some((f["frame"].as_u64()?, f["senders"][1]["stale_from_frame"].as_u64()?)))
        .collect();
    assert!(!used.is_empty(), "{frames}");
    for (f, g) in &used {
        assert!(g < f && (f - g) * 100 <= 300, "frame {f} from {g}");
    }
    assert_eq!(stale["stale_stand_ins"]["rsu"].as_u64().unwrap(), used.len() as u64);
    assert_eq!(stale["ledger"], plain["ledger"], "the ledger does not change");
}
