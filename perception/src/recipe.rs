//! Training recipes: one file per scenario family
//! (`models/<family>/recipe.toml`) holding everything every learned model
//! of the family trains with (data, augmentation, optimiser, schedule,
//! validation, the selection fractions of the archs that share BEV maps,
//! the plateau rule) and, per shipped model, only what may differ: its
//! arch, the switch that makes it a variant (positional encoding, codec)
//! and its step count, set by where its run reached the plateau.
//!
//! `v2x train --recipe <file> --model <name>` reads it; the model card
//! points at the file instead of repeating flags.

use crate::augment::AugmentSpec;
use crate::error::{PerceptionError, Result};
use crate::plateau::PlateauRule;
use serde::Deserialize;
use sim::scenario::DetectorArch;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The largest recipe file read.
const MAX_RECIPE_BYTES: u64 = 1 << 20;

/// A family's recipe.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// The scenario whose family the data comes from.
    pub scenario: PathBuf,
    /// Model profile (cpu or paper).
    pub profile: String,
    pub data: DataRecipe,
    pub optimiser: OptimiserRecipe,
    pub schedule: ScheduleRecipe,
    pub augment: AugmentRecipe,
    /// Archs that share BEV maps (pyramid_lidar, ptp, coscoco, prgaf): each
    /// partner's level-0 map is kept to its most confident cells at a share
    /// drawn per step from these, so one set of weights serves every
    /// `model.select_fraction` (empty: every cell always crosses).
    #[serde(default)]
    pub select_fractions: Vec<f64>,
    /// Cooperative archs and early fusion: at most this many agents per
    /// training sample (the ego plus partners drawn per step), for
    /// families with large fleets.
    pub max_agents: Option<usize>,
    #[serde(default)]
    pub plateau: PlateauRule,
    /// Delayed partners (archs that fuse BEV maps): the datasets store every
    /// sample's agents some frames earlier and a share of the training
    /// samples fuses the partners' older captures, the fusion delay-aware
    /// (absent: fresh partners only).
    pub staleness: Option<StalenessRecipe>,
    /// Where the models' weights go (`<weights_dir>/<name>.safetensors`;
    /// default: the recipe's directory). The cooperative archs start from
    /// `<weights_dir>/single_lidar.safetensors` unless a model says `init`.
    pub weights_dir: Option<PathBuf>,
    /// The shipped models, by file name.
    pub models: BTreeMap<String, ModelRecipe>,
}

/// The data every model trains and validates on.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataRecipe {
    /// Training and validation dataset directories (built when missing, with images).
    pub train: PathBuf,
    pub val: PathBuf,
    pub train_samples: usize,
    /// Validation samples, all scored at every validation point.
    pub val_samples: usize,
    /// Samples taken from each world.
    pub per_world: usize,
}

/// AdamW and clipping.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimiserRecipe {
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    pub seed: u64,
}

/// The learning-rate schedule, validation and checkpoints.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleRecipe {
    /// Linear warm-up steps (a count, not a share, so two runs of
    /// different lengths share their schedule up to the first milestone).
    pub warmup_steps: u64,
    /// The learning rate is multiplied by `gamma` at each of these shares of the steps.
    pub milestones: Vec<f64>,
    pub gamma: f64,
    /// Validation points over the run: every `steps / validations` steps
    /// (rounded down) and at the end.
    pub validations: u64,
    pub checkpoint_every: u64,
}

/// The augmentation every model takes (cameras included: see
/// [`crate::augment::Augment::camera`]).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentRecipe {
    /// Rotation about z drawn from [-rotation_deg, rotation_deg].
    pub rotation_deg: f64,
    /// Mirror across the x axis with probability 1/2.
    pub flip: bool,
    /// Uniform scale drawn from [lo, hi].
    pub scale: [f64; 2],
}

/// Training with delayed partners ([`crate::delayed`]).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StalenessRecipe {
    /// Share of the training samples whose partners are their older captures.
    pub fraction: f64,
    /// The older capture is 1 to this many frames before the sample's frame
    /// (drawn per sample when the dataset is built).
    pub max_frames: u64,
}

