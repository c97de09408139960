//! Realtime runs: wall-clock ticking, the emulator holding messages until
//! their arrival time, and the communication stress test.

mod common;
use common::{json, run_dair, stderr, v2x};

#[test]
fn realtime_run_delivers_with_link_latency_on_the_clock() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rt");
    let o = run_dair(&[
        "--set",
        "world.frames=20",
        "--time",
        "realtime",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = json(&out.join("report.json"));
    assert_eq!(r["time_mode"], "realtime");
    assert_eq!(r["ledger"]["total"], 40);
    // Every message is accounted for; on an idle machine all 20 meet the
    // 100 ms deadline, on a loaded one the wall clock may make a few late.
    let rsu = &r["ledger"]["per_link"]["rsu"];
    let (delivered, late) = (rsu["delivered"].as_u64().unwrap(), rsu["late"].as_u64().unwrap());
    assert_eq!(delivered + late, 20, "{rsu}");
    assert!(delivered >= 10, "most messages meet the deadline: {rsu}");
    // 69 kB at 27 Mb/s is 20.5 ms on the air, plus 10 ms latency: no message
    // can arrive sooner than 30.5 ms after capture on the wall clock (the
    // agent's own processing comes on top, more on a loaded machine).
    let min = r["latency_ms"]["per_link"]["rsu"]["p50_ms"].as_f64().unwrap();
    assert!((30.5..1000.0).contains(&min), "rsu p50 latency {min} ms");
    let outcomes = json(&out.join("outcomes.json"));
    for o in outcomes.as_array().unwrap().iter().filter(|o| o["sender"] == 1) {
        let tx = o["tx_end_us"].as_u64().unwrap() - o["tx_start_us"].as_u64().unwrap();
        assert!((20_000..=21_500).contains(&tx), "serialisation took {tx} us");
        assert!(
            o["arrival_time_us"].as_u64().unwrap() >= o["tx_end_us"].as_u64().unwrap() + 10_000,
            "held for the 10 ms latency"
        );
    }
}

/// Eight agents replaying ~2 MB recorded payloads at 10 Hz for 10 s through a
/// shared 100 Mb/s medium: 16 MB offered per frame, so queues overflow.
#[test]
fn stress_eight_replaying_agents_through_a_limited_medium() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let o = v2x(&[
        "run",
        "scenarios/stress_8.toml",
        "--set",
        "world.frames=3",
        "--record",
        "--out",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "recording: {}", stderr(&o));
    let size = std::fs::metadata(rec.join("payloads/v3/frame_000001.v2x"))
        .unwrap()
        .len();
    assert!(
        (1_800_000..2_500_000).contains(&size),
        "recorded message of {size} bytes"
    );
    let out = tmp.path().join("stress");
    let source = format!("replay:{}", rec.join("payloads").display());
    let o = v2x(&[
        "run",
        "scenarios/stress_8.toml",
        "--time",
        "realtime",
        "--source",
        &source,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = json(&out.join("report.json"));
    let l = &r["ledger"];
    assert_eq!(l["total"], 8 * 100, "every message accounted");
    let sum: u64 = ["delivered", "late", "lost", "dropped", "rejected"]
        .iter()
        .map(|k| l[k].as_u64().unwrap())
        .sum();
    assert_eq!(sum, 800);
    assert!(
        l["dropped"].as_u64().unwrap() > 0,
        "the medium cannot carry 1.3 Gb/s: {l}"
    );
    let throughput = r["bytes_on_air"]["throughput_mbps"].as_f64().unwrap();
    assert!(
        throughput <= 100.0 * 1.05,
        "throughput {throughput} Mb/s on a 100 Mb/s medium"
    );
    assert!(throughput > 80.0, "the medium is kept busy: {throughput} Mb/s");
    let run = json(&out.join("run.json"));
    let rss = run["channel_peak_rss_bytes"].as_u64().unwrap();
    // Queues hold at most 6 MB per link (48 MB); the rest is code and buffers.
    assert!(rss < 400 << 20, "emulator peak RSS {rss} bytes");
}
