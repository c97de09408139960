//! `v2x dataset build` and `v2x train`: thin shells over
//! `perception::dataset` and `perception::train` with progress bars.

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use indicatif::{ProgressBar, ProgressStyle};
use perception::config::ModelConfig;
use perception::dataset::{BuildSpec, Dataset, Split};
use perception::detector::LidarDetector;
use perception::train::{TrainEvent, TrainSpec, train_lidar};
use perception::zoo::family;
use sim::scenario::DetectorArch;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Builds a dataset split with a progress bar.
pub fn build_dataset(scenario: &Path, overrides: &[String], spec: &BuildSpec, out: &Path) -> Result<Dataset> {
    let sc = sim::scenario::load(scenario, overrides)?;
    let bar = ProgressBar::new(spec.samples as u64).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} samples, {per_sec}, eta {eta}")
            .expect("static template")
            .progress_chars("=> "),
    );
    bar.set_message(format!("building {} {}", family(scenario), spec.split.name()));
    perception::dataset::build(&sc, &family(scenario), spec, out, |done, _| {
        bar.set_position(done as u64)
    })
    .with_context(|| format!("building the dataset in {}", out.display()))?;
    bar.finish();
    Ok(Dataset::open(out)?)
}

/// Opens `dir`, or builds it first when it does not exist yet.
pub fn open_or_build(
    scenario: &Path,
    dir: &Path,
    split: Split,
    samples: usize,
    per_world: usize,
    images: bool,
    delayed_partners: u64,
) -> Result<Dataset> {
    if dir.join("meta.json").exists() {
        let ds = Dataset::open(dir)?;
        if ds.meta.scenario != family(scenario) || ds.meta.split != split {
            bail!(
                "{}: holds the {} split of `{}`, not the {} split of `{}`",
                dir.display(),
                ds.meta.split.name(),
                ds.meta.scenario,
                split.name(),
                family(scenario)
            );
        }
        if images && !ds.meta.images {
            bail!(
                "{}: built without camera images, which this arch needs; build it with `v2x dataset build --images` or pass another --data/--val",
                dir.display()
            );
        }
        let held = ds.meta.delayed.as_ref().map_or(0, |d| d.max_frames);
        if delayed_partners > 0 && held != delayed_partners {
            bail!(
                "{}: holds delayed partners of up to {held} frames, the recipe's staleness.max_frames is {delayed_partners}; remove it (it is rebuilt) or build it with `v2x dataset build --delayed-partners {delayed_partners}`",
                dir.display()
            );
        }
        return Ok(ds);
    }
    let spec = BuildSpec {
        split,
        samples,
        per_world,
        images,
        delayed_partners,
    };
    build_dataset(scenario, &[], &spec, dir)
}