/// One shipped model: what makes it this model.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelRecipe {
    pub arch: DetectorArch,
    pub steps: u64,
    /// RG-Attn positional encoding (archs with cameras; default learnable).
    pub pe: Option<String>,
    /// Start weights: a path or `none` (default: the family's single_lidar
    /// for cooperative archs, nothing for single_lidar).
    pub init: Option<String>,
    /// Train the learned codec at this ratio on `base`, the model frozen.
    pub autoencoder: Option<usize>,
    pub base: Option<PathBuf>,
    /// Whether the recipe's `select_fractions` apply (default: yes for the
    /// archs that share BEV maps, except codec training).
    pub select: Option<bool>,
    /// Whether the recipe's `staleness` applies (default: yes for the archs
    /// that fuse BEV maps, except codec training).
    pub stale: Option<bool>,
    /// Why this model exists, for its card (variants).
    pub purpose: Option<String>,
}

impl Recipe {
    /// Reads and checks a recipe file.
    pub fn load(path: &Path) -> Result<Recipe> {
        let bytes = sim::files::read_bounded(path, MAX_RECIPE_BYTES).map_err(crate::error::io_at(path))?;
        let bad = |reason: String| PerceptionError::Recipe {
            path: path.to_path_buf(),
            reason,
        };
        let text = std::str::from_utf8(&bytes).map_err(|_| bad("not UTF-8 text".into()))?;
        let recipe: Recipe = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        recipe.check().map_err(bad)?;
        Ok(recipe)
    }

    /// Every value in range, every model trainable.
    fn check(&self) -> std::result::Result<(), String> {
        let o = &self.optimiser;
        if o.batch == 0 {
            return Err("optimiser.batch: must be at least 1".into());
        }
        for (name, v) in [("optimiser.lr", o.lr), ("optimiser.max_grad_norm", o.max_grad_norm)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("{name} = {v}: must be positive and finite"));
            }
        }
        if !(o.weight_decay >= 0.0 && o.weight_decay.is_finite()) {
            return Err(format!("optimiser.weight_decay = {}: must be >= 0", o.weight_decay));
        }
        let s = &self.schedule;
        if s.milestones.iter().any(|m| !(*m > 0.0 && *m < 1.0)) || s.milestones.windows(2).any(|w| w[0] >= w[1]) {
            return Err(format!(
                "schedule.milestones = {:?}: shares of the steps in (0, 1), increasing",
                s.milestones
            ));
        }
        if !(s.gamma > 0.0 && s.gamma <= 1.0) {
            return Err(format!("schedule.gamma = {}: must be in (0, 1]", s.gamma));
        }
        if s.validations == 0 {
            return Err("schedule.validations: at least 1 (the end of the run)".into());
        }
        let d = &self.data;
        if d.train_samples == 0 || d.val_samples == 0 || d.per_world == 0 {
            return Err("data: train_samples, val_samples and per_world must be at least 1".into());
        }
        let a = &self.augment;
        if !(a.rotation_deg >= 0.0 && a.rotation_deg <= 180.0) {
            return Err(format!(
                "augment.rotation_deg = {}: must be in [0, 180]",
                a.rotation_deg
            ));
        }
        if !(a.scale[0] > 0.0 && a.scale[0] <= a.scale[1] && a.scale[1].is_finite()) {
            return Err(format!("augment.scale = {:?}: needs 0 < lo <= hi", a.scale));
        }
        if let Some(f) = self.select_fractions.iter().find(|f| !(**f > 0.0 && **f <= 1.0)) {
            return Err(format!("select_fractions: {f} is not a share in (0, 1]"));
        }
        if let Some(st) = &self.staleness {
            if !(st.fraction >= 0.0 && st.fraction <= 1.0) {
                return Err(format!("staleness.fraction = {}: a share in [0, 1]", st.fraction));
            }
            if st.max_frames == 0 {
                return Err("staleness.max_frames: at least 1 frame".into());
            }
        }
        let p = &self.plateau;
        if !(p.window > 0.0 && p.window < 1.0 && p.min_gain >= 0.0 && p.min_gain.is_finite()) {
            return Err(format!(
                "plateau: window {} must be in (0, 1), min_gain {} >= 0",
                p.window, p.min_gain
            ));
        }
        if self.max_agents == Some(0) {
            return Err("max_agents: at least 1 (the ego)".into());
        }
        if self.models.is_empty() {
            return Err("models: the recipe names no model".into());
        }
        for (name, m) in &self.models {
            if matches!(m.arch, DetectorArch::Late | DetectorArch::None) {
                return Err(format!("models.{name}.arch = {}: nothing to train", m.arch.name()));
            }
            if m.steps == 0 {
                return Err(format!("models.{name}.steps: must be at least 1"));
            }
            if m.base.is_some() && m.autoencoder.is_none() {
                return Err(format!(
                    "models.{name}.base: only codec training (autoencoder) takes a base"
                ));
            }
        }
        Ok(())
    }

    /// The model `name`, or an error listing the recipe's models.
    pub fn model(&self, name: &str, path: &Path) -> Result<&ModelRecipe> {
        self.models.get(name).ok_or_else(|| PerceptionError::Recipe {
            path: path.to_path_buf(),
            reason: format!(
                "no model `{name}`; the recipe has: {}",
                self.models.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        })
    }

    /// The augmentation ranges as the training loop takes them.
    pub fn augment_spec(&self) -> AugmentSpec {
        AugmentSpec {
            max_rotation: self.augment.rotation_deg.to_radians(),
            flip: self.augment.flip,
            scale: (self.augment.scale[0], self.augment.scale[1]),
        }
    }

    /// Steps between validation points of a run of `steps`.
    pub fn val_every(&self, steps: u64) -> u64 {
        (steps / self.schedule.validations).max(1)
    }

    /// Where model `name`'s weights go, for the recipe read from `path`.
    pub fn weights_path(&self, path: &Path, name: &str) -> PathBuf {
        let dir = match &self.weights_dir {
            Some(d) => d.clone(),
            None => path.parent().unwrap_or_else(|| Path::new(".")).to_path_buf(),
        };
        dir.join(format!("{name}.safetensors"))
    }

    /// The trained model a codec model `name` is added to: its `base`, else
    /// the recipe's model of its arch.
    pub fn base_of(&self, path: &Path, name: &str) -> Option<PathBuf> {
        let m = self.models.get(name)?;
        m.autoencoder?;
        Some(m.base.clone().unwrap_or_else(|| self.weights_path(path, m.arch.name())))
    }

    /// The start weights of model `name`: its `init` (`none`: from
    /// scratch), else the recipe's single_lidar for an arch other than
    /// single_lidar itself; `none` for codec training (it starts from `base`).
    pub fn init_of(&self, path: &Path, name: &str) -> Option<String> {
        let m = self.models.get(name)?;
        match &m.init {
            Some(i) => Some(i.clone()),
            None if m.arch == DetectorArch::SingleLidar || m.autoencoder.is_some() => Some("none".into()),
            None => Some(self.weights_path(path, "single_lidar").to_string_lossy().into_owned()),
        }
    }
}

