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
pub fn open_or_build(scenario: &Path, dir: &Path, split: Split, samples: usize, images: bool) -> Result<Dataset> {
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
        return Ok(ds);
    }
    let spec = BuildSpec {
        split,
        samples,
        per_world: 10,
        images,
    };
    build_dataset(scenario, &[], &spec, dir)
}

/// Arguments of `v2x train`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Architecture: single_lidar, early (the single-agent detector on
    /// every agent's merged cloud), single_lc, pyramid_lidar, ptp,
    /// coscoco, prgaf.
    #[arg(long)]
    pub arch: DetectorArch,
    /// Start weights: a single_lidar file (a cooperative arch takes its
    /// encoder and head; single_lidar and early fine-tune it) or a trained model of
    /// the same arch (fine-tuning, e.g. on another family); `none`: from
    /// scratch. Default for cooperative archs: the family's single_lidar,
    /// else models/single_lidar.safetensors.
    #[arg(long)]
    pub init: Option<String>,
    /// Cooperative archs and early: at most K agents per training sample (the ego
    /// plus partners drawn per step), for large fleets on small machines.
    #[arg(long)]
    pub max_agents: Option<usize>,
    /// Cooperative archs that share BEV features: each partner's level-0
    /// map crosses as its most confident cells, at a share drawn per step
    /// from these (e.g. 1,0.25,0.0625,0.015625,0.00390625), so one set of
    /// weights serves every `model.select_fraction`.
    #[arg(long, value_delimiter = ',')]
    pub select_fractions: Vec<f64>,
    /// Cooperative archs: softmax temperature of the pyramid fusion's
    /// agent weights (HEAL: 1.0, at most e / (e + n - 1) of a cell's
    /// weight for an agent that alone sees it).
    #[arg(long)]
    pub fusion_temperature: Option<f64>,
    /// RG-Attn positional encoding: none, learnable, depth_height.
    #[arg(long, default_value = "learnable")]
    pub pe: String,
    /// Train the learned channel codec at this ratio (2, 4, 8, 16, 32) on
    /// a trained model (--base), the model frozen.
    #[arg(long)]
    pub autoencoder: Option<usize>,
    /// The trained model the codec is added to (default models/<family>/<arch>.safetensors).
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// Scenario whose family the data comes from.
    #[arg(long)]
    pub scenario: PathBuf,
    /// Model profile: cpu or paper.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// Optimizer steps (the shipped single_lidar used the default 2000).
    #[arg(long, default_value_t = 2000)]
    pub steps: u64,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Resume from a checkpoint written by an earlier run (OUT with extension .ckpt.safetensors).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Training dataset directory (default data/<family>/train, or train_img
    /// for camera archs; built when missing).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Validation dataset directory (default data/<family>/val, built when missing).
    #[arg(long)]
    pub val: Option<PathBuf>,
    /// Samples to build when the training set is missing.
    #[arg(long, default_value_t = 2000)]
    pub train_samples: usize,
    /// Validation samples (built when missing, and scored).
    #[arg(long, default_value_t = DEFAULT_VAL_SAMPLES)]
    pub val_samples: usize,
    /// Validate every N steps.
    #[arg(long, default_value_t = DEFAULT_VAL_EVERY)]
    pub val_every: u64,
    /// Output weights (.safetensors); the card goes beside it as .md.
    #[arg(long)]
    pub out: PathBuf,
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
    };
    build_dataset(&args.scenario, &args.overrides, &spec, &args.out)
}

impl TrainArgs {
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
fn data_flags(args: &TrainArgs) -> String {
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
    let train_ds = open_or_build(&args.scenario, &data, Split::Train, args.train_samples, images)?;
    let val_ds = open_or_build(&args.scenario, &val_dir, Split::Val, args.val_samples, images)?;
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let spec = TrainSpec {
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        seed: args.seed,
        val_every: args.val_every,
        val_samples: args.val_samples,
        max_agents: args.max_agents,
        select_fractions: args.select_fractions.clone(),
        ..TrainSpec::default()
    };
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
                perception::weights::load_into(
                    &vars,
                    &file,
                    init,
                    &[("arch", "single_lidar"), ("profile", &cfg.profile)],
                )?;
                println!("fine-tuning {}", init.display());
                init_note = format!("- fine-tuned from `{}` (every tensor)\n", init.display());
            }
            Model::Lidar(Box::new(det))
        }
        (Some(arch), None) => {
            let mut m = perception::architectures::CoopDetector::new(&cfg, arch, pe, vb)?;
            if let Some(t) = args.fusion_temperature {
                m = m.with_fusion_temperature(t);
            }
            perception::init::seeded_init(&vars, args.seed)?;
            if let Some(init) = &args.init_weights() {
                let (n, src) = perception::coop_train::init_from(&m, &vars, init)?;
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
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("{}: cannot open the training log", log_path.display()))?;
    let mut smooth: Option<f64> = None;
    let mut validations = Vec::new();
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
    let wall = t0.elapsed().as_secs_f64();
    let e = perception::eval::score(&frames);
    let card = model_card(args, &cfg, &train_ds, &val_ds, wall, &e, &validations, &init_note);
    let card_path = args.out.with_extension("md");
    std::fs::write(&card_path, card)
        .with_context(|| format!("{}: cannot write the model card", card_path.display()))?;
    println!("weights: {}\ncard: {}", args.out.display(), card_path.display());
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn model_card(
    args: &TrainArgs,
    cfg: &ModelConfig,
    train: &Dataset,
    val: &Dataset,
    wall_s: f64,
    e: &perception::ap::Evaluation,
    validations: &[(u64, f64, f64, f64)],
    init_note: &str,
) -> String {
    let mut s = String::new();
    s += &format!("# {} ({} profile)\n\n", args.arch.name(), cfg.profile);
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
    s += if cams {
        "- augmentation: rotation in [-45, 45] deg only (applied to every agent in its own frame, relative poses conjugated, camera extrinsics rotated); images unchanged\n"
    } else if coop.is_some() {
        "- augmentation: flip across x, rotation in [-45, 45] deg, scale [0.95, 1.05], applied to every agent in its own frame with the relative poses conjugated\n"
    } else {
        "- augmentation: flip across x, rotation in [-45, 45] deg, scale [0.95, 1.05]\n"
    };
    s += match (coop, cams) {
        (None, _) if args.arch == DetectorArch::Early => {
            "- input: every agent's cloud moved into the ego frame (its true pose) and merged; training targets: vehicles with >= 1 point of any agent's LiDAR"
        }
        (None, _) => "- training targets: vehicles with >= 1 point of the ego LiDAR",
        (Some(_), false) => {
            "- training targets: vehicles with >= 1 point of any agent's LiDAR; occupancy targets per agent: boxes its own LiDAR hit"
        }
        (Some(_), true) => {
            "- training targets: vehicles hit by any agent's LiDAR or kept by the evaluation rule (cameras count); occupancy targets per agent: boxes its own LiDAR hit; camera column labels for the auxiliary head"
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
    s += &format!(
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
    );
    s += "- AdamW (weight decay 0.01), warm-up then x0.1 at 70% and 90% of the steps, global-norm clip 10\n";
    s += &format!(
        "- wall time of this invocation: {:.1} min on {} threads\n",
        wall_s / 60.0,
        rayon_threads()
    );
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

/// Threads candle's CPU kernels use (rayon's pool: RAYON_NUM_THREADS or the cores).
pub(crate) fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}
