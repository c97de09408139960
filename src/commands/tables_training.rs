//! The training behind each model `v2x tables` evaluates, read off the
//! training log beside its weights (`<name>.log.jsonl`, appended by every
//! invocation of `v2x train`; `perception::train_log`): the steps, the
//! validation AP at the end, whether the validation AP50 reached its plateau
//! (the family recipe's rule, else the trust issue's: a gain below 0.005
//! over the last fifth of the steps) and the wall time over every resumed
//! invocation. docs/results.md quotes this section instead of copying the
//! model cards by hand. A log that does not end at the step the weights
//! hold (a later run on the same output that stopped early, or a resumed run
//! killed past its weights) is reported as such, not read as theirs.

use anyhow::{Context, Result};
use perception::plateau::{Plateau, PlateauRule};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Largest training log read: a 10 000-step run logs about 3 MB.
const MAX_LOG_BYTES: u64 = 64 << 20;

/// What one model's log says about its training.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainedModel {
    /// The label the tables give it.
    pub model: String,
    /// Its weight file; the log is `<stem>.log.jsonl` beside it.
    pub weights: PathBuf,
    /// Why there is nothing to say (no log, unreadable, no validation curve,
    /// a log that ends elsewhere than the weights' step).
    pub unknown: Option<String>,
    /// The step of the last validation point, which is the step the weights
    /// hold (their `step` metadata) where they record one.
    pub steps: u64,
    /// Validation AP30 / AP50 / AP70 at `steps`.
    pub final_ap: [f64; 3],
    /// Validation points in the log.
    pub validations: usize,
    /// The plateau judged on the curve (`None`: too few points to tell).
    pub plateau: Option<PlateauJudged>,
    /// Seconds over every invocation, and how many there were.
    pub wall_s: f64,
    pub invocations: usize,
}

/// The plateau rule applied to a run's validation curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlateauJudged {
    /// The validation point the window starts at.
    pub from_step: u64,
    /// AP50 at the end minus AP50 at `from_step`.
    pub gain: f64,
    /// Whether the gain is below the rule's `min_gain`.
    pub reached: bool,
}

/// The plateau rule the models of `weights_family` were trained under: their
/// recipe's (`models/<family>/recipe.toml`) where it exists, else the trust
/// issue's default; with where it came from, for the section's header.
pub fn plateau_rule(weights_family: &str) -> Result<(PlateauRule, String)> {
    let path = PathBuf::from(format!("models/{weights_family}/recipe.toml"));
    if !path.exists() {
        return Ok((PlateauRule::default(), "the default rule (no recipe)".into()));
    }
    let recipe = perception::recipe::Recipe::load(&path)
        .with_context(|| format!("{}: the plateau rule of the training section", path.display()))?;
    Ok((recipe.plateau, format!("the rule of `{}`", path.display())))
}

/// Where the training log of `weights` lives (`x.safetensors` -> `x.log.jsonl`).
fn log_of(weights: &Path) -> PathBuf {
    weights.with_extension("log.jsonl")
}

/// A model the tables evaluated.
#[derive(Debug, Clone, Copy)]
pub struct Evaluated<'a> {
    pub label: &'a str,
    pub weights: &'a Path,
    /// The step its weights hold (their `step` metadata), where recorded.
    pub weights_step: Option<u64>,
}

/// One row per distinct weight file of `models`, in order (a label whose
/// weights an earlier label already showed is left out).
pub fn training(models: &[Evaluated], rule: &PlateauRule) -> Vec<TrainedModel> {
    let mut seen: Vec<&Path> = Vec::new();
    let mut rows = Vec::new();
    for m in models {
        if seen.contains(&m.weights) {
            continue;
        }
        seen.push(m.weights);
        rows.push(trained(m, rule));
    }
    rows
}

