//! `v2x sweep`: one real `v2x run` per (variant, grid value), results
//! collected into sweep.json / sweep.md / sweep_ap50.png / sweep_ap50_bytes.png.

mod common;
use common::{json, stderr, v2x};

#[test]
fn a_sweep_runs_every_point_and_collects_what_each_run_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sweep");
    // Two frames on raw links without a fallback, for the sweep and the lone run.
    let sets = [
        "--set",
        "world.frames=2",
        "--set",
        "model.fallback=none",
        "--set",
        "channel.default.codec=[]",
    ];
    let mut args = vec![
        "sweep",
        "scenarios/dair_like.toml",
        "--grid",
        "channel.default.rate_mbps=2,2000",
    ];
    args.extend(sets);
    args.extend([
        "--variant",
        "late:model.detector=late",
        "--variant",
        "early:model.detector=early",
        "--no-feature-cache",
        "--out",
        out.to_str().unwrap(),
    ]);
    let o = v2x(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = json(&out.join("sweep.json"));
    let points = s["points"].as_array().unwrap();
    assert_eq!(points.len(), 4);
    for p in points {
        // Each point is its run: the sweep's figures are that report's.
        let r = json(&std::path::Path::new(p["dir"].as_str().unwrap()).join("report.json"));
        assert_eq!(p["ap50"], r["detection"]["ap"]["ap50"]);
        assert_eq!(p["bytes_per_frame"], r["bytes_on_air"]["per_frame"]);
        assert_eq!(r["scenario"]["world"]["frames"], 2);
        assert_eq!(r["detection"]["arch"], p["variant"]);
        let partner = &r["ledger"]["per_link"]["rsu"];
        assert_eq!(p["delivered"], partner["delivered"]);
        assert_eq!(p["late"], partner["late"]);
    }
    let at = |v: &str, rate: &str| points.iter().find(|p| p["variant"] == v && p["value"] == rate).unwrap();
    // Boxes fit 2 Mb/s; half a megabyte of points does not.
    assert_eq!(at("late", "2")["delivered"], 2);
    assert_eq!(at("early", "2")["delivered"], 0);
    assert_eq!(at("early", "2000")["delivered"], 2);
    assert!(at("late", "2")["bytes_per_frame"].as_f64().unwrap() < 10_000.0);
    assert!(at("early", "2000")["bytes_per_frame"].as_f64().unwrap() > 100_000.0);
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(md.contains("| late | 2 |") && md.contains("| early | 2000 |"), "{md}");
    assert!(std::fs::metadata(out.join("sweep_ap50.png")).unwrap().len() > 1000);
    assert!(std::fs::metadata(out.join("sweep_ap50_bytes.png")).unwrap().len() > 1000);
    // The four runs share one world: its two frames' ground truth and each
    // agent's two LiDAR captures were simulated once, and a run without the
    // caches sends and scores exactly the same.
    assert_eq!(cache_entries(&out.join("truth_cache")), 2);
    assert_eq!(cache_entries(&out.join("capture_cache")), 4);
    // `--no-feature-cache`: late fusion's boxes were encoded by every run and kept nowhere.
    assert!(!out.join("feature_cache").exists());
    let alone = tmp.path().join("alone");
    let mut args = vec!["run", "scenarios/dair_like.toml"];
    args.extend(sets);
    args.extend([
        "--set",
        "model.detector=early",
        "--set",
        "channel.default.rate_mbps=2000",
        "--out",
        alone.to_str().unwrap(),
    ]);
    let o = v2x(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let swept = std::path::Path::new(at("early", "2000")["dir"].as_str().unwrap());
    for file in ["detections.json", "frames.json"] {
        assert_eq!(
            std::fs::read(alone.join(file)).unwrap(),
            std::fs::read(swept.join(file)).unwrap(),
            "{file}"
        );
    }
    let sent = |dir: &std::path::Path| json(&dir.join("report.json"))["bytes_on_air"].clone();
    assert_eq!(sent(&alone), sent(swept));
    // That last run read everything back instead of simulating it.
    let log = |name: &str| std::fs::read_to_string(swept.join("logs").join(name)).unwrap();
    assert!(
        log("fusion.log").contains("truth cache: 2 of 2 frames read back"),
        "{}",
        log("fusion.log")
    );
    for agent in ["agent-rsu.log", "agent-vehicle.log"] {
        assert!(
            log(agent).contains("capture cache: 2 of 2 captures read back"),
            "{}",
            log(agent)
        );
    }
}

/// Entries of a cache directory: one subdirectory per program, whose files
/// are the entries.
fn cache_entries(dir: &std::path::Path) -> usize {
    let programs: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(programs.len(), 1, "one program wrote {dir:?}: {programs:?}");
    std::fs::read_dir(&programs[0]).unwrap().count()
}

/// Two runs of one world with a fallback: the second reads the ground
/// truth and the fallback's ego-alone detections back, and reports what
/// the first did (and a run without the cache).
#[test]
fn two_runs_of_one_world_share_the_truth_and_the_ego_alone_detections() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("truth");
    let run = |name: &str, cached: bool| {
        let out = tmp.path().join(name);
        let mut args = vec![
            "run",
            "scenarios/dair_like.toml",
            "--set",
            "world.frames=2",
            "--set",
            "model.detector=early",
            "--out",
            out.to_str().unwrap(),
        ];
        if cached {
            args.extend(["--truth-cache", cache.to_str().unwrap()]);
        }
        let o = v2x(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    let (first, second, plain) = (run("first", true), run("second", true), run("plain", false));
    let log = std::fs::read_to_string(second.join("logs/fusion.log")).unwrap();
    assert!(
        log.contains("truth cache: 2 of 2 frames read back")
            && log.contains("ego-alone cache: 2 of 2 frames read back"),
        "{log}"
    );
    for file in ["detections.json", "ego_alone.json", "frames.json"] {
        let read = |dir: &std::path::Path| std::fs::read(dir.join(file)).unwrap();
        assert_eq!(read(&first), read(&second), "{file}");
        assert_eq!(read(&plain), read(&second), "{file}");
    }
}

#[test]
fn the_capture_and_feature_caches_are_refused_in_realtime() {
    for flag in ["--capture-cache", "--feature-cache"] {
        let tmp = tempfile::tempdir().unwrap();
        let o = v2x(&[
            "run",
            "scenarios/dair_like.toml",
            "--time",
            "realtime",
            flag,
            tmp.path().join("c").to_str().unwrap(),
            "--out",
            tmp.path().join("run").to_str().unwrap(),
        ]);
        let e = stderr(&o);
        assert!(
            !o.status.success() && e.contains(&format!("{flag}: virtual time only")),
            "{e}"
        );
        assert!(
            !tmp.path().join("run").exists() && !tmp.path().join("c").exists(),
            "nothing started"
        );
    }
}

#[test]
fn a_bad_sweep_point_is_refused_before_any_run() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sweep");
    let o = v2x(&[
        "sweep",
        "scenarios/dair_like.toml",
        "--grid",
        "channel.default.rate_mbps=6,0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("channel.default.rate_mbps = 0") && err.contains("variant base"),
        "{err}"
    );
    assert!(!out.join("base").exists(), "no point ran");
    // An ablation of stale fusion in a variant that leaves the staleness
    // out (0 in virtual time, which the scenario alone cannot tell):
    // refused with the run's own message before the first point runs.
    let o = v2x(&[
        "sweep",
        "scenarios/dair_like.toml",
        "--grid",
        "channel.default.latency_ms=0,200",
        "--variant",
        "stale:model.detector=ptp;model.max_staleness_ms=300",
        "--variant",
        "raw:model.detector=ptp;model.stale_pose_compensation=false",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("model.stale_pose_compensation = false: applies to stale data, and this virtual run fuses none")
            && err.contains("variant raw"),
        "{err}"
    );
    assert!(!out.join("stale").exists() && !out.join("raw").exists(), "no point ran");
}

/// `--seeds`: every point on each world, then pooled over the worlds with
/// intervals and paired with the baseline variant and the ego alone;
/// `--reuse` keeps the finished runs of a repeated sweep.
#[test]
fn a_sweep_over_worlds_pools_them_with_intervals_and_reuses_finished_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sweep");
    let shared = tmp.path().join("sim_cache");
    let args = [
        "sweep",
        "scenarios/dair_like.toml",
        "--sim-cache",
        shared.to_str().unwrap(),
        "--grid",
        "channel.default.rate_mbps=2000",
        "--seeds",
        "7001,7002",
        "--set",
        "world.frames=2",
        "--set",
        "channel.default.codec=[]",
        "--variant",
        "early:model.detector=early",
        "--variant",
        "late:model.detector=late;model.fallback=none",
        "--baseline",
        "late",
        "--reuse",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = v2x(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("(reused)"));
    let s = json(&out.join("sweep.json"));
    assert_eq!(s["points"].as_array().unwrap().len(), 4, "two variants on two worlds");
    // What the simulator produced for the two worlds went to --sim-cache:
    // each world's two frames' truth and early's fallback's two ego-alone
    // detections (late runs without a fallback), and two agents' captures.
    let entries = |d: &str| cache_entries(&shared.join(d));
    assert_eq!((entries("truth_cache"), entries("capture_cache")), (8, 8));
    assert!(!out.join("truth_cache").exists() && !out.join("capture_cache").exists());
    let seeds: Vec<u64> = s["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            json(&std::path::Path::new(p["dir"].as_str().unwrap()).join("report.json"))["scenario"]["world"]["seed"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(seeds, vec![7001, 7002, 7001, 7002]);
    let pooled = s["pooled"].as_array().unwrap();
    assert_eq!(pooled.len(), 2);
    for p in pooled {
        let ap = &p["ap"];
        assert_eq!((ap["worlds"].as_u64(), ap["resamples"].as_u64()), (Some(2), Some(1000)));
        let (v, lo, hi) = (
            ap["ap50"].as_f64().unwrap(),
            ap["ap50_ci"]["lo"].as_f64().unwrap(),
            ap["ap50_ci"]["hi"].as_f64().unwrap(),
        );
        assert!(lo <= v && v <= hi, "{p}");
    }
    assert!(
        pooled[0]["ego_alone"]["ap50"].as_f64().is_some(),
        "early has the single_lidar fallback"
    );
    assert!(pooled[1]["ego_alone"].is_null(), "late has none");
    let against: Vec<(&str, &str)> = s["differences"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| (d["variant"].as_str().unwrap(), d["against"].as_str().unwrap()))
        .collect();
    assert_eq!(against, vec![("early", "ego alone"), ("early", "late")]);
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(
        md.contains("Pooled over the worlds") && md.contains("| early | 2000 | late |"),
        "{md}"
    );
    // Each table is a section of its own, so `v2x docs` can quote it.
    let pairs = ::v2x::generated_blocks::section(&md, "Paired differences").unwrap();
    assert!(
        pairs.contains("| early | 2000 | late |") && !pairs.contains("| worlds |"),
        "{pairs}"
    );
    for heading in ["## Runs", "## Pooled over the worlds"] {
        assert!(md.contains(&format!("\n{heading}\n")), "{heading}: {md}");
    }
    // Again: every run is reused, and the pooled figures are the same.
    let again = v2x(&args);
    assert!(again.status.success(), "{}", stderr(&again));
    assert_eq!(stderr(&again).matches("(reused)").count(), 4, "{}", stderr(&again));
    assert_eq!(json(&out.join("sweep.json"))["pooled"], s["pooled"]);
}

/// `--once`: late and early fusion, which refuse `model.select_fraction`,
/// run once without the grid key in a selection sweep; each one result
/// stands at every value, so it pairs with the swept variant at each of
/// them, and the tables list it once.
#[test]
fn a_once_variant_runs_one_point_without_the_grid_key_and_stands_at_every_value() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sweep");
    let base = [
        "sweep",
        "scenarios/dair_like.toml",
        "--grid",
        "model.select_fraction=1,0.0625",
        "--seeds",
        "7001,7002",
        "--set",
        "world.frames=2",
        "--variant",
        "pyramid:model.detector=pyramid_lidar;model.select=confidence",
        "--variant",
        "late:model.detector=late;model.fallback=none;channel.default.codec=[]",
        "--variant",
        "early:model.detector=early",
        "--baseline",
        "late",
        "--out",
        out.to_str().unwrap(),
    ];
    // Without --once, late cannot take the grid key: refused before any run.
    let refused = v2x(&base);
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("model.select"), "{}", stderr(&refused));
    let mut args = base.to_vec();
    args.extend(["--once", "late", "--once", "early"]);
    let o = v2x(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    // Two worlds: late ran twice in all, pyramid_lidar four times.
    let runs = |v: &str| stderr(&o).lines().filter(|l| l.starts_with(&format!("{v} "))).count();
    assert_eq!(
        (runs("late"), runs("early"), runs("pyramid")),
        (2, 2, 4),
        "{}",
        stderr(&o)
    );
    let s = json(&out.join("sweep.json"));
    let points = s["points"].as_array().unwrap();
    let late: Vec<_> = points.iter().filter(|p| p["variant"] == "late").collect();
    assert_eq!(late.len(), 4, "late's two runs stand at both values");
    for p in &late {
        assert_eq!(p["once"], true);
        let r = json(&std::path::Path::new(p["dir"].as_str().unwrap()).join("report.json"));
        assert!(
            r["scenario"]["model"]["select_fraction"].is_null(),
            "the key was not applied"
        );
        assert_eq!(p["ap50"], r["detection"]["ap"]["ap50"]);
    }
    let at = |value: &str, seed: u64| {
        late.iter()
            .find(|p| p["value"] == value && p["seed"] == seed)
            .map(|p| p["dir"].as_str().unwrap().to_string())
            .unwrap()
    };
    assert_eq!(at("1", 7001), at("0.0625", 7001), "one run per world");
    assert!(at("1", 7001).ends_with("late/once/seed_7001"));
    // Pooled, each once variant is listed once; pyramid is paired with late
    // at each value, early (once against once) and early's ego alone once.
    let pooled: Vec<(&str, &str)> = s["pooled"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["variant"].as_str().unwrap(), p["value"].as_str().unwrap()))
        .collect();
    assert_eq!(
        pooled,
        vec![
            ("pyramid", "1"),
            ("pyramid", "0.0625"),
            ("late", "any (run once)"),
            ("early", "any (run once)")
        ]
    );
    let pairs = |against: &str| -> Vec<(String, String)> {
        s["differences"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["against"] == against)
            .map(|d| {
                (
                    d["variant"].as_str().unwrap().into(),
                    d["value"].as_str().unwrap().into(),
                )
            })
            .collect()
    };
    let own = |v: &str, value: &str| (v.to_string(), value.to_string());
    assert_eq!(
        pairs("late"),
        vec![
            own("pyramid", "1"),
            own("pyramid", "0.0625"),
            own("early", "any (run once)")
        ]
    );
    assert_eq!(
        pairs("ego alone"),
        vec![
            own("pyramid", "1"),
            own("pyramid", "0.0625"),
            own("early", "any (run once)")
        ]
    );
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert_eq!(md.matches("| late | any (run once) (world 7001) |").count(), 1, "{md}");
    assert_eq!(md.matches("| early | any (run once) | late |").count(), 1, "{md}");
    assert!(md.contains("run once without `model.select_fraction`"), "{md}");
    // Each world's frames went through each model stage once: pyramid_lidar's
    // maps and late fusion's boxes (two agents, two frames, two worlds each).
    // The second fraction read pyramid_lidar's back and sends and scores what
    // a run without the cache does.
    assert_eq!(cache_entries(&out.join("feature_cache")), 16);
    let swept = out.join("pyramid/0.0625/seed_7002");
    for agent in ["agent-rsu.log", "agent-vehicle.log"] {
        let log = std::fs::read_to_string(swept.join("logs").join(agent)).unwrap();
        assert!(
            log.contains("feature cache: 2 of 2 model-stage outputs read back"),
            "{log}"
        );
    }
    let plain = tmp.path().join("plain");
    let o = v2x(&[
        "run",
        "scenarios/dair_like.toml",
        "--set",
        "world.frames=2",
        "--set",
        "world.seed=7002",
        "--set",
        "model.detector=pyramid_lidar",
        "--set",
        "model.select=confidence",
        "--set",
        "model.select_fraction=0.0625",
        "--out",
        plain.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for file in ["detections.json", "frames.json"] {
        let read = |dir: &std::path::Path| std::fs::read(dir.join(file)).unwrap();
        assert_eq!(read(&plain), read(&swept), "{file}");
    }
    let sent = |dir: &std::path::Path| json(&dir.join("report.json"))["bytes_on_air"].clone();
    assert_eq!(sent(&plain), sent(&swept));
}
