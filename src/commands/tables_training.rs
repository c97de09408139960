//! The training behind each model `v2x tables` evaluates, read off the
//! training log beside its weights (`<name>.log.jsonl`, appended by every
//! invocation of `v2x train`; `perception::train_log`): the steps, the
//! validation AP at the end, whether the validation AP50 reached its plateau
//! (the family recipe's rule, else the trust issue's: a gain below 0.005
//! over the last fifth of the steps) and the wall time over every resumed
//! invocation. docs/results.md quotes this section instead of copying the
//! model cards by hand.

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
    pub weights: PathBuf,
    /// Why there is nothing to say (no log, unreadable, no validation curve).
    pub unknown: Option<String>,
    /// The step of the last validation point (the end of training).
    pub steps: u64,
    /// Validation AP30 / AP50 / AP70 at `steps`.
    pub final_ap: [f64; 3],
    /// Validation points in the log.
    pub validations: usize,
    /// The plateau judged on the curve (`None`: too few points to tell).
    pub plateau_from_step: Option<u64>,
    pub plateau_gain: Option<f64>,
    pub plateau_reached: Option<bool>,
    /// Seconds over every invocation, and how many there were.
    pub wall_s: f64,
    pub invocations: usize,
}

/// Where the training log of `weights` lives (`x.safetensors` -> `x.log.jsonl`).
fn log_of(weights: &Path) -> PathBuf {
    weights.with_extension("log.jsonl")
}

/// One row per distinct weight file of `models` ((label, weights), in order;
/// a label whose weights an earlier label already showed is left out).
pub fn training(models: &[(&str, &Path)], rule: &PlateauRule) -> Vec<TrainedModel> {
    let mut seen: Vec<&Path> = Vec::new();
    let mut rows = Vec::new();
    for &(label, weights) in models {
        if seen.contains(&weights) {
            continue;
        }
        seen.push(weights);
        rows.push(trained(label, weights, rule));
    }
    rows
}

fn trained(label: &str, weights: &Path, rule: &PlateauRule) -> TrainedModel {
    let mut row = TrainedModel {
        model: label.to_string(),
        weights: weights.to_path_buf(),
        unknown: None,
        steps: 0,
        final_ap: [f64::NAN; 3],
        validations: 0,
        plateau_from_step: None,
        plateau_gain: None,
        plateau_reached: None,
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
    row.steps = steps;
    row.final_ap = [ap30, ap50, ap70];
    let curve: Vec<(u64, f64)> = history.validations.iter().map(|v| (v.0, v.2)).collect();
    if let Some(Plateau {
        from_step,
        gain,
        reached,
        ..
    }) = rule.judge(&curve, steps)
    {
        row.plateau_from_step = Some(from_step);
        row.plateau_gain = Some(gain);
        row.plateau_reached = Some(reached);
    }
    row
}

/// The section of tables.md.
pub fn markdown(rows: &[TrainedModel], rule: &PlateauRule) -> String {
    let mut s = format!(
        "\n## Training of the evaluated models (from their logs)\n\nPlateau: validation AP50 gained less than {} over the last {:.0}% of the steps. Each weight file once.\n\n| model | weights | steps | validation points | val AP30 / AP50 / AP70 at the end | AP50 gain over the window | plateau | wall time (h) | invocations |\n|---|---|---|---|---|---|---|---|---|\n",
        rule.min_gain,
        rule.window * 100.0
    );
    for r in rows {
        let name = r.weights.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        if let Some(why) = &r.unknown {
            s += &format!("| {} | {name} | / | / | / | / | unknown ({why}) | / | / |\n", r.model);
            continue;
        }
        let (gain, verdict) = match (r.plateau_from_step, r.plateau_gain, r.plateau_reached) {
            (Some(from), Some(g), Some(reached)) => (
                format!("{g:+.4} (steps {from}-{})", r.steps),
                if reached { "reached" } else { "not reached" },
            ),
            _ => ("/".to_string(), "too few points"),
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
                ("rising", &rising),
                ("rising_again", &rising),
                ("flat", &flat),
                ("missing", &missing),
            ],
            &rule,
        );
        assert_eq!(rows.len(), 3, "one row per weight file");
        let r = &rows[0];
        assert_eq!((r.steps, r.validations, r.invocations), (100, 3, 2));
        assert_eq!(r.final_ap, [0.7, 0.52, 0.35]);
        assert_eq!(r.wall_s, 3600.0);
        // The window starts at the last point at or before step 80.
        assert_eq!(r.plateau_from_step, Some(80));
        assert!((r.plateau_gain.unwrap() - 0.02).abs() < 1e-12);
        assert_eq!(r.plateau_reached, Some(false));
        let f = &rows[1];
        assert_eq!(f.plateau_reached, Some(true));
        assert!((f.plateau_gain.unwrap() - 0.001).abs() < 1e-12);
        assert!(rows[2].unknown.as_deref().unwrap().contains("missing.log.jsonl"));
        let md = markdown(&rows, &rule);
        assert!(
            md.contains("| rising | rising.safetensors | 100 | 3 | 0.700 / 0.520 / 0.350 | +0.0200 (steps 80-100) | not reached | 1.00 | 2 |"),
            "{md}"
        );
        assert!(md.contains("| flat | flat.safetensors | 100 | 3 |") && md.contains("| reached |"), "{md}");
        assert!(md.contains("| missing | missing.safetensors | / |"), "{md}");
        assert!(!md.contains("rising_again"));
    }
}
