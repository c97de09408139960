//! `v2x bench archs`: the paper's cost claims on this machine (cpu
//! profile): RG-Attn forward per camera against a naive cross-attention of
//! every BEV cell to every camera token with the same projections (the
//! linear-vs-quadratic claim), and the per-frame inference latency of every
//! learned arch with the scenario's agents (2 in dair_like), with the
//! prgaf / ptp ratio. Weights are freshly initialised: cost does not depend
//! on their values.

use super::bench::median;
use super::bench_detector::summary;
use anyhow::Result;
use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use perception::architectures::{CoopArch, CoopDetector};
use perception::config::ModelConfig;
use perception::coop_input::inference_inputs;
use perception::rg_attn::{PositionalEncoding, RgAttn, SectorCamera, SectorGeometry, SectorSamplers};
use perception::sample::capture_sample;
use perception::warp::BevGeometry;
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::Instant;

fn ms<T>(f: impl FnOnce() -> Result<T>) -> Result<f64> {
    let t = Instant::now();
    f()?;
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

/// Arguments of `v2x bench archs`.
#[derive(Debug, Clone, clap::Args)]
pub struct ArchsBenchArgs {
    #[arg(long, default_value = "scenarios/dair_like.toml")]
    pub scenario: PathBuf,
    #[arg(long, default_value_t = 7)]
    pub reps: usize,
    #[command(flatten)]
    pub kernels: super::bench::KernelChoice,
    /// With --compare: training steps (loss + backward, batch 2) per arch and path.
    #[arg(long, default_value_t = 3)]
    pub train_reps: usize,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs the benchmark with `reps` repetitions per measurement.
pub fn archs(args: &ArchsBenchArgs) -> Result<Value> {
    let (scenario, reps) = (args.scenario.as_path(), args.reps);
    let cfg = ModelConfig::cpu();
    let dev = Device::Cpu;
    let reps = reps.max(1);
    // RG-Attn vs naive cross-attention on F_bev [1, C1, H1, W1] and F_cam [1, C2, H2, W2].
    let c1 = cfg.bev_channels();
    let cam = cfg.camera;
    let bev = BevGeometry::of(&cfg.grid, 1);
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
    let attn = RgAttn::new(
        c1,
        cam.c2,
        bev.height,
        cam.h2,
        8,
        PositionalEncoding::Learnable,
        vb.pp("rg"),
    )?;
    let fbev = Tensor::randn(0f32, 1.0, (1, c1, bev.height, bev.width), &dev)?;
    let fcam = Tensor::randn(0f32, 1.0, (1, cam.c2, cam.h2, cam.w2), &dev)?;
    // A forward camera 1 m ahead of the agent centre, 1.6 m up.
    let pose = nalgebra::Isometry3::translation(1.0, 0.0, 1.6) * sim::frames::optical_to_body();
    let sector = SectorSamplers::new(
        SectorGeometry::new(
            &SectorCamera {
                optical_to_target: pose,
                width: 320.0,
                fx: 160.0,
                cx: 160.0,
                columns: perception::camera::ColumnPlacement::receptive_field(&cfg.camera, 320.0, cam.w2),
            },
            cam.w2,
            bev.height,
            cfg.grid.half_diagonal(),
        ),
        &bev,
        &dev,
    )?;
    let q = candle_nn::linear(c1, c1, vb.pp("naive.q"))?;
    let k = candle_nn::linear(cam.c2, c1, vb.pp("naive.k"))?;
    let v = candle_nn::linear(cam.c2, c1, vb.pp("naive.v"))?;
    let naive = || -> Result<Tensor> {
        let heads = 8;
        let dh = c1 / heads;
        let cells = bev.height * bev.width;
        let tokens = cam.h2 * cam.w2;
        let bt = fbev.flatten_from(2)?.squeeze(0)?.t()?.contiguous()?; // [cells, C1]
        let ct = fcam.flatten_from(2)?.squeeze(0)?.t()?.contiguous()?; // [tokens, C2]
        let split = |t: Tensor, n: usize| t.reshape((n, heads, dh))?.transpose(0, 1)?.contiguous();
        let qh = split(q.forward(&bt)?, cells)?;
        let kh = split(k.forward(&ct)?, tokens)?;
        let vh = split(v.forward(&ct)?, tokens)?;
        let s = (qh.matmul(&kh.transpose(1, 2)?.contiguous()?)? / (dh as f64).sqrt())?;
        Ok(candle_nn::ops::softmax(&s, D::Minus1)?.matmul(&vh)?)
    };
    let (mut rg_ms, mut naive_ms) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        rg_ms.push(ms(|| Ok(attn.fuse(&fbev, &fcam, &sector, None)?))?);
        naive_ms.push(ms(naive)?);
    }
    // Per-frame latency of every learned arch on real frames.
    let sc = sim::scenario::load(scenario, &[])?;
    let simulator = sim::Simulator::new(&sc);
    let samples: Vec<_> = (0..reps as u64)
        .map(|f| capture_sample(&simulator, f * 5, true))
        .collect();
    let mut models = Vec::new();
    for arch in CoopArch::ALL {
        let vars = VarMap::new();
        let m = CoopDetector::new(
            &cfg,
            arch,
            PositionalEncoding::Learnable,
            VarBuilder::from_varmap(&vars, DType::F32, &dev),
        )?;
        perception::init::seeded_init(&vars, 1)?;
        models.push((m, vars));
    }
    // Archs (and, with --compare, kernel paths) interleaved within each
    // frame, so load from other processes spreads over all of them alike
    // and the ratios stay meaningful.
    use perception::fast_conv::{Kernels, set_kernels};
    let paths: Vec<Kernels> = if args.kernels.compare {
        vec![Kernels::Candle, Kernels::Fast]
    } else {
        vec![args.kernels.kernels]
    };
    let mut times: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); models.len()]; paths.len()];
    for s in &samples {
        for (i, (m, _)) in models.iter().enumerate() {
            let inputs = inference_inputs(s, &m.arch.training_mix(), &cfg.camera, &dev)?;
            for (p, &k) in paths.iter().enumerate() {
                set_kernels(k);
                times[p][i].push(ms(|| Ok(m.detect(std::slice::from_ref(&inputs))?))?);
            }
        }
    }
    // With --compare, one training step per arch and path, interleaved the same way.
    let mut train: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); models.len()]; paths.len()];
    if args.kernels.compare {
        let batches = models
            .iter()
            .map(|(m, _)| super::bench_profile::train_batch(&samples[..2.min(samples.len())], m.arch, &cfg, &dev))
            .collect::<Result<Vec<_>>>()?;
        for _ in 0..args.train_reps.max(1) {
            for (i, ((m, _), (frames, gts))) in models.iter().zip(&batches).enumerate() {
                for (p, &k) in paths.iter().enumerate() {
                    set_kernels(k);
                    train[p][i].push(ms(|| {
                        let (loss, _) = m.loss(frames, gts, None)?;
                        Ok(loss.backward()?)
                    })?);
                }
            }
        }
    }
    set_kernels(args.kernels.kernels);
    // The last path measured is the reported one (fast with --compare).
    let mut per_arch = serde_json::Map::new();
    let mut medians = std::collections::BTreeMap::new();
    for ((m, _), t) in models.iter().zip(times.last().cloned().unwrap_or_default()) {
        medians.insert(m.arch.name(), median(&t));
        per_arch.insert(m.arch.name().into(), summary(t));
    }
    let compare = args.kernels.compare.then(|| {
        let candle: serde_json::Map<String, Value> = models
            .iter()
            .enumerate()
            .map(|(i, (m, _))| {
                let c = median(&times[0][i]);
                let (tc, tf) = (median(&train[0][i]), median(&train[1][i]));
                (
                    m.arch.name().to_string(),
                    json!({
                        "candle_p50_ms": c,
                        "fast_p50_ms": medians[m.arch.name()],
                        "candle_over_fast": c / medians[m.arch.name()],
                        "train_step_b2": {"candle_p50_ms": tc, "fast_p50_ms": tf, "candle_over_fast": tc / tf},
                    }),
                )
            })
            .collect();
        Value::Object(candle)
    });
    Ok(json!({
        "profile": cfg.profile,
        "threads": super::train::rayon_threads(),
        "agents": sc.agents.len(),
        "rg_attn_per_camera": {
            "bev": [c1, bev.height, bev.width], "camera": [cam.c2, cam.h2, cam.w2],
            "rg_attn_ms": summary(rg_ms.clone()),
            "naive_full_cross_attention_ms": summary(naive_ms.clone()),
            "naive_over_rg_attn": median(&naive_ms) / median(&rg_ms),
        },
        "kernels": if args.kernels.compare { Kernels::Fast } else { args.kernels.kernels }.name(),
        "frame_latency_ms": per_arch,
        "prgaf_over_ptp": medians["prgaf"] / medians["ptp"],
        "kernels_compared": compare,
    }))
}
