//! A sweep over several worlds (`v2x sweep --seeds`): each (variant, grid
//! value) pooled over its worlds' frames, AP with 95% intervals from a
//! bootstrap that resamples worlds (`perception::bootstrap`), and the
//! paired differences a comparison needs: every variant against each
//! baseline variant (`--baseline`), and against the ego alone (the single-agent fallback
//! on the same frames) where the variant has one. Runs whose links follow
//! a schedule are also pooled per segment between its steps.

use anyhow::{Context, Result};
use fusion_server::segments::{SETTLE_FRAMES, SegmentBlock};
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

/// One segment of a link schedule (frames `from_frame..to_frame`) of a
/// (variant, grid value), pooled over its worlds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PooledSegment {
    pub variant: String,
    pub value: String,
    pub from_frame: u64,
    pub to_frame: u64,
    /// Partner messages delivered by the deadline, every world's together.
    pub on_time_share: f64,
    /// The lowest world's share from [`SETTLE_FRAMES`] after the step on
    /// (`None`: the segment is shorter).
    pub settled_lowest: Option<f64>,
    /// AP over every world's frames of the segment, with intervals.
    pub ap: ApWithIntervals,
    /// The ego alone on the same frames.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ego_alone: Option<ApWithIntervals>,
    /// AP minus the ego alone's, worlds resampled in pairs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub against_ego_alone: Option<ApWithIntervals>,
    /// Worlds whose segment scores an AP50 below their own ego alone's
    /// (`None`: the variant has no ego alone).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub worlds_below_ego_alone: Option<usize>,
}

/// A sweep pooled over its worlds.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Pooled {
    pub points: Vec<PooledPoint>,
    pub differences: Vec<PairedDifference>,
    /// Per segment of the links' schedules (runs with a schedule only).
    pub segments: Vec<PooledSegment>,
    /// Comparisons that could not be paired, and why.
    pub unpaired: Vec<String>,
}

/// The run directories of one (variant, grid value), one per world, with
/// their bytes per frame and, where the links follow a schedule, their
/// segments (one list per run, in the same order; empty without).
pub struct WorldRuns<'a> {
    pub variant: &'a str,
    pub value: &'a str,
    pub runs: Vec<(u64, PathBuf, f64)>,
    pub segments: Vec<&'a [SegmentBlock]>,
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
    let mut segments = Vec::new();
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
        segments.extend(segments_of(p, &frames, alone.as_deref(), &mut unpaired));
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
        segments,
        unpaired,
    })
}

/// The segments of one (variant, value) whose runs have them, pooled: the
/// frames of each segment from every world (`frames`, and the ego alone's
/// `alone`, as `pool` read them), scored with intervals and paired with the
/// ego alone on the same frames. Worlds that disagree on the segments
/// (another schedule) are said in `unpaired` and left out.
fn segments_of(
    p: &WorldRuns,
    frames: &[FrameDetections],
    alone: Option<&[FrameDetections]>,
    unpaired: &mut Vec<String>,
) -> Vec<PooledSegment> {
    let mut out = Vec::new();
    let Some(first) = p.segments.first().filter(|s| !s.is_empty()) else {
        return out;
    };
    let ranges: Vec<(u64, u64)> = first.iter().map(|s| (s.from_frame, s.to_frame)).collect();
    let same = |s: &[SegmentBlock]| s.iter().map(|s| (s.from_frame, s.to_frame)).eq(ranges.iter().copied());
    if p.segments.len() != p.runs.len() || !p.segments.iter().all(|s| same(s)) {
        unpaired.push(format!(
            "variant {} at {}: segments not pooled: its worlds' runs have different segments",
            p.variant, p.value
        ));
        return out;
    }
    for (k, &(from, to)) in ranges.iter().enumerate() {
        let inside = |of: &[FrameDetections]| -> Vec<FrameDetections> {
            of.iter().filter(|f| (from..to).contains(&f.frame)).cloned().collect()
        };
        let (mine, theirs) = (inside(frames), alone.map(inside));
        let Ok(ap) = ap_intervals(&mine, RESAMPLES, SEED) else {
            continue;
        };
        let blocks: Vec<&SegmentBlock> = p.segments.iter().map(|s| &s[k]).collect();
        let (messages, on_time) = blocks
            .iter()
            .fold((0, 0), |(m, o), b| (m + b.partner_messages, o + b.on_time));
        out.push(PooledSegment {
            variant: p.variant.to_string(),
            value: p.value.to_string(),
            from_frame: from,
            to_frame: to,
            on_time_share: if messages == 0 {
                0.0
            } else {
                on_time as f64 / messages as f64
            },
            settled_lowest: blocks
                .iter()
                .map(|b| b.on_time_share_settled)
                .collect::<Option<Vec<f64>>>()
                .and_then(|s| s.into_iter().reduce(f64::min)),
            ap,
            ego_alone: theirs.as_ref().and_then(|t| ap_intervals(t, RESAMPLES, SEED).ok()),
            against_ego_alone: theirs
                .as_ref()
                .and_then(|t| paired_difference(&mine, t, RESAMPLES, SEED).ok()),
            worlds_below_ego_alone: theirs.is_some().then(|| {
                blocks
                    .iter()
                    .filter(|b| matches!((b.ap, b.ego_alone), (Some(a), Some(e)) if a.ap50 < e.ap50))
                    .count()
            }),
        });
    }
    out
}

