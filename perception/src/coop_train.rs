//! Training and validation of the cooperative architectures
//! ([`crate::architectures`]) on multi-agent samples, through the same loop
//! as the single-agent detector, plus loading and initialisation of their
//! weight files.

use crate::architectures::{CoopArch, CoopDetector};
use crate::augment::Augment;
use crate::autoencoder::DecoderOutput;
use crate::camera::ColumnRule;
use crate::coop_input::{InputSpec, SensorMix, agent_inputs, coop_train_gt, inference_inputs};
use crate::dataset::Dataset;
use crate::error::{PerceptionError, Result};
use crate::eval::{FrameDetections, eval_gt};
use crate::rg_attn::{PositionalEncoding, seeded_dropout};
use crate::sample::Sample;
use crate::train::{StepLoss, TrainEvent, TrainSpec, Trainee, augment_rng, metadata_for, train_loop};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use std::collections::BTreeMap;
use std::path::Path;

/// Dropout rate of RG-Attn during training (the paper's 0.1).
pub const RG_DROPOUT: f64 = 0.1;

/// The value of [`CoopDetector::DELAY_METADATA_KEY`] in a delay-aware
/// model's files: one learned staleness rate per pyramid level.
pub const DELAY_AWARE: &str = "rate_per_level";

/// Metadata of a cooperative model's files.
pub fn coop_metadata(model: &CoopDetector, step: u64) -> BTreeMap<String, String> {
    let mut m = metadata_for(model.arch.name(), &model.cfg, step);
    m.insert("positional_encoding".into(), model.pe.name().into());
    if let Some(c) = &model.codec {
        m.insert("autoencoder_ratio".into(), c.ratio.to_string());
        m.insert(DecoderOutput::METADATA_KEY.into(), c.output.name().into());
    }
    if model.arch.uses_cameras() {
        m.insert(ColumnRule::METADATA_KEY.into(), model.camera_columns.name().into());
    }
    if model.delay_aware() {
        m.insert(CoopDetector::DELAY_METADATA_KEY.into(), DELAY_AWARE.into());
    }
    // Written only when it differs from HEAL's, so older files read the same.
    if let Some(t) = model
        .fusion_temperature()
        .filter(|&t| t != crate::pyramid::DEFAULT_TEMPERATURE)
    {
        m.insert("fusion_temperature".into(), t.to_string());
    }
    m
}

/// Builds the model a weight file describes (profile, positional encoding
/// and codec from its metadata), unfilled, checking it is for `arch`.
fn build_for(file: &crate::weights::WeightFile, path: &Path, arch: CoopArch) -> Result<(CoopDetector, VarMap)> {
    let meta = |k: &str| file.metadata.get(k).cloned();
    crate::weights::check_metadata(file, path, &[("arch", arch.name())])?;
    let profile = meta("profile").unwrap_or_else(|| "cpu".into());
    let cfg = crate::config::ModelConfig::by_name(&profile).ok_or_else(|| PerceptionError::WeightsFormat {
        path: path.to_path_buf(),
        reason: format!("unknown profile `{profile}` in the metadata"),
    })?;
    let pe_name = meta("positional_encoding").unwrap_or_else(|| "learnable".into());
    let pe = PositionalEncoding::parse(&pe_name).ok_or_else(|| PerceptionError::WeightsFormat {
        path: path.to_path_buf(),
        reason: format!("unknown positional_encoding `{pe_name}` in the metadata"),
    })?;
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let mut model = CoopDetector::new(&cfg, arch, pe, vb.clone())?;
    if let Some(t) = meta("fusion_temperature") {
        let t: f64 = t.parse().map_err(|_| PerceptionError::WeightsFormat {
            path: path.to_path_buf(),
            reason: format!("fusion_temperature `{t}` is not a number"),
        })?;
        model = model.with_fusion_temperature(t);
    }
    match meta(CoopDetector::DELAY_METADATA_KEY).as_deref() {
        None => {}
        Some(DELAY_AWARE) => model = model.with_delay_awareness(vb.clone())?,
        Some(other) => {
            return Err(PerceptionError::WeightsFormat {
                path: path.to_path_buf(),
                reason: format!("unknown {} `{other}` in the metadata", CoopDetector::DELAY_METADATA_KEY),
            });
        }
    }
    let fidelity = Fidelity::of(file, path)?;
    model.camera_columns = fidelity.camera_columns;
    if let Some(r) = meta("autoencoder_ratio") {
        let ratio: usize = r.parse().map_err(|_| PerceptionError::WeightsFormat {
            path: path.to_path_buf(),
            reason: format!("autoencoder_ratio `{r}` is not a number"),
        })?;
        model = model.with_codec(ratio, fidelity.codec_decoder, vb)?;
    }
    Ok((model, vars))
}

