//! `v2x sweep`: the harness's budget experiment. One real multi-process
//! `v2x run` per (variant, grid value), e.g. every detector against link
//! rates; collects AP, bytes per frame and message fates into
//! `sweep.json`, `sweep.md` and an AP50 chart; with `--seeds`, every
//! point on several worlds, pooled with intervals (`sweep_pooled`).

use crate::commands::plot::{Series, line_chart};
use crate::commands::run::{RunArgs, run};
use crate::commands::sweep_pooled::{EGO_ALONE, PairedDifference, Pooled, PooledPoint, PooledSegment, WorldRuns, pool};
use anyhow::{Context, Result, bail};
use fusion_server::report::RunReport;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// One named set of overrides (e.g. `ptp_ae32` = detector, weights, codec).
#[derive(Debug, Clone, PartialEq)]
pub struct Variant {
    pub name: String,
    pub sets: Vec<String>,
}

impl Variant {
    /// Parses `NAME:KEY=VALUE;KEY=VALUE...` (`;` separates overrides, so
    /// values may hold commas, as TOML arrays do).
    pub fn parse(text: &str) -> Result<Variant> {
        let (name, rest) = text
            .split_once(':')
            .with_context(|| format!("--variant {text}: expected NAME:KEY=VALUE[;KEY=VALUE...]"))?;
        let name = name.trim();
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
            bail!("--variant {text}: the name must be letters, digits, '_' or '-'");
        }
        let sets: Vec<String> = rest
            .split(';')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect();
        if let Some(bad) = sets.iter().find(|s| !s.contains('=')) {
            bail!("--variant {text}: `{bad}` is not KEY=VALUE");
        }
        Ok(Variant {
            name: name.to_string(),
            sets,
        })
    }
}

/// The swept axis: one scenario key and its values.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    pub key: String,
    pub values: Vec<String>,
}

impl std::str::FromStr for Grid {
    type Err = String;

    fn from_str(text: &str) -> std::result::Result<Grid, String> {
        Grid::parse(text).map_err(|e| format!("{e:#}"))
    }
}

impl std::str::FromStr for Variant {
    type Err = String;

    fn from_str(text: &str) -> std::result::Result<Variant, String> {
        Variant::parse(text).map_err(|e| format!("{e:#}"))
    }
}

impl Grid {
    /// Parses `KEY=V1,V2,...`; commas inside `[...]`, `{...}` or quotes
    /// belong to the value (`pose_noise={ sigma_p_m = 0.4, sigma_r_deg = 0.4 },...`).
    pub fn parse(text: &str) -> Result<Grid> {
        let (key, values) = text
            .split_once('=')
            .with_context(|| format!("--grid {text}: expected KEY=V1,V2,..."))?;
        let mut parts = Vec::new();
        let (mut depth, mut quoted, mut cur) = (0i32, false, String::new());
        for c in values.chars() {
            match c {
                '"' => quoted = !quoted,
                '[' | '{' if !quoted => depth += 1,
                ']' | '}' if !quoted => depth -= 1,
                ',' if !quoted && depth == 0 => {
                    parts.push(std::mem::take(&mut cur));
                    continue;
                }
                _ => {}
            }
            cur.push(c);
        }
        parts.push(cur);
        let values: Vec<String> = parts
            .iter()
            .map(|v| v.trim())
            .filter(|v| !v.is_empty())
            .map(String::from)
            .collect();
        if key.trim().is_empty() || values.is_empty() {
            bail!("--grid {text}: expected KEY=V1,V2,...");
        }
        Ok(Grid {
            key: key.trim().to_string(),
            values,
        })
    }
}

