//! Realtime runs: wall-clock ticking, the emulator holding messages until
//! their arrival time, stages that skip frames while busy, streaming AP,
//! and the communication stress test.

mod common;
use common::{DAIR, json, run_dair, stderr, v2x};
use serde_json::Value;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

/// Realtime runs measure the wall clock: run in parallel on two cores they
/// starve each other (a stress run saw a third of its medium's rate), so
/// the tests of this file take turns.
static WALL_CLOCK: Mutex<()> = Mutex::new(());

fn one_at_a_time() -> MutexGuard<'static, ()> {
    WALL_CLOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A 12-frame realtime run of dair_like with the single-agent detector
/// (fast here) and the given extra compute delays; returns (report, frames).
fn slow_run(out: &Path, agent_delay_ms: u32, fusion_delay_ms: u32) -> (Value, Vec<Value>) {
    let agent = format!("compute.agent_delay_ms={agent_delay_ms}");
    let fusion = format!("compute.fusion_delay_ms={fusion_delay_ms}");
    let o = v2x(&[
        "run",
        DAIR,
        "--time",
        "realtime",
        "--set",
        "world.frames=12",
        "--set",
        "model.detector=single_lidar",
        "--set",
        "model.fallback=none",
        "--set",
        &agent,
        "--set",
        &fusion,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let frames = json(&out.join("frames.json")).as_array().unwrap().clone();
    (json(&out.join("report.json")), frames)
}

/// Frames detected on, in order.
fn detected(frames: &[Value]) -> Vec<u64> {
    frames
        .iter()
        .filter(|f| f["skipped"].is_null())
        .map(|f| f["frame"].as_u64().unwrap())
        .collect()
}

/// The streaming sources recomputed from frames.json: for each frame, the
/// newest detected frame no later than it whose output was ready by its due
/// time (capture + the 100 ms deadline).
fn expected_sources(frames: &[Value]) -> Vec<Option<u64>> {
    let ready: Vec<(u64, u64)> = frames
        .iter()
        .filter(|f| f["skipped"].is_null())
        .map(|f| (f["frame"].as_u64().unwrap(), f["finished_us"].as_u64().unwrap()))
        .collect();
    (0..frames.len() as u64)
        .map(|f| {
            let due = f * 100_000 + 100_000;
            ready
                .iter()
                .filter(|&&(g, t)| g <= f && t <= due)
                .map(|&(g, _)| g)
                .max()
        })
        .collect()
}

/// Per frame of report.json's streaming block, the frame whose output stood in.
fn streaming_sources(st: &Value) -> Vec<Option<u64>> {
    st["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["source"].as_u64())
        .collect()
}

#[test]
fn a_slow_agent_skips_frames_and_every_frame_keeps_one_fate() {
    let _turn = one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let (r, frames) = slow_run(&tmp.path().join("rt"), 250, 0);
    // Each frame takes an agent over 250 ms: two more frames come due meanwhile,
    // so at most every other frame is produced (but the last, 11: no newer
    // frame comes due after it).
    let outcomes = json(&tmp.path().join("rt/outcomes.json"));
    let outcomes = outcomes.as_array().unwrap();
    assert_eq!(r["ledger"]["total"], 24, "one fate per (sender, frame)");
    for sender in [0, 1] {
        let mine: Vec<&Value> = outcomes.iter().filter(|o| o["sender"] == sender).collect();
        let mut fates: Vec<u64> = mine.iter().map(|o| o["frame"].as_u64().unwrap()).collect();
        fates.sort_unstable();
        assert_eq!(fates, (0..12).collect::<Vec<_>>(), "sender {sender}");
        let produced: Vec<u64> = mine
            .iter()
            .filter(|o| o["fate"] != "skipped")
            .map(|o| o["frame"].as_u64().unwrap())
            .collect();
        assert_eq!(produced[0], 0, "frame 0 finds the agent free");
        assert!(
            produced.windows(2).all(|w| w[1] - w[0] >= 2 || w[1] == 11),
            "sender {sender} produced {produced:?}"
        );
        for o in mine.iter().filter(|o| o["fate"] == "skipped") {
            assert_eq!(o["reason"], "compute busy");
            assert_eq!(o["bytes_on_air"], 0);
        }
        let skipped = mine.len() - produced.len();
        assert!(skipped >= 5, "sender {sender} skipped {skipped} of 12");
    }
    let vehicle_skipped = r["ledger"]["per_link"]["vehicle"]["skipped"].as_u64().unwrap();
    assert_eq!(r["compute"]["agents"]["vehicle"]["skipped"], vehicle_skipped);
    let limiting = &r["compute"]["limiting_stage"];
    assert!(limiting["stage"].as_str().unwrap().starts_with("agent "), "{limiting}");
    assert!(limiting["p50_ms"].as_f64().unwrap() >= 250.0, "{limiting}");
    assert_eq!(limiting["limits_frame_rate"], true);
    // The server detects only on frames with the ego's own data (and, when
    // two such complete at once, as at the end, on the newer).
    let own: Vec<u64> = outcomes
        .iter()
        .filter(|o| o["sender"] == 0 && o["fate"] == "delivered")
        .map(|o| o["frame"].as_u64().unwrap())
        .collect();
    for f in &frames {
        let has_own = own.contains(&f["frame"].as_u64().unwrap());
        match (has_own, f["skipped"].as_str()) {
            (true, None) | (true, Some("compute busy")) | (false, Some("no data of the ego's own")) => {}
            other => panic!("{other:?}: {f}"),
        }
    }
    let done = detected(&frames);
    // Streaming AP: frames 0 and 1 are due (at 100 and 200 ms) before the
    // first output can be ready (over 250 ms); each frame is scored with the
    // newest output ready when it was due.
    let st = &r["detection"]["streaming"];
    let sources = streaming_sources(st);
    assert_eq!(sources, expected_sources(&frames));
    assert_eq!(sources[..2], [None, None]);
    let none = sources.iter().filter(|s| s.is_none()).count();
    assert_eq!(st["frames_without_output"], none);
    assert_eq!(st["ap"]["frames"], 12);
    assert!(done.len() >= 4, "{done:?}");
    assert_eq!(r["detection"]["ap"]["frames"], done.len());
    assert_eq!(r["detection"]["frames_detected"], done.len());
}

#[test]
fn a_slow_fusion_server_detects_on_the_newest_complete_frame() {
    let _turn = one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let (r, frames) = slow_run(&tmp.path().join("rt"), 0, 250);
    assert_eq!(frames.len(), 12);
    let done = detected(&frames);
    assert_eq!(done[0], 0);
    // As with a slow agent: at most every other frame, but the last.
    assert!(
        done.windows(2).all(|w| w[1] - w[0] >= 2 || w[1] == 11),
        "detected {done:?}"
    );
    let busy: Vec<&Value> = frames.iter().filter(|f| !f["skipped"].is_null()).collect();
    assert!(busy.len() >= 5, "{} frames skipped", busy.len());
    for f in &busy {
        assert_eq!(f["skipped"], "compute busy");
        assert!(f["compute_us"].is_null() && f["finished_us"].is_null());
        // The frame's messages still have their fates: the agents were not busy.
        assert!(
            f["senders"].as_array().unwrap().iter().all(|s| !s["fate"].is_null()),
            "{f}"
        );
    }
    for f in frames.iter().filter(|f| f["skipped"].is_null()) {
        assert!(f["compute_us"].as_u64().unwrap() >= 250_000, "{f}");
    }
    assert_eq!(r["ledger"]["skipped"], 0, "no agent skipped");
    assert_eq!(r["compute"]["fusion"]["skipped"], busy.len());
    let limiting = &r["compute"]["limiting_stage"];
    assert_eq!(limiting["stage"], "fusion");
    assert_eq!(limiting["limits_frame_rate"], true);
    let st = &r["detection"]["streaming"];
    let sources = streaming_sources(st);
    assert_eq!(sources, expected_sources(&frames));
    assert_eq!(sources[..2], [None, None], "no output is ready before 250 ms");
    // Every scored output is at least 100 ms old: none is ready by its own frame's due time.
    for f in st["frames"].as_array().unwrap() {
        if let Some(age) = f["age_ms"].as_f64() {
            assert!(age >= 100.0, "{f}");
        }
    }
}

#[test]
fn realtime_run_delivers_with_link_latency_on_the_clock() {
    let _turn = one_at_a_time();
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
    assert_eq!(
        r["scenario"]["model"]["max_staleness_ms"], 200.0,
        "left out, realtime fuses partner data up to two frame periods old"
    );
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

/// A 10-frame realtime run of dair_like with late fusion (single_lidar boxes,
/// fast here), a 300 ms deadline on every link (long enough for a loaded
/// machine), the RSU's link taking `rsu_latency_ms`, stale boxes fused up
/// to 400 ms old, and the fusion server reserving `reserve_ms` of each
/// frame's deadline for its own work; returns (run.json, frames, outcomes).
fn reserve_run(out: &Path, rsu_latency_ms: u32, reserve_ms: u32) -> (Value, Vec<Value>, Vec<Value>) {
    let reserve = format!("compute.fusion_reserve_ms={reserve_ms}");
    let latency = format!("channel.links.rsu.latency_ms={rsu_latency_ms}");
    let o = run_dair(&[
        "--time",
        "realtime",
        "--set",
        "world.frames=10",
        "--set",
        "model.detector=late",
        "--set",
        "model.fallback=none",
        "--set",
        "channel.default.deadline_ms=300",
        "--set",
        &latency,
        "--set",
        "model.max_staleness_ms=400",
        "--set",
        &reserve,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows = |file: &str| json(&out.join(file)).as_array().unwrap().clone();
    (json(&out.join("run.json")), rows("frames.json"), rows("outcomes.json"))
}

/// The RSU's entry of a frame of frames.json.
fn rsu(frame: &Value) -> &Value {
    &frame["senders"][1]
}

#[test]
fn a_fusion_reserve_stops_waiting_for_a_slow_partner_whose_map_serves_a_later_frame() {
    let _turn = one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    // Reserving 290 ms of the 300, the server waits for partners until 10 ms
    // after capture; the RSU's boxes arrive 200 ms after their capture at
    // the earliest, the ego's as soon as its detection is done, so frames
    // are assembled without the RSU's own boxes (and once the server has
    // seen them all come after the cut-off, as soon as the ego's own data is
    // in). The RSU's newest boxes that have arrived by then stand in,
    // mostly those of two or three frames before, 200-300 ms old.
    let (run, frames, outcomes) = reserve_run(&tmp.path().join("cut"), 200, 290);
    assert_eq!(frames.len(), 10);
    let arrival = |sender: u64, frame: u64| {
        outcomes
            .iter()
            .find(|o| o["sender"] == sender && o["frame"] == frame)
            .and_then(|o| o["arrival_time_us"].as_u64())
    };
    let detected: Vec<&Value> = frames.iter().filter(|f| f["skipped"].is_null()).collect();
    for f in &detected {
        let frame = f["frame"].as_u64().unwrap();
        assert_eq!(f["reserve_us"], 290_000, "{f}");
        let assembled = f["assembled_us"].as_u64().unwrap();
        assert!(
            assembled >= arrival(0, frame).unwrap(),
            "assembled before the ego's data: {f}"
        );
    }
    // An ego frame more than 200 ms late (a very loaded machine) lets the RSU's boxes in first.
    let cut_off = detected
        .iter()
        .filter(|f| {
            let frame = f["frame"].as_u64().unwrap();
            rsu(f)["fate"].is_null()
                && f["by_deadline"] == true
                && arrival(1, frame).is_some_and(|a| f["assembled_us"].as_u64().unwrap() < a)
        })
        .count();
    assert!(
        cut_off >= 8,
        "{cut_off} of {} frames assembled before the RSU's boxes came",
        detected.len()
    );
    let stale: Vec<(u64, u64)> = detected
        .iter()
        .filter_map(|f| Some((f["frame"].as_u64()?, rsu(f)["stale_from_frame"].as_u64()?)))
        .collect();
    // Older, and at most the 400 ms of model.max_staleness_ms (usually 2-3
    // frames; 1 where the ego's frame came late enough).
    assert!(stale.iter().all(|&(f, g)| g < f && g + 4 >= f), "{stale:?}");
    assert!(stale.len() >= 5, "the RSU's earlier boxes stood in on {stale:?}");
    // A realtime fusion server computes on every core where each of the two
    // agents has one (they wait for their next capture meanwhile).
    if let (Some(agent), Some(fusion)) = (run["threads_per_process"].as_u64(), run["fusion_threads"].as_u64()) {
        let cores = std::thread::available_parallelism().unwrap().get() as u64;
        let share = (cores / 3).max(1);
        assert_eq!(
            (agent, fusion),
            (share, if cores >= 2 { cores } else { share }),
            "{run}"
        );
    }
    // Without a reserve the server waits until the deadline, and the RSU's
    // own boxes (30 ms latency) make nearly every frame.
    let (_, frames, _) = reserve_run(&tmp.path().join("wait"), 30, 0);
    let fresh = frames.iter().filter(|f| rsu(f)["fate"] == "delivered").count();
    assert!(fresh >= 8, "the RSU's own boxes made {fresh} of 10 frames");
    for f in frames.iter().filter(|f| f["skipped"].is_null()) {
        assert_eq!(f["reserve_us"], 0, "{f}");
    }
}

/// A 6-frame realtime run of dair_like with the single-agent detector and
/// the sensors simulated `sensors`; returns report.json's compute block.
fn compute_with_sensors(out: &Path, sensors: &str) -> Value {
    let o = run_dair(&[
        "--set",
        "world.frames=6",
        "--set",
        "model.detector=single_lidar",
        "--set",
        "model.fallback=none",
        "--time",
        "realtime",
        "--sensors",
        sensors,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    json(&out.join("report.json"))["compute"].clone()
}

#[test]
fn realtime_agents_simulate_their_sensors_ahead_unless_asked_inline() {
    let _turn = one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let ahead = compute_with_sensors(&tmp.path().join("ahead"), "ahead");
    let inline = compute_with_sensors(&tmp.path().join("inline"), "inline");
    assert_eq!(ahead["sensors"], "ahead");
    assert_eq!(inline["sensors"], "inline");
    for agent in ["vehicle", "rsu"] {
        let taken = ahead["agents"][agent]["capture"]["p50_ms"].as_f64().unwrap();
        let simulated = inline["agents"][agent]["capture"]["p50_ms"].as_f64().unwrap();
        assert_eq!(ahead["agents"][agent]["capture"]["count"], 6, "{ahead}");
        // Taking a frame from memory against ray-casting a LiDAR scan of
        // tens of thousands of points.
        assert!(taken < 1.0, "{agent}: {taken} ms to take a frame simulated ahead");
        assert!(simulated > taken, "{agent}: simulated {simulated} ms, taken {taken} ms");
    }
    // Virtual time waits for the sensors anyway: asking for ahead there is a mistake.
    let o = run_dair(&[
        "--set",
        "world.frames=1",
        "--sensors",
        "ahead",
        "--out",
        tmp.path().join("virtual").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--sensors ahead: realtime only"), "{}", stderr(&o));
}

/// Eight agents replaying ~2 MB recorded payloads at 10 Hz for 10 s through a
/// shared 100 Mb/s medium: 16 MB offered per frame, so queues overflow.
#[test]
fn stress_eight_replaying_agents_through_a_limited_medium() {
    let _turn = one_at_a_time();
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
    let sum: u64 = ["delivered", "late", "lost", "dropped", "rejected", "skipped"]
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

#[test]
fn a_killed_agent_in_realtime_gets_its_sender_down_fates_as_its_frames_come_due() {
    let _turn = one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rt");
    let o = run_dair(&[
        "--set",
        "world.frames=20",
        "--time",
        "realtime",
        "--kill-agent",
        "rsu:5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let r = json(&out.join("report.json"));
    assert_eq!(r["ledger"]["total"], 40, "one fate per (sender, frame)");
    let outcomes = json(&out.join("outcomes.json"));
    let down: Vec<&Value> = outcomes
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["sender"] == 1 && o["reason"] == "sender down")
        .collect();
    assert!(down.len() >= 14, "frames 5.. (or 6..) of 20 are down: {}", down.len());
    for o in &down {
        assert_eq!(o["fate"], "lost");
        // Decided when its frame came due, not all at once when the agent died.
        assert!(
            o["submit_time_us"].as_u64().unwrap() >= o["capture_time_us"].as_u64().unwrap(),
            "{o}"
        );
    }
    let last = down
        .iter()
        .map(|o| o["submit_time_us"].as_u64().unwrap())
        .max()
        .unwrap();
    assert!(last >= 1_900_000, "frame 19's fate came at {last} us");
}
