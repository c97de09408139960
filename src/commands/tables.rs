//! `v2x tables`: the paper's result tables and figures on a scenario
//! family's validation split, with the single-process evaluation path:
//! Table 1 (AP of every arch), Table 2 (sensor mixes), Table 3 (RG-Attn
//! positional encodings in PTP), Fig. 5 (AP vs number of agents), Fig. 6
//! (AP vs pose noise), Fig. 7 (head heatmaps of ptp and pyramid_lidar on
//! the frames where the camera gains and loses most) and the payload sizes.
//! Writes `tables.md`, `results.json` and the figure PNGs; archs without shipped weights are
//! listed as missing rather than guessed.

use crate::commands::eval::pose_offsets;
use crate::commands::plot::{Series, line_chart};
use crate::commands::tables_settings::Setting;
use crate::commands::train::open_or_build;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use perception::ap::Evaluation;
use perception::coop_input::{SensorMix, apply_pose_noise};
use perception::dataset::Split;
use perception::eval::{FrameDetections, eval_gt, score};
use perception::sample::Sample;
use perception::zoo::family;
use perception::zoo::{Model, default_weights};
use serde_json::json;
use sim::scenario::DetectorArch;
use std::path::{Path, PathBuf};

/// Arguments of `v2x tables`.
#[derive(Debug, Clone, clap::Args)]
pub struct TablesArgs {
    /// Scenario whose family's shipped weights and val split are used.
    #[arg(long)]
    pub scenario: PathBuf,
    /// Validation set with images (default data/<family>/val_img, built when missing).
    #[arg(long)]
    pub val: Option<PathBuf>,
    /// Validation frames used (the default: 200 frames of 20 worlds, so the
    /// intervals resample enough worlds).
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Pose-noise levels of Fig. 6, sigma_p (m) = sigma_r (deg).
    #[arg(long, value_delimiter = ',', default_value = "0,0.2,0.4,0.6")]
    pub noise: Vec<f64>,
    /// Use the shipped weights of this family (cross-family generalisation).
    #[arg(long)]
    pub models_from: Option<String>,
    /// Only these models, comma-separated (labels of Table 1).
    #[arg(long, value_delimiter = ',')]
    pub only: Option<Vec<String>>,
    /// Output directory (default out/tables/<family>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Another `v2x tables` output directory whose evaluations (its
    /// evaluations.json: the same weights, val set and frames, by the same
    /// build of this program) are taken instead of recomputed, e.g. from
    /// invocations with disjoint `--only` run side by side (repeat for
    /// several).
    #[arg(long = "cache-from", value_name = "DIR")]
    pub cache_from: Vec<PathBuf>,
}

/// A model in the tables: its label, arch and weight file.
struct Entry {
    label: String,
    arch: DetectorArch,
    weights: PathBuf,
    model: Model,
    /// xxh3 of the weight file: evaluations cached on disk are keyed by it.
    weights_hash: u64,
    /// The training step the weights hold (their `step` metadata), if recorded.
    weights_step: Option<u64>,
}

/// One evaluation as cached in `<out>/evaluations.json`: the scored frames,
/// or why the model could not run.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
enum Cached {
    Frames(Vec<FrameDetections>),
    Skipped(serde_json::Value),
}

/// ptp's scored frames through one lossy codec chain, named as the compression table names it.
type ChainFrames = (String, Vec<FrameDetections>);
/// A Table 1 row: model label, sensor mix, AP (None: could not run).
type ModelRow = (String, String, Option<Evaluation>);
/// A named AP (None: could not run).
type NamedAp = (String, Option<Evaluation>);
/// One line of a sweep: arch and (x, AP) points.
type SweepLine = (String, Vec<(f64, Option<Evaluation>)>);

/// Mixes of Table 2, in the paper's order.
pub const TABLE2_MIXES: &[&str] = &["L", "LC", "LC+C", "LC+L", "LC+LC"];
/// Archs of Table 2.
pub const TABLE2_ARCHS: &[DetectorArch] = &[
    DetectorArch::Late,
    DetectorArch::PyramidLidar,
    DetectorArch::Ptp,
    DetectorArch::Coscoco,
    DetectorArch::Prgaf,
];
/// Archs of the sweeps (Fig. 5 and 6).
pub const SWEEP_ARCHS: &[DetectorArch] = &[
    DetectorArch::Early,
    DetectorArch::Late,
    DetectorArch::PyramidLidar,
    DetectorArch::Ptp,
    DetectorArch::Coscoco,
    DetectorArch::Prgaf,
];