/// Arguments of `v2x sweep`.
#[derive(Debug, Clone, clap::Args)]
pub struct SweepArgs {
    /// Scenario file (TOML).
    pub scenario: PathBuf,
    /// The swept key and its values, e.g. channel.default.rate_mbps=2,6,27,100.
    #[arg(long, value_name = "KEY=V1,V2,...")]
    pub grid: Grid,
    /// A named set of overrides, `;`-separated, e.g. 'late:model.detector=late'
    /// (repeat for several; default one variant, the scenario as given).
    #[arg(long = "variant", value_name = "NAME:KEY=VALUE;...")]
    pub variants: Vec<Variant>,
    /// Override for every point.
    #[arg(long = "set", value_name = "KEY.PATH=VALUE")]
    pub overrides: Vec<String>,
    /// Transport between the processes: iceoryx2, zenoh (network) or zenoh-shm.
    #[arg(long, default_value = "iceoryx2")]
    pub transport: String,
    /// World seeds to run every point on (`A..B` or `S1,S2,...`): each
    /// (variant, value) is then also pooled over its worlds, with 95%
    /// intervals from resampling the worlds, and paired with the baseline
    /// variant and with its ego alone (`sweep_pooled`).
    #[arg(long)]
    pub seeds: Option<crate::frame_range::Seeds>,
    /// A variant the others are paired with (repeat for several; default:
    /// the first variant).
    #[arg(long = "baseline", value_name = "VARIANT")]
    pub baselines: Vec<String>,
    /// A variant the grid key does not apply to (e.g. late fusion in a
    /// `model.select_fraction` sweep, which it would refuse): it runs once
    /// (per world) without the key, and that result stands at every grid
    /// value, so the variant pairs with the others and draws beside them
    /// (repeat for several).
    #[arg(long = "once", value_name = "VARIANT")]
    pub once: Vec<String>,
    /// Keep a point whose directory already holds a finished run of the
    /// same resolved scenario instead of running it again (an interrupted
    /// sweep goes on where it stopped).
    #[arg(long)]
    pub reuse: bool,
    /// Where the runs keep what the simulator produced, so that each world
    /// is simulated once (`truth_cache/`, `capture_cache/`), and what the
    /// agents' learned models encoded from it, so that each (world, model)
    /// is encoded once (`feature_cache/`); default: the output directory.
    /// Sweeps of the same worlds may share one.
    #[arg(long, value_name = "DIR")]
    pub sim_cache: Option<PathBuf>,
    /// Encode every run's agent features afresh and keep none on disk: for
    /// sweeps that run each (world, model) once (one grid value per
    /// variant), where `feature_cache/` would only fill the disk (an
    /// opv2v_like agent's level-0 map is about 1 MB a frame, and lz4 does
    /// not shrink it). The simulator's caches stay.
    #[arg(long)]
    pub no_feature_cache: bool,
    /// Output directory (one run directory per point inside).
    #[arg(long)]
    pub out: PathBuf,
}

impl SweepArgs {
    /// Whether `variant` is a `--once` variant.
    fn runs_once(&self, variant: &str) -> bool {
        self.once.iter().any(|o| o == variant)
    }

    /// Whether sweep.md and sweep.json list a result of `variant` at
    /// `value`: at every value, a `--once` variant's (which stands at every
    /// value) only at the first.
    fn listed_at(&self, variant: &str, value: &str) -> bool {
        !self.runs_once(variant) || value == self.grid.values[0]
    }
}

/// One point's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Point {
    pub variant: String,
    pub value: String,
    /// The world seed with `--seeds`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// A `--once` variant: the grid key was not applied, and this run
    /// stands at every value.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub once: bool,
    pub ap30: Option<f64>,
    pub ap50: Option<f64>,
    pub ap70: Option<f64>,
    /// Mean bytes on air per frame, all links.
    pub bytes_per_frame: f64,
    /// Fates of the partners' messages (every link but the ego's own).
    pub delivered: u64,
    pub late: u64,
    pub lost: u64,
    pub dropped: u64,
    /// The slowest partner link's median latency (capture to arrival).
    pub latency_p50_ms: Option<f64>,
    /// With link schedules: per segment between steps, messages on time and AP.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<fusion_server::segments::SegmentBlock>,
    /// Partner messages whose BEV map arrived in each form (e.g. "int8
    /// sparse"), all partner links together.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub map_forms: BTreeMap<String, u64>,
    /// The point's run directory (report.json and friends).
    pub dir: String,
}

impl Point {
    /// The grid value, with its world under `--seeds` ("27 (world 7001)").
    fn label(&self) -> String {
        let value = match self.once {
            true => "any (run once)",
            false => &self.value,
        };
        match self.seed {
            Some(s) => format!("{value} (world {s})"),
            None => value.to_string(),
        }
    }
}

