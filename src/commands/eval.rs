//! `v2x eval`: runs a trained detector on the frames of a scenario as given
//! (so `--set world.seed=N` evaluates on unseen worlds; `--seeds` on several,
//! pooled, with 95% intervals from resampling the worlds) and writes
//! `report.json` (the AP block, recall by LiDAR visibility), `detections.json` (boxes and GT per frame,
//! ego frame) and `bev_*.png` pictures of predictions against GT.

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use perception::coop_input::{SensorMix, apply_pose_noise, crop_partner_points};
use perception::eval::{FrameDetections, eval_gt, score};
use perception::sample::capture_sample;
use perception::zoo::Model;
use sim::scenario::DetectorArch;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `v2x eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub arch: DetectorArch,
    #[arg(long)]
    pub scenario: PathBuf,
    #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
    pub overrides: Vec<String>,
    /// Weight file (default models/<family>/<arch>.safetensors, family = the scenario's file stem).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Frames A..B with B excluded (default: all of world.frames).
    #[arg(long)]
    pub frames: Option<String>,
    /// Evaluate on each of these worlds (`A..B` or `S1,S2,...`, each as
    /// `world.seed`) and pool them: report.json then gives the pooled AP
    /// with 95% intervals from resampling the worlds, and each world's AP.
    #[arg(long)]
    pub seeds: Option<crate::frame_range::Seeds>,
    /// BEV pictures to write.
    #[arg(long, default_value_t = 4)]
    pub pictures: usize,
    /// At each picture frame also write the classification-head heatmaps
    /// (one PNG per anchor yaw, one fixed colour scale) of the model and,
    /// for an arch with cameras, of its LiDAR-only counterpart's shipped
    /// weights (pyramid_lidar; single_lidar for single_lc): the paper's Fig. 7.
    #[arg(long)]
    pub heatmaps: bool,
    /// Sensor mix: the ego's modality, then every other agent's (LC, LC+L,
    /// LC+C, LC+LC, L+L, ...). Default: every agent with every sensor the arch uses.
    #[arg(long)]
    pub mix: Option<String>,
    /// Pose error of the other agents: sigma_p (m) = sigma_r (deg), Gaussian, seeded per frame.
    #[arg(long, default_value_t = 0.0)]
    pub pose_noise: f64,
    /// Diagnostic: drop every partner point outside that partner's own
    /// BEV grid before fusion, so early fusion covers only what a
    /// partner's feature map (intermediate) or detections (late) cover.
    #[arg(long)]
    pub crop_partners: bool,
    #[arg(long)]
    pub out: PathBuf,
}

/// Loads the model of an arch (the per-family default weights unless given).
pub fn load_model(arch: DetectorArch, scenario: &Path, weights: Option<&Path>) -> Result<(Model, PathBuf)> {
    if arch == DetectorArch::None {
        bail!("--arch none: unknown architecture (known: {})", DetectorArch::known());
    }
    let path = weights
        .map(Path::to_path_buf)
        .unwrap_or_else(|| perception::zoo::default_weights(arch, &perception::zoo::family(scenario)));
    if !path.exists() {
        bail!(
            "{}: no weights for `{}` (train them with `v2x train --arch {}` or pass --weights)",
            path.display(),
            arch.name(),
            perception::zoo::weights_model(arch).name()
        );
    }
    Ok((Model::load(arch, &path)?, path))
}

/// The pose offsets of a frame's agents: the channel emulator's draw with
/// sigma_p = `sigma` m and sigma_r = `sigma` deg, seeded by (seed, agent, frame).
pub fn pose_offsets(sigma: f64, seed: u64, agents: usize, frame: u64) -> Vec<[f64; 3]> {
    if sigma <= 0.0 {
        return Vec::new();
    }
    let noise = channel_emulator::pose_noise::PoseNoise {
        sigma_p_m: sigma,
        sigma_r_deg: sigma,
        ..Default::default()
    };
    (0..agents)
        .map(|a| {
            let o = channel_emulator::pose_noise::draw(&noise, seed, a, frame);
            [o.dx, o.dy, o.dyaw]
        })
        .collect()
}

/// What one world's evaluation gave.
#[derive(Default)]
struct Scored {
    frames: Vec<FrameDetections>,
    visibility: Vec<Vec<perception::visibility::GtVisibility>>,
    forward_s: Vec<f64>,
}

/// Runs the evaluation; returns the report JSON.
pub fn eval(args: &EvalArgs) -> Result<serde_json::Value> {
    let (model, weights) = load_model(args.arch, &args.scenario, args.weights.as_deref())?;
    let worlds: Vec<Vec<String>> = match &args.seeds {
        None => vec![args.overrides.clone()],
        Some(seeds) => seeds
            .0
            .iter()
            .map(|s| {
                let mut sets = args.overrides.clone();
                sets.push(format!("world.seed={s}"));
                sets
            })
            .collect(),
    };
    let scenario = sim::scenario::load(&args.scenario, &worlds[0])?;
    let mix = match &args.mix {
        Some(m) => SensorMix::parse(m).with_context(|| format!("--mix {m}: expected e.g. LC, LC+L, LC+C, L+L"))?,
        None => model.default_mix(),
    };
    let cfg = model.cfg().clone();
    let range = match &args.frames {
        Some(text) => crate::frame_range::parse_frames(text, scenario.world.frames).map_err(anyhow::Error::msg)?,
        None => 0..scenario.world.frames,
    };
    if args.heatmaps && args.arch == DetectorArch::Late {
        bail!("--heatmaps: late fusion merges boxes and has no head map to draw");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let counterpart = match perception::heatmap::lidar_counterpart(args.arch) {
        Some(arch) if args.heatmaps => {
            let (m, path) = load_model(arch, &args.scenario, None)
                .with_context(|| format!("--heatmaps: the LiDAR-only counterpart {}", arch.name()))?;
            println!("heatmaps beside {} ({})", arch.name(), path.display());
            let mix = m.default_mix();
            Some((arch, m, mix))
        }
        _ => None,
    };
    let mut all = Scored::default();
    let mut per_world = Vec::new();
    for (i, sets) in worlds.iter().enumerate() {
        let world = sim::scenario::load(&args.scenario, sets)?;
        // Pictures of the first world only.
        let scored = eval_world(
            args,
            &model,
            &mix,
            &world,
            range.clone(),
            if i == 0 { args.pictures } else { 0 },
            counterpart.as_ref(),
        )?;
        per_world.push(serde_json::json!({"seed": world.world.seed, "ap": score(&scored.frames)}));
        all.frames.extend(scored.frames);
        all.visibility.extend(scored.visibility);
        all.forward_s.extend(scored.forward_s);
    }
    let Scored {
        frames,
        visibility,
        mut forward_s,
    } = all;
    let e = score(&frames);
    let recall =
        perception::visibility::recall_by_visibility(&frames, &visibility, perception::visibility::TARGET_PRECISION);
    let per_frame: Vec<serde_json::Value> = frames
        .iter()
        .map(|f| {
            let tp = |t: f64| {
                perception::ap::match_frame(&f.detections, &f.gt, t)
                    .scored
                    .iter()
                    .filter(|x| x.1)
                    .count()
            };
            serde_json::json!({"seed": f.seed, "frame": f.frame, "gt": f.gt.len(), "detections": f.detections.len(),
                "tp30": tp(0.3), "tp50": tp(0.5), "tp70": tp(0.7)})
        })
        .collect();
    forward_s.sort_by(f64::total_cmp);
    let median_ms = forward_s.get(forward_s.len() / 2).copied().unwrap_or(0.0) * 1e3;
    let mut report = serde_json::json!({
        "arch": args.arch.name(),
        "weights": weights,
        "profile": cfg.profile,
        "mix": mix.name(),
        "pose_noise": {"sigma_p_m": args.pose_noise, "sigma_r_deg": args.pose_noise},
        "partners_cropped_to_own_grid": args.crop_partners,
        "scenario": args.scenario,
        "overrides": args.overrides,
        "seed": scenario.world.seed,
        "frames": [range.start, range.end],
        "gt_rule": "vehicles seen by any sensor of any agent (>= 1 LiDAR point or >= 30 camera pixels), centre inside the grid",
        "detector_ms_median": median_ms,
        "ap": e,
        "recall_by_visibility": recall,
        "per_frame": per_frame,
    });
    // Beside each AP its 95% interval from resampling the worlds (frames
    // of one world are correlated); one world has no spread to resample,
    // so its interval is the AP itself (`worlds` says so: use --seeds).
    let ci =
        perception::bootstrap::ap_intervals(&frames, perception::bootstrap::RESAMPLES, perception::bootstrap::SEED)?;
    report["ap"]["ci95"] = serde_json::json!({
        "ap30": ci.ap30_ci,
        "ap50": ci.ap50_ci,
        "ap70": ci.ap70_ci,
        "worlds": ci.worlds,
        "resamples": ci.resamples,
        "seed": perception::bootstrap::SEED,
    });
    if let Some(seeds) = &args.seeds {
        // One seed no longer describes the frames: `seeds` does (scenario.toml is the first world's).
        report["seed"] = serde_json::Value::Null;
        report["seeds"] = serde_json::json!(seeds.0);
        report["per_world"] = serde_json::json!(per_world);
    }
    write_json(&args.out.join("report.json"), &report)?;
    write_json(&args.out.join("detections.json"), &serde_json::to_value(&frames)?)?;
    let resolved = toml::to_string_pretty(&scenario).context("serialising the resolved scenario")?;
    std::fs::write(args.out.join("scenario.toml"), resolved)
        .with_context(|| format!("{}: cannot write scenario.toml", args.out.display()))?;
    Ok(report)
}

/// One world's frames `range`, detected and scored; `pictures` BEV
/// pictures spread over them.
fn eval_world(
    args: &EvalArgs,
    model: &Model,
    mix: &SensorMix,
    scenario: &sim::Scenario,
    range: std::ops::Range<u64>,
    pictures: usize,
    counterpart: Option<&(DetectorArch, Model, SensorMix)>,
) -> Result<Scored> {
    let cfg = model.cfg();
    let simulator = sim::Simulator::new(scenario);
    let n = (range.end - range.start) as usize;
    let pictures: Vec<u64> = (0..pictures.min(n))
        .map(|k| range.start + (k * n / pictures.max(1)) as u64)
        .collect();
    let bar = ProgressBar::new(n as u64).with_style(
        ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} frames {per_sec}").expect("static template"),
    );
    let mut out = Scored::default();
    for f in range.clone() {
        let mut s = capture_sample(&simulator, f, model.uses_cameras());
        let offsets = pose_offsets(args.pose_noise, scenario.world.seed, s.agents.len(), f);
        apply_pose_noise(&mut s, &offsets);
        if args.crop_partners {
            crop_partner_points(&mut s, &cfg.grid);
        }
        let ego = &s.agents[s.ego()];
        let t = Instant::now();
        let dets = model
            .detect(&s, mix)
            .with_context(|| format!("frame {f} with sensor mix {}", mix.name()))?;
        out.forward_s.push(t.elapsed().as_secs_f64());
        let fd = FrameDetections {
            seed: s.seed,
            frame: f,
            agent: ego.name.clone(),
            detections: dets,
            gt: eval_gt(ego, &cfg.grid),
        };
        out.visibility
            .push(perception::visibility::gt_visibility(&s, &cfg.grid));
        if pictures.contains(&f) {
            let path = args.out.join(format!("bev_{f:06}.png"));
            let pts = if args.arch == DetectorArch::SingleLidar {
                ego.points.clone()
            } else {
                perception::coop::merged_points(&s)
            };
            let layer = crate::commands::bev_picture::Layer {
                detections: &fd.detections,
                colour: crate::commands::bev_picture::DETECTION_COLOUR,
            };
            crate::commands::bev_picture::draw(&cfg.grid, &pts, &fd.gt, &[layer], &path)?;
            if args.heatmaps {
                use crate::commands::heatmaps::{Drawn, write};
                let mut drawn = vec![Drawn {
                    label: args.arch.name(),
                    model,
                    mix,
                }];
                if let Some((arch, m, mix)) = counterpart {
                    drawn.push(Drawn {
                        label: arch.name(),
                        model: m,
                        mix,
                    });
                }
                write(&args.out, &format!("heat_{f:06}"), &s, &drawn)?;
            }
        }
        out.frames.push(fd);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(out)
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
}
