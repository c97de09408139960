//! `v2x bench profile` and `v2x bench kernels`: the measurements the
//! speed work aims by.
//!
//! - `profile` runs one model's inference or training step (loss +
//!   backward) on real frames in a loop for a fixed time, so a sampling
//!   profiler (`scripts/profile_ops.sh` runs `perf`) sees only that
//!   workload; it reports the step's median time.
//! - `kernels` measures, in one run, candle's f32 matrix-multiply peak
//!   (2048 x 2048) and the achieved GFLOP/s of the 3x3 convolutions at the
//!   cpu profile's backbone shapes, forward and backward.
//!
//! Weights are freshly initialised: the cost does not depend on their values.

use super::bench::median;
use anyhow::{Result, bail};
use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use perception::architectures::{CoopArch, CoopDetector};
use perception::augment::Augment;
use perception::config::ModelConfig;
use perception::coop_input::{InputSpec, agent_inputs, coop_train_gt, inference_inputs};
use perception::detector::LidarDetector;
use perception::fast_conv::Kernels;
use perception::rg_attn::PositionalEncoding;
use perception::sample::{Sample, capture_sample};
use serde_json::{Value, json};
use sim::scenario::DetectorArch;
use std::path::PathBuf;
use std::time::Instant;

/// What one profiled step does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProfileMode {
    /// Inference on one frame (every agent of the scenario).
    Forward,
    /// One training step's loss and backward pass (batch 2 for the
    /// cooperative archs, 4 for single_lidar, as they train).
    Train,
}

/// Arguments of `v2x bench profile`.
#[derive(Debug, Clone, clap::Args)]
pub struct ProfileBenchArgs {
    /// single_lidar, pyramid_lidar, ptp, coscoco, prgaf or single_lc.
    #[arg(long)]
    pub arch: DetectorArch,
    #[arg(long, value_enum, default_value = "forward")]
    pub mode: ProfileMode,
    /// How long to repeat the step, seconds.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    #[arg(long, default_value = "scenarios/dair_like.toml")]
    pub scenario: PathBuf,
    /// The models' convolutions: candle's conv2d or im2col + gemm.
    #[arg(long, value_enum, default_value = "fast")]
    pub kernels: Kernels,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Arguments of `v2x bench kernels`.
#[derive(Debug, Clone, clap::Args)]
pub struct KernelsBenchArgs {
    /// Repetitions per measurement (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub reps: usize,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Milliseconds `f` takes, median over `reps` calls after one warm-up.
fn time_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(&t))
}

/// The step to repeat.
type Step<'a> = Box<dyn FnMut() -> Result<()> + 'a>;

