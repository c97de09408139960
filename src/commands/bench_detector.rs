//! `v2x bench detector`: the `cpu` detector's cost per frame (pillarisation,
//! forward, post-processing) and per training step, plus the evidence for
//! the matmul + pixel-shuffle upsampling: both it and candle's
//! `conv_transpose2d` measured forward + backward in the same run.

use anyhow::Result;
use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use perception::config::ModelConfig;
use perception::detector::LidarDetector;
use perception::sample::capture_sample;
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::Instant;

fn time<T>(f: impl FnOnce() -> Result<T>) -> Result<(f64, T)> {
    let t = Instant::now();
    let v = f()?;
    Ok((t.elapsed().as_secs_f64() * 1e3, v))
}

/// Arguments of `v2x bench detector`.
#[derive(Debug, Clone, clap::Args)]
pub struct DetectorBenchArgs {
    #[arg(long, default_value = "scenarios/dair_like.toml")]
    pub scenario: PathBuf,
    #[arg(long, default_value_t = 10)]
    pub frames: u64,
    /// Trained weights (default: freshly initialised; cost does not depend on the values).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// With --compare: forward, detect and the training step on both paths.
    #[command(flatten)]
    pub kernels: super::bench::KernelChoice,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs the detector benchmark on `frames` frames of `scenario`.
pub fn detector(args: &DetectorBenchArgs) -> Result<Value> {
    use perception::fast_conv::{Kernels, set_kernels};
    set_kernels(args.kernels.kernels);
    let (scenario, frames, weights) = (args.scenario.as_path(), args.frames, args.weights.as_deref());
    let sc = sim::scenario::load(scenario, &[])?;
    let det = match weights {
        Some(w) => perception::detector::LidarDetector::load(w, sim::scenario::DetectorArch::SingleLidar)?,
        None => {
            let vars = VarMap::new();
            let det = LidarDetector::new(
                &ModelConfig::cpu(),
                VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
            )?;
            perception::init::seeded_init(&vars, 1)?;
            det
        }
    };
    let simulator = sim::Simulator::new(&sc);
    let samples: Vec<_> = (0..frames.max(1))
        .map(|f| capture_sample(&simulator, f * 3, false))
        .collect();
    let clouds: Vec<&[[f32; 4]]> = samples.iter().map(|s| s.agents[s.ego()].points.as_slice()).collect();
    let (mut pill, mut fwd, mut total) = (Vec::new(), Vec::new(), Vec::new());
    for c in &clouds {
        let (t, _) = time(|| {
            Ok(perception::pillars::pillarise(
                &det.cfg.grid,
                det.cfg.max_points_per_pillar,
                &[c],
            ))
        })?;
        pill.push(t);
        let (t, _) = time(|| Ok(det.forward(&[c], false)?))?;
        fwd.push(t);
        let (t, _) = time(|| Ok(det.detect(&[c])?))?;
        total.push(t);
    }
    // Training step cost (loss + backward) at batch 4, fresh weights.
    let vars = VarMap::new();
    let tdet = LidarDetector::new(&det.cfg, VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu))?;
    let gts: Vec<_> = samples
        .iter()
        .map(|s| perception::eval::train_gt(&s.agents[s.ego()], &det.cfg.grid))
        .collect();
    let mut steps = Vec::new();
    let step = |k: usize| -> Result<f64> {
        let batch: Vec<&[[f32; 4]]> = (0..4).map(|i| clouds[(k + i) % clouds.len()]).collect();
        let gt: Vec<_> = (0..4).map(|i| gts[(k + i) % gts.len()].clone()).collect();
        Ok(time(|| {
            let (loss, _) = tdet.loss(&batch, &gt)?;
            Ok(loss.backward()?)
        })?
        .0)
    };
    for k in 0..3.min(samples.len()) {
        steps.push(step(k)?);
    }
    // --compare: candle's and our convolutions interleaved, frame by frame.
    let compared = if args.kernels.compare {
        let (mut fc, mut ff, mut dc, mut df, mut sc_, mut sf) = (vec![], vec![], vec![], vec![], vec![], vec![]);
        for (k, c) in clouds.iter().enumerate() {
            for (kern, f, d) in [(Kernels::Candle, &mut fc, &mut dc), (Kernels::Fast, &mut ff, &mut df)] {
                set_kernels(kern);
                f.push(time(|| Ok(det.forward(&[c], false)?))?.0);
                d.push(time(|| Ok(det.detect(&[c])?))?.0);
            }
            if k < 3 {
                set_kernels(Kernels::Candle);
                sc_.push(step(k)?);
                set_kernels(Kernels::Fast);
                sf.push(step(k)?);
            }
        }
        set_kernels(args.kernels.kernels);
        let m = super::bench::median;
        Some(json!({
            "forward_p50_ms": {"candle": m(&fc), "fast": m(&ff), "candle_over_fast": m(&fc) / m(&ff)},
            "detect_p50_ms": {"candle": m(&dc), "fast": m(&df), "candle_over_fast": m(&dc) / m(&df)},
            "train_step_b4_p50_ms": {"candle": m(&sc_), "fast": m(&sf), "candle_over_fast": m(&sc_) / m(&sf)},
        }))
    } else {
        None
    };
    // Upsampling by 4 of [4, 128, 16, 32] to 32 channels: ours vs conv_transpose2d.
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 128, 16, 32), &dev)?)?;
    let uvars = VarMap::new();
    let up = perception::layers::UpBnRelu::new(128, 32, 4, VarBuilder::from_varmap(&uvars, DType::F32, &dev))?;
    let wct = Var::from_tensor(&Tensor::randn(0f32, 0.05, (128, 32, 4, 4), &dev)?)?;
    let ct = candle_nn::ConvTranspose2d::new(
        wct.as_tensor().clone(),
        None,
        candle_nn::ConvTranspose2dConfig {
            stride: 4,
            ..Default::default()
        },
    );
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    for _ in 0..5 {
        ours.push(time(|| Ok(up.upsample(x.as_tensor())?.sqr()?.sum_all()?.backward()?))?.0);
        theirs.push(time(|| Ok(ct.forward(x.as_tensor())?.sqr()?.sum_all()?.backward()?))?.0);
    }
    let med = super::bench::median;
    Ok(json!({
        "profile": det.cfg.profile,
        "frames": clouds.len(),
        "threads": super::train::rayon_threads(),
        "points_per_frame_median": med(&clouds.iter().map(|c| c.len() as f64).collect::<Vec<_>>()),
        "pillarise_ms": summary(pill),
        "forward_ms": summary(fwd),
        "detect_ms": summary(total),
        "train_step_b4_ms": summary(steps.clone()),
        "train_steps_per_s_b4": 1e3 / med(&steps),
        "upsample_x4_fwd_bwd_ms": {"matmul_pixel_shuffle": summary(ours.clone()), "candle_conv_transpose2d": summary(theirs.clone()),
            "speedup": med(&theirs) / med(&ours)},
        "kernels": args.kernels.kernels.name(),
        "kernels_compared": compared,
    }))
}

/// Median, p95 and max of timings in milliseconds (the same percentile rule as the other benches).
pub(crate) fn summary(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    let at = |p: f64| super::bench::percentile(&v, p);
    json!({ "n": v.len(), "p50_ms": at(0.5), "p95_ms": at(0.95), "max_ms": v.last().copied() })
}