/// Arguments of `v2x train`: a recipe and one of its models, or every value as a flag.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// A family's training recipe (e.g. models/dair_like/recipe.toml):
    /// data, augmentation, optimiser, schedule and each model's arch and
    /// steps come from it; pick the model with --model.
    #[arg(long, requires = "model")]
    pub recipe: Option<PathBuf>,
    /// The recipe's model to train (its weights go to the recipe's
    /// weights_dir, default beside the recipe, as <model>.safetensors unless --out).
    #[arg(long, requires = "recipe")]
    pub model: Option<String>,
    /// Architecture: single_lidar, early (the single-agent detector on
    /// every agent's merged cloud), single_lc, pyramid_lidar, ptp,
    /// coscoco, prgaf.
    #[arg(long, required_unless_present = "recipe", conflicts_with = "recipe")]
    pub arch: Option<DetectorArch>,
    /// Start weights: a single_lidar file (a cooperative arch takes its
    /// encoder and head; single_lidar and early fine-tune it) or a trained model of
    /// the same arch (fine-tuning, e.g. on another family); `none`: from
    /// scratch. Default for cooperative archs: the family's single_lidar,
    /// else models/single_lidar.safetensors.
    #[arg(long, conflicts_with = "recipe")]
    pub init: Option<String>,
    /// Cooperative archs and early: at most K agents per training sample (the ego
    /// plus partners drawn per step), for large fleets on small machines.
    #[arg(long, conflicts_with = "recipe")]
    pub max_agents: Option<usize>,
    /// Cooperative archs that share BEV features: each partner's level-0
    /// map crosses as its most confident cells, at a share drawn per step
    /// from these (e.g. 1,0.25,0.0625,0.015625,0.00390625), so one set of
    /// weights serves every `model.select_fraction`.
    #[arg(long, value_delimiter = ',', conflicts_with = "recipe")]
    pub select_fractions: Vec<f64>,
    /// Cooperative archs: softmax temperature of the pyramid fusion's
    /// agent weights (HEAL: 1.0, at most e / (e + n - 1) of a cell's
    /// weight for an agent that alone sees it).
    #[arg(long, conflicts_with = "recipe")]
    pub fusion_temperature: Option<f64>,
    /// RG-Attn positional encoding: none, learnable, depth_height.
    #[arg(long, default_value = "learnable", conflicts_with = "recipe")]
    pub pe: String,
    /// Train the learned channel codec at this ratio (2, 4, 8, 16, 32) on
    /// a trained model (--base), the model frozen.
    #[arg(long, conflicts_with = "recipe")]
    pub autoencoder: Option<usize>,
    /// The trained model the codec is added to (default models/<family>/<arch>.safetensors).
    #[arg(long, conflicts_with = "recipe")]
    pub base: Option<PathBuf>,
    /// Scenario whose family the data comes from.
    #[arg(long, required_unless_present = "recipe", conflicts_with = "recipe")]
    pub scenario: Option<PathBuf>,
    /// Model profile: cpu or paper.
    #[arg(long, default_value = "cpu", conflicts_with = "recipe")]
    pub profile: String,
    /// Optimizer steps (the shipped single_lidar used the default 2000).
    #[arg(long, default_value_t = 2000, conflicts_with = "recipe")]
    pub steps: u64,
    #[arg(long, default_value_t = 4, conflicts_with = "recipe")]
    pub batch: usize,
    #[arg(long, default_value_t = 2e-3, conflicts_with = "recipe")]
    pub lr: f64,
    #[arg(long, default_value_t = 7, conflicts_with = "recipe")]
    pub seed: u64,
    /// Resume from a checkpoint written by an earlier run (OUT with extension .ckpt.safetensors).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Training dataset directory (default data/<family>/train, or train_img
    /// for camera archs; built when missing).
    #[arg(long, conflicts_with = "recipe")]
    pub data: Option<PathBuf>,
    /// Validation dataset directory (default data/<family>/val, built when missing).
    #[arg(long, conflicts_with = "recipe")]
    pub val: Option<PathBuf>,
    /// Samples to build when the training set is missing.
    #[arg(long, default_value_t = 2000, conflicts_with = "recipe")]
    pub train_samples: usize,
    /// Validation samples (built when missing, and scored).
    #[arg(long, default_value_t = DEFAULT_VAL_SAMPLES, conflicts_with = "recipe")]
    pub val_samples: usize,
    /// Validate every N steps.
    #[arg(long, default_value_t = DEFAULT_VAL_EVERY, conflicts_with = "recipe")]
    pub val_every: u64,
    /// Output weights (.safetensors); the card goes beside it as .md.
    #[arg(long, required_unless_present = "recipe")]
    pub out: Option<PathBuf>,
}

/// A training run with every value decided: from the flags, or from a
/// recipe's model (then `recipe` says which, and the card points at it).
#[derive(Debug, Clone)]
pub struct TrainRun {
    pub arch: DetectorArch,
    pub init: Option<String>,
    pub max_agents: Option<usize>,
    pub select_fractions: Vec<f64>,
    /// Training with delayed partners (the recipe's `staleness`, for archs
    /// that fuse BEV maps); the fusion is then delay-aware.
    pub stale: Option<perception::recipe::StalenessRecipe>,
    /// Delayed captures the training dataset is built with (frames; 0: none):
    /// a recipe's `staleness.max_frames` for every model, so all of them
    /// share one dataset.
    pub delayed_partners: u64,
    pub fusion_temperature: Option<f64>,
    pub pe: String,
    pub autoencoder: Option<usize>,
    pub base: Option<PathBuf>,
    pub scenario: PathBuf,
    pub profile: String,
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    pub resume: Option<PathBuf>,
    pub data: Option<PathBuf>,
    pub val: Option<PathBuf>,
    pub train_samples: usize,
    pub val_samples: usize,
    pub per_world: usize,
    pub val_every: u64,
    pub out: PathBuf,
    pub recipe: Option<RecipeUse>,
}

/// The recipe a run follows.
#[derive(Debug, Clone)]
pub struct RecipeUse {
    pub path: PathBuf,
    pub model: String,
    pub recipe: perception::recipe::Recipe,
}

impl TrainRun {
    /// The run `args` describe.
    pub fn from_args(args: &TrainArgs) -> Result<TrainRun> {
        if let (Some(path), Some(model)) = (&args.recipe, &args.model) {
            return TrainRun::from_recipe(path, model, args.out.clone(), args.resume.clone());
        }
        let missing = |flag: &str| anyhow::anyhow!("{flag} is required without --recipe");
        Ok(TrainRun {
            arch: args.arch.ok_or_else(|| missing("--arch"))?,
            init: args.init.clone(),
            max_agents: args.max_agents,
            select_fractions: args.select_fractions.clone(),
            stale: None,
            delayed_partners: 0,
            fusion_temperature: args.fusion_temperature,
            pe: args.pe.clone(),
            autoencoder: args.autoencoder,
            base: args.base.clone(),
            scenario: args.scenario.clone().ok_or_else(|| missing("--scenario"))?,
            profile: args.profile.clone(),
            steps: args.steps,
            batch: args.batch,
            lr: args.lr,
            seed: args.seed,
            resume: args.resume.clone(),
            data: args.data.clone(),
            val: args.val.clone(),
            train_samples: args.train_samples,
            val_samples: args.val_samples,
            per_world: 10,
            val_every: args.val_every,
            out: args.out.clone().ok_or_else(|| missing("--out"))?,
            recipe: None,
        })
    }