/// The behaviours a weight file fixes that changed after files were
/// written: read from its metadata, a missing key meaning the behaviour
/// before the fix (what the file was trained with).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fidelity {
    pub camera_columns: ColumnRule,
    pub codec_decoder: DecoderOutput,
}

impl Fidelity {
    /// The file's behaviours (a value that is not known is an error naming the file).
    pub fn of(file: &crate::weights::WeightFile, path: &Path) -> Result<Fidelity> {
        fn key<T>(
            file: &crate::weights::WeightFile,
            path: &Path,
            key: &str,
            legacy: T,
            parse: fn(&str) -> Option<T>,
        ) -> Result<T> {
            match file.metadata.get(key) {
                None => Ok(legacy),
                Some(v) => parse(v).ok_or_else(|| PerceptionError::WeightsFormat {
                    path: path.to_path_buf(),
                    reason: format!("unknown {key} `{v}` in the metadata"),
                }),
            }
        }
        Ok(Fidelity {
            camera_columns: key(
                file,
                path,
                ColumnRule::METADATA_KEY,
                ColumnRule::ImageSpan,
                ColumnRule::parse,
            )?,
            codec_decoder: key(
                file,
                path,
                DecoderOutput::METADATA_KEY,
                DecoderOutput::Relu,
                DecoderOutput::parse,
            )?,
        })
    }

    /// Gives `model` these behaviours (a resumed run continues with what
    /// its checkpoint was trained with).
    pub fn apply(self, model: &mut CoopDetector) {
        model.camera_columns = self.camera_columns;
        if let Some(c) = model.codec.as_mut() {
            c.output = self.codec_decoder;
        }
    }
}

/// Builds the model a weight file describes and fills it, checking it is for `arch`.
pub fn load(path: &Path, arch: CoopArch) -> Result<(CoopDetector, VarMap)> {
    let file = crate::weights::read(path)?;
    // build_for checked the arch; the profile and codec come from this file's own metadata.
    let (model, vars) = build_for(&file, path, arch)?;
    crate::weights::load_into(&vars, &file, path, &[])?;
    Ok((model, vars))
}

/// A trained model plus a fresh channel codec at `ratio` (seeded), the
/// model frozen: what codec training starts from.
pub fn with_new_codec(base: &Path, arch: CoopArch, ratio: usize, seed: u64) -> Result<(CoopDetector, VarMap)> {
    let file = crate::weights::read(base)?;
    if file.metadata.contains_key("autoencoder_ratio") {
        return Err(PerceptionError::WeightsFormat {
            path: base.to_path_buf(),
            reason: "already holds a codec; start from the model without one".into(),
        });
    }
    let (model, vars) = build_for(&file, base, arch)?;
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let mut model = model.with_codec(ratio, DecoderOutput::Linear, vb)?;
    crate::init::seeded_init(&vars, seed)?;
    set_all_but_codec(&vars, &file, base)?;
    model.frozen_base = true;
    Ok((model, vars))
}

/// Copies every tensor a `single_lidar` weight file has for this model
/// (PFN, backbone levels, neck, head); returns how many were set. The
/// rest (fusion, RG-Attn, camera encoder) keeps its seeded initialisation.
pub fn init_from_single_lidar(model: &CoopDetector, vars: &VarMap, path: &Path) -> Result<usize> {
    let file = crate::weights::read(path)?;
    crate::weights::check_metadata(&file, path, &[("arch", "single_lidar")])?;
    let data = vars.data().lock().expect("var map lock");
    let mut n = 0;
    for (name, var) in data.iter() {
        if let Some(src) = model.single_lidar_name(name) {
            crate::weights::set_var(var, &file, path, &src)?;
            n += 1;
        }
    }
    Ok(n)
}