/// The named variant: early fusion run on the family's single-agent weights.
pub const EARLY_ON_SINGLE: &str = "early_on_single_lidar_weights";

/// Runs every table; returns results.json's value.
pub fn tables(args: &TablesArgs) -> Result<serde_json::Value> {
    let out = &args.out.clone().unwrap_or_else(|| default_out(&args.scenario));
    let fam = family(&args.scenario);
    let weights_fam = args.models_from.clone().unwrap_or_else(|| fam.clone());
    let val_dir = args
        .val
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("data/{fam}/val_img")));
    let val = open_or_build(&args.scenario, &val_dir, Split::Val, args.frames.max(1), 10, true, 0)?;
    let n = args.frames.min(val.len());
    if n < args.frames {
        eprintln!(
            "warning: {} holds {} val samples, so the tables score {n} frames, not the {} asked for (remove the directory to rebuild it larger)",
            val_dir.display(),
            val.len(),
            args.frames
        );
    }
    let samples: Vec<Sample> = (0..n).map(|i| val.get(i)).collect::<Result<_, _>>()?;
    // What an evaluation cached on disk depends on beyond its weights and
    // frames: the program that ran it (a rebuilt binary may detect or score
    // differently) and the dataset's contents (a rebuilt one under the same
    // path holds other frames): its meta.json and the size of its samples.
    let program = crate::processes::program_identity("v2x tables")?;
    let dataset = {
        let meta = std::fs::read(val_dir.join("meta.json"))
            .with_context(|| format!("{}: cannot read meta.json", val_dir.display()))?;
        let samples_len = std::fs::metadata(val_dir.join("samples.bin")).map_or(0, |m| m.len());
        xxhash_rust::xxh3::xxh3_64(&meta) ^ samples_len.rotate_left(32)
    };
    // Every model with weights for this family; ablation variants of ptp beside them.
    let mut entries = Vec::new();
    let mut missing = Vec::new();
    let mut add = |label: &str, arch: DetectorArch, weights: PathBuf| -> Result<()> {
        if args.only.as_ref().is_some_and(|o| !o.iter().any(|x| x == label)) {
            return Ok(());
        }
        if !weights.exists() {
            missing.push(json!({"model": label, "weights": weights}));
            return Ok(());
        }
        let model = Model::load(arch, &weights).with_context(|| format!("loading {label}"))?;
        let bytes = std::fs::read(&weights).with_context(|| format!("{}: cannot read", weights.display()))?;
        let weights_step = perception::weights::metadata_of(&bytes, &weights)?
            .get("step")
            .and_then(|s| s.parse().ok());
        entries.push(Entry {
            label: label.to_string(),
            arch,
            weights,
            model,
            weights_hash: xxhash_rust::xxh3::xxh3_64(&bytes),
            weights_step,
        });
        Ok(())
    };
    for arch in DetectorArch::EVALUABLE {
        add(arch.name(), arch, default_weights(arch, &weights_fam))?;
    }
    // Early fusion on the single-agent weights, where the family has its own
    // merged-cloud weights (the row that shows what training on merged clouds adds).
    if default_weights(DetectorArch::Early, &weights_fam) != default_weights(DetectorArch::SingleLidar, &weights_fam) {
        add(
            EARLY_ON_SINGLE,
            DetectorArch::Early,
            default_weights(DetectorArch::SingleLidar, &weights_fam),
        )?;
    }
    // Table 3's ablations (the learnable row is the shipped ptp: every model
    // of a family follows its recipe) and the learned codec.
    for pe in ["none", "depth_height"] {
        add(
            &format!("ptp_pe_{pe}"),
            DetectorArch::Ptp,
            perception::zoo::family_file(&weights_fam, &format!("ptp_pe_{pe}")),
        )?;
    }
    add(
        "ptp_ae32",
        DetectorArch::Ptp,
        perception::zoo::family_file(&weights_fam, "ptp_ae32"),
    )?;
    let find = |label: &str| entries.iter().find(|e| e.label == label);
    // Evaluations an arch cannot run (e.g. a mix without a usable LiDAR), with the reason.
    let skipped = std::cell::RefCell::new(Vec::new());
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("tables [{bar:30}] {pos}/{len} evaluations {msg}").expect("static template"),
    );
    let max_agents = samples.iter().map(|s| s.agents.len()).max().unwrap_or(1);
    // The same evaluation asked twice (Table 2's LC+LC, Fig. 6 at sigma 0,
    // Fig. 5 with every agent are all Table 1 for some archs) runs once.
    let memo: std::cell::RefCell<std::collections::HashMap<String, Option<Evaluation>>> = Default::default();
    // The scored frames behind each evaluation, for intervals and paired differences.
    let scored: std::cell::RefCell<std::collections::HashMap<String, Vec<FrameDetections>>> = Default::default();
    // Evaluations of earlier invocations on the same frames with the same
    // weights, by this program on this val set (the end of every key).
    let this_build = format!("|{program:032x}|{dataset:016x}");
    let cache_path = out.join("evaluations.json");
    let mut cache: std::collections::BTreeMap<String, Cached> = std::fs::read(&cache_path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    for dir in &args.cache_from {
        let path = dir.join("evaluations.json");
        let bytes = std::fs::read(&path).with_context(|| format!("--cache-from {}: cannot read", path.display()))?;
        let other: std::collections::BTreeMap<String, Cached> = serde_json::from_slice(&bytes)
            .with_context(|| format!("--cache-from {}: not a v2x tables evaluation cache", path.display()))?;
        let before = cache.len();
        for (key, evaluation) in other.into_iter().filter(|(k, _)| k.ends_with(&this_build)) {
            cache.entry(key).or_insert(evaluation);
        }
        if cache.len() == before {
            eprintln!(
                "warning: --cache-from {}: no evaluation of this program on this val set to take (another build's, or the same as this directory's)",
                dir.display()
            );
        }
    }
    // Evaluations of another build or val set can never be read again: dropped.
    let held = cache.len();
    cache.retain(|k, _| k.ends_with(&this_build));
    if !args.cache_from.is_empty() || cache.len() < held {
        // The merged cache is this directory's from now on.
        std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
        std::fs::write(&cache_path, serde_json::to_vec(&cache)?)
            .with_context(|| format!("{}: cannot write", cache_path.display()))?;
    }
    let disk = std::cell::RefCell::new(cache);
    let evaluate_once = |e: &Entry, mix: &SensorMix, sigma: f64, agents: Option<usize>| -> Cached {
        bar.set_message(format!("{} {} sigma {sigma}", e.label, mix.name()));
        let mut frames = Vec::with_capacity(samples.len());
        for s in &samples {
            let mut s = s.clone();
            if let Some(k) = agents {
                let ego = s.ego();
                let mut kept = 0;
                s.agents = s
                    .agents
                    .into_iter()
                    .enumerate()
                    .filter(|(i, _)| {
                        let keep = *i == ego || kept + 1 < k;
                        if *i != ego && keep {
                            kept += 1;
                        }
                        keep
                    })
                    .map(|(_, a)| a)
                    .collect();
            }
            let offsets = pose_offsets(sigma, s.seed, s.agents.len(), s.frame);
            apply_pose_noise(&mut s, &offsets);
            let ego = &s.agents[s.ego()];
            let dets = match e.model.detect(&s, mix) {
                Ok(d) => d,
                Err(err) => {
                    return Cached::Skipped(json!({"model": e.label, "mix": mix.name(), "sigma": sigma,
                        "agents": agents, "reason": err.to_string()}));
                }
            };
            frames.push(FrameDetections {
                seed: s.seed,
                frame: s.frame,
                agent: ego.name.clone(),
                detections: dets,
                gt: eval_gt(ego, &e.model.cfg().grid),
            });
        }
        Cached::Frames(frames)
    };
    let run = |e: &Entry, mix: &SensorMix, sigma: f64, agents: Option<usize>| -> Option<Evaluation> {
        let agents = agents.filter(|&k| k < max_agents);
        let key = format!("{}|{}|{sigma}|{agents:?}", e.label, mix.name());
        if let Some(hit) = memo.borrow().get(&key) {
            bar.inc(1);
            return hit.clone();
        }
        let disk_key = format!(
            "{key}|{:016x}|{}|{}{this_build}",
            e.weights_hash,
            val_dir.display(),
            samples.len()
        );
        let cached = disk.borrow().get(&disk_key).cloned();
        let fresh = cached.is_none();
        let c = cached.unwrap_or_else(|| evaluate_once(e, mix, sigma, agents));
        bar.inc(1);
        let result = match &c {
            Cached::Frames(frames) => {
                scored.borrow_mut().insert(key.clone(), frames.clone());
                Some(score(frames))
            }
            Cached::Skipped(why) => {
                skipped.borrow_mut().push(why.clone());
                None
            }
        };
        if fresh {
            disk.borrow_mut().insert(disk_key, c);
            // Written after every new evaluation, so an interrupted run keeps its work.
            if let Ok(bytes) = serde_json::to_vec(&*disk.borrow()) {
                let _ = std::fs::create_dir_all(out);
                let _ = std::fs::write(&cache_path, bytes);
            }
        }
        memo.borrow_mut().insert(key, result.clone());
        result
    };
    bar.set_length(
        (entries.len()
            + TABLE2_ARCHS.len() * TABLE2_MIXES.len()
            + (SWEEP_ARCHS.len() + 1) * (args.noise.len() + max_agents)) as u64,
    );
    let ap = ap_json;
    // Table 1.
    let mut t1 = Vec::new();
    let mut t1_frames: Vec<(String, Vec<FrameDetections>)> = Vec::new();
    for e in &entries {
        let mix = e.model.default_mix();
        t1.push((e.label.clone(), mix.name(), run(e, &mix, 0.0, None)));
        if let Some(frames) = scored.borrow().get(&format!("{}|{}|0|None", e.label, mix.name())) {
            t1_frames.push((e.label.clone(), frames.clone()));
        }
    }
    let trust = crate::commands::tables_intervals::table1(&t1_frames)?;
    // Table 2.
    let mut t2 = Vec::new();
    for &arch in TABLE2_ARCHS {
        let Some(e) = find(arch.name()) else { continue };
        let row: Vec<(String, Option<Evaluation>)> = TABLE2_MIXES
            .iter()
            .map(|m| {
                let mix = SensorMix::parse(m).expect("static mixes parse");
                (m.to_string(), run(e, &mix, 0.0, None))
            })
            .collect();
        t2.push((arch.name().to_string(), row));
    }
    // Table 3.
    let t3_rows = [
        ("no cross-modal attention (pyramid_lidar)", "pyramid_lidar"),
        ("RG-Attn, no positional encoding", "ptp_pe_none"),
        ("RG-Attn, learnable encoding", "ptp"),
        ("RG-Attn, depth-height hybrid", "ptp_pe_depth_height"),
    ];
    let t3: Vec<(String, Option<Evaluation>)> = t3_rows
        .iter()
        .map(|(name, label)| {
            let r = t1.iter().find(|r| r.0 == *label).and_then(|r| r.2.clone());
            (name.to_string(), r)
        })
        .collect();
    // Fig. 6: pose noise; Fig. 5: number of agents.
    let mut fig6 = Vec::new();
    let mut fig5 = Vec::new();
    let sweep_labels = SWEEP_ARCHS.iter().map(|a| a.name()).chain([EARLY_ON_SINGLE]);
    for label in sweep_labels {
        let Some(e) = find(label) else { continue };
        let mix = e.model.default_mix();
        let pts: Vec<(f64, Option<Evaluation>)> = args.noise.iter().map(|&s| (s, run(e, &mix, s, None))).collect();
        fig6.push((label.to_string(), pts));
        let pts: Vec<(f64, Option<Evaluation>)> = (1..=max_agents)
            .map(|k| (k as f64, run(e, &mix, 0.0, Some(k))))
            .collect();
        fig5.push((label.to_string(), pts));
    }
    bar.finish_and_clear();
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let series = |rows: &[SweepLine], pick: fn(&Evaluation) -> f64| -> Vec<Series> {
        rows.iter()
            .map(|(name, pts)| Series {
                name: name.clone(),
                points: pts
                    .iter()
                    .filter_map(|(x, e)| e.as_ref().map(|e| (*x, pick(e))))
                    .collect(),
            })
            .collect()
    };
    line_chart(
        &out.join("fig6_pose_noise.png"),
        &format!("{fam}: AP50 vs pose noise"),
        "sigma_p (m) = sigma_r (deg)",
        "AP50",
        &series(&fig6, |e| e.ap50),
    )?;
    line_chart(
        &out.join("fig5_agents.png"),
        &format!("{fam}: AP50 vs agents"),
        "agents taking part",
        "AP50",
        &series(&fig5, |e| e.ap50),
    )?;
    let models: Vec<(&str, &Model)> = entries.iter().map(|e| (e.label.as_str(), &e.model)).collect();
    let (fig7_md, fig7) = crate::commands::tables_fig7::fig7(&models, &samples, &t1_frames, out)?;
    let payloads = payload_sizes(&entries, &samples);
    let (compression, codec_frames) = compression(&entries, &samples, &t1)?;
    // Intervals of Table 2, Fig. 5/6 and the codecs, and their paired differences.
    let frames_of = |label: &str, setting: &Setting| -> Option<Vec<FrameDetections>> {
        let e = find(label)?;
        let default = e.model.default_mix().name();
        let key = match setting {
            Setting::Default => format!("{label}|{default}|0|None"),
            Setting::Mix(m) => format!("{label}|{m}|0|None"),
            Setting::Sigma(s) => format!("{label}|{default}|{s}|None"),
            Setting::Agents(k) => format!("{label}|{default}|0|{:?}", Some(*k).filter(|&k| k < max_agents)),
            Setting::Codec(c) => {
                return codec_frames
                    .iter()
                    .find(|(name, _)| name == c && label == "ptp")
                    .map(|(_, f)| f.clone());
            }
        };
        scored.borrow().get(&key).cloned()
    };
    let table2_archs: Vec<&str> = TABLE2_ARCHS.iter().map(|a| a.name()).collect();
    let sweep_labels: Vec<&str> = SWEEP_ARCHS.iter().map(|a| a.name()).chain([EARLY_ON_SINGLE]).collect();
    let codec_names: Vec<String> = codec_frames.iter().map(|(n, _)| n.clone()).collect();
    let evaluated = crate::commands::tables_settings::Evaluated {
        table2_archs: &table2_archs,
        mixes: TABLE2_MIXES,
        sweep_labels: &sweep_labels,
        noise: &args.noise,
        max_agents,
        codecs: &codec_names,
    };
    let settings_trust = crate::commands::tables_settings::settings(&evaluated, &frames_of)?;
    // The training behind each evaluated model, under its family recipe's plateau rule.
    let (rule, rule_source) = crate::commands::tables_training::plateau_rule(&weights_fam)?;
    let trained_models: Vec<crate::commands::tables_training::Evaluated> = entries
        .iter()
        .map(|e| crate::commands::tables_training::Evaluated {
            label: &e.label,
            weights: &e.weights,
            weights_step: e.weights_step,
        })
        .collect();
    let trained = crate::commands::tables_training::training(&trained_models, &rule);
    let mut md = markdown(&fam, &weights_fam, n, &t1, &t2, &t3, &fig6, &fig5, &payloads, &missing);
    md += &crate::commands::tables_training::markdown(&trained, &rule, &rule_source);
    md += &trust.markdown();
    md += &compression_markdown(&compression);
    md += &settings_trust.markdown();
    md += &fig7_md;
    std::fs::write(out.join("tables.md"), &md).with_context(|| format!("{}: cannot write tables.md", out.display()))?;
    let result = json!({
        "family": fam,
        "weights_family": weights_fam,
        "val": val_dir,
        "frames": n,
        "models": entries.iter().map(|e| json!({"label": e.label, "arch": e.arch.name(), "weights": e.weights})).collect::<Vec<_>>(),
        "missing": missing,
        "skipped": skipped.borrow().clone(),
        "table1": t1.iter().map(|(l, m, e)| json!({"model": l, "mix": m, "ap": ap(e)})).collect::<Vec<_>>(),
        "table2": t2.iter().map(|(a, row)| json!({"arch": a, "mixes": row.iter().map(|(m, e)| json!({"mix": m, "ap": ap(e)})).collect::<Vec<_>>()})).collect::<Vec<_>>(),
        "table3": t3.iter().map(|(n, e)| json!({"variant": n, "ap": ap(e)})).collect::<Vec<_>>(),
        "fig6_pose_noise": fig6.iter().map(|(a, pts)| json!({"arch": a, "points": pts.iter().map(|(x, e)| json!({"sigma": x, "ap": ap(e)})).collect::<Vec<_>>()})).collect::<Vec<_>>(),
        "fig5_agents": fig5.iter().map(|(a, pts)| json!({"arch": a, "points": pts.iter().map(|(x, e)| json!({"agents": x, "ap": ap(e)})).collect::<Vec<_>>()})).collect::<Vec<_>>(),
        "payload_bytes": payloads,
        "compression": compression,
        "training": trained,
        "table1_intervals": trust.intervals,
        "table1_differences": trust.differences,
        "settings_intervals": settings_trust.grids,
        "settings_differences": settings_trust.differences,
        "fig7": fig7,
    });
    std::fs::write(out.join("results.json"), serde_json::to_string_pretty(&result)?)
        .with_context(|| format!("{}: cannot write results.json", out.display()))?;
    Ok(result)
}