    /// Model `model` of the recipe at `path`.
    pub fn from_recipe(path: &Path, model: &str, out: Option<PathBuf>, resume: Option<PathBuf>) -> Result<TrainRun> {
        let recipe = perception::recipe::Recipe::load(path)?;
        let m = recipe.model(model, path)?.clone();
        Ok(TrainRun {
            arch: m.arch,
            init: recipe.init_of(path, model),
            max_agents: recipe.max_agents,
            select_fractions: if m.selects() {
                recipe.select_fractions.clone()
            } else {
                Vec::new()
            },
            stale: recipe.staleness.filter(|_| m.trains_stale()),
            delayed_partners: recipe.staleness.map_or(0, |st| st.max_frames),
            fusion_temperature: None,
            pe: m.pe.clone().unwrap_or_else(|| "learnable".into()),
            autoencoder: m.autoencoder,
            base: recipe.base_of(path, model),
            scenario: recipe.scenario.clone(),
            profile: recipe.profile.clone(),
            steps: m.steps,
            batch: recipe.optimiser.batch,
            lr: recipe.optimiser.lr,
            seed: recipe.optimiser.seed,
            resume,
            data: Some(recipe.data.train.clone()),
            val: Some(recipe.data.val.clone()),
            train_samples: recipe.data.train_samples,
            val_samples: recipe.data.val_samples,
            per_world: recipe.data.per_world,
            val_every: recipe.val_every(m.steps),
            out: out.unwrap_or_else(|| recipe.weights_path(path, model)),
            recipe: Some(RecipeUse {
                path: path.to_path_buf(),
                model: model.to_string(),
                recipe,
            }),
        })
    }

    /// The training loop's settings: the recipe's, or the defaults (camera
    /// archs without a recipe: rotation only, as the models trained before
    /// recipes were).
    fn spec(&self) -> TrainSpec {
        let base = TrainSpec {
            steps: self.steps,
            batch: self.batch,
            lr: self.lr,
            seed: self.seed,
            val_every: self.val_every,
            val_samples: self.val_samples,
            max_agents: self.max_agents,
            select_fractions: self.select_fractions.clone(),
            stale_fraction: self.stale.map_or(0.0, |st| st.fraction),
            ..TrainSpec::default()
        };
        match &self.recipe {
            Some(r) => {
                let (o, s) = (&r.recipe.optimiser, &r.recipe.schedule);
                TrainSpec {
                    weight_decay: o.weight_decay,
                    max_grad_norm: o.max_grad_norm,
                    checkpoint_every: s.checkpoint_every,
                    augment: r.recipe.augment_spec(),
                    warmup: Some(s.warmup_steps),
                    milestones: s.milestones.clone(),
                    gamma: s.gamma,
                    ..base
                }
            }
            None if perception::architectures::CoopArch::of(self.arch).is_some_and(|a| a.uses_cameras()) => TrainSpec {
                augment: perception::augment::AugmentSpec {
                    flip: false,
                    scale: (1.0, 1.0),
                    ..Default::default()
                },
                ..base
            },
            None => base,
        }
    }
}

/// The arch a LiDAR-only detector's start weights must declare: a model of
/// its own arch (early fusion adapting one family's merged-cloud detector to
/// the next) or else the single-agent detector, whose tensors every LiDAR-only
/// arch shares (early fusion starting from the single agent).
fn lidar_init_arch(arch: DetectorArch, file: &perception::weights::WeightFile) -> &'static str {
    if file.metadata.get("arch").map(String::as_str) == Some(arch.name()) {
        arch.name()
    } else {
        "single_lidar"
    }
}

/// Arguments of `v2x dataset build`.
#[derive(Debug, Clone, clap::Args)]
pub struct BuildArgs {
    /// Scenario file (TOML); its world seed is the base the split's seeds are derived from.
    pub scenario: PathBuf,
    #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
    pub overrides: Vec<String>,
    /// train or val (disjoint worlds).
    #[arg(long)]
    pub split: String,
    /// Samples to build.
    #[arg(long)]
    pub frames: usize,
    /// Samples taken from each world (evenly spaced over its frames).
    #[arg(long, default_value_t = 10)]
    pub per_world: usize,
    /// Keep camera images and per-column labels (large).
    #[arg(long)]
    pub images: bool,
    /// Also store every sample's agents 1 to N frames earlier (training
    /// with delayed partners; 0: none).
    #[arg(long, default_value_t = 0)]
    pub delayed_partners: u64,
    #[arg(long)]
    pub out: PathBuf,
}