/// Runs `args.mode` of `args.arch` in a loop for `args.seconds`.
pub fn profile(args: &ProfileBenchArgs) -> Result<Value> {
    perception::fast_conv::set_kernels(args.kernels);
    let cfg = ModelConfig::cpu();
    let dev = Device::Cpu;
    let sc = sim::scenario::load(&args.scenario, &[])?;
    let simulator = sim::Simulator::new(&sc);
    let with_images = CoopArch::of(args.arch).is_some_and(CoopArch::uses_cameras);
    let samples: Vec<Sample> = (0..4u64)
        .map(|f| capture_sample(&simulator, f * 5, with_images))
        .collect();
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
    let mut step: Step = match (args.arch, CoopArch::of(args.arch)) {
        (DetectorArch::SingleLidar, _) => {
            let det = LidarDetector::new(&cfg, vb)?;
            perception::init::seeded_init(&vars, 1)?;
            let clouds: Vec<Vec<[f32; 4]>> = samples.iter().map(|s| s.agents[s.ego()].points.clone()).collect();
            let gts: Vec<_> = samples
                .iter()
                .map(|s| perception::eval::train_gt(&s.agents[s.ego()], &cfg.grid))
                .collect();
            let mut k = 0;
            match args.mode {
                ProfileMode::Forward => Box::new(move || {
                    k = (k + 1) % clouds.len();
                    det.forward(&[&clouds[k]], false)?;
                    Ok(())
                }),
                ProfileMode::Train => Box::new(move || {
                    let batch: Vec<&[[f32; 4]]> = clouds.iter().map(Vec::as_slice).collect();
                    let (loss, _) = det.loss(&batch, &gts)?;
                    loss.backward()?;
                    Ok(())
                }),
            }
        }
        (_, Some(arch)) => {
            let m = CoopDetector::new(&cfg, arch, PositionalEncoding::Learnable, vb)?;
            perception::init::seeded_init(&vars, 1)?;
            let mix = arch.training_mix();
            match args.mode {
                ProfileMode::Forward => {
                    let inputs: Vec<_> = samples
                        .iter()
                        .map(|s| inference_inputs(s, &mix, &cfg.camera, &dev))
                        .collect::<std::result::Result<_, _>>()?;
                    let mut k = 0;
                    Box::new(move || {
                        k = (k + 1) % inputs.len();
                        m.detect(&[inputs[k].clone()])?;
                        Ok(())
                    })
                }
                ProfileMode::Train => {
                    let (frames, gts) = train_batch(&samples[..2], arch, &cfg, &dev)?;
                    Box::new(move || {
                        let (loss, _) = m.loss(&frames, &gts, None)?;
                        loss.backward()?;
                        Ok(())
                    })
                }
            }
        }
        (other, None) => bail!(
            "--arch {}: profile a model (single_lidar or a learned arch)",
            other.name()
        ),
    };
    let start = Instant::now();
    let mut times = Vec::new();
    while times.is_empty() || start.elapsed().as_secs_f64() < args.seconds {
        let t = Instant::now();
        step()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let n = times.len();
    Ok(json!({
        "arch": args.arch.name(),
        "mode": format!("{:?}", args.mode).to_lowercase(),
        "kernels": args.kernels.name(),
        "profile": cfg.profile,
        "agents": samples[0].agents.len(),
        "steps": n,
        "p50_ms": median(&times),
    }))
}

/// A cooperative arch's training batch from `samples` (one frame each):
/// every agent's inputs with labels, no augmentation, and the training
/// targets inside the grid.
pub(crate) type TrainBatch = (
    Vec<Vec<perception::coop_input::AgentInput>>,
    Vec<Vec<perception::boxes::Box3>>,
);

pub(crate) fn train_batch(samples: &[Sample], arch: CoopArch, cfg: &ModelConfig, dev: &Device) -> Result<TrainBatch> {
    let mix = arch.training_mix();
    let spec = InputSpec {
        mix,
        augment: Augment::IDENTITY,
        camera: &cfg.camera,
        labels: true,
    };
    let frames = samples
        .iter()
        .map(|s| agent_inputs(s, &spec, dev))
        .collect::<std::result::Result<_, _>>()?;
    let gts = samples
        .iter()
        .map(|s| {
            coop_train_gt(s, &mix, arch.uses_cameras(), &Augment::IDENTITY)
                .into_iter()
                .filter(|b| cfg.grid.contains(b.x, b.y))
                .collect()
        })
        .collect();
    Ok((frames, gts))
}

/// Multiply-adds of a 3x3 convolution, as FLOPs: 2 C_in C_out 9 H_out W_out per sample.
fn conv_flops(batch: usize, c_in: usize, c_out: usize, h_out: usize, w_out: usize) -> f64 {
    2.0 * (batch * c_in * c_out * 9 * h_out * w_out) as f64
}

/// candle's matmul peak and the backbone's 3x3 convolutions, in one run.
pub fn kernels(args: &KernelsBenchArgs) -> Result<Value> {
    let dev = Device::Cpu;
    let reps = args.reps.max(1);
    let n = 2048;
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let mm_ms = time_ms(reps, || {
        a.matmul(&b)?;
        Ok(())
    })?;
    let peak = 2.0 * (n * n * n) as f64 / (mm_ms * 1e-3) / 1e9;
    // The cpu profile's backbone levels (32 / 64 / 128 channels at strides
    // 1 / 2 / 2 on the BEV grid), each level's first (strided) convolution;
    // batch 2 (two agents).
    let cfg = ModelConfig::cpu();
    let bev = perception::warp::BevGeometry::of(&cfg.grid, 1);
    let (mut h, mut w) = (bev.height, bev.width);
    let mut rows = Vec::new();
    let mut c_prev = cfg.levels[0].channels;
    for (i, level) in cfg.levels.iter().enumerate() {
        let stride = level.stride;
        let (h_out, w_out) = (h / stride, w / stride);
        let c = level.channels;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, c_prev, h, w), &dev)?)?;
        let conv_cfg = candle_nn::Conv2dConfig {
            padding: 1,
            stride,
            ..Default::default()
        };
        let vars = VarMap::new();
        let conv = candle_nn::conv2d(c_prev, c, 3, conv_cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev))?;
        let fwd_ms = time_ms(reps, || {
            conv.forward(x.as_tensor())?;
            Ok(())
        })?;
        let train_ms = time_ms(reps, || {
            conv.forward(x.as_tensor())?.sum_all()?.backward()?;
            Ok(())
        })?;
        // The same convolution on the im2col + gemm path, interleaved in this run.
        let weight = conv.weight();
        let fast_fwd_ms = time_ms(reps, || {
            perception::fast_conv::conv2d(x.as_tensor(), weight, stride, 1)?;
            Ok(())
        })?;
        let fast_train_ms = time_ms(reps, || {
            perception::fast_conv::conv2d(x.as_tensor(), weight, stride, 1)?
                .sum_all()?
                .backward()?;
            Ok(())
        })?;
        let flops = conv_flops(2, c_prev, c, h_out, w_out);
        let gflops = |f: f64, ms: f64| f / (ms * 1e-3) / 1e9;
        rows.push(json!({
            "level": i, "input": [2, c_prev, h, w], "output": [2, c, h_out, w_out], "stride": stride,
            "candle": {
                "forward_ms": fwd_ms, "forward_gflops": gflops(flops, fwd_ms),
                // Backward: the input and the weight gradients, each one forward's FLOPs.
                "forward_backward_ms": train_ms, "forward_backward_gflops": gflops(3.0 * flops, train_ms),
            },
            "fast": {
                "forward_ms": fast_fwd_ms, "forward_gflops": gflops(flops, fast_fwd_ms),
                "forward_backward_ms": fast_train_ms, "forward_backward_gflops": gflops(3.0 * flops, fast_train_ms),
            },
            "speedup_forward": fwd_ms / fast_fwd_ms,
            "speedup_forward_backward": train_ms / fast_train_ms,
        }));
        (h, w, c_prev) = (h_out, w_out, c);
    }
    Ok(json!({
        "matmul": {"n": n, "ms": mm_ms, "gflops": peak},
        "conv3x3": rows,
        "threads": candle_core::utils::get_num_threads(),
    }))
}