fn trained(m: &Evaluated, rule: &PlateauRule) -> TrainedModel {
    let (label, weights) = (m.label, m.weights);
    let mut row = TrainedModel {
        model: label.to_string(),
        weights: weights.to_path_buf(),
        unknown: None,
        steps: 0,
        final_ap: [f64::NAN; 3],
        validations: 0,
        plateau: None,
        wall_s: 0.0,
        invocations: 0,
    };
    let path = log_of(weights);
    let text = match sim::files::read_bounded(&path, MAX_LOG_BYTES) {
        Ok(bytes) => String::from_utf8_lossy(&bytes).into_owned(),
        Err(e) => {
            row.unknown = Some(format!("{}: {e}", path.display()));
            return row;
        }
    };
    let history = perception::train_log::history(&text, u64::MAX);
    row.wall_s = history.wall_s;
    row.invocations = history.invocations;
    row.validations = history.validations.len();
    let Some(&(steps, ap30, ap50, ap70)) = history.validations.last() else {
        row.unknown = Some(format!("{}: no validation point", path.display()));
        return row;
    };
    // The step the weights hold, where they record it (older files do not).
    if let Some(held) = m.weights_step.filter(|&held| held != steps) {
        row.unknown = Some(format!(
            "{}: the last validation is at step {steps}, the weights hold step {held}",
            path.display()
        ));
        return row;
    }
    row.steps = steps;
    row.final_ap = [ap30, ap50, ap70];
    let curve: Vec<(u64, f64)> = history.validations.iter().map(|v| (v.0, v.2)).collect();
    row.plateau = rule.judge(&curve, steps).map(
        |Plateau {
             from_step,
             gain,
             reached,
             ..
         }| PlateauJudged {
            from_step,
            gain,
            reached,
        },
    );
    row
}