/// `v2x dataset build`: the dataset cache `args` describe.
pub fn build(args: &BuildArgs) -> Result<Dataset> {
    let split = match args.split.as_str() {
        "train" => Split::Train,
        "val" => Split::Val,
        other => anyhow::bail!("--split {other}: must be train or val"),
    };
    let spec = BuildSpec {
        split,
        samples: args.frames,
        per_world: args.per_world,
        images: args.images,
        delayed_partners: args.delayed_partners,
    };
    build_dataset(&args.scenario, &args.overrides, &spec, &args.out)
}

impl TrainRun {
    /// The start weights `--init` names (see [`resolve_init`]).
    pub fn init_weights(&self) -> Option<PathBuf> {
        resolve_init(self.arch, self.init.as_deref(), &self.scenario)
    }
}

/// The start weights `--init` names: `none`, a path, or (absent) the
/// default: `single_lidar` of the scenario's family (else
/// `models/single_lidar.safetensors`) for a cooperative arch, nothing for
/// `single_lidar` itself.
pub fn resolve_init(arch: DetectorArch, given: Option<&str>, scenario: &Path) -> Option<PathBuf> {
    match given {
        Some("none") => None,
        Some(p) => Some(PathBuf::from(p)),
        None if arch == DetectorArch::SingleLidar => None,
        None => Some(perception::zoo::default_weights(
            DetectorArch::SingleLidar,
            &family(scenario),
        )),
    }
}

/// What a LiDAR-only arch trains on: early fusion the merged clouds.
fn lidar_input(arch: DetectorArch) -> perception::train::LidarInput {
    if arch == DetectorArch::Early {
        perception::train::LidarInput::Merged
    } else {
        perception::train::LidarInput::Ego
    }
}

/// Validation samples `v2x train` builds and scores unless told otherwise.
pub const DEFAULT_VAL_SAMPLES: usize = 100;
/// Validation points of a training run by default, steps apart.
const DEFAULT_VAL_EVERY: u64 = 500;

/// The dataset flags of a card's command line that were given explicitly or
/// differ from their defaults (the command must reproduce the run).
fn data_flags(args: &TrainRun) -> String {
    let mut s = String::new();
    if let Some(d) = &args.data {
        s += &format!(" --data {}", d.display());
    }
    if let Some(v) = &args.val {
        s += &format!(" --val {}", v.display());
    }
    if args.val_samples != DEFAULT_VAL_SAMPLES {
        s += &format!(" --val-samples {}", args.val_samples);
    }
    if args.val_every != DEFAULT_VAL_EVERY {
        s += &format!(" --val-every {}", args.val_every);
    }
    s
}

/// Runs `v2x train` and writes the weights and the model card.
pub fn train(args: &TrainArgs) -> Result<()> {
    run(&TrainRun::from_args(args)?)
}