fn point_of(variant: &str, value: &str, seed: Option<u64>, dir: &Path) -> Result<Point> {
    let r = RunReport::read(&dir.join("report.json")).map_err(anyhow::Error::msg)?;
    let ap = |k: fn(&perception::ap::Evaluation) -> f64| r.detection.as_ref().map(|d| k(&d.ap));
    // Fates and latency of the partners' links (the ego's own message never goes on the air).
    let ego = r.ego_name().to_string();
    let links: Vec<_> = r
        .ledger
        .per_link
        .iter()
        .filter(|(k, _)| **k != ego)
        .map(|(_, v)| v)
        .collect();
    let count = |k: fn(&channel_emulator::ledger::FateCounts) -> u64| links.iter().map(|l| k(l)).sum::<u64>();
    let latency = r
        .latency_ms
        .per_link
        .iter()
        .filter(|(k, _)| **k != ego)
        .map(|(_, l)| l.p50_ms)
        .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
    Ok(Point {
        variant: variant.to_string(),
        value: value.to_string(),
        seed,
        once: false,
        ap30: ap(|e| e.ap30),
        ap50: ap(|e| e.ap50),
        ap70: ap(|e| e.ap70),
        bytes_per_frame: r.bytes_on_air.per_frame,
        delivered: count(|c| c.delivered),
        late: count(|c| c.late),
        lost: count(|c| c.lost),
        dropped: count(|c| c.dropped),
        latency_p50_ms: latency,
        segments: r.segments.clone(),
        map_forms: {
            let mut forms = BTreeMap::new();
            for (form, n) in r.shared_maps.iter().filter(|(k, _)| **k != ego).flat_map(|(_, f)| f) {
                *forms.entry(form.clone()).or_insert(0) += n;
            }
            forms
        },
        dir: dir.display().to_string(),
    })
}

