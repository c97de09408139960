//! Table 1 of `v2x tables` with what a comparison needs: each model's AP
//! with a 95% interval from resampling the val split's worlds, and the
//! paired differences docs/results.md discusses (every model against the
//! single agent and late fusion; the RG-Attn archs against pyramid_lidar; every
//! intermediate fusion against early fusion; prgaf, coscoco and the ptp
//! variants against ptp, coscoco against prgaf), each with its
//! interval from resampling the same worlds for both
//! (`perception::bootstrap`).

use anyhow::Result;
use perception::bootstrap::{ApWithIntervals, RESAMPLES, SEED, ap_intervals, paired_difference};
use perception::eval::FrameDetections;
use serde::Serialize;

/// One model's AP with its intervals.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelInterval {
    pub model: String,
    pub ap: ApWithIntervals,
}

/// A model's AP minus another's on the same frames.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelDifference {
    pub model: String,
    pub against: String,
    pub difference: ApWithIntervals,
    /// "above" / "below" / "inconclusive" on AP50.
    pub verdict: &'static str,
}

/// Table 1's intervals and differences.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Table1Trust {
    pub intervals: Vec<ModelInterval>,
    pub differences: Vec<ModelDifference>,
}

/// The pairs compared: (model, against).
fn pairs(models: &[&str]) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut add = |a: &str, b: &str| {
        let pair = (a.to_string(), b.to_string());
        if a != b && models.contains(&a) && models.contains(&b) && !out.contains(&pair) {
            out.push(pair);
        }
    };
    for m in models {
        add(m, "single_lidar");
        add(m, "late");
    }
    // The RG-Attn architectures against the LiDAR-only pyramid.
    for m in ["ptp", "coscoco", "prgaf"] {
        add(m, "pyramid_lidar");
    }
    // Every intermediate fusion against early fusion, and the RG-Attn
    // architectures' order among themselves.
    for m in ["pyramid_lidar", "ptp", "coscoco", "prgaf"] {
        add(m, "early");
    }
    add("coscoco", "prgaf");
    for m in ["prgaf", "coscoco", "ptp_ae32", "ptp_pe_none", "ptp_pe_depth_height"] {
        add(m, "ptp");
    }
    out
}

/// Intervals of every model of `rows` (label, Table 1's scored frames) and
/// the differences of the pairs that have both.
pub fn table1(rows: &[(String, Vec<FrameDetections>)]) -> Result<Table1Trust> {
    let mut t = Table1Trust::default();
    for (model, frames) in rows {
        t.intervals.push(ModelInterval {
            model: model.clone(),
            ap: ap_intervals(frames, RESAMPLES, SEED)?,
        });
    }
    let models: Vec<&str> = rows.iter().map(|(m, _)| m.as_str()).collect();
    let frames_of = |m: &str| rows.iter().find(|(l, _)| l == m).map(|(_, f)| f);
    for (a, b) in pairs(&models) {
        let (Some(fa), Some(fb)) = (frames_of(&a), frames_of(&b)) else {
            continue;
        };
        // Every Table 1 model scores the same val frames; a pair that does not is left out.
        if let Ok(difference) = paired_difference(fa, fb, RESAMPLES, SEED) {
            t.differences.push(ModelDifference {
                verdict: difference.ap50_verdict(),
                model: a,
                against: b,
                difference,
            });
        }
    }
    Ok(t)
}

impl Table1Trust {
    /// The two tables of tables.md.
    pub fn markdown(&self) -> String {
        if self.intervals.is_empty() {
            return String::new();
        }
        let worlds = self.intervals[0].ap.worlds;
        let mut s = format!(
            "\n## Table 1 with 95% intervals ({worlds} worlds, {RESAMPLES} resamples of the worlds, seed {SEED})\n\n| model | AP30 | AP50 | AP70 |\n|---|---|---|---|\n"
        );
        for m in &self.intervals {
            let a = &m.ap;
            s += &format!("| {} | {} |\n", m.model, a.cells());
        }
        if !self.differences.is_empty() {
            s += "\n## Paired differences on Table 1's frames (model minus reference; AP50 \"above\" / \"below\" only where its interval excludes 0)\n\n| model | against | AP30 difference | AP50 difference | AP70 difference | AP50 |\n|---|---|---|---|---|---|\n";
            for d in &self.differences {
                let x = &d.difference;
                s += &format!("| {} | {} | {} | {} |\n", d.model, d.against, x.cells(), d.verdict);
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_model_is_paired_with_the_references_it_has() {
        let p = pairs(&["single_lidar", "late", "ptp", "prgaf", "pyramid_lidar"]);
        let has = |a: &str, b: &str| p.contains(&(a.to_string(), b.to_string()));
        assert!(has("ptp", "single_lidar") && has("ptp", "late") && has("late", "single_lidar"));
        assert!(has("ptp", "pyramid_lidar") && has("prgaf", "ptp"));
        assert!(!has("single_lidar", "single_lidar") && !has("ptp", "early") && !has("coscoco", "ptp"));
        let all = pairs(&["early", "pyramid_lidar", "ptp", "coscoco", "prgaf"]);
        let has_all = |a: &str, b: &str| all.contains(&(a.to_string(), b.to_string()));
        for m in ["pyramid_lidar", "ptp", "coscoco", "prgaf"] {
            assert!(has_all(m, "early"), "{m} against early fusion");
        }
        assert!(has_all("coscoco", "prgaf") && !has_all("prgaf", "coscoco"));
        assert_eq!(all.len(), all.iter().collect::<std::collections::BTreeSet<_>>().len());
        assert_eq!(
            p.len(),
            p.iter().collect::<std::collections::BTreeSet<_>>().len(),
            "no pair twice"
        );
    }
}
