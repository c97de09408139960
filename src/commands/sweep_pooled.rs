//! A sweep over several worlds (`v2x sweep --seeds`): each (variant, grid
//! value) pooled over its worlds' frames, AP with 95% intervals from a
//! bootstrap that resamples worlds (`perception::bootstrap`), and the
//! paired differences a comparison needs: every variant against each
//! baseline variant (`--baseline`), and against the ego alone (the single-agent fallback
//! on the same frames) where the variant has one.

use anyhow::{Context, Result};
use perception::bootstrap::{ApWithIntervals, RESAMPLES, SEED, ap_intervals, paired_difference, with_interval};
use perception::eval::FrameDetections;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One (variant, grid value) over every world of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PooledPoint {
    pub variant: String,
    pub value: String,
    /// The world seeds pooled.
    pub seeds: Vec<u64>,
    /// AP over every world's frames, with intervals.
    pub ap: ApWithIntervals,
    /// The ego alone (the fallback on the ego's own points) on the same frames.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ego_alone: Option<ApWithIntervals>,
    /// Mean bytes on air per frame over the worlds.
    pub bytes_per_frame: f64,
}

/// The reference of a variant's difference against its own ego alone.
pub const EGO_ALONE: &str = "ego alone";

/// A variant's AP minus a reference's, worlds resampled in pairs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedDifference {
    pub variant: String,
    pub value: String,
    /// The baseline variant's name, or [`EGO_ALONE`].
    pub against: String,
    pub difference: ApWithIntervals,
}

/// A sweep pooled over its worlds.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Pooled {
    pub points: Vec<PooledPoint>,
    pub differences: Vec<PairedDifference>,
    /// Comparisons that could not be paired, and why.
    pub unpaired: Vec<String>,
}

/// The run directories of one (variant, grid value), one per world, with
/// their bytes per frame.
pub struct WorldRuns<'a> {
    pub variant: &'a str,
    pub value: &'a str,
    pub runs: Vec<(u64, PathBuf, f64)>,
}

fn frames_of(dir: &Path, file: &str) -> Result<Option<Vec<FrameDetections>>> {
    let path = dir.join(file);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: cannot read", path.display()))?;
    Ok(Some(serde_json::from_str(&text).with_context(|| {
        format!("{}: not a list of scored frames", path.display())
    })?))
}

/// Every world's frames of `file` in `runs` (None: a run without them).
fn pooled_frames(runs: &WorldRuns, file: &str) -> Result<Option<Vec<FrameDetections>>> {
    let mut all = Vec::new();
    for (_, dir, _) in &runs.runs {
        match frames_of(dir, file)? {
            Some(f) => all.extend(f),
            None => return Ok(None),
        }
    }
    Ok(Some(all))
}

/// Pools each (variant, value) and pairs it with its own ego alone and
/// with each baseline variant's runs at the same value.
pub fn pool(points: &[WorldRuns], baselines: &[&str]) -> Result<Pooled> {
    let mut pooled = Vec::new();
    let mut differences = Vec::new();
    let mut unpaired = Vec::new();
    let named = |p: &WorldRuns, what: &str| format!("variant {} at {}: {what}", p.variant, p.value);
    for p in points {
        let Some(frames) = pooled_frames(p, "detections.json")? else {
            unpaired.push(named(
                p,
                "not pooled: a world's run scored no frames (no detections.json)",
            ));
            continue;
        };
        let ap = match ap_intervals(&frames, RESAMPLES, SEED) {
            Ok(ap) => ap,
            Err(e) => {
                unpaired.push(named(p, &format!("not pooled: {e}")));
                continue;
            }
        };
        let alone = pooled_frames(p, "ego_alone.json")?.filter(|a| !a.is_empty());
        let ego_alone = alone.as_ref().and_then(|a| ap_intervals(a, RESAMPLES, SEED).ok());
        let mut references: Vec<(String, Vec<FrameDetections>)> = Vec::new();
        if let Some(a) = &alone {
            references.push((EGO_ALONE.into(), a.clone()));
        }
        for baseline in baselines {
            let reference = points
                .iter()
                .find(|q| q.variant == *baseline && q.value == p.value && q.variant != p.variant);
            if let Some(q) = reference
                && let Some(theirs) = pooled_frames(q, "detections.json")?
            {
                references.push((baseline.to_string(), theirs));
            }
        }
        for (against, theirs) in references {
            // Runs that scored different frames (a realtime run skips some) cannot be paired: said, not fatal.
            match paired_difference(&frames, &theirs, RESAMPLES, SEED) {
                Ok(difference) => differences.push(PairedDifference {
                    variant: p.variant.to_string(),
                    value: p.value.to_string(),
                    against,
                    difference,
                }),
                Err(e) => unpaired.push(named(p, &format!("not paired with {against}: {e}"))),
            }
        }
        pooled.push(PooledPoint {
            variant: p.variant.to_string(),
            value: p.value.to_string(),
            seeds: p.runs.iter().map(|(s, _, _)| *s).collect(),
            ap,
            ego_alone,
            bytes_per_frame: p.runs.iter().map(|(_, _, b)| b).sum::<f64>() / p.runs.len().max(1) as f64,
        });
    }
    Ok(Pooled {
        points: pooled,
        differences,
        unpaired,
    })
}

/// The markdown of the pooled points and the differences.
pub fn markdown(grid_key: &str, pooled: &Pooled) -> String {
    let differences = &pooled.differences;
    let unpaired = &pooled.unpaired;
    let pooled = &pooled.points;
    let mut md = format!(
        "\n## Pooled over the worlds\n\nPooled over the worlds (every world's frames together; 95% intervals from {RESAMPLES} resamples of the worlds, seed {SEED}):\n\n| variant | {grid_key} | worlds | AP30 | AP50 | AP70 | ego alone AP50 | bytes/frame |\n|---|---|---|---|---|---|---|---|\n"
    );
    for p in pooled {
        md += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {:.0} |\n",
            p.variant,
            p.value,
            p.ap.worlds,
            with_interval(p.ap.ap30, p.ap.ap30_ci),
            with_interval(p.ap.ap50, p.ap.ap50_ci),
            with_interval(p.ap.ap70, p.ap.ap70_ci),
            p.ego_alone
                .map_or("-".to_string(), |e| with_interval(e.ap50, e.ap50_ci)),
            p.bytes_per_frame
        );
    }
    if !differences.is_empty() {
        md += &format!(
            "\n## Paired differences\n\nPaired differences (the variant's AP minus the reference's on the same frames, worlds resampled together; AP50 \"above\" / \"below\" only where its interval excludes 0):\n\n| variant | {grid_key} | against | AP30 difference | AP50 difference | AP70 difference | AP50 |\n|---|---|---|---|---|---|---|\n"
        );
        for d in differences {
            let x = &d.difference;
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                d.variant,
                d.value,
                d.against,
                with_interval(x.ap30, x.ap30_ci),
                with_interval(x.ap50, x.ap50_ci),
                with_interval(x.ap70, x.ap70_ci),
                x.ap50_verdict()
            );
        }
    }
    if !unpaired.is_empty() {
        md += "\n## Not paired\n\n";
        for u in unpaired {
            md += &format!("- {u}\n");
        }
    }
    md
}
