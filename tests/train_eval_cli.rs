//! `v2x dataset build`, `v2x train` and `v2x eval` end to end on the tiny
//! profile: a dataset is built, a model trained for a few steps and
//! evaluated on frames of an unseen world; bad weights fail cleanly.

mod common;
use common::{eval_dair, json, stderr, v2x};

#[test]
fn build_train_eval_round_trip_and_bad_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let p = |s: &str| tmp.path().join(s).to_string_lossy().into_owned();
    for (split, n) in [("train", "3"), ("val", "2")] {
        let o = v2x(&[
            "dataset",
            "build",
            "scenarios/dair_like.toml",
            "--split",
            split,
            "--frames",
            n,
            "--per-world",
            "2",
            "--out",
            &p(split),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let meta = json(&tmp.path().join(split).join("meta.json"));
        assert_eq!(meta["index"].as_array().unwrap().len(), n.parse::<usize>().unwrap());
    }
    let weights = p("m/tiny.safetensors");
    // `v2x train` of a tiny model on the two datasets above: its arch, start
    // weights (none: the arch's default), steps and output.
    let train_tiny = |arch: &str, init: Option<&str>, steps: &str, out: &str| {
        let mut args = vec!["train", "--arch", arch];
        if let Some(init) = init {
            args.extend(["--init", init]);
        }
        let (data, val) = (p("train"), p("val"));
        args.extend([
            "--scenario",
            "scenarios/dair_like.toml",
            "--profile",
            "tiny",
            "--steps",
            steps,
            "--batch",
            "1",
            "--val-samples",
            "2",
            "--data",
            &data,
            "--val",
            &val,
            "--out",
            out,
        ]);
        v2x(&args)
    };
    let o = train_tiny("single_lidar", None, "3", &weights);
    assert!(o.status.success(), "{}", stderr(&o));
    let card = std::fs::read_to_string(tmp.path().join("m/tiny.md")).unwrap();
    assert!(
        card.contains("single_lidar (tiny profile)") && card.contains("AP50"),
        "{card}"
    );
    // The card's command reproduces the run, dataset flags included.
    let data_flags = format!(" --data {} --val {} --val-samples 2 --out", p("train"), p("val"));
    assert!(card.contains(&data_flags), "{card}");
    let log = std::fs::read_to_string(tmp.path().join("m/tiny.log.jsonl")).unwrap();
    assert_eq!(log.lines().filter(|l| l.contains("\"loss\"")).count(), 3);
    // A camera arch refuses a dataset built without images, naming it.
    let train_dir = p("train");
    let o = train_tiny("ptp", None, "1", &p("m/ptp.safetensors"));
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains(&train_dir) && err.contains("without camera images"),
        "{err}"
    );
    // --fusion-temperature needs an arch with pyramid fusion.
    let o = v2x(&[
        "train",
        "--arch",
        "single_lc",
        "--scenario",
        "scenarios/dair_like.toml",
        "--fusion-temperature",
        "10",
        "--out",
        &p("m/lc.safetensors"),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--fusion-temperature"), "{}", stderr(&o));

    let out = p("eval");
    let o = v2x(&[
        "eval",
        "--arch",
        "single_lidar",
        "--scenario",
        "scenarios/dair_like.toml",
        "--set",
        "world.seed=99",
        "--weights",
        &weights,
        "--frames",
        "0..3",
        "--pictures",
        "1",
        "--heatmaps",
        "--out",
        &out,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The head's heatmaps beside the picture, one per anchor yaw (no
    // counterpart: single_lidar has no cameras).
    for yaw in [0, 90] {
        let png = tmp.path().join(format!("eval/heat_000000_single_lidar_yaw{yaw}.png"));
        assert!(
            std::fs::metadata(&png).map(|m| m.len()).unwrap_or(0) > 1000,
            "{}",
            png.display()
        );
    }
    let r = json(&tmp.path().join("eval/report.json"));
    assert_eq!(r["seed"], 99);
    for k in ["ap30", "ap50", "ap70"] {
        assert!(r["ap"][k].as_f64().unwrap().is_finite(), "{k}");
    }
    assert!(r["ap"]["opencood"]["ap_50"].is_number() && r["ap"]["by_range"]["0-30"]["ap50"].is_number());
    let pf = r["per_frame"].as_array().unwrap();
    assert_eq!(pf.len(), 3);
    let gt_sum: u64 = pf.iter().map(|f| f["gt"].as_u64().unwrap()).sum();
    assert_eq!(
        gt_sum,
        r["ap"]["num_gt"].as_u64().unwrap(),
        "per-frame counts add up to the total"
    );
    let d = json(&tmp.path().join("eval/detections.json"));
    let frames = d.as_array().unwrap();
    assert_eq!(frames.len(), 3);
    assert!(
        frames.iter().any(|f| !f["gt"].as_array().unwrap().is_empty()),
        "dair_like frames have vehicles"
    );
    assert!(tmp.path().join("eval/bev_000000.png").exists());

    // The cooperative baselines run on the same weights and score the same GT.
    for arch in ["early", "late"] {
        let o = v2x(&[
            "eval",
            "--arch",
            arch,
            "--scenario",
            "scenarios/dair_like.toml",
            "--weights",
            &weights,
            "--frames",
            "0..2",
            "--pictures",
            "0",
            "--out",
            &p(arch),
        ]);
        assert!(o.status.success(), "{arch}: {}", stderr(&o));
        let r = json(&tmp.path().join(arch).join("report.json"));
        assert_eq!(r["arch"], arch);
        assert!(r["ap"]["ap50"].as_f64().unwrap().is_finite());
    }

    // Early fusion trained on the merged clouds, fine-tuned from those weights.
    let early = p("m/early.safetensors");
    let o = train_tiny("early", Some(weights.as_str()), "2", &early);
    assert!(o.status.success(), "{}", stderr(&o));
    let card = std::fs::read_to_string(tmp.path().join("m/early.md")).unwrap();
    assert!(
        card.contains("early (tiny profile)") && card.contains("merged") && card.contains("fine-tuned from"),
        "{card}"
    );
    let own = eval_dair(&tmp.path().join("early_own"), "early", "0..2", &["--weights", &early]);
    assert_eq!(own["arch"], "early");
    // The file says what it was trained for: single_lidar does not take it.
    let o = v2x(&[
        "eval",
        "--arch",
        "single_lidar",
        "--scenario",
        "scenarios/dair_like.toml",
        "--weights",
        &early,
        "--frames",
        "0..1",
        "--out",
        &out,
    ]);
    assert!(!o.status.success() && stderr(&o).contains("early"), "{}", stderr(&o));

    // Early fusion also starts from an early model (one family's merged-cloud
    // detector adapting to the next); the single agent does not.
    let o = train_tiny("early", Some(early.as_str()), "1", &p("m/early_again.safetensors"));
    assert!(o.status.success(), "{}", stderr(&o));
    let card = std::fs::read_to_string(tmp.path().join("m/early_again.md")).unwrap();
    assert!(card.contains(&format!("fine-tuned from `{early}`")), "{card}");
    let o = train_tiny(
        "single_lidar",
        Some(early.as_str()),
        "1",
        &p("m/single_from_early.safetensors"),
    );
    assert!(
        !o.status.success() && stderr(&o).contains("arch") && stderr(&o).contains("early"),
        "{}",
        stderr(&o)
    );

    // Bad input: a missing file, a file of another arch, garbage.
    let bad = |w: &str| {
        v2x(&[
            "eval",
            "--arch",
            "single_lidar",
            "--scenario",
            "scenarios/dair_like.toml",
            "--weights",
            w,
            "--frames",
            "0..1",
            "--out",
            &out,
        ])
    };
    let o = bad(&p("nope.safetensors"));
    assert!(
        !o.status.success() && stderr(&o).contains("nope.safetensors"),
        "{}",
        stderr(&o)
    );
    std::fs::write(p("junk.safetensors"), b"\x08\0\0\0\0\0\0\0{}garbage").unwrap();
    let o = bad(&p("junk.safetensors"));
    assert!(
        !o.status.success() && stderr(&o).contains("junk.safetensors"),
        "{}",
        stderr(&o)
    );
    let o = v2x(&[
        "eval",
        "--arch",
        "ptp_nonexistent",
        "--scenario",
        "scenarios/dair_like.toml",
        "--weights",
        &weights,
        "--out",
        &out,
    ]);
    // clap names the value and lists every architecture (the one `DetectorArch` enum).
    assert!(
        !o.status.success()
            && stderr(&o).contains("invalid value 'ptp_nonexistent' for '--arch <ARCH>'")
            && stderr(&o)
                .contains("possible values: single_lidar, early, late, single_lc, pyramid_lidar, ptp, coscoco, prgaf"),
        "{}",
        stderr(&o)
    );
}

/// A recipe trains its models with the values it holds: the card points at
/// it, judges the plateau and counts epochs; a resumed run keeps the curve
/// of the invocation before it. The shipped recipes read.
#[test]
fn a_recipe_trains_its_models_and_a_resumed_run_keeps_its_curve() {
    for family in ["dair_like", "opv2v_like"] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("models/{family}/recipe.toml"));
        let r = perception::recipe::Recipe::load(&path).unwrap();
        for m in [
            "single_lidar",
            "early",
            "pyramid_lidar",
            "single_lc",
            "ptp",
            "coscoco",
            "prgaf",
            "ptp_ae32",
        ] {
            assert!(r.models.contains_key(m), "{family}: {m}");
        }
        assert!(
            r.data.val_samples >= 200 && r.data.val_samples / r.data.per_world >= 20,
            "{family}: 200 frames of 20 worlds"
        );
        assert!(
            r.schedule.validations >= 10,
            "{family}: a validation point every 10% of the steps"
        );
    }
    let tmp = tempfile::tempdir().unwrap();
    let p = |s: &str| tmp.path().join(s).to_string_lossy().into_owned();
    // The train split at frames 0 and 50 of one world, the second with a
    // capture 1-3 frames earlier (the recipe's delayed partners); at first
    // built without them.
    let build = |split: &str, delayed: &str| {
        let o = v2x(&[
            "dataset",
            "build",
            "scenarios/dair_like.toml",
            "--split",
            split,
            "--frames",
            "2",
            "--per-world",
            if split == "train" { "2" } else { "1" },
            "--images",
            "--delayed-partners",
            delayed,
            "--out",
            &p(split),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    };
    build("train", "0");
    build("val", "0");
    let recipe = format!(
        r#"scenario = "scenarios/dair_like.toml"
profile = "tiny"
select_fractions = [1.0, 0.25]

[staleness]
fraction = 0.5
max_frames = 3

[data]
train = "{train}"
val = "{val}"
train_samples = 2
val_samples = 2
per_world = 1

[optimiser]
batch = 1
lr = 0.001
weight_decay = 0.01
max_grad_norm = 10.0
seed = 3

[schedule]
warmup_steps = 1
milestones = [0.7, 0.9]
gamma = 0.1
validations = 5
checkpoint_every = 2

[augment]
rotation_deg = 45.0
flip = true
scale = [0.95, 1.05]

[models.ptp_tiny]
arch = "ptp"
steps = 5
init = "none"
"#,
        train = p("train"),
        val = p("val")
    );
    std::fs::create_dir_all(tmp.path().join("m")).unwrap();
    let recipe_path = p("m/recipe.toml");
    // A first invocation trains 3 steps; the recipe then grows to 5 and the
    // run resumes from the step-3 checkpoint: the card holds both
    // invocations' curve and time.
    std::fs::write(&recipe_path, recipe.replace("steps = 5", "steps = 3")).unwrap();
    let o = v2x(&["train", "--recipe", &recipe_path, "--model", "ptp_tiny"]);
    assert!(
        !o.status.success() && stderr(&o).contains("holds delayed partners of up to 0 frames"),
        "{}",
        stderr(&o)
    );
    std::fs::remove_dir_all(p("train")).unwrap();
    build("train", "3");
    let o = v2x(&["train", "--recipe", &recipe_path, "--model", "ptp_tiny"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let first = std::fs::read_to_string(tmp.path().join("m/ptp_tiny.md")).unwrap();
    assert!(first.contains("over 1 invocation(s)"), "{first}");
    std::fs::write(&recipe_path, &recipe).unwrap();
    let o = v2x(&[
        "train",
        "--recipe",
        &recipe_path,
        "--model",
        "ptp_tiny",
        "--resume",
        &p("m/ptp_tiny.ckpt.safetensors"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let card = std::fs::read_to_string(tmp.path().join("m/ptp_tiny.md")).unwrap();
    assert!(
        card.contains(&format!("v2x train --recipe {recipe_path} --model ptp_tiny`")),
        "{card}"
    );
    assert!(
        card.contains("5 steps = 2.5 epochs of the 2 training samples"),
        "{card}"
    );
    assert!(card.contains("over 2 invocation(s)"), "{card}");
    // Named by the recipe's model, not its arch.
    assert!(card.starts_with("# ptp_tiny (tiny profile)"), "{card}");
    assert!(
        card.contains("flip across x, rotation in [-45, 45] deg, scale [0.95, 1.05]"),
        "{card}"
    );
    assert!(card.contains("a share drawn per step from [1.0, 0.25]"), "{card}");
    assert!(
        card.contains(
            "delayed partners: 1 of the 2 training samples hold every agent's capture 1-3 frames earlier (the delay drawn per sample when the dataset was built; a world's first frame has none); each step puts those in place of the fresh partners with probability 50% (so in 25.0% of the samples)"
        ),
        "{card}"
    );
    let weights = perception::weights::read(&tmp.path().join("m/ptp_tiny.safetensors")).unwrap();
    assert_eq!(
        weights.metadata.get("fusion_staleness").map(String::as_str),
        Some("rate_per_level"),
        "a delay-aware fusion"
    );
    assert!(card.contains("linear warm-up over 1 steps"), "{card}");
    assert!(card.contains("- plateau "), "{card}");
    // Validation at steps 1, 2, 3 (the first invocation's end), 4 and 5.
    let rows = |c: &str| {
        c.lines()
            .filter(|l| l.starts_with("| ") && l.split('|').count() == 6 && !l.contains("step") && !l.contains(" m |"))
            .map(|l| l.split('|').nth(1).unwrap().trim().to_string())
            .collect::<Vec<_>>()
    };
    assert_eq!(rows(&card), ["1", "2", "3", "4", "5"], "{card}");
    // A checkpoint follows its step's validation, so a run stopped just
    // after the checkpoint has already logged that point.
    let log = std::fs::read_to_string(tmp.path().join("m/ptp_tiny.log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let at = |key: &str| {
        lines
            .iter()
            .position(|j| j["step"] == 2 && j.get(key).is_some())
            .unwrap_or_else(|| panic!("no {key} at step 2: {log}"))
    };
    assert!(at("val_ap30") < at("checkpoint"), "{log}");
    // A flag the recipe decides is refused beside it; an unknown model is named.
    let o = v2x(&["train", "--recipe", &recipe_path, "--model", "ptp_tiny", "--steps", "9"]);
    assert!(
        !o.status.success() && stderr(&o).contains("cannot be used with"),
        "{}",
        stderr(&o)
    );
    let o = v2x(&["train", "--recipe", &recipe_path, "--model", "prgaf"]);
    assert!(
        !o.status.success() && stderr(&o).contains("no model `prgaf`"),
        "{}",
        stderr(&o)
    );
}