/// Bytes one non-ego agent puts on the air per frame for each payload kind
/// (uncompressed f32; raw points at 16 B per point, boxes at 32 B).
fn payload_sizes(entries: &[Entry], samples: &[Sample]) -> serde_json::Value {
    let others: Vec<&perception::sample::AgentSample> = samples
        .iter()
        .flat_map(|s| s.agents.iter().filter(|a| !a.ego))
        .collect();
    let mean = |f: &dyn Fn(&perception::sample::AgentSample) -> usize| -> f64 {
        others.iter().map(|a| f(a) as f64).sum::<f64>() / others.len().max(1) as f64
    };
    let points = mean(&|a| a.points.len() * 16);
    let cams = mean(&|a| a.cameras.len());
    let Some(cfg) = entries.first().map(|e| e.model.cfg().clone()) else {
        return json!({});
    };
    let (h, w) = cfg.head_shape();
    let bev = cfg.levels[0].channels * h * w * 4;
    let cam = cfg.camera.c2 * cfg.camera.h2 * cfg.camera.w2 * 4;
    json!({
        "raw_points (early)": points,
        "boxes (late, 100 max)": 100 * 32,
        "lidar_bev level 0 (pyramid_lidar, ptp, coscoco, prgaf)": bev,
        "camera features per camera (coscoco, prgaf)": cam,
        "cameras per agent": cams,
    })
}