/// Runs a resolved training run.
pub fn run(args: &TrainRun) -> Result<()> {
    if matches!(args.arch, DetectorArch::Late | DetectorArch::None) {
        bail!(
            "--arch {}: nothing to train (late fusion runs the single_lidar detector on every agent); trainable: {}",
            args.arch.name(),
            DetectorArch::EVALUABLE
                .iter()
                .filter(|a| **a != DetectorArch::Late)
                .map(|a| a.name())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let cfg = ModelConfig::by_name(&args.profile)
        .with_context(|| format!("--profile {}: unknown profile (cpu or paper)", args.profile))?;
    let fam = family(&args.scenario);
    let coop = perception::architectures::CoopArch::of(args.arch);
    let images = coop.is_some_and(|a| a.uses_cameras());
    if let Some(t) = args.fusion_temperature {
        if coop.is_none_or(|a| !a.cooperative()) {
            bail!("--fusion-temperature: {} has no pyramid fusion", args.arch.name());
        }
        if !(t > 0.0 && t.is_finite()) {
            bail!("--fusion-temperature {t}: needs a positive, finite value");
        }
    }
    if !args.select_fractions.is_empty() {
        if coop.is_none_or(|a| !a.cooperative()) {
            bail!("--select-fractions: {} shares no BEV features", args.arch.name());
        }
        if let Some(f) = args.select_fractions.iter().find(|f| !(**f > 0.0 && **f <= 1.0)) {
            bail!("--select-fractions: {f} is not a share in (0, 1]");
        }
        if args.autoencoder.is_some() {
            bail!(
                "--select-fractions with --autoencoder: the learned codec encodes the dense map, selection sends cells"
            );
        }
    }
    let suffix = if images { "_img" } else { "" };
    let data = args
        .data
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("data/{fam}/train{suffix}")));
    let val_dir = args
        .val
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("data/{fam}/val{suffix}")));
    let pe = perception::rg_attn::PositionalEncoding::parse(&args.pe).with_context(|| {
        format!(
            "--pe {}: unknown positional encoding (none, learnable, depth_height)",
            args.pe
        )
    })?;
    if let Some(init) = args.init_weights().as_ref()
        && !init.exists()
    {
        bail!(
            "--init {}: no such weight file (train single_lidar first, or pass --init none)",
            init.display()
        );
    }
    // A recipe's datasets hold images for every arch (same data, same training targets).
    let images = images || args.recipe.is_some();
    let train_ds = open_or_build(
        &args.scenario,
        &data,
        Split::Train,
        args.train_samples,
        args.per_world,
        images,
        args.delayed_partners,
    )?;
    // Validation scores fresh partners.
    let val_ds = open_or_build(
        &args.scenario,
        &val_dir,
        Split::Val,
        args.val_samples,
        args.per_world,
        images,
        0,
    )?;
    if args.recipe.is_some() && val_ds.len() < args.val_samples {
        bail!(
            "{}: holds {} validation samples, the recipe scores {}; remove it (it is rebuilt) or build it with `v2x dataset build --split val --frames {} --images`",
            val_dir.display(),
            val_ds.len(),
            args.val_samples,
            args.val_samples
        );
    }
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let spec = args.spec();
    enum Model {
        Lidar(Box<LidarDetector>),
        Coop(Box<perception::architectures::CoopDetector>),
    }
    let mut init_note = "- initialised from scratch (seeded)\n".to_string();
    let model = match (coop, args.autoencoder) {
        (None, Some(_)) => bail!("--autoencoder: {} shares no BEV map to compress", args.arch.name()),
        (Some(arch), Some(ratio)) => {
            let base = args
                .base
                .clone()
                .unwrap_or_else(|| perception::zoo::family_file(&fam, arch.name()));
            if !base.exists() {
                bail!(
                    "--base {}: no such weight file (train {} first)",
                    base.display(),
                    arch.name()
                );
            }
            let (m, v) = perception::coop_train::with_new_codec(&base, arch, ratio, args.seed)?;
            println!("codec at ratio {ratio} on {} (frozen)", base.display());
            *vars.data().lock().expect("var map lock") = v.data().lock().expect("var map lock").clone();
            Model::Coop(Box::new(m))
        }
        (None, None) => {
            let det = LidarDetector::new(&cfg, vb)?;
            perception::init::seeded_init(&vars, args.seed)?;
            if let Some(init) = &args.init_weights() {
                let file = perception::weights::read(init)?;
                let start_arch = lidar_init_arch(args.arch, &file);
                perception::weights::load_into(&vars, &file, init, &[("arch", start_arch), ("profile", &cfg.profile)])?;
                println!("fine-tuning {}", init.display());
                init_note = format!("- fine-tuned from `{}` (every tensor)\n", init.display());
            }
            Model::Lidar(Box::new(det))
        }
        (Some(arch), None) => {
            let mut m = perception::architectures::CoopDetector::new(&cfg, arch, pe, vb.clone())?;
            if args.stale.is_some() {
                m = m.with_delay_awareness(vb)?;
            }
            if let Some(t) = args.fusion_temperature {
                m = m.with_fusion_temperature(t);
            }
            perception::init::seeded_init(&vars, args.seed)?;
            if let Some(init) = &args.init_weights() {
                let (n, src) = perception::coop_train::init_from(&mut m, &vars, init)?;
                println!("initialised {n} tensors from {}", init.display());
                init_note = match src {
                    perception::coop_train::InitSource::SingleLidar => {
                        format!("- LiDAR encoder, neck and head initialised from `{}`\n", init.display())
                    }
                    perception::coop_train::InitSource::SameArch => {
                        format!("- fine-tuned from `{}` (every tensor)\n", init.display())
                    }
                };
            }
            Model::Coop(Box::new(m))
        }
    };
    // A resumed run continues with the behaviours its checkpoint was trained
    // with (files written before a fidelity fix lack its key).
    // Read once: its step (the log's history and start marker) and its behaviours.
    let checkpoint = args
        .resume
        .as_ref()
        .map(|ck| perception::weights::read(ck).map(|f| (ck, f)))
        .transpose()?;
    let resume_step = checkpoint.as_ref().map(|(ck, f)| checkpoint_step(f, ck)).transpose()?;
    let mut model = model;
    if let (Some((ck, file)), Model::Coop(m)) = (&checkpoint, &mut model) {
        perception::coop_train::Fidelity::of(file, ck)?.apply(m);
    }
    drop(checkpoint); // the training loop reads the weights and moments itself
    let bar = ProgressBar::new(args.steps).with_style(
        ProgressStyle::with_template("[{elapsed_precise}] [{bar:30}] {pos}/{len} {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    let t0 = Instant::now();
    let log_path = args.out.with_extension("log.jsonl");
    if let Some(dir) = log_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    // A resumed run continues its log (its curve and wall time so far come
    // from it); a fresh run starts a new one.
    let earlier = match resume_step {
        Some(step) => {
            let text = std::fs::read_to_string(&log_path).unwrap_or_default();
            perception::train_log::history(&text, step)
        }
        None => Default::default(),
    };
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(args.resume.is_some())
        .truncate(args.resume.is_none())
        .open(&log_path)
        .with_context(|| format!("{}: cannot open the training log", log_path.display()))?;
    {
        use std::io::Write;
        // Marks where this invocation starts, for the next reader of the log.
        let from = resume_step.unwrap_or(0);
        writeln!(log, "{}", serde_json::json!({"step": from, "invocation_start": true}))
            .with_context(|| format!("{}: cannot write the training log", log_path.display()))?;
    }
    let mut smooth: Option<f64> = None;
    let mut validations = earlier.validations.clone();
    let first_step = std::cell::Cell::new(None::<u64>);
    let on_event = |ev: &TrainEvent| {
        use std::io::Write;
        let line = match ev {
            TrainEvent::Step {
                step,
                loss,
                parts,
                aux,
                grad_norm,
                lr,
            } => {
                if first_step.get().is_none() {
                    first_step.set(Some(*step - 1));
                    bar.set_position(*step - 1);
                    bar.reset_elapsed();
                }
                smooth = Some(smooth.map_or(*loss, |s| 0.98 * s + 0.02 * loss));
                let done = step - first_step.get().unwrap_or(0);
                let rate = done as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                bar.set_position(*step);
                let extra: String = aux.iter().map(|(k, v)| format!(" {k} {v:.3}")).collect();
                bar.set_message(format!(
                    "loss {:.3} (cls {:.3} reg {:.3} dir {:.3}{extra}) {rate:.2} steps/s",
                    smooth.unwrap_or(*loss),
                    parts.cls,
                    parts.reg,
                    parts.dir
                ));
                let mut j = serde_json::json!({"step": step, "loss": loss, "cls": parts.cls, "reg": parts.reg, "dir": parts.dir,
                        "positives": parts.positives, "grad_norm": grad_norm, "lr": lr, "elapsed_s": t0.elapsed().as_secs_f64()});
                for (k, v) in aux {
                    j[*k] = serde_json::json!(v);
                }
                j
            }
            TrainEvent::Validation { step, ap30, ap50, ap70 } => {
                bar.println(format!("step {step}: val AP30 {ap30:.3} AP50 {ap50:.3} AP70 {ap70:.3}"));
                // A resumed run redoes the point it stopped at: keep one per step.
                validations.retain(|v| v.0 != *step);
                validations.push((*step, *ap30, *ap50, *ap70));
                serde_json::json!({"step": step, "val_ap30": ap30, "val_ap50": ap50, "val_ap70": ap70})
            }
            TrainEvent::Checkpoint { step, path } => serde_json::json!({"step": step, "checkpoint": path}),
        };
        let _ = writeln!(log, "{line}");
    };
    let frames = match &model {
        Model::Lidar(det) => train_lidar(
            lidar_input(args.arch),
            det,
            &vars,
            &train_ds,
            &val_ds,
            &spec,
            &args.out,
            args.resume.as_deref(),
            on_event,
        )?,
        Model::Coop(m) => perception::coop_train::train_coop(
            m,
            &vars,
            &train_ds,
            &val_ds,
            &spec,
            &args.out,
            args.resume.as_deref(),
            on_event,
        )?,
    };
    bar.finish();
    let wall = Wall {
        this_s: t0.elapsed().as_secs_f64(),
        total_s: earlier.wall_s + t0.elapsed().as_secs_f64(),
        invocations: earlier.invocations + 1,
    };
    let e = perception::eval::score(&frames);
    let card = model_card(args, &cfg, &train_ds, &val_ds, &wall, &e, &validations, &init_note);
    let card_path = args.out.with_extension("md");
    std::fs::write(&card_path, card)
        .with_context(|| format!("{}: cannot write the model card", card_path.display()))?;
    println!("weights: {}\ncard: {}", args.out.display(), card_path.display());
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn model_card(
    args: &TrainRun,
    cfg: &ModelConfig,
    train: &Dataset,
    val: &Dataset,
    wall: &Wall,
    e: &perception::ap::Evaluation,
    validations: &[(u64, f64, f64, f64)],
    init_note: &str,
) -> String {
    let mut s = String::new();
    // A recipe's model is named by the recipe (ptp_ae32, ptp_pe_none), not by its arch.
    let name = args.recipe.as_ref().map_or(args.arch.name(), |r| r.model.as_str());
    s += &format!("# {name} ({} profile)\n\n", cfg.profile);
    s += "Written by `v2x train` at the end of training.\n\n";
    s += "## Data\n";
    s += &format!(
        "- train: `{}` split of `{}`: {} samples from {} worlds (seeds hashed from base seed {}), frames {:?} of each\n",
        train.meta.split.name(),
        train.meta.scenario,
        train.len(),
        train.meta.seeds.len(),
        train.meta.base_seed,
        train.meta.frames
    );
    s += &format!(
        "- val: {} samples from {} worlds disjoint from the training worlds; the first {} are scored below\n",
        val.len(),
        val.meta.seeds.len(),
        args.val_samples.min(val.len())
    );
    let coop = perception::architectures::CoopArch::of(args.arch);
    let cams = coop.is_some_and(|a| a.uses_cameras());
    let spec = args.spec();
    s += &format!(
        "- augmentation: {}\n",
        augmentation_text(&spec.augment, coop.is_some(), cams)
    );
    s += match (coop, cams) {
        (None, _) if args.arch == DetectorArch::Early => {
            "- input: every agent's cloud moved into the ego frame (its true pose) and merged; training targets: vehicles with >= 1 point of any agent's LiDAR"
        }
        (None, _) => "- training targets: vehicles with >= 1 point of the ego LiDAR",
        (Some(_), false) => {
            "- training targets: vehicles with >= 1 point of any agent's LiDAR; occupancy targets per agent (HEAL's): the anchor assignment of the boxes its own LiDAR hit (positive, negative, the band between ignored) max-pooled to every level"
        }
        (Some(_), true) => {
            "- training targets: vehicles hit by any agent's LiDAR or kept by the evaluation rule (cameras count); occupancy targets per agent (HEAL's): the anchor assignment of the boxes its own LiDAR hit (positive, negative, the band between ignored) max-pooled to every level; camera column labels for the auxiliary head"
        }
    };
    s += "; evaluation GT: the scenario's evaluation rule (any sensor of any agent), centre inside the grid\n";
    if let Some(a) = coop {
        s += &format!("- sensor mix in training and validation: {}\n", a.training_mix().name());
        match &args.autoencoder {
            Some(r) => {
                s += &format!(
                    "- learned channel codec at ratio {r} on `{}`; every other tensor frozen (inference-mode batch norm)\n",
                    args.base
                        .as_ref()
                        .map(|p| p.display().to_string())
                        .unwrap_or_else(|| "the family's shipped model".into())
                )
            }
            None => s += init_note,
        }
        if let Some(k) = args.max_agents {
            s += &format!("- at most {k} agents per training sample (the ego and partners drawn per step)\n");
        }
        if !args.select_fractions.is_empty() {
            s += &format!(
                "- each partner's level-0 map kept to its most confident cells, a share drawn per step from {:?} (confidence-selected sparse sharing)\n",
                args.select_fractions
            );
        }
        if let Some(st) = &args.stale {
            let held = train.delayed_count();
            s += &format!(
                "- delayed partners: {held} of the {} training samples hold every agent's capture 1-{} frames earlier (the delay drawn per sample when the dataset was built; a world's first frame has none); each step puts those in place of the fresh partners with probability {:.0}% (so in {:.1}% of the samples), at the partner's pose of then, the targets those of the sample's frame; the fusion is delay-aware (a learned logit penalty per level and second of staleness)\n",
                train.len(),
                st.max_frames,
                st.fraction * 100.0,
                st.fraction * 100.0 * held as f64 / train.len().max(1) as f64,
            );
        }
        s += &format!("- RG-Attn positional encoding: {}\n", args.pe);
        if let Some(t) = args.fusion_temperature {
            s += &format!("- pyramid fusion weights: softmax over agents of {t} x occupancy score (HEAL: 1)\n");
        }
    }
    if coop.is_none() {
        s += init_note;
    }
    s += "\n";
    s += "## Training\n";
    if let Some(r) = &args.recipe {
        let default_out = r.recipe.weights_path(&r.path, &r.model);
        s += &format!(
            "- command: `v2x train --recipe {} --model {}{}` (the recipe holds every value of this run; model `{}`: arch {}, {} steps{})\n",
            r.path.display(),
            r.model,
            if args.out == default_out {
                String::new()
            } else {
                format!(" --out {}", args.out.display())
            },
            r.model,
            args.arch.name(),
            args.steps,
            r.recipe.models[&r.model]
                .purpose
                .as_ref()
                .map(|p| format!("; {p}"))
                .unwrap_or_default()
        );
    } else {
        s += &legacy_command(args, coop);
    }
    let decay = if spec.milestones.is_empty() {
        "no decay".to_string()
    } else {
        format!(
            "x{} at {} of the steps",
            spec.gamma,
            spec.milestones
                .iter()
                .map(|m| format!("{:.0}%", m * 100.0))
                .collect::<Vec<_>>()
                .join(" and ")
        )
    };
    s += &format!(
        "- AdamW (weight decay {}), batch {}, learning rate {}, linear warm-up over {} steps, then {decay}, global-norm clip {}\n",
        spec.weight_decay,
        spec.batch,
        spec.lr,
        spec.warmup_steps(),
        spec.max_grad_norm
    );
    s += &format!(
        "- {} steps = {:.1} epochs of the {} training samples; wall time {:.1} min over {} invocation(s) (this one {:.1} min, on {} thread(s))\n",
        args.steps,
        (args.steps * args.batch as u64) as f64 / train.len().max(1) as f64,
        train.len(),
        wall.total_s / 60.0,
        wall.invocations,
        wall.this_s / 60.0,
        rayon_threads()
    );
    let rule = args.recipe.as_ref().map(|r| r.recipe.plateau).unwrap_or_default();
    let curve: Vec<(u64, f64)> = validations.iter().map(|v| (v.0, v.2)).collect();
    s += &match rule.judge(&curve, args.steps) {
        Some(p) => format!("- plateau {}\n", p.sentence(&rule)),
        None => format!(
            "- plateau: not judged (no validation point before the last {:.0}% of the steps)\n",
            rule.window * 100.0
        ),
    };
    s += "- validation during training:\n\n| step | AP30 | AP50 | AP70 |\n|---|---|---|---|\n";
    for (st, a, b, c) in validations {
        s += &format!("| {st} | {a:.3} | {b:.3} | {c:.3} |\n");
    }
    s += "\n## Validation AP at the end\n";
    s += &format!(
        "AP30 {:.3}, AP50 {:.3}, AP70 {:.3} over {} frames, {} GT boxes (global sort, VOC all-points).\n\n",
        e.ap30, e.ap50, e.ap70, e.frames, e.num_gt
    );
    s += "| range | AP30 | AP50 | AP70 | GT |\n|---|---|---|---|---|\n";
    for (k, b) in &e.by_range {
        s += &format!(
            "| {k} m | {:.3} | {:.3} | {:.3} | {} |\n",
            b.ap30, b.ap50, b.ap70, b.num_gt
        );
    }
    s += &format!(
        "\n## Profile\n```json\n{}\n```\n",
        serde_json::to_string_pretty(cfg).unwrap_or_default()
    );
    s
}

/// The `v2x train` flags of a run without a recipe.
fn legacy_command(args: &TrainRun, coop: Option<perception::architectures::CoopArch>) -> String {
    format!(
        "- command: `v2x train --arch {}{}{}{} --scenario {} --profile {} --steps {} --batch {} --lr {} --seed {}{} --out {}`\n",
        args.arch.name(),
        match (&args.autoencoder, coop) {
            (Some(r), _) => format!(" --autoencoder {r}"),
            (None, Some(_)) => format!(" --pe {}", args.pe),
            (None, None) => String::new(),
        },
        match (&args.autoencoder, &args.init_weights()) {
            (None, Some(i)) => format!(" --init {}", i.display()),
            (None, None) if coop.is_some() => " --init none".to_string(),
            _ => String::new(),
        },
        args.max_agents
            .map(|k| format!(" --max-agents {k}"))
            .unwrap_or_default()
            + &(if args.select_fractions.is_empty() {
                String::new()
            } else {
                format!(
                    " --select-fractions {}",
                    args.select_fractions
                        .iter()
                        .map(f64::to_string)
                        .collect::<Vec<_>>()
                        .join(",")
                )
            })
            + &args
                .fusion_temperature
                .map(|t| format!(" --fusion-temperature {t}"))
                .unwrap_or_default(),
        args.scenario.display(),
        args.profile,
        args.steps,
        args.batch,
        args.lr,
        args.seed,
        data_flags(args),
        args.out.display()
    )
}

/// The card's words for the augmentation `a` of a LiDAR-only (`coop`
/// false), cooperative or camera (`cams`) arch.
fn augmentation_text(a: &perception::augment::AugmentSpec, coop: bool, cams: bool) -> String {
    let mut parts = Vec::new();
    if a.flip {
        parts.push("flip across x".to_string());
    }
    if a.max_rotation > 0.0 {
        let d = a.max_rotation.to_degrees();
        parts.push(format!("rotation in [-{d:.0}, {d:.0}] deg"));
    }
    if a.scale.1 > a.scale.0 {
        parts.push(format!("scale [{}, {}]", a.scale.0, a.scale.1));
    }
    if parts.is_empty() {
        return "none".into();
    }
    let mut s = parts.join(", ");
    if coop {
        s += ", applied to every agent in its own frame with the relative poses conjugated";
    }
    if cams {
        s += if a.flip || a.scale.1 > a.scale.0 {
            "; cameras move with the scene (extrinsics rotated and scaled, a flip mirrors the image and the extrinsic)"
        } else {
            "; cameras: extrinsics rotated, images unchanged"
        };
    }
    s
}

/// The step checkpoint `file` (read from `ck`) was written at (its metadata).
fn checkpoint_step(file: &perception::weights::WeightFile, ck: &Path) -> Result<u64> {
    file.metadata
        .get("step")
        .and_then(|s| s.parse().ok())
        .with_context(|| format!("{}: no `step` in the checkpoint metadata", ck.display()))
}

/// Wall time of a run: this invocation's and all of them together.
struct Wall {
    this_s: f64,
    total_s: f64,
    invocations: usize,
}

/// Threads candle's CPU kernels use (rayon's pool: RAYON_NUM_THREADS or the cores).
pub(crate) fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}
