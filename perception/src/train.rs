//! The training loop: seeded data order and augmentation, AdamW with a step
//! schedule and global-norm clipping, periodic validation AP, checkpoints
//! that resume bit-for-bit (weights, optimizer moments, batch-norm statistics
//! and the step; data order and augmentation are functions of seed and step).

use crate::augment::{Augment, AugmentSpec};
use crate::boxes::Box3;
use crate::dataset::Dataset;
use crate::detector::LidarDetector;
use crate::error::{PerceptionError, Result};
use crate::eval::{FrameDetections, eval_gt, score, train_gt};
use crate::head::LossParts;
use crate::optim::{AdamW, AdamWConfig, StepSchedule, clip_grad_norm};
use crate::weights;
use candle_core::Var;
use candle_nn::VarMap;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// How to train.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSpec {
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub max_grad_norm: f64,
    pub seed: u64,
    /// Validate every this many steps (0: only at the end).
    pub val_every: u64,
    /// Validation samples used (the first ones of the val split).
    pub val_samples: usize,
    pub checkpoint_every: u64,
    pub augment: AugmentSpec,
    /// Cooperative training: at most this many agents per sample (the ego
    /// plus partners drawn per step); `None` keeps every agent.
    pub max_agents: Option<usize>,
    /// Cooperative archs: each partner's level-0 map crosses as its most
    /// confident cells at a share drawn per step from these (empty: every
    /// cell), so one set of weights serves every `model.select_fraction`.
    pub select_fractions: Vec<f64>,
    /// Cooperative archs: the share of training samples whose partners are
    /// their delayed captures ([`crate::delayed`]; the dataset must hold
    /// them); 0: fresh partners only.
    pub stale_fraction: f64,
    /// Linear warm-up steps (`None`: a twentieth of the steps, 1 to 200).
    pub warmup: Option<u64>,
    /// Shares of the steps at which the learning rate is multiplied by `gamma`.
    pub milestones: Vec<f64>,
    pub gamma: f64,
}

impl TrainSpec {
    /// Steps of the linear warm-up: `warmup`, else a twentieth of the steps (1 to 200).
    pub fn warmup_steps(&self) -> u64 {
        self.warmup.unwrap_or((self.steps / 20).clamp(1, 200)).max(1)
    }
}

impl Default for TrainSpec {
    fn default() -> Self {
        TrainSpec {
            steps: 2000,
            batch: 4,
            lr: 2e-3,
            weight_decay: 1e-2,
            max_grad_norm: 10.0,
            seed: 7,
            val_every: 500,
            val_samples: 100,
            checkpoint_every: 250,
            augment: AugmentSpec::default(),
            max_agents: None,
            select_fractions: Vec::new(),
            stale_fraction: 0.0,
            warmup: None,
            milestones: vec![0.7, 0.9],
            gamma: 0.1,
        }
    }
}

/// What the loop reports as it goes.
#[derive(Debug, Clone, PartialEq)]
pub enum TrainEvent {
    Step {
        step: u64,
        loss: f64,
        parts: LossParts,
        /// Further named terms (occupancy, column loss, ...).
        aux: Vec<(&'static str, f64)>,
        grad_norm: f64,
        lr: f64,
    },
    Validation {
        step: u64,
        ap30: f64,
        ap50: f64,
        ap70: f64,
    },
    Checkpoint {
        step: u64,
        path: PathBuf,
    },
}

/// The trainable variables of a var map: everything but batch-norm running statistics.
pub fn trainable(vars: &VarMap) -> Vec<(String, Var)> {
    let data = vars.data().lock().expect("var map lock");
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(n, _)| !n.ends_with("running_mean") && !n.ends_with("running_var"))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Sample indices of step `step`: epochs are seeded permutations.
pub fn batch_indices(len: usize, batch: usize, seed: u64, step: u64) -> Vec<usize> {
    let mut out = Vec::with_capacity(batch);
    let mut cached: Option<(u64, Vec<usize>)> = None;
    for k in 0..batch as u64 {
        let pos = step * batch as u64 + k;
        let (epoch, within) = (pos / len as u64, (pos % len as u64) as usize);
        if cached.as_ref().map(|c| c.0) != Some(epoch) {
            let mut perm: Vec<usize> = (0..len).collect();
            perm.shuffle(&mut ChaCha8Rng::seed_from_u64(
                seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            ));
            cached = Some((epoch, perm));
        }
        out.push(cached.as_ref().expect("set above").1[within]);
    }
    out
}

/// What a LiDAR-only detector is trained (and validated) on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LidarInput {
    /// The ego's own cloud: `single_lidar`, also late fusion's per-agent detector.
    Ego,
    /// Every LiDAR agent's cloud moved into the ego frame and merged: early
    /// fusion, trained on what it runs on (denser clouds, an RSU's mounting
    /// height) instead of reusing single-agent weights.
    Merged,
}