/// The shared level-0 map of `ptp` under every codec: measured bytes on 10
/// frames (lossless and quantising chains of the channel emulator, and the
/// learned codec's latent), with the AP of `ptp` and `ptp_ae32` from Table 1.
/// With the table, ptp's scored frames through each lossy chain (for their
/// intervals and paired differences).
fn compression(
    entries: &[Entry],
    samples: &[Sample],
    t1: &[ModelRow],
) -> Result<(serde_json::Value, Vec<ChainFrames>)> {
    let Some(ptp) = entries.iter().find(|e| e.label == "ptp") else {
        return Ok((json!(null), Vec::new()));
    };
    let Model::Coop(m) = &ptp.model else {
        return Ok((json!(null), Vec::new()));
    };
    let mut maps: Vec<Vec<f32>> = Vec::new();
    let mut shape = Vec::new();
    for s in samples.iter().take(10) {
        let inputs =
            perception::coop_input::inference_inputs(s, &SensorMix::FULL, &m.cfg.camera, &candle_core::Device::Cpu)?;
        for t in m.forward(&[inputs], false, None)?.shared {
            shape = t.dims()[1..].iter().map(|&d| d as u32).collect();
            maps.push(t.flatten_all()?.to_vec1()?);
        }
    }
    if maps.is_empty() {
        return Ok((json!(null), Vec::new()));
    }
    use wire::CodecId::*;
    let chains: [(&str, Vec<wire::CodecId>); 5] = [
        ("none (f32)", vec![]),
        ("lz4", vec![Lz4]),
        ("zlib", vec![Zlib]),
        ("f16 + lz4", vec![F16, Lz4]),
        ("int8 + zlib", vec![Int8, Zlib]),
    ];
    let ap_of = |label: &str| t1.iter().find(|r| r.0 == label).and_then(|r| r.2.clone());
    let mut rows = Vec::new();
    let mut lossy_frames = Vec::new();
    for (name, stages) in chains {
        let lossy = stages
            .iter()
            .any(|c| matches!(c, wire::CodecId::F16 | wire::CodecId::Int8));
        let chain = wire::codec::Chain { stages, zlib_level: 6 };
        let mut total = 0usize;
        for v in &maps {
            let raw: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            total += chain.encode(&raw, wire::DType::F32, &shape)?.len();
        }
        // A lossless chain keeps ptp's AP; a lossy one is scored on what the receiver decodes.
        let ap = if lossy {
            let frames = frames_through_chain(m, samples, &chain)?;
            let ap = score(&frames);
            lossy_frames.push((name.to_string(), frames));
            Some(ap)
        } else {
            ap_of("ptp")
        };
        rows.push(
            json!({"codec": name, "bytes_per_agent_frame": total as f64 / maps.len() as f64, "ap": ap_json(&ap)}),
        );
    }
    let raw = shape.iter().product::<u32>() as f64 * 4.0;
    let mut learned = json!(null);
    if let Some(e) = entries.iter().find(|e| e.label == "ptp_ae32")
        && let Model::Coop(am) = &e.model
        && let Some(c) = &am.codec
    {
        learned = json!({"ratio": c.ratio, "bytes_per_agent_frame": raw / c.ratio as f64,
            "ap": ap_json(&ap_of("ptp_ae32"))});
    }
    let table = json!({
        "map_shape": shape,
        "frames": maps.len(),
        "chains": rows,
        "ptp_ap": ap_json(&ap_of("ptp")),
        "autoencoder": learned,
    });
    Ok((table, lossy_frames))
}