/// The section of tables.md; `rule_source` says where the rule came from.
pub fn markdown(rows: &[TrainedModel], rule: &PlateauRule, rule_source: &str) -> String {
    let mut s = format!(
        "\n## Training of the evaluated models (from their logs)\n\nPlateau ({rule_source}): validation AP50 gained less than {} over the last {:.0}% of the steps. Each weight file once.\n\n| model | weights | steps | validation points | val AP30 / AP50 / AP70 at the end | AP50 gain over the window | plateau | wall time (h) | invocations |\n|---|---|---|---|---|---|---|---|---|\n",
        rule.min_gain,
        rule.window * 100.0
    );
    for r in rows {
        let name = r
            .weights
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        if let Some(why) = &r.unknown {
            s += &format!("| {} | {name} | / | / | / | / | unknown ({why}) | / | / |\n", r.model);
            continue;
        }
        let (gain, verdict) = match r.plateau {
            Some(p) => (
                format!("{:+.4} (steps {}-{})", p.gain, p.from_step, r.steps),
                if p.reached { "reached" } else { "not reached" },
            ),
            None => ("/".to_string(), "too few points"),
        };
        s += &format!(
            "| {} | {name} | {} | {} | {:.3} / {:.3} / {:.3} | {gain} | {verdict} | {:.2} | {} |\n",
            r.model,
            r.steps,
            r.validations,
            r.final_ap[0],
            r.final_ap[1],
            r.final_ap[2],
            r.wall_s / 3600.0,
            r.invocations
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model with weights that record no step (as older files).
    fn ev<'a>(label: &'a str, weights: &'a Path) -> Evaluated<'a> {
        Evaluated {
            label,
            weights,
            weights_step: None,
        }
    }

    fn log(dir: &Path, name: &str, lines: &[&str]) -> PathBuf {
        let weights = dir.join(format!("{name}.safetensors"));
        std::fs::write(log_of(&weights), lines.join("\n")).unwrap();
        weights
    }

    #[test]
    fn a_resumed_log_gives_its_steps_curve_plateau_and_wall_time() {
        let tmp = tempfile::tempdir().unwrap();
        let rising = log(
            tmp.path(),
            "rising",
            &[
                r#"{"step":0,"invocation_start":true}"#,
                r#"{"step":1,"elapsed_s":10.0,"loss":1.0}"#,
                r#"{"step":50,"val_ap30":0.5,"val_ap50":0.40,"val_ap70":0.2}"#,
                r#"{"step":80,"val_ap30":0.6,"val_ap50":0.50,"val_ap70":0.3}"#,
                r#"{"step":80,"elapsed_s":1800.0,"loss":0.5}"#,
                r#"{"step":80,"invocation_start":true}"#,
                r#"{"step":81,"elapsed_s":5.0,"loss":0.5}"#,
                r#"{"step":100,"elapsed_s":1800.0,"loss":0.4}"#,
                r#"{"step":100,"val_ap30":0.7,"val_ap50":0.52,"val_ap70":0.35}"#,
            ],
        );
        let flat = log(
            tmp.path(),
            "flat",
            &[
                r#"{"step":40,"val_ap30":0.5,"val_ap50":0.600,"val_ap70":0.2}"#,
                r#"{"step":80,"val_ap30":0.5,"val_ap50":0.603,"val_ap70":0.2}"#,
                r#"{"step":100,"val_ap30":0.5,"val_ap50":0.604,"val_ap70":0.2}"#,
                r#"{"step":100,"elapsed_s":7.0}"#,
            ],
        );
        let missing = tmp.path().join("missing.safetensors");
        let rule = PlateauRule::default();
        let rows = training(
            &[
                ev("rising", &rising),
                ev("rising_again", &rising),
                ev("flat", &flat),
                ev("missing", &missing),
            ],
            &rule,
        );
        assert_eq!(rows.len(), 3, "one row per weight file");
        let r = &rows[0];
        assert_eq!((r.steps, r.validations, r.invocations), (100, 3, 2));
        assert_eq!(r.final_ap, [0.7, 0.52, 0.35]);
        assert_eq!(r.wall_s, 3600.0);
        // The window starts at the last point at or before step 80.
        let p = r.plateau.unwrap();
        assert_eq!((p.from_step, p.reached), (80, false));
        assert!((p.gain - 0.02).abs() < 1e-12);
        let f = rows[1].plateau.unwrap();
        assert!(f.reached);
        assert!((f.gain - 0.001).abs() < 1e-12);
        assert!(rows[2].unknown.as_deref().unwrap().contains("missing.log.jsonl"));
        let md = markdown(&rows, &rule, "the default rule (no recipe)");
        assert!(
            md.contains(
                "Plateau (the default rule (no recipe)): validation AP50 gained less than 0.005 over the last 20%"
            ),
            "{md}"
        );
        assert!(
            md.contains("| rising | rising.safetensors | 100 | 3 | 0.700 / 0.520 / 0.350 | +0.0200 (steps 80-100) | not reached | 1.00 | 2 |"),
            "{md}"
        );
        assert!(
            md.contains("| flat | flat.safetensors | 100 | 3 |") && md.contains("| reached |"),
            "{md}"
        );
        assert!(md.contains("| missing | missing.safetensors | / |"), "{md}");
        assert!(!md.contains("rising_again"));
    }

    #[test]
    fn an_empty_log_or_one_that_ends_elsewhere_than_the_weights_is_not_theirs() {
        let tmp = tempfile::tempdir().unwrap();
        let empty = log(tmp.path(), "empty", &[]);
        // A log whose last validation is at step 100 beside weights of step 60
        // (a later run on the same output that stopped early).
        let other = log(
            tmp.path(),
            "other",
            &[
                r#"{"step":50,"val_ap30":0.5,"val_ap50":0.4,"val_ap70":0.2}"#,
                r#"{"step":100,"val_ap30":0.6,"val_ap50":0.5,"val_ap70":0.3}"#,
            ],
        );
        let vars = candle_nn::VarMap::new();
        vars.get(
            (2,),
            "w",
            candle_nn::Init::Const(1.0),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let metadata = [("step".to_string(), "60".to_string())].into_iter().collect();
        perception::weights::save(&vars, &Default::default(), &metadata, &other).unwrap();
        // The step as `v2x tables` reads it off the weight file's header.
        let held = perception::weights::metadata_of(&std::fs::read(&other).unwrap(), &other).unwrap()["step"]
            .parse()
            .ok();
        assert_eq!(held, Some(60));
        let other_model = Evaluated {
            weights_step: held,
            ..ev("other", &other)
        };
        let rows = training(&[ev("empty", &empty), other_model], &PlateauRule::default());
        assert!(
            rows[0].unknown.as_deref().unwrap().contains("no validation point"),
            "{:?}",
            rows[0]
        );
        assert!(
            rows[1]
                .unknown
                .as_deref()
                .unwrap()
                .contains("the last validation is at step 100, the weights hold step 60"),
            "{:?}",
            rows[1]
        );
        // The same weights with their own log's last validation at step 60 are read.
        std::fs::write(
            log_of(&other),
            r#"{"step":60,"val_ap30":0.6,"val_ap50":0.5,"val_ap70":0.3}"#,
        )
        .unwrap();
        let rows = training(&[other_model], &PlateauRule::default());
        assert_eq!((rows[0].unknown.as_deref(), rows[0].steps), (None, 60));
    }
}