impl LidarInput {
    /// The `arch` metadata of weights trained on this input.
    pub fn arch(self) -> &'static str {
        match self {
            LidarInput::Ego => "single_lidar",
            LidarInput::Merged => "early",
        }
    }
}

/// Runs validation: detection on the first `n` val samples, on the ego's
/// cloud or the merged one.
pub fn validate(det: &LidarDetector, val: &Dataset, n: usize, input: LidarInput) -> Result<Vec<FrameDetections>> {
    let mut frames = Vec::new();
    for i in 0..n.min(val.len()) {
        let s = val.get(i)?;
        let ego = &s.agents[s.ego()];
        let dets = match input {
            LidarInput::Ego => det.detect(&[&ego.points])?.remove(0),
            LidarInput::Merged => crate::coop::early(det, &s)?,
        };
        frames.push(FrameDetections {
            seed: s.seed,
            frame: s.frame,
            agent: ego.name.clone(),
            detections: dets,
            gt: eval_gt(ego, &det.cfg.grid),
        });
    }
    Ok(frames)
}

/// Metadata stored in weight files and checkpoints.
pub fn metadata(arch: &str, det: &LidarDetector, step: u64) -> BTreeMap<String, String> {
    metadata_for(arch, &det.cfg, step)
}

/// Metadata of any model on `cfg`.
pub fn metadata_for(arch: &str, cfg: &crate::config::ModelConfig, step: u64) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("arch".to_string(), arch.to_string()),
        ("profile".to_string(), cfg.profile.clone()),
        (
            "config".to_string(),
            serde_json::to_string(cfg).expect("config serialises"),
        ),
        ("step".to_string(), step.to_string()),
    ])
}

/// The checkpoint path beside the output weights.
pub fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.safetensors")
}

/// What one training step computed.
pub struct StepLoss {
    pub loss: candle_core::Tensor,
    pub parts: LossParts,
    /// Further named loss terms or statistics, for the log.
    pub aux: Vec<(&'static str, f64)>,
}

/// A model the generic loop trains: its loss on a batch of sample indices
/// (with the step, for seeded augmentation), its validation frames and the
/// metadata its files carry.
pub struct Trainee<'a> {
    pub vars: &'a VarMap,
    /// Training samples (for the data order).
    pub len: usize,
    pub loss: &'a dyn Fn(u64, &[usize]) -> Result<StepLoss>,
    pub validate: &'a dyn Fn() -> Result<Vec<FrameDetections>>,
    pub metadata: &'a dyn Fn(u64) -> BTreeMap<String, String>,
    /// Metadata a resumed checkpoint must carry (arch, profile, ...).
    pub expect: &'a [(&'static str, &'a str)],
    /// Train only the variables whose names start with this (the rest frozen).
    pub only: Option<&'a str>,
}

/// Trains `det` (whose variables live in `vars`) on `train`'s `input`
/// clouds, starting from `resume` when given. Returns the final validation
/// frames.
#[allow(clippy::too_many_arguments)]
pub fn train_lidar(
    input: LidarInput,
    det: &LidarDetector,
    vars: &VarMap,
    train: &Dataset,
    val: &Dataset,
    spec: &TrainSpec,
    out: &Path,
    resume: Option<&Path>,
    on_event: impl FnMut(&TrainEvent),
) -> Result<Vec<FrameDetections>> {
    require_samples(train)?;
    let loss = |step: u64, idx: &[usize]| -> Result<StepLoss> {
        let mut clouds = Vec::with_capacity(idx.len());
        let mut gts: Vec<Vec<Box3>> = Vec::with_capacity(idx.len());
        for (k, &i) in idx.iter().enumerate() {
            let mut s = train.get(i)?;
            let aug = Augment::draw(&spec.augment, &mut augment_rng(spec.seed, step, k));
            match input {
                LidarInput::Ego => {
                    let mut ego = s.agents[s.ego()].clone();
                    aug.points(&mut ego.points);
                    for g in &mut ego.gt {
                        g.bbox = aug.bbox(&g.bbox);
                    }
                    gts.push(train_gt(&ego, &det.cfg.grid));
                    clouds.push(ego.points);
                }
                LidarInput::Merged => {
                    if let Some(max) = spec.max_agents {
                        crate::coop_input::keep_agents(&mut s, max, &mut augment_rng(spec.seed ^ 0x5EED_A6E7, step, k));
                    }
                    // Augmenting the merged cloud in the ego frame is augmenting every agent alike.
                    let mut cloud = crate::coop::merged_points(&s);
                    aug.points(&mut cloud);
                    let mix = crate::coop_input::SensorMix::FULL;
                    gts.push(crate::coop_input::coop_train_gt(&s, &mix, false, &aug));
                    clouds.push(cloud);
                }
            }
        }
        let refs: Vec<&[[f32; 4]]> = clouds.iter().map(|c| c.as_slice()).collect();
        let (loss, parts) = det.loss(&refs, &gts)?;
        Ok(StepLoss {
            loss,
            parts,
            aux: Vec::new(),
        })
    };
    let arch = input.arch();
    let validate_fn = || validate(det, val, spec.val_samples, input);
    let meta = |step: u64| metadata(arch, det, step);
    let t = Trainee {
        vars,
        len: train.len(),
        loss: &loss,
        validate: &validate_fn,
        metadata: &meta,
        expect: &[("arch", arch), ("profile", &det.cfg.profile)],
        only: None,
    };
    train_loop(&t, spec, out, resume, on_event)
}