/// ptp's scored frames when every partner's level-0 map crosses `chain`
/// (encoded at the sender, decoded at the receiver) before fusion, as in
/// `v2x run`.
fn frames_through_chain(
    m: &perception::architectures::CoopDetector,
    samples: &[Sample],
    chain: &wire::codec::Chain,
) -> Result<Vec<FrameDetections>> {
    let dev = candle_core::Device::Cpu;
    let mut frames = Vec::with_capacity(samples.len());
    for s in samples {
        let mut inputs = perception::coop_input::inference_inputs(s, &m.arch.training_mix(), &m.cfg.camera, &dev)?;
        for a in inputs.iter_mut().filter(|a| !a.is_ego) {
            let Some(map) = m.agent_features(a)?.level0 else {
                continue;
            };
            let dims: Vec<u32> = map.dims()[1..].iter().map(|&d| d as u32).collect();
            let raw: Vec<u8> = map
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect();
            let back = wire::codec::decode(
                &chain.encode(&raw, wire::DType::F32, &dims)?,
                &chain.stages,
                wire::DType::F32,
                &dims,
            )?;
            let values: Vec<f32> = back
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect();
            // ptp painted the map at the sender: its points and cameras stay there.
            a.level0 = Some(candle_core::Tensor::from_vec(values, map.dims(), &dev)?);
            a.points = None;
            a.cameras.clear();
        }
        let ego = &s.agents[s.ego()];
        frames.push(FrameDetections {
            seed: s.seed,
            frame: s.frame,
            agent: ego.name.clone(),
            detections: m.detect(&[inputs])?.remove(0),
            gt: eval_gt(ego, &m.cfg.grid),
        });
    }
    Ok(frames)
}