/// Where a cooperative model's start came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InitSource {
    /// Encoder and head from a `single_lidar` file.
    SingleLidar,
    /// Every tensor from a trained model of the same arch (fine-tuning,
    /// e.g. on another scenario family); a codec is not copied.
    SameArch,
}

/// Initialises from `path`: a `single_lidar` file (see
/// [`init_from_single_lidar`]) or a trained model of the same arch, whose
/// profile and positional encoding must match. Returns the tensors set and
/// which kind of file it was. A same-arch file also gives the model its
/// camera placement ([`Fidelity`]).
pub fn init_from(model: &mut CoopDetector, vars: &VarMap, path: &Path) -> Result<(usize, InitSource)> {
    let file = crate::weights::read(path)?;
    if file.metadata.get("arch").map(String::as_str) == Some("single_lidar") {
        return Ok((init_from_single_lidar(model, vars, path)?, InitSource::SingleLidar));
    }
    crate::weights::check_metadata(
        &file,
        path,
        &[
            ("arch", model.arch.name()),
            ("profile", &model.cfg.profile),
            ("positional_encoding", model.pe.name()),
        ],
    )?;
    // Fine-tuning keeps the camera placement the file was trained with.
    model.camera_columns = Fidelity::of(&file, path)?.camera_columns;
    Ok((set_all_but_codec(vars, &file, path)?, InitSource::SameArch))
}

/// Sets every variable but the codec's from the file (which must hold
/// each one, shaped alike, except the delay rates of a model made
/// delay-aware after the file: they keep their start); returns how many
/// were set.
fn set_all_but_codec(vars: &VarMap, file: &crate::weights::WeightFile, path: &Path) -> Result<usize> {
    let data = vars.data().lock().expect("var map lock");
    let mut n = 0;
    let stale_rate = format!("fusion.{}", crate::pyramid::STALE_RATE_PREFIX);
    let absent_rate = |name: &str| name.starts_with(&stale_rate) && !file.tensors.contains_key(name);
    for (name, var) in data.iter().filter(|(n, _)| !n.starts_with("codec.") && !absent_rate(n)) {
        crate::weights::set_var(var, file, path, name)?;
        n += 1;
    }
    Ok(n)
}

/// Detections of the ego for one sample under a sensor mix.
pub fn detect_sample(model: &CoopDetector, s: &Sample, mix: &SensorMix) -> Result<Vec<crate::boxes::Detection>> {
    let inputs = inference_inputs(s, mix, &model.cfg.camera, &Device::Cpu)?;
    model.check(&inputs).map_err(PerceptionError::Config)?;
    Ok(model.detect(&[inputs])?.remove(0))
}

/// Validation frames: the first `n` val samples under the arch's training mix.
pub fn validate_coop(model: &CoopDetector, val: &Dataset, n: usize) -> Result<Vec<FrameDetections>> {
    let mut frames = Vec::new();
    for i in 0..n.min(val.len()) {
        let s = val.get(i)?;
        let ego = &s.agents[s.ego()];
        frames.push(FrameDetections {
            seed: s.seed,
            frame: s.frame,
            agent: ego.name.clone(),
            detections: detect_sample(model, &s, &model.arch.training_mix())?,
            gt: eval_gt(ego, &model.cfg.grid),
        });
    }
    Ok(frames)
}