/// A file-system-safe directory name for a grid value.
fn slug(v: &str) -> String {
    v.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Runs every point; `progress` gets one line per point.
pub fn sweep(args: &SweepArgs, interrupted: Arc<AtomicBool>, mut progress: impl FnMut(&str)) -> Result<Vec<Point>> {
    let variants = if args.variants.is_empty() {
        vec![Variant {
            name: "base".into(),
            sets: vec![],
        }]
    } else {
        args.variants.clone()
    };
    if let Some(d) = variants
        .iter()
        .enumerate()
        .find(|(i, v)| variants[..*i].iter().any(|o| o.name == v.name))
    {
        bail!("--variant {}: the name is used twice", d.1.name);
    }
    if let Some(b) = args.baselines.iter().find(|b| !variants.iter().any(|v| v.name == **b)) {
        bail!("--baseline {b}: no such variant");
    }
    if let Some(o) = args.once.iter().find(|o| !variants.iter().any(|v| v.name == **o)) {
        bail!("--once {o}: no such variant");
    }
    if args.seeds.is_none() && !args.baselines.is_empty() {
        bail!("--baseline: pairs variants over the worlds of --seeds; give --seeds too");
    }
    let sets_seed = |sets: &[String]| sets.iter().any(|s| s.trim_start().starts_with("world.seed"));
    if args.seeds.is_some()
        && (args.grid.key == "world.seed" || sets_seed(&args.overrides) || variants.iter().any(|v| sets_seed(&v.sets)))
    {
        bail!("--seeds sets world.seed for every point; drop world.seed from --grid, --set and the variants");
    }
    let seeds: Vec<Option<u64>> = match &args.seeds {
        Some(s) => s.0.iter().map(|&s| Some(s)).collect(),
        None => vec![None],
    };
    // Every point's scenario is validated before the first run starts.
    for v in &variants {
        for value in grid_values(args, v) {
            for seed in &seeds {
                let sets = overrides(args, v, value, *seed);
                let s = sim::scenario::load(&args.scenario, &sets).with_context(|| point_name(args, v, value))?;
                crate::commands::run::check_stale_options(&s, fusion_server::report::TimeMode::Virtual)
                    .with_context(|| point_name(args, v, value))?;
            }
        }
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let mut points = Vec::new();
    let mut runs_done = 0;
    for v in &variants {
        for value in grid_values(args, v) {
            for &seed in &seeds {
                if interrupted.load(Ordering::Relaxed) {
                    bail!("interrupted after {runs_done} of the sweep's runs");
                }
                runs_done += 1;
                let mut dir = args.out.join(&v.name).join(value.map_or("once".into(), slug));
                if let Some(s) = seed {
                    dir = dir.join(format!("seed_{s}"));
                }
                let sets = overrides(args, v, value, seed);
                let reused = args.reuse && finished_run_of(&args.scenario, &sets, &args.transport, &dir);
                if !reused {
                    let mut run_args = RunArgs::new(args.scenario.clone(), sets, args.transport.clone(), dir.clone());
                    // Every point of one world senses the same frames and is scored on the
                    // same ground truth: both simulated once; each model's agent features
                    // of those frames are encoded once.
                    let cache = args.sim_cache.as_ref().unwrap_or(&args.out);
                    run_args.truth_cache = Some(cache.join("truth_cache"));
                    run_args.capture_cache = Some(cache.join("capture_cache"));
                    run_args.feature_cache = (!args.no_feature_cache).then(|| cache.join("feature_cache"));
                    run(&run_args, interrupted.clone(), &mut |_| {}).with_context(|| point_name(args, v, value))?;
                }
                match value {
                    Some(value) => {
                        let p = point_of(&v.name, value, seed, &dir)?;
                        progress(&point_line(args, &p, reused));
                        points.push(p);
                    }
                    // The one run stands at every grid value.
                    None => {
                        let first = point_of(&v.name, &args.grid.values[0], seed, &dir)?;
                        progress(&point_line(
                            args,
                            &Point {
                                once: true,
                                ..first.clone()
                            },
                            reused,
                        ));
                        points.extend(args.grid.values.iter().map(|value| Point {
                            value: value.clone(),
                            once: true,
                            ..first.clone()
                        }));
                    }
                }
            }
        }
    }
    write_outputs(args, &variants, &points)?;
    Ok(points)
}

/// Whether `dir` holds a finished run (its report.json, written last) of
/// exactly the scenario `sets` resolve to, over `transport`, in virtual
/// time, by this version of v2x and its wire format, with the scored
/// frames the pooling reads (a run from before `ego_alone.json` existed
/// is kept; the pooling then has no ego alone for its point).
fn finished_run_of(scenario: &Path, sets: &[String], transport: &str, dir: &Path) -> bool {
    let (Ok(wanted), Ok(done)) = (
        crate::commands::run::resolved_scenario(scenario, sets),
        RunReport::read(&dir.join("report.json")),
    ) else {
        return false;
    };
    let scored = done.detection.is_none() || dir.join("detections.json").exists();
    done.scenario == wanted
        && done.transport == transport
        && done.time_mode == fusion_server::report::TimeMode::Virtual
        && done.versions.v2x == env!("CARGO_PKG_VERSION")
        && done.versions.wire == wire::VERSION
        && !done.interrupted
        && done.error.is_none()
        && scored
}

/// The progress line of one point.
fn point_line(args: &SweepArgs, p: &Point, reused: bool) -> String {
    format!(
        "{} {}{}: AP50 {} at {:.0} bytes/frame ({} delivered, {} late, {} lost, {} dropped){}",
        p.variant,
        match p.once {
            true => format!("run once without {}", args.grid.key),
            false => format!("{}={}", args.grid.key, p.value),
        },
        p.seed.map_or(String::new(), |s| format!(" world {s}")),
        p.ap50.map_or("-".into(), |a| format!("{a:.3}")),
        p.bytes_per_frame,
        p.delivered,
        p.late,
        p.lost,
        p.dropped,
        if reused { " (reused)" } else { "" }
    )
}

/// The grid values a variant runs at: each of them, or for a `--once`
/// variant a single run without the grid key (`None`).
fn grid_values<'a>(args: &'a SweepArgs, v: &Variant) -> Vec<Option<&'a str>> {
    match args.runs_once(&v.name) {
        true => vec![None],
        false => args.grid.values.iter().map(|g| Some(g.as_str())).collect(),
    }
}

/// How errors name a point: "variant late at channel.default.rate_mbps=6"
/// (a `--once` variant: "variant late, run once without model.select_fraction").
fn point_name(args: &SweepArgs, v: &Variant, value: Option<&str>) -> String {
    match value {
        Some(value) => format!("variant {} at {}={value}", v.name, args.grid.key),
        None => format!("variant {}, run once without {}", v.name, args.grid.key),
    }
}

