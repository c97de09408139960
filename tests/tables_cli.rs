//! `v2x tables` on a few frames with the shipped dair_like weights of ptp,
//! its ratio-32 codec and pyramid_lidar: Table 1 rows, the sweeps, the
//! compression table, whose lossy chains are scored on what a receiver
//! decodes, the Fig. 7 heatmaps, and every section docs/results.md shows.

mod common;
use common::{json, stderr, v2x};

#[test]
fn tables_score_models_and_lossy_chains_on_the_val_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("tables");
    let val = tmp.path().join("val_img");
    // `v2x tables` on the first 2 val frames, two noise levels, into `out`.
    let tables_of = |only: &str, out: &std::path::Path, extra: &[&str]| {
        let mut args = vec![
            "tables",
            "--scenario",
            "scenarios/dair_like.toml",
            "--val",
            val.to_str().unwrap(),
            "--frames",
            "2",
            "--noise",
            "0,0.6",
            "--only",
            only,
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(extra);
        v2x(&args)
    };
    let tables = || {
        let o = tables_of("ptp,ptp_ae32,pyramid_lidar,early_on_single_lidar_weights", &out, &[]);
        assert!(o.status.success(), "{}", stderr(&o));
    };
    tables();
    let r = json(&out.join("results.json"));
    let t1 = r["table1"].as_array().unwrap();
    assert_eq!(t1.len(), 4, "{t1:?}");
    // The named variant is a row the command evaluates (early fusion on the
    // single-agent weights, beside the family's merged-cloud early model).
    let variant = t1
        .iter()
        .find(|row| row["model"] == "early_on_single_lidar_weights")
        .unwrap();
    assert!(variant["ap"]["ap50"].is_number(), "{variant}");
    let ptp = &t1.iter().find(|row| row["model"] == "ptp").unwrap()["ap"];
    assert!(ptp["ap50"].as_f64().unwrap() > 0.3, "{ptp}");
    let c = &r["compression"];
    let chains = c["chains"].as_array().unwrap();
    assert_eq!(chains.len(), 5);
    for row in chains {
        let name = row["codec"].as_str().unwrap();
        let ap = &row["ap"];
        assert!(ap["ap50"].is_number(), "{name}: every chain is scored");
        if ["none (f32)", "lz4", "zlib"].contains(&name) {
            assert_eq!(ap, ptp, "{name} is lossless");
        } else {
            // int8 / f16 move detections a little at most.
            let d = (ap["ap50"].as_f64().unwrap() - ptp["ap50"].as_f64().unwrap()).abs();
            assert!(d < 0.1, "{name}: {d}");
        }
        let bytes = row["bytes_per_agent_frame"].as_f64().unwrap();
        assert!(
            bytes > 0.0 && bytes <= 64.0 * 64.0 * 64.0 * 4.0 + 64.0,
            "{name}: {bytes}"
        );
    }
    assert_eq!(c["autoencoder"]["ratio"], 32);
    assert!(c["autoencoder"]["ap"]["ap50"].is_number());
    let fig6 = r["fig6_pose_noise"].as_array().unwrap();
    assert_eq!(fig6[0]["points"].as_array().unwrap().len(), 2);
    assert!(
        fig6.iter().any(|l| l["arch"] == "early_on_single_lidar_weights"),
        "{fig6:?}"
    );
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(md.contains("int8 + zlib") && !md.contains("not scored"), "{md}");
    // Table 1 with intervals over the val worlds, and the pair the two models make.
    let intervals = r["table1_intervals"].as_array().unwrap();
    assert_eq!(intervals.len(), 4);
    let ptp_ci = &intervals.iter().find(|m| m["model"] == "ptp").unwrap()["ap"];
    assert_eq!(ptp_ci["ap50"], ptp["ap50"], "the interval is around Table 1's AP");
    assert!(ptp_ci["ap50_ci"]["lo"].as_f64().unwrap() <= ptp["ap50"].as_f64().unwrap());
    let d = r["table1_differences"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["model"] == "ptp_ae32")
        .unwrap();
    assert_eq!(
        (d["model"].as_str(), d["against"].as_str()),
        (Some("ptp_ae32"), Some("ptp"))
    );
    let ae = &t1.iter().find(|row| row["model"] == "ptp_ae32").unwrap()["ap"];
    let want = ae["ap50"].as_f64().unwrap() - ptp["ap50"].as_f64().unwrap();
    assert!((d["difference"]["ap50"].as_f64().unwrap() - want).abs() < 1e-12, "{d}");
    assert!(
        md.contains("## Table 1 with 95% intervals") && md.contains("| ptp_ae32 | ptp |"),
        "{md}"
    );
    // Each evaluated weight file's training, read off its log: the recipe's
    // runs validate at least ten times and say whether they reached the plateau.
    let training = r["training"].as_array().unwrap();
    assert_eq!(training.len(), 4, "{training:?}");
    for t in training {
        assert!(t["unknown"].is_null(), "{t}");
        assert!(t["validations"].as_u64().unwrap() >= 10, "{t}");
        assert!(t["plateau"]["reached"].is_boolean(), "{t}");
        assert!(t["wall_s"].as_f64().unwrap() > 0.0, "{t}");
    }
    let ptp_training = training.iter().find(|t| t["model"] == "ptp").unwrap();
    assert!(
        (ptp_training["final_ap"][1].as_f64().unwrap() - 0.929).abs() < 0.0005,
        "the card's validation AP50: {ptp_training}"
    );
    for png in ["fig5_agents.png", "fig6_pose_noise.png"] {
        assert!(std::fs::metadata(out.join(png)).unwrap().len() > 1000, "{png}");
    }
    // Every section docs/results.md shows of a family's tables.md (read off
    // its generated blocks' markers) is written here, up to what depends on
    // the run (a heading's last parenthesis: worlds, agent-frames).
    let headings: Vec<String> = md
        .lines()
        .filter_map(|l| l.strip_prefix("## "))
        .map(without_run_details)
        .collect();
    let results = std::fs::read_to_string("docs/results.md").unwrap();
    let shown: Vec<String> = results
        .lines()
        .filter_map(|l| {
            l.split_once("tables.md § ")
                .filter(|_| l.contains("generated from out/tables/"))
        })
        .map(|(_, rest)| without_run_details(rest.trim_end_matches("-->").trim()))
        .collect();
    assert!(shown.len() >= 10, "{shown:?}");
    for section in shown.iter().chain(&[
        // What every family's tables hold whether or not results.md quotes it.
        "Table 1: AP of every architecture".to_string(),
        "Fig. 6: pose noise, sigma_p (m) = sigma_r (deg)".to_string(),
        "Fig. 5: number of agents".to_string(),
        // What results.md is to cite as well: the intervals beyond Table 1.
        "Table 2 with 95% intervals".to_string(),
        "Fig. 6 with 95% intervals".to_string(),
        "Fig. 5 with 95% intervals".to_string(),
        "Compression with 95% intervals".to_string(),
        "Paired differences across sensor mixes, pose noise, agents and codecs".to_string(),
    ]) {
        assert!(headings.contains(section), "tables.md lacks `{section}`: {headings:?}");
    }
    let settings = r["settings_differences"].as_array().unwrap();
    let partner = settings
        .iter()
        .find(|d| d["question"] == "a LiDAR-only partner" && d["model"] == "ptp")
        .unwrap();
    assert_eq!(
        (partner["setting"].as_str(), partner["against_setting"].as_str()),
        (Some("mix LC+L"), Some("mix LC+LC"))
    );
    assert!(partner["difference"]["ap50_ci"]["lo"].is_number(), "{partner}");
    assert!(
        settings
            .iter()
            .any(|d| d["question"] == "what a lossy codec costs" && d["setting"] == "codec int8 + zlib"),
        "{settings:?}"
    );
    // Fig. 7: the two frames, both models' heatmaps per anchor yaw.
    let f7 = &r["fig7"];
    for key in ["gain", "loss"] {
        let files = f7[key]["files"].as_array().unwrap();
        assert_eq!(files.len(), 4, "{f7}");
        for f in files {
            assert!(
                std::fs::metadata(out.join(f.as_str().unwrap())).unwrap().len() > 1000,
                "{f}"
            );
        }
        let (c, l) = (
            f7[key]["ptp"].as_i64().unwrap(),
            f7[key]["pyramid_lidar"].as_i64().unwrap(),
        );
        assert_eq!(f7[key]["net_hits_gain"].as_i64().unwrap(), c - l);
    }
    // `v2x docs` fills a document's generated blocks from this output as
    // written (how docs/results.md shows it) and then finds nothing stale.
    let doc = tmp.path().join("results.md");
    std::fs::write(
        &doc,
        "# Results\n\n### Table 1\n<!-- generated from tables/tables.md § Table 1: AP of every architecture -->\n| hand | edited |\n<!-- end generated -->\n\n<!-- copied from tables/fig5_agents.png to fig5.png -->\n",
    )
    .unwrap();
    let docs = |check: bool| {
        let mut args = vec!["docs", doc.to_str().unwrap(), "--root", tmp.path().to_str().unwrap()];
        if check {
            args.push("--check");
        }
        v2x(&args)
    };
    let o = docs(true);
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        !o.status.success() && said.contains("results.md:4: block from tables/tables.md"),
        "{said}"
    );
    assert!(
        said.contains("fig5.png is missing") && said.contains("2 differ from their sources"),
        "{said}"
    );
    let o = docs(false);
    assert!(o.status.success(), "{}", stderr(&o));
    let filled = std::fs::read_to_string(&doc).unwrap();
    let ptp_row = md.lines().find(|l| l.starts_with("| ptp | LC+LC |")).unwrap();
    assert!(
        filled.contains(ptp_row) && !filled.contains("| hand | edited |"),
        "{filled}"
    );
    assert_eq!(
        std::fs::read(tmp.path().join("fig5.png")).unwrap(),
        std::fs::read(out.join("fig5_agents.png")).unwrap()
    );
    let o = docs(true);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    // A second run reuses the cached evaluations (same frames, same weights):
    // emptied detections in the cache show up as AP 0 instead of being recomputed.
    let cache_path = out.join("evaluations.json");
    let mut cache = json(&cache_path);
    let keys: Vec<String> = cache.as_object().unwrap().keys().cloned().collect();
    assert!(keys.len() >= 4, "{keys:?}");
    let ptp_key = keys
        .iter()
        .find(|k| k.starts_with("ptp|LC+LC|0|None|"))
        .unwrap()
        .clone();
    for f in cache[&ptp_key]["Frames"].as_array_mut().unwrap() {
        f["detections"] = serde_json::json!([]);
    }
    std::fs::write(&cache_path, serde_json::to_vec(&cache).unwrap()).unwrap();
    tables();
    let again = json(&out.join("results.json"));
    let row = |r: &serde_json::Value, m: &str| {
        r["table1"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["model"] == m)
            .unwrap()["ap"]
            .clone()
    };
    assert_eq!(
        row(&again, "ptp")["ap50"],
        0.0,
        "the cached (emptied) evaluation was used"
    );
    assert_eq!(row(&again, "ptp_ae32"), row(&r, "ptp_ae32"));
    // Another output directory takes them with --cache-from (invocations
    // with disjoint --only run side by side, then one over all).
    let other = tmp.path().join("merged");
    let o = tables_of("ptp", &other, &["--cache-from", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(row(&json(&other.join("results.json")), "ptp")["ap50"], 0.0);
    assert!(json(&other.join("evaluations.json")).get(&ptp_key).is_some());
    let nowhere = tmp.path().join("nowhere");
    let missing = tables_of("ptp", &other, &["--cache-from", nowhere.to_str().unwrap()]);
    assert!(!missing.status.success());
    assert!(stderr(&missing).contains("--cache-from") && stderr(&missing).contains("nowhere"));
}

/// A heading without its last parenthesised part (which names what depends
/// on the run: worlds, frames), e.g. "Table 1 with 95% intervals (20
/// worlds, ...)" -> "Table 1 with 95% intervals".
fn without_run_details(heading: &str) -> String {
    let h = heading.trim();
    if !h.ends_with(')') {
        return h.to_string();
    }
    let mut depth = 0;
    for (i, c) in h.char_indices().rev() {
        match c {
            ')' => depth += 1,
            '(' => {
                depth -= 1;
                if depth == 0 {
                    return h[..i].trim_end().to_string();
                }
            }
            _ => {}
        }
    }
    h.to_string()
}
