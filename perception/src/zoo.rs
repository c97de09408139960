//! Every architecture `v2x eval`, the tables and the fusion server can run,
//! behind one type: loading from a weight file, the default weight file of
//! a scenario family, and detection on a sample under a sensor mix.

use crate::architectures::{CoopArch, CoopDetector};
use crate::boxes::Detection;
use crate::config::ModelConfig;
use crate::coop_input::SensorMix;
use crate::detector::LidarDetector;
use crate::error::{PerceptionError, Result};
use crate::sample::Sample;
use sim::scenario::DetectorArch;
use std::path::{Path, PathBuf};

/// A loaded model.
pub enum Model {
    /// The single-agent detector on the ego's own cloud.
    SingleLidar(LidarDetector),
    /// The single-agent detector on the merged clouds of every LiDAR agent.
    Early(LidarDetector),
    /// The single-agent detector per agent, boxes merged at the ego.
    Late(LidarDetector),
    Coop(Box<CoopDetector>),
}

/// The trained model an arch falls back on: early and late fusion reuse the
/// single-agent detector (early fusion's own merged-cloud weights come
/// first where a family has them, see [`default_weights`]).
pub fn weights_model(arch: DetectorArch) -> DetectorArch {
    match arch {
        DetectorArch::Early | DetectorArch::Late => DetectorArch::SingleLidar,
        a => a,
    }
}

/// The shipped weights of `arch` for a scenario family:
/// `models/<family>/<model>.safetensors`, or `models/<model>.safetensors`
/// (the first single_lidar, trained on dair_like) when only that exists.
/// Early fusion takes `models/<family>/early.safetensors` (trained on
/// merged clouds) when it exists, else the single-agent detector.
pub fn default_weights(arch: DetectorArch, family: &str) -> PathBuf {
    if arch == DetectorArch::Early {
        let own = family_file(family, DetectorArch::Early.name());
        if own.exists() {
            return own;
        }
    }
    let m = weights_model(arch).name();
    let per_family = family_file(family, m);
    let shared = PathBuf::from(format!("models/{m}.safetensors"));
    if !per_family.exists() && shared.exists() {
        shared
    } else {
        per_family
    }
}

/// The scenario family of a scenario file: its stem (`scenarios/dair_like.toml`
/// -> `dair_like`); datasets live in `data/<family>/`, weights in `models/<family>/`.
pub fn family(scenario: &Path) -> String {
    scenario
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scenario".into())
}

/// The shipped weight file `name` of a family: `models/<family>/<name>.safetensors`
/// (an arch's name, or a named variant such as `ptp_pe_none`).
pub fn family_file(family: &str, name: &str) -> PathBuf {
    PathBuf::from(format!("models/{family}/{name}.safetensors"))
}

/// The weight file a scenario's detector (or fallback) runs on when nothing
/// resolved `model.weights` (`model.fallback_weights`): the first shipped
/// single-agent model.
const UNRESOLVED_WEIGHTS: &str = "models/single_lidar.safetensors";

/// Fills a scenario's unset `model.weights` and `model.fallback_weights`
/// with the shipped weights of its family ([`default_weights`]), so every
/// process of a run reads the same files from the resolved scenario.
pub fn resolve_scenario_weights(s: &mut sim::Scenario, family: &str) {
    let shipped = |arch: DetectorArch| default_weights(arch, family).to_string_lossy().into_owned();
    if s.model.detector != DetectorArch::None && s.model.weights.is_none() {
        s.model.weights = Some(shipped(s.model.detector));
    }
    if let Some(f) = s.model.fallback
        && s.model.fallback_weights.is_none()
    {
        s.model.fallback_weights = Some(shipped(f));
    }
}

/// The detector's weight file of a scenario.
pub fn detector_weights(m: &sim::scenario::ModelConfig) -> PathBuf {
    PathBuf::from(m.weights.as_deref().unwrap_or(UNRESOLVED_WEIGHTS))
}

/// The fallback detector's weight file of a scenario.
pub fn fallback_weights(m: &sim::scenario::ModelConfig) -> PathBuf {
    PathBuf::from(m.fallback_weights.as_deref().unwrap_or(UNRESOLVED_WEIGHTS))
}

impl Model {
    /// Loads `arch` from `path`, checking the file is for that model.
    pub fn load(arch: DetectorArch, path: &Path) -> Result<Model> {
        Ok(match arch {
            DetectorArch::SingleLidar => Model::SingleLidar(LidarDetector::load(path, DetectorArch::SingleLidar)?),
            DetectorArch::Early => {
                // Merged-cloud weights, or the single-agent detector on the merged cloud.
                let file = crate::weights::read(path)?;
                let trained_as = match file.metadata.get("arch").map(String::as_str) {
                    Some("early") => DetectorArch::Early,
                    _ => DetectorArch::SingleLidar,
                };
                Model::Early(LidarDetector::load(path, trained_as)?)
            }
            DetectorArch::Late => Model::Late(LidarDetector::load(path, DetectorArch::SingleLidar)?),
            other => {
                let a = CoopArch::of(other).ok_or_else(|| {
                    PerceptionError::Config(format!(
                        "`{}` is not a model (known: {})",
                        other.name(),
                        DetectorArch::known()
                    ))
                })?;
                Model::Coop(Box::new(crate::coop_train::load(path, a)?.0))
            }
        })
    }

    pub fn cfg(&self) -> &ModelConfig {
        match self {
            Model::SingleLidar(d) | Model::Early(d) | Model::Late(d) => &d.cfg,
            Model::Coop(m) => &m.cfg,
        }
    }

    /// Whether the model looks at camera images (the sample must hold them).
    pub fn uses_cameras(&self) -> bool {
        matches!(self, Model::Coop(m) if m.arch.uses_cameras())
    }

    /// The mix the model is evaluated on by default: every agent with every
    /// sensor the model uses.
    pub fn default_mix(&self) -> SensorMix {
        match self {
            Model::Coop(m) => m.arch.training_mix(),
            _ => CoopArch::PyramidLidar.training_mix(),
        }
    }

    /// The ego's detections for one sample under `mix`.
    pub fn detect(&self, s: &Sample, mix: &SensorMix) -> Result<Vec<Detection>> {
        match self {
            Model::Coop(m) => crate::coop_train::detect_sample(m, s, mix),
            Model::SingleLidar(d) => {
                if !mix.ego.lidar {
                    return Err(PerceptionError::Config(
                        "single_lidar: the mix gives the ego no LiDAR".into(),
                    ));
                }
                let ego = &s.agents[s.ego()];
                Ok(d.detect(&[&ego.points])?.remove(0))
            }
            Model::Early(d) | Model::Late(d) => {
                // Only the agents whose LiDAR takes part.
                let mut t = s.clone();
                let keep: Vec<bool> = (0..s.agents.len()).map(|i| mix.of(s, i).lidar).collect();
                for (a, &k) in t.agents.iter_mut().zip(&keep) {
                    if !k {
                        a.has_lidar = false;
                        a.points.clear();
                    }
                }
                if !keep.iter().any(|&k| k) {
                    return Err(PerceptionError::Config(
                        "early/late fusion: no agent brings a LiDAR".into(),
                    ));
                }
                Ok(match self {
                    Model::Early(_) => crate::coop::early(d, &t)?,
                    _ => crate::coop::late(d, &t)?,
                })
            }
        }
    }
}