fn compression_markdown(c: &serde_json::Value) -> String {
    if c.is_null() {
        return "\n## Compression\n\nNo `ptp` weights: not measured.\n".into();
    }
    let mut s = format!(
        "\n## Compression of the shared map (ptp, level 0 {}, {} agent-frames)\n\n| codec | bytes per agent and frame | AP30 | AP50 | AP70 |\n|---|---|---|---|---|\n",
        serde_json::to_string(&c["map_shape"]).unwrap_or_default(),
        c["frames"]
    );
    let ap = |a: &serde_json::Value| {
        if a.is_null() {
            "/ | / | /".to_string()
        } else {
            format!(
                "{:.3} | {:.3} | {:.3}",
                a["ap30"].as_f64().unwrap_or(0.0),
                a["ap50"].as_f64().unwrap_or(0.0),
                a["ap70"].as_f64().unwrap_or(0.0)
            )
        }
    };
    for r in c["chains"].as_array().into_iter().flatten() {
        let name = r["codec"].as_str().unwrap_or("");
        let a = ap(&r["ap"]);
        s += &format!(
            "| {name} | {:.0} | {a} |\n",
            r["bytes_per_agent_frame"].as_f64().unwrap_or(0.0)
        );
    }
    let ae = &c["autoencoder"];
    if !ae.is_null() {
        s += &format!(
            "| learned autoencoder x{} | {:.0} | {} |\n",
            ae["ratio"],
            ae["bytes_per_agent_frame"].as_f64().unwrap_or(0.0),
            ap(&ae["ap"])
        );
    }
    s
}

