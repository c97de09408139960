//! `v2x eval`: runs a trained detector on the frames of a scenario as given
//! (so `--set world.seed=N` evaluates on unseen worlds) and writes
//! `report.json` (the AP block), `detections.json` (boxes and GT per frame,
//! ego frame) and `bev_*.png` pictures of predictions against GT.

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use perception::boxes::Box3;
use perception::config::ModelConfig;
use perception::detector::LidarDetector;
use perception::eval::{FrameDetections, eval_gt, score};
use perception::sample::capture_sample;
use sim::viz::Canvas;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `v2x eval`.
#[derive(Debug, Clone)]
pub struct EvalArgs {
    pub arch: String,
    pub scenario: PathBuf,
    pub overrides: Vec<String>,
    pub weights: Option<PathBuf>,
    /// Frames A..B (default: all of world.frames).
    pub frames: Option<String>,
    /// How many BEV pictures to write (evenly spread over the frames).
    pub pictures: usize,
    pub out: PathBuf,
}

/// Architectures `v2x eval` runs: the single-agent detector and the two
/// non-learned cooperative baselines built on its weights.
pub const EVAL_ARCHS: &[&str] = &["single_lidar", "early", "late"];

/// The trained model an arch runs on: early and late fusion reuse the
/// single-agent detector (not retrained on merged clouds), so for now every
/// arch maps to `single_lidar`.
fn model_of(_arch: &str) -> &'static str {
    "single_lidar"
}

/// The weights `v2x eval` uses for an arch when `--weights` is not given.
pub fn default_weights(arch: &str) -> PathBuf {
    PathBuf::from(format!("models/{}.safetensors", model_of(arch)))
}

/// Loads a detector from a weight file, checking arch and profile.
pub fn load_detector(arch: &str, path: &Path) -> Result<LidarDetector> {
    Ok(LidarDetector::load(path, arch)?)
}

/// Runs the evaluation; returns the report JSON.
pub fn eval(args: &EvalArgs) -> Result<serde_json::Value> {
    if !EVAL_ARCHS.contains(&args.arch.as_str()) {
        bail!(
            "--arch {}: unknown architecture (known: {})",
            args.arch,
            EVAL_ARCHS.join(", ")
        );
    }
    let scenario = sim::scenario::load(&args.scenario, &args.overrides)?;
    let weights = args.weights.clone().unwrap_or_else(|| default_weights(&args.arch));
    let det = load_detector(model_of(&args.arch), &weights)?;
    let range = match &args.frames {
        Some(text) => crate::frame_range::parse_frames(text, scenario.world.frames).map_err(anyhow::Error::msg)?,
        None => 0..scenario.world.frames,
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let simulator = sim::Simulator::new(&scenario);
    let n = (range.end - range.start) as usize;
    let pictures: Vec<u64> = (0..args.pictures.min(n))
        .map(|k| range.start + (k * n / args.pictures.max(1)) as u64)
        .collect();
    let bar = ProgressBar::new(n as u64).with_style(
        ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} frames {per_sec}").expect("static template"),
    );
    let mut frames = Vec::with_capacity(n);
    let mut forward_s = Vec::with_capacity(n);
    for f in range.clone() {
        let s = capture_sample(&simulator, f, false);
        let ego = &s.agents[s.ego()];
        let t = Instant::now();
        let dets = match args.arch.as_str() {
            "early" => perception::coop::early(&det, &s)?,
            "late" => perception::coop::late(&det, &s)?,
            _ => det.detect(&[&ego.points])?.remove(0),
        };
        forward_s.push(t.elapsed().as_secs_f64());
        let fd = FrameDetections {
            seed: s.seed,
            frame: f,
            agent: ego.name.clone(),
            detections: dets,
            gt: eval_gt(ego, &det.cfg.grid),
        };
        if pictures.contains(&f) {
            let path = args.out.join(format!("bev_{f:06}.png"));
            let pts = if args.arch == "single_lidar" {
                ego.points.clone()
            } else {
                perception::coop::merged_points(&s)
            };
            draw(&det.cfg, &pts, &fd, &path)?;
        }
        frames.push(fd);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let e = score(&frames);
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
            serde_json::json!({"frame": f.frame, "gt": f.gt.len(), "detections": f.detections.len(),
                "tp30": tp(0.3), "tp50": tp(0.5), "tp70": tp(0.7)})
        })
        .collect();
    forward_s.sort_by(f64::total_cmp);
    let median_ms = forward_s.get(forward_s.len() / 2).copied().unwrap_or(0.0) * 1e3;
    let report = serde_json::json!({
        "arch": args.arch,
        "weights": weights,
        "profile": det.cfg.profile,
        "scenario": args.scenario,
        "overrides": args.overrides,
        "seed": scenario.world.seed,
        "frames": [range.start, range.end],
        "gt_rule": "vehicles seen by any sensor of any agent (>= 1 LiDAR point or >= 30 camera pixels), centre inside the grid",
        "detector_ms_median": median_ms,
        "ap": e,
        "per_frame": per_frame,
    });
    write_json(&args.out.join("report.json"), &report)?;
    write_json(&args.out.join("detections.json"), &serde_json::to_value(&frames)?)?;
    let resolved = toml::to_string_pretty(&scenario).context("serialising the resolved scenario")?;
    std::fs::write(args.out.join("scenario.toml"), resolved)
        .with_context(|| format!("{}: cannot write scenario.toml", args.out.display()))?;
    Ok(report)
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
}

/// Picture of one frame: points (grey), GT (green), predictions (red, with a
/// heading tick and brightness by score); x forward is up.
fn draw(cfg: &ModelConfig, points: &[[f32; 4]], fd: &FrameDetections, path: &Path) -> Result<()> {
    let ppm = 6.0;
    let g = cfg.grid;
    let (w, h) = (((g.y_max - g.y_min) * ppm) as u32, ((g.x_max - g.x_min) * ppm) as u32);
    let to_px = |x: f64, y: f64| [(g.y_max - y) * ppm, (g.x_max - x) * ppm];
    let mut c = Canvas::new(w, h, [12, 12, 16]);
    for p in points {
        let [u, v] = to_px(p[0] as f64, p[1] as f64);
        c.put(u as i64, v as i64, [110, 110, 110]);
    }
    let outline = |c: &mut Canvas, b: &Box3, col: [u8; 3]| {
        let pts: Vec<[f64; 2]> = b.corners().iter().map(|p| to_px(p[0], p[1])).collect();
        c.polygon(&pts, col);
        let (s, co) = b.yaw.sin_cos();
        let front = to_px(b.x + co * b.l / 2.0, b.y + s * b.l / 2.0);
        c.line(to_px(b.x, b.y), front, col);
    };
    for b in &fd.gt {
        outline(&mut c, b, [40, 220, 90]);
    }
    for d in &fd.detections {
        let k = (0.4 + 0.6 * d.score).min(1.0);
        outline(&mut c, &d.bbox, [(255.0 * k) as u8, (50.0 * k) as u8, (50.0 * k) as u8]);
    }
    sim::viz::write_rgb_png(path, w, h, &c.rgb).with_context(|| format!("{}: cannot write", path.display()))
}