impl ModelRecipe {
    /// Whether the arch fuses partners' BEV maps.
    fn shares_bev(&self) -> bool {
        crate::architectures::CoopArch::of(self.arch).is_some_and(|a| a.cooperative())
    }

    /// Whether the recipe's selection fractions apply to this model.
    pub fn selects(&self) -> bool {
        self.select.unwrap_or(self.shares_bev() && self.autoencoder.is_none())
    }

    /// Whether the recipe's delayed partners apply to this model.
    pub fn trains_stale(&self) -> bool {
        self.stale.unwrap_or(self.shares_bev() && self.autoencoder.is_none())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RECIPE: &str = r#"
scenario = "scenarios/dair_like.toml"
profile = "cpu"
select_fractions = [1.0, 0.25]

[staleness]
fraction = 0.25
max_frames = 3

[data]
train = "data/dair_like/train_img"
val = "data/dair_like/val_img"
train_samples = 1500
val_samples = 200
per_world = 10

[optimiser]
batch = 2
lr = 0.001
weight_decay = 0.01
max_grad_norm = 10.0
seed = 7

[schedule]
warmup_steps = 200
milestones = [0.7, 0.9]
gamma = 0.1
validations = 10
checkpoint_every = 250

[augment]
rotation_deg = 45.0
flip = true
scale = [0.95, 1.05]

[models.single_lidar]
arch = "single_lidar"
steps = 6000

[models.ptp]
arch = "ptp"
steps = 4000

[models.ptp_ae32]
arch = "ptp"
steps = 600
autoencoder = 32
purpose = "the ratio-32 codec"
"#;

    fn write(text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("recipe.toml");
        std::fs::write(&p, text).unwrap();
        (dir, p)
    }

    #[test]
    fn a_recipe_reads_and_resolves_its_models() {
        let (_d, p) = write(RECIPE);
        let r = Recipe::load(&p).unwrap();
        assert_eq!(r.plateau, PlateauRule::default());
        let ptp = r.model("ptp", &p).unwrap();
        assert_eq!((ptp.arch, ptp.steps), (DetectorArch::Ptp, 4000));
        assert!(ptp.selects(), "ptp shares BEV maps");
        assert!(!r.model("single_lidar", &p).unwrap().selects());
        assert!(
            !r.model("ptp_ae32", &p).unwrap().selects(),
            "codec training sends the dense map"
        );
        assert_eq!(
            r.staleness,
            Some(StalenessRecipe {
                fraction: 0.25,
                max_frames: 3
            })
        );
        assert!(ptp.trains_stale(), "ptp fuses BEV maps");
        assert!(!r.model("single_lidar", &p).unwrap().trains_stale());
        assert!(!r.model("ptp_ae32", &p).unwrap().trains_stale(), "codec training");
        assert_eq!(r.val_every(4000), 400);
        let a = r.augment_spec();
        assert!((a.max_rotation - std::f64::consts::FRAC_PI_4).abs() < 1e-12 && a.flip);
        let at = Path::new("models/dair_like/recipe.toml");
        assert_eq!(
            r.weights_path(at, "ptp"),
            PathBuf::from("models/dair_like/ptp.safetensors")
        );
        // The coop archs start from the recipe's own single_lidar.
        assert_eq!(
            r.init_of(at, "ptp").as_deref(),
            Some("models/dair_like/single_lidar.safetensors")
        );
        assert_eq!(r.init_of(at, "single_lidar").as_deref(), Some("none"));
        assert_eq!(
            r.base_of(at, "ptp_ae32"),
            Some(PathBuf::from("models/dair_like/ptp.safetensors"))
        );
        assert_eq!(r.base_of(at, "ptp"), None);
        assert_eq!(r.init_of(at, "ptp_ae32").as_deref(), Some("none"));
        let staged = Recipe {
            weights_dir: Some("models/dair_like/next".into()),
            ..r.clone()
        };
        assert_eq!(
            staged.weights_path(at, "ptp"),
            PathBuf::from("models/dair_like/next/ptp.safetensors")
        );
        assert_eq!(
            staged.init_of(at, "ptp").as_deref(),
            Some("models/dair_like/next/single_lidar.safetensors")
        );
        let err = r.model("prgaf", &p).unwrap_err().to_string();
        assert!(err.contains("no model `prgaf`") && err.contains("ptp_ae32"), "{err}");
    }

    #[test]
    fn a_bad_recipe_names_its_file_and_field() {
        for (from, to, says) in [
            ("batch = 2", "batch = 0", "optimiser.batch"),
            (
                "milestones = [0.7, 0.9]",
                "milestones = [0.9, 0.7]",
                "schedule.milestones",
            ),
            (
                "select_fractions = [1.0, 0.25]",
                "select_fractions = [1.5]",
                "select_fractions",
            ),
            ("steps = 4000", "steps = 0", "models.ptp.steps"),
            (
                "arch = \"ptp\"\nsteps = 4000",
                "arch = \"late\"\nsteps = 4000",
                "nothing to train",
            ),
            ("gamma = 0.1", "gamma = 0.1\ncolour = 3", "unknown field `colour`"),
            ("scale = [0.95, 1.05]", "scale = [1.05, 0.95]", "augment.scale"),
            ("fraction = 0.25", "fraction = 1.5", "staleness.fraction"),
            ("max_frames = 3", "max_frames = 0", "staleness.max_frames"),
        ] {
            assert!(RECIPE.contains(from), "{from}");
            let (_d, p) = write(&RECIPE.replacen(from, to, 1));
            let err = Recipe::load(&p).unwrap_err().to_string();
            assert!(err.contains("recipe.toml") && err.contains(says), "{to}: {err}");
        }
        let err = Recipe::load(Path::new("/nonexistent/recipe.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/recipe.toml"), "{err}");
    }
}