/// The markdown of the pooled points and the differences.
pub fn markdown(grid_key: &str, pooled: &Pooled) -> String {
    let differences = &pooled.differences;
    let unpaired = &pooled.unpaired;
    let pooled_segments = &pooled.segments;
    let pooled = &pooled.points;
    let mut md = format!(
        "\n## Pooled over the worlds\n\nPooled over the worlds (every world's frames together; 95% intervals from {RESAMPLES} resamples of the worlds, seed {SEED}):\n\n| variant | {grid_key} | worlds | AP30 | AP50 | AP70 | ego alone AP50 | bytes/frame |\n|---|---|---|---|---|---|---|---|\n"
    );
    for p in pooled {
        md += &format!(
            "| {} | {} | {} | {} | {} | {:.0} |\n",
            p.variant,
            p.value,
            p.ap.worlds,
            p.ap.cells(),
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
                "| {} | {} | {} | {} | {} |\n",
                d.variant,
                d.value,
                d.against,
                x.cells(),
                x.ap50_verdict()
            );
        }
    }
    if !pooled_segments.is_empty() {
        md += &format!(
            "\n## Segments pooled over the worlds\n\nPer segment of the links' schedules, every world's frames of the segment together: partner messages delivered by the deadline (all worlds' messages, and the lowest world's share from {SETTLE_FRAMES} frames after the step on), AP50 with its interval, the ego alone's on the same frames, their paired difference and how many worlds score the segment below their own ego alone:\n\n| variant | {grid_key} | frames | on time | on time, settled (lowest world) | AP50 | ego alone AP50 | AP50 minus ego alone | worlds below ego alone |\n|---|---|---|---|---|---|---|---|---|\n"
        );
        let pct = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
        for g in pooled_segments {
            md += &format!(
                "| {} | {} | {}..{} | {} | {} | {} | {} | {} | {} |\n",
                g.variant,
                g.value,
                g.from_frame,
                g.to_frame,
                pct(Some(g.on_time_share)),
                pct(g.settled_lowest),
                with_interval(g.ap.ap50, g.ap.ap50_ci),
                g.ego_alone
                    .map_or("-".to_string(), |e| with_interval(e.ap50, e.ap50_ci)),
                g.against_ego_alone.map_or("-".to_string(), |d| format!(
                    "{} ({})",
                    with_interval(d.ap50, d.ap50_ci),
                    d.ap50_verdict()
                )),
                g.worlds_below_ego_alone
                    .map_or("-".to_string(), |n| format!("{n} of {}", g.ap.worlds))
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

#[cfg(test)]
mod tests {
    use super::*;
    use perception::ap::ApBlock;
    use perception::boxes::{Box3, Detection};

    const CAR: Box3 = Box3 {
        x: 10.0,
        y: 0.0,
        z: 0.8,
        l: 4.5,
        w: 1.9,
        h: 1.6,
        yaw: 0.0,
    };

    /// Frames 0..4 of world `seed`, one car each, found on the frames in `found`.
    fn frames(seed: u64, found: &[u64]) -> Vec<FrameDetections> {
        (0..4)
            .map(|frame| FrameDetections {
                seed,
                frame,
                agent: "vehicle".into(),
                detections: match found.contains(&frame) {
                    true => vec![Detection { bbox: CAR, score: 0.9 }],
                    false => vec![],
                },
                gt: vec![CAR],
            })
            .collect()
    }

    fn block(from: u64, to: u64, on_time: u64, settled: Option<f64>, ap50: f64, alone50: f64) -> SegmentBlock {
        let ap = |a: f64| ApBlock {
            ap30: a,
            ap50: a,
            ap70: a,
            num_gt: 2,
            num_detections: 2,
        };
        SegmentBlock {
            from_frame: from,
            to_frame: to,
            partner_messages: 2,
            on_time,
            on_time_share: on_time as f64 / 2.0,
            on_time_share_settled: settled,
            ap: Some(ap(ap50)),
            ego_alone: Some(ap(alone50)),
        }
    }

    #[test]
    fn segments_pool_every_worlds_frames_and_pair_them_with_the_ego_alone() {
        // A step at frame 2. World 1 finds the car on every frame, its ego
        // alone on the first two only; world 2 loses it after the step, its
        // ego alone keeps it.
        let tmp = tempfile::tempdir().unwrap();
        let write = |name: &str, file: &str, f: Vec<FrameDetections>| {
            let dir = tmp.path().join(name);
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join(file), serde_json::to_vec(&f).unwrap()).unwrap();
            dir
        };
        let w1 = write("w1", "detections.json", frames(1, &[0, 1, 2, 3]));
        write("w1", "ego_alone.json", frames(1, &[0, 1]));
        let w2 = write("w2", "detections.json", frames(2, &[0, 1]));
        write("w2", "ego_alone.json", frames(2, &[0, 1, 2, 3]));
        let s1 = [block(0, 2, 2, Some(1.0), 1.0, 1.0), block(2, 4, 1, None, 1.0, 0.0)];
        let s2 = [block(0, 2, 2, Some(1.0), 1.0, 1.0), block(2, 4, 2, None, 0.0, 1.0)];
        let runs = WorldRuns {
            variant: "auto",
            value: "100",
            runs: vec![(1, w1.clone(), 1.0), (2, w2.clone(), 1.0)],
            segments: vec![&s1, &s2],
        };
        let mut unpaired = Vec::new();
        let frames = pooled_frames(&runs, "detections.json").unwrap().unwrap();
        let alone = pooled_frames(&runs, "ego_alone.json").unwrap().unwrap();
        let pooled = segments_of(&runs, &frames, Some(&alone), &mut unpaired);
        assert_eq!(
            pool(std::slice::from_ref(&runs), &[]).unwrap().segments,
            pooled,
            "pool pools them"
        );
        assert!(unpaired.is_empty(), "{unpaired:?}");
        assert_eq!(pooled.len(), 2);
        let (before, after) = (&pooled[0], &pooled[1]);
        assert_eq!(
            (before.from_frame, before.to_frame, after.from_frame, after.to_frame),
            (0, 2, 2, 4)
        );
        // Before the step every car is found by both: AP 1, no difference.
        assert_eq!((before.ap.ap50, before.ap.worlds), (1.0, 2));
        assert_eq!(before.ego_alone.unwrap().ap50, 1.0);
        assert_eq!(before.against_ego_alone.unwrap().ap50, 0.0);
        assert_eq!((before.on_time_share, before.settled_lowest), (1.0, Some(1.0)));
        assert_eq!(before.worlds_below_ego_alone, Some(0));
        // After it each finds half the cars (all-points AP 0.5), world 2 below its ego alone.
        assert_eq!(after.ap.ap50, 0.5);
        assert_eq!(after.ego_alone.unwrap().ap50, 0.5);
        assert_eq!(after.against_ego_alone.unwrap().ap50, 0.0);
        assert_eq!((after.on_time_share, after.settled_lowest), (0.75, None));
        assert_eq!(after.worlds_below_ego_alone, Some(1));
        let md = markdown(
            "rate",
            &Pooled {
                segments: pooled.clone(),
                ..Pooled::default()
            },
        );
        assert!(md.contains("## Segments pooled over the worlds"), "{md}");
        assert!(md.contains("| auto | 100 | 2..4 | 75.0% | - | 0.500 ["), "{md}");
        assert!(md.ends_with("| 1 of 2 |\n"), "{md}");
        // Worlds whose runs were cut at other frames are not pooled, and said.
        let s3 = [block(0, 3, 2, Some(1.0), 1.0, 1.0), block(3, 4, 1, None, 1.0, 0.0)];
        let other = WorldRuns {
            segments: vec![&s1, &s3],
            ..runs
        };
        assert!(segments_of(&other, &frames, Some(&alone), &mut unpaired).is_empty());
        assert!(unpaired[0].contains("different segments"), "{unpaired:?}");
    }
}