/// Refuses an empty training set, naming its directory.
pub fn require_samples(train: &Dataset) -> Result<()> {
    if train.is_empty() {
        return Err(PerceptionError::Dataset {
            path: train.dir.clone(),
            reason: "the training set is empty".into(),
        });
    }
    Ok(())
}

/// The augmentation RNG of sample `k` of step `step`.
pub fn augment_rng(seed: u64, step: u64, k: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ (step << 8) ^ k as u64 ^ 0xA5A5_0000_0000)
}

/// The loop every model trains with: AdamW over the trainable variables,
/// the warm-up + step schedule, clipping, checkpoints, validation, and the
/// final weights at `out`.
pub fn train_loop(
    t: &Trainee,
    spec: &TrainSpec,
    out: &Path,
    resume: Option<&Path>,
    mut on_event: impl FnMut(&TrainEvent),
) -> Result<Vec<FrameDetections>> {
    let vars = t.vars;
    let params: Vec<(String, Var)> = trainable(vars)
        .into_iter()
        .filter(|(n, _)| t.only.is_none_or(|p| n.starts_with(p)))
        .collect();
    let mut opt = AdamW::new(
        params,
        AdamWConfig {
            lr: spec.lr,
            weight_decay: spec.weight_decay,
            ..Default::default()
        },
    )?;
    let mut start = 0;
    if let Some(ck) = resume {
        let file = weights::read(ck)?;
        weights::load_into(vars, &file, ck, t.expect)?;
        let step: u64 =
            file.metadata
                .get("step")
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| PerceptionError::WeightsFormat {
                    path: ck.to_path_buf(),
                    reason: "no `step` in the checkpoint metadata".into(),
                })?;
        opt.restore(&file.tensors, step)?;
        start = step;
    }
    let schedule = StepSchedule {
        base: spec.lr,
        warmup: spec.warmup_steps(),
        milestones: spec.milestones.clone(),
        gamma: spec.gamma,
        total: spec.steps,
    };
    let ckpt = checkpoint_path(out);
    let score_val = |frames: &[FrameDetections], step: u64| {
        let e = score(frames);
        TrainEvent::Validation {
            step,
            ap30: e.ap30,
            ap50: e.ap50,
            ap70: e.ap70,
        }
    };
    for step in start..spec.steps {
        let idx = batch_indices(t.len, spec.batch, spec.seed, step);
        let StepLoss { loss, parts, aux } = (t.loss)(step, &idx)?;
        let loss_v = loss.to_scalar::<f32>()? as f64;
        let mut grads = loss.backward()?;
        let grad_norm = clip_grad_norm(&opt, &mut grads, spec.max_grad_norm)?;
        let lr = schedule.lr(step);
        if loss_v.is_finite() && grad_norm.is_finite() {
            opt.step(&grads, lr)?;
        }
        on_event(&TrainEvent::Step {
            step: step + 1,
            loss: loss_v,
            parts,
            aux,
            grad_norm,
            lr,
        });
        let done = step + 1;
        // Validation before the checkpoint of the same step: a run stopped
        // between the two resumes from the checkpoint before and redoes
        // both, where the other order would lose the point for good (a
        // resumed run starts after its checkpoint's step).
        if spec.val_every > 0 && done % spec.val_every == 0 && done < spec.steps {
            on_event(&score_val(&(t.validate)()?, done));
        }
        if spec.checkpoint_every > 0 && done % spec.checkpoint_every == 0 && done < spec.steps {
            weights::save(vars, &opt.state(), &(t.metadata)(done), &ckpt)?;
            on_event(&TrainEvent::Checkpoint {
                step: done,
                path: ckpt.clone(),
            });
        }
    }
    weights::save(vars, &BTreeMap::new(), &(t.metadata)(spec.steps), out)?;
    weights::save(vars, &opt.state(), &(t.metadata)(spec.steps), &ckpt)?;
    let frames = (t.validate)()?;
    on_event(&score_val(&frames, spec.steps));
    Ok(frames)
}