/// Every override of a point: the sweep's, the variant's, the grid value
/// (none for a `--once` variant) and the world.
fn overrides(args: &SweepArgs, v: &Variant, value: Option<&str>, seed: Option<u64>) -> Vec<String> {
    let mut sets = args.overrides.clone();
    sets.extend(v.sets.iter().cloned());
    if let Some(value) = value {
        sets.push(format!("{}={value}", args.grid.key));
    }
    if let Some(s) = seed {
        sets.push(format!("world.seed={s}"));
    }
    sets
}

/// With `--seeds`: every (variant, value) pooled over its worlds, and the
/// paired differences (`sweep_pooled`).
fn pooled_over_worlds(args: &SweepArgs, variants: &[Variant], points: &[Point]) -> Result<Pooled> {
    if args.seeds.is_none() {
        return Ok(Pooled::default());
    }
    let mut groups = Vec::new();
    for v in variants {
        for value in &args.grid.values {
            let of_worlds: Vec<&Point> = points
                .iter()
                .filter(|p| p.variant == v.name && p.value == *value && p.seed.is_some())
                .collect();
            groups.push(WorldRuns {
                variant: &v.name,
                value,
                runs: of_worlds
                    .iter()
                    .filter_map(|p| p.seed.map(|s| (s, PathBuf::from(&p.dir), p.bytes_per_frame)))
                    .collect(),
                segments: of_worlds.iter().map(|p| p.segments.as_slice()).collect(),
            });
        }
    }
    let baselines: Vec<&str> = if args.baselines.is_empty() {
        vec![variants[0].name.as_str()]
    } else {
        args.baselines.iter().map(String::as_str).collect()
    };
    pool(&groups, &baselines)
}

/// How sweep.md and sweep.json name the value of a `--once` variant's run.
const ONCE_VALUE: &str = "any (run once)";

/// The pooled points and differences as the tables list them: a `--once`
/// variant's (which stand at every value) once, valued [`ONCE_VALUE`], and
/// so its differences against its ego alone or another `--once` variant;
/// its differences against a swept variant stay per value.
fn listed_once(args: &SweepArgs, pooled: &Pooled) -> Pooled {
    let once = |v: &str| args.runs_once(v);
    let mut listed = Pooled::default();
    for p in pooled.points.iter().filter(|p| args.listed_at(&p.variant, &p.value)) {
        listed.points.push(match once(&p.variant) {
            true => PooledPoint {
                value: ONCE_VALUE.into(),
                ..p.clone()
            },
            false => p.clone(),
        });
    }
    for d in &pooled.differences {
        let collapses = once(&d.variant) && (d.against == EGO_ALONE || once(&d.against));
        match (collapses, args.listed_at(&d.variant, &d.value)) {
            (false, _) => listed.differences.push(d.clone()),
            (true, true) => listed.differences.push(PairedDifference {
                value: ONCE_VALUE.into(),
                ..d.clone()
            }),
            (true, false) => {}
        }
    }
    for g in pooled.segments.iter().filter(|g| args.listed_at(&g.variant, &g.value)) {
        listed.segments.push(match once(&g.variant) {
            true => PooledSegment {
                value: ONCE_VALUE.into(),
                ..g.clone()
            },
            false => g.clone(),
        });
    }
    for u in &pooled.unpaired {
        if !listed.unpaired.contains(u) {
            listed.unpaired.push(u.clone());
        }
    }
    listed
}