/// Trains a cooperative model on every agent with every sensor (the
/// paper's LC+LC training), validation with the same mix.
#[allow(clippy::too_many_arguments)]
pub fn train_coop(
    model: &CoopDetector,
    vars: &VarMap,
    train: &Dataset,
    val: &Dataset,
    spec: &TrainSpec,
    out: &Path,
    resume: Option<&Path>,
    on_event: impl FnMut(&TrainEvent),
) -> Result<Vec<FrameDetections>> {
    crate::train::require_samples(train)?;
    if spec.stale_fraction > 0.0 && !train.has_delayed_partners() {
        return Err(PerceptionError::Dataset {
            path: train.dir.clone(),
            reason: "training with delayed partners needs a dataset built with them (delayed_partners > 0)".into(),
        });
    }
    if spec.stale_fraction > 0.0 && train.delayed_count() == 0 {
        return Err(PerceptionError::Dataset {
            path: train.dir.clone(),
            reason: "training with delayed partners: no sample holds an older capture (every sample is a world's first frame); take more frames per world".into(),
        });
    }
    if spec.stale_fraction > 0.0 && !model.delay_aware() {
        return Err(PerceptionError::Config(format!(
            "{}: training with delayed partners needs a delay-aware fusion",
            model.arch.name()
        )));
    }
    if model.arch.uses_cameras() && !train.meta.images {
        return Err(PerceptionError::Dataset {
            path: train.dir.clone(),
            reason: format!(
                "{} trains on camera images; this dataset was built without --images",
                model.arch.name()
            ),
        });
    }
    let dev = Device::Cpu;
    let grid = model.cfg.grid;
    let loss = |step: u64, idx: &[usize]| -> Result<StepLoss> {
        let mut frames = Vec::with_capacity(idx.len());
        let mut gts = Vec::with_capacity(idx.len());
        for (k, &i) in idx.iter().enumerate() {
            let mut s = train.get(i)?;
            if let Some(max) = spec.max_agents {
                // A stream of its own, so capping agents leaves the augmentation draws unchanged.
                crate::coop_input::keep_agents(&mut s, max, &mut augment_rng(spec.seed ^ 0x5EED_A6E7, step, k));
            }
            let aug = Augment::draw(&spec.augment, &mut augment_rng(spec.seed, step, k));
            let mix = model.arch.training_mix();
            // The targets are the objects of the sample's own frame, whatever the partners send.
            let gt: Vec<_> = coop_train_gt(&s, &mix, model.arch.uses_cameras(), &aug)
                .into_iter()
                .filter(|b| grid.contains(b.x, b.y))
                .collect();
            // The partners replaced by their older captures, and how old those are.
            let mut stale: (Vec<String>, f64) = (Vec::new(), 0.0);
            if crate::delayed::draw_use(spec.stale_fraction, spec.seed, step, k)
                && let Some(d) = train.delayed(i)?
            {
                stale = (crate::delayed::use_delayed_partners(&mut s, &d), d.staleness_s);
            }
            let mut inputs = agent_inputs(
                &s,
                &InputSpec {
                    mix,
                    augment: aug,
                    camera: &model.cfg.camera,
                    labels: true,
                },
                &dev,
            )?;
            if !spec.select_fractions.is_empty() {
                // Each partner's map crosses at a share drawn per step (a stream of its own).
                use rand::Rng;
                let mut rng = augment_rng(spec.seed ^ 0x5E1E_C7ED, step, k);
                for a in inputs.iter_mut().filter(|a| !a.is_ego) {
                    let f = spec.select_fractions[rng.random_range(0..spec.select_fractions.len())];
                    a.keep_fraction = (f < 1.0).then_some(f);
                }
            }
            for a in inputs.iter_mut().filter(|a| !a.is_ego && stale.0.contains(&a.name)) {
                a.staleness_s = stale.1;
            }
            frames.push(inputs);
            gts.push(gt);
        }
        let mut drop = seeded_dropout(RG_DROPOUT, spec.seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D), &dev);
        let (loss, parts) = model.loss(&frames, &gts, Some(&mut drop))?;
        let mut aux = vec![("occupancy", parts.occupancy)];
        if model.codec.is_some() {
            aux.push(("codec_mse", parts.codec_mse));
        }
        if model.arch.uses_cameras() {
            aux.push(("column", parts.column));
            aux.push(("column_accuracy", parts.column_accuracy));
        }
        Ok(StepLoss {
            loss,
            parts: parts.det,
            aux,
        })
    };
    let validate = || validate_coop(model, val, spec.val_samples);
    let meta = |step: u64| coop_metadata(model, step);
    let t = Trainee {
        vars,
        len: train.len(),
        loss: &loss,
        validate: &validate,
        metadata: &meta,
        // A checkpoint resumes only into a model with the same staleness
        // rates, so a resumed run can neither drop nor invent them.
        expect: &[
            ("arch", model.arch.name()),
            ("profile", &model.cfg.profile),
            (
                CoopDetector::DELAY_METADATA_KEY,
                if model.delay_aware() {
                    DELAY_AWARE
                } else {
                    crate::weights::ABSENT_METADATA
                },
            ),
        ],
        // Codec training: the model is frozen, only the autoencoder learns.
        only: model.frozen_base.then_some("codec."),
    };
    train_loop(&t, spec, out, resume, on_event)
}