/// An AP block as JSON (null: the evaluation could not run).
fn ap_json(e: &Option<Evaluation>) -> serde_json::Value {
    match e {
        Some(e) => json!({"ap30": e.ap30, "ap50": e.ap50, "ap70": e.ap70}),
        None => json!(null),
    }
}

fn fmt(e: &Option<Evaluation>) -> String {
    match e {
        Some(e) => format!("{:.3} | {:.3} | {:.3}", e.ap30, e.ap50, e.ap70),
        None => "/ | / | /".into(),
    }
}

#[allow(clippy::too_many_arguments)]
fn markdown(
    fam: &str,
    weights_fam: &str,
    n: usize,
    t1: &[ModelRow],
    t2: &[(String, Vec<NamedAp>)],
    t3: &[NamedAp],
    fig6: &[SweepLine],
    fig5: &[SweepLine],
    payloads: &serde_json::Value,
    missing: &[serde_json::Value],
) -> String {
    let mut s = format!(
        "# Results on `{fam}` (first {n} frames of the val split)\n\nWritten by `v2x tables`; weights trained on `{weights_fam}`.\n\n"
    );
    s += "## Table 1: AP of every architecture\n\n| model | mix | AP30 | AP50 | AP70 |\n|---|---|---|---|---|\n";
    for (l, m, e) in t1 {
        s += &format!("| {l} | {m} | {} |\n", fmt(e));
    }
    s += "\n## Table 2: sensor mixes (AP30 / AP50 / AP70; `/`: the arch cannot run the mix)\n\n| arch |";
    for m in TABLE2_MIXES {
        s += &format!(" {m} |");
    }
    s += "\n|---|";
    for _ in TABLE2_MIXES {
        s += "---|";
    }
    s += "\n";
    for (a, row) in t2 {
        s += &format!("| {a} |");
        for (_, e) in row {
            s += &match e {
                Some(e) => format!(" {:.3} / {:.3} / {:.3} |", e.ap30, e.ap50, e.ap70),
                None => " / |".into(),
            };
        }
        s += "\n";
    }
    s += "\n## Table 3: RG-Attn positional encoding in PTP\n\n| variant | AP30 | AP50 | AP70 |\n|---|---|---|---|\n";
    for (v, e) in t3 {
        s += &format!("| {v} | {} |\n", fmt(e));
    }
    let sweep = |s: &mut String, title: &str, x: &str, rows: &[SweepLine]| {
        *s += &format!("\n## {title} (AP50)\n\n| arch |");
        if let Some((_, pts)) = rows.first() {
            for (v, _) in pts {
                *s += &format!(" {x} {v} |");
            }
            *s += "\n|---|";
            for _ in pts {
                *s += "---|";
            }
            *s += "\n";
        }
        for (a, pts) in rows {
            *s += &format!("| {a} |");
            for (_, e) in pts {
                *s += &match e {
                    Some(e) => format!(" {:.3} |", e.ap50),
                    None => " / |".into(),
                };
            }
            *s += "\n";
        }
    };
    sweep(&mut s, "Fig. 6: pose noise, sigma_p (m) = sigma_r (deg)", "sigma", fig6);
    sweep(&mut s, "Fig. 5: number of agents", "agents", fig5);
    s += "\n## Payload bytes per agent and frame (uncompressed)\n\n| payload | bytes |\n|---|---|\n";
    if let Some(m) = payloads.as_object() {
        for (k, v) in m {
            s += &format!("| {k} | {:.0} |\n", v.as_f64().unwrap_or(0.0));
        }
    }
    if !missing.is_empty() {
        s += "\n## Not evaluated (no weights)\n\n";
        for m in missing {
            s += &format!("- {} ({})\n", m["model"].as_str().unwrap_or(""), m["weights"]);
        }
    }
    s
}

/// The default output directory of `v2x tables`.
pub fn default_out(scenario: &Path) -> PathBuf {
    PathBuf::from(format!("out/tables/{}", family(scenario)))
}