fn write_outputs(args: &SweepArgs, variants: &[Variant], points: &[Point]) -> Result<()> {
    // The charts draw a `--once` variant at every value; the tables list it once.
    let pooled = pooled_over_worlds(args, variants, points)?;
    let listed = listed_once(args, &pooled);
    let json = serde_json::json!({
        "scenario": args.scenario.display().to_string(),
        "grid": {"key": args.grid.key, "values": args.grid.values},
        "overrides": args.overrides,
        "seeds": args.seeds.as_ref().map(|s| &s.0),
        "variants": variants.iter().map(|v| serde_json::json!({"name": v.name, "sets": v.sets})).collect::<Vec<_>>(),
        "points": points,
        "pooled": listed.points,
        "differences": listed.differences,
        "segments_pooled": listed.segments,
        "unpaired": listed.unpaired,
    });
    let path = args.out.join("sweep.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&json)?)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    let fmt = |a: Option<f64>| a.map_or("-".to_string(), |a| format!("{a:.3}"));
    let mut md = format!(
        "# Sweep of `{}` over {}\n\nEvery point is one `v2x run` (virtual time) of `{}`{}.\n\n",
        args.grid.key,
        args.grid.values.join(", "),
        args.scenario.display(),
        if args.overrides.is_empty() {
            String::new()
        } else {
            format!(" with `--set {}`", args.overrides.join("` `--set "))
        }
    );
    for v in variants {
        md += &format!(
            "- `{}`: {}{}\n",
            v.name,
            if v.sets.is_empty() {
                "the scenario as given".to_string()
            } else {
                format!("`{}`", v.sets.join("`, `"))
            },
            match args.runs_once(&v.name) {
                true => format!(
                    "; run once without `{}`, its result standing at every value",
                    args.grid.key
                ),
                false => String::new(),
            }
        );
    }
    // A `--once` variant's run is listed once, not at every value.
    let rows = || points.iter().filter(|p| args.listed_at(&p.variant, &p.value));
    md += &format!(
        "\n## Runs\n\nFates count the partners' messages; latency is the slowest partner link's median.\n\n| variant | {} | AP30 | AP50 | AP70 | bytes/frame | delivered | late | lost | dropped | latency p50 ms |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        args.grid.key
    );
    for p in rows() {
        md += &format!(
            "| {} | {} | {} | {} | {} | {:.0} | {} | {} | {} | {} | {} |\n",
            p.variant,
            p.label(),
            fmt(p.ap30),
            fmt(p.ap50),
            fmt(p.ap70),
            p.bytes_per_frame,
            p.delivered,
            p.late,
            p.lost,
            p.dropped,
            p.latency_p50_ms.map_or("-".into(), |l| format!("{l:.1}"))
        );
    }
    if points.iter().any(|p| !p.segments.is_empty()) {
        md += &format!(
            "\n## Segments of the links' schedules\n\nPer segment of the links' schedules: partner messages delivered by the deadline (all, and from {} frames after the step on), AP50 of the detector and of the ego alone on the segment's frames.\n\n| variant | {} | frames | on time | on time, settled | AP50 | ego alone AP50 |\n|---|---|---|---|---|---|---|\n",
            fusion_server::segments::SETTLE_FRAMES,
            args.grid.key
        );
        let pct = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
        for p in rows() {
            for seg in &p.segments {
                md += &format!(
                    "| {} | {} | {}..{} | {} | {} | {} | {} |\n",
                    p.variant,
                    p.label(),
                    seg.from_frame,
                    seg.to_frame,
                    pct(Some(seg.on_time_share)),
                    pct(seg.on_time_share_settled),
                    fmt(seg.ap.map(|a| a.ap50)),
                    fmt(seg.ego_alone.map(|a| a.ap50))
                );
            }
        }
    }
    if points.iter().any(|p| !p.map_forms.is_empty()) {
        md += &format!(
            "\n## Maps by form\n\nHow the partners' BEV maps arrived: frames per lossy stage (f32: none), sparse (selected cells) or dense.\n\n| variant | {} | maps by form |\n|---|---|---|\n",
            args.grid.key
        );
        for p in rows().filter(|p| !p.map_forms.is_empty()) {
            let forms: Vec<String> = p.map_forms.iter().map(|(f, n)| format!("{f} {n}")).collect();
            md += &format!("| {} | {} | {} |\n", p.variant, p.label(), forms.join(", "));
        }
    }
    if !listed.points.is_empty() {
        md += &crate::commands::sweep_pooled::markdown(&args.grid.key, &listed);
    }
    let path = args.out.join("sweep.md");
    std::fs::write(&path, md).with_context(|| format!("{}: cannot write", path.display()))?;
    // What the charts draw: each point, or with --seeds each point pooled over its worlds.
    let drawn: Vec<(String, String, f64, Option<f64>)> = if pooled.points.is_empty() {
        points
            .iter()
            .map(|p| (p.variant.clone(), p.value.clone(), p.bytes_per_frame, p.ap50))
            .collect()
    } else {
        pooled
            .points
            .iter()
            .map(|p| (p.variant.clone(), p.value.clone(), p.bytes_per_frame, Some(p.ap.ap50)))
            .collect()
    };
    // AP50 against what each point put on the air, as the field draws it
    // (x: log2 of bytes per frame, whatever the grid varied).
    let by_bytes: Vec<Series> = variants
        .iter()
        .map(|v| {
            let mut points: Vec<(f64, f64)> = drawn
                .iter()
                .filter(|p| p.0 == v.name && p.2 > 0.0)
                .filter_map(|p| p.3.map(|a| (p.2.log2(), a)))
                .collect();
            points.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
            // A `--once` variant's one run stands at every value: one point.
            points.dedup();
            Series {
                name: v.name.clone(),
                points,
            }
        })
        .filter(|s| !s.points.is_empty())
        .collect();
    if !by_bytes.is_empty() {
        line_chart(
            &args.out.join("sweep_ap50_bytes.png"),
            "AP50 against bytes on the air",
            "log2 bytes per frame on the air",
            "AP50",
            &by_bytes,
        )?;
    }
    // The chart needs numeric grid values and a detector.
    let numeric: Option<Vec<f64>> = args.grid.values.iter().map(|v| v.parse::<f64>().ok()).collect();
    // Values from 0 (a latency sweep) draw on a linear axis; positive ones
    // spanning 20x or more on a log axis (a rate sweep).
    if let Some(xs) = numeric.filter(|xs| xs.iter().all(|x| x.is_finite() && *x >= 0.0)) {
        let min = xs.iter().cloned().fold(f64::INFINITY, f64::min);
        let max = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let log = min > 0.0 && max / min >= 20.0;
        let series: Vec<Series> = variants
            .iter()
            .map(|v| Series {
                name: v.name.clone(),
                points: drawn
                    .iter()
                    .filter(|p| p.0 == v.name)
                    .filter_map(|p| {
                        // The point's own grid value (a point may be missing).
                        let x = xs[args.grid.values.iter().position(|g| *g == p.1)?];
                        p.3.map(|a| (if log { x.log10() } else { x }, a))
                    })
                    .collect(),
            })
            .filter(|s| !s.points.is_empty())
            .collect();
        if !series.is_empty() {
            let x_label = if log {
                format!("log10 {}", args.grid.key)
            } else {
                args.grid.key.clone()
            };
            line_chart(
                &args.out.join("sweep_ap50.png"),
                "AP50 per sweep point",
                &x_label,
                "AP50",
                &series,
            )?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_and_grids_parse_and_bad_ones_are_named() {
        let v = Variant::parse(r#"ptp_ae32:model.detector=ptp;channel.default.codec=["autoencoder", "lz4"]"#).unwrap();
        assert_eq!(v.name, "ptp_ae32");
        assert_eq!(
            v.sets,
            vec!["model.detector=ptp", r#"channel.default.codec=["autoencoder", "lz4"]"#]
        );
        assert!(
            Variant::parse("no-colon")
                .unwrap_err()
                .to_string()
                .contains("NAME:KEY=VALUE")
        );
        assert!(Variant::parse("a b:x=1").unwrap_err().to_string().contains("name"));
        assert!(
            Variant::parse("a:x")
                .unwrap_err()
                .to_string()
                .contains("`x` is not KEY=VALUE")
        );
        let g = Grid::parse("channel.default.rate_mbps=2, 6,27").unwrap();
        assert_eq!((g.key.as_str(), g.values.len()), ("channel.default.rate_mbps", 3));
        assert!(Grid::parse("channel.default.rate_mbps=").is_err());
        let g = Grid::parse(
            "channel.default.pose_noise={ sigma_p_m = 0.0, sigma_r_deg = 0.0 },{ sigma_p_m = 0.4, sigma_r_deg = 0.4 }",
        )
        .unwrap();
        assert_eq!(
            g.values,
            vec![
                "{ sigma_p_m = 0.0, sigma_r_deg = 0.0 }",
                "{ sigma_p_m = 0.4, sigma_r_deg = 0.4 }"
            ]
        );
        let g = Grid::parse(r#"channel.default.codec=["int8", "lz4"],["lz4"]"#).unwrap();
        assert_eq!(g.values, vec![r#"["int8", "lz4"]"#, r#"["lz4"]"#]);
        assert_eq!(slug(r#"["int8", "lz4"]"#), "__int8____lz4__");
    }
}
