//! `v2x tables`' Fig. 7 analog: of the Table 1 frames, the one where ptp
//! (RG-Attn) gains most over its LiDAR-only counterpart pyramid_lidar and
//! the one where it loses most, by true minus false positives at IoU 0.5,
//! each drawn as both models' classification-head heatmaps
//! ([`crate::commands::heatmaps`]).

use crate::commands::heatmaps::{Drawn, write};
use anyhow::Result;
use perception::eval::FrameDetections;
use perception::sample::Sample;
use perception::zoo::Model;
use serde_json::json;
use std::path::Path;

/// The camera arch and the LiDAR-only one compared.
const CAMERA: &str = "ptp";
const LIDAR: &str = "pyramid_lidar";

/// True minus false positives of a frame's detections at IoU 0.5.
fn net_hits(f: &FrameDetections) -> i64 {
    let m = perception::ap::match_frame(&f.detections, &f.gt, 0.5);
    let tp = m.scored.iter().filter(|s| s.1).count() as i64;
    tp - (m.scored.len() as i64 - tp)
}

/// The two frames (index into `samples`, gain) where the camera arch's net
/// hits exceed the LiDAR-only arch's most and least; ties go to the earlier
/// frame. `None` when either has no frames.
fn extremes(camera: &[FrameDetections], lidar: &[FrameDetections]) -> Option<((usize, i64), (usize, i64))> {
    let gains: Vec<(usize, i64)> = camera
        .iter()
        .zip(lidar)
        .enumerate()
        .map(|(i, (c, l))| (i, net_hits(c) - net_hits(l)))
        .collect();
    let best = *gains.iter().max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))?;
    let worst = *gains.iter().min_by(|a, b| a.1.cmp(&b.1).then(a.0.cmp(&b.0)))?;
    Some((best, worst))
}

/// Draws the two frames into `out`; returns tables.md's section and
/// results.json's value (null where a model is missing).
pub fn fig7(
    models: &[(&str, &Model)],
    samples: &[Sample],
    t1_frames: &[(String, Vec<FrameDetections>)],
    out: &Path,
) -> Result<(String, serde_json::Value)> {
    let frames = |label: &str| t1_frames.iter().find(|(l, _)| l == label).map(|(_, f)| f);
    let model = |label: &str| models.iter().find(|(l, _)| *l == label).map(|(_, m)| *m);
    let (Some(cf), Some(lf), Some(cm), Some(lm)) = (frames(CAMERA), frames(LIDAR), model(CAMERA), model(LIDAR)) else {
        return Ok((
            format!("\n## Fig. 7 analog\n\nNot drawn: it needs {CAMERA} and {LIDAR} in Table 1.\n"),
            json!(null),
        ));
    };
    let Some((best, worst)) = extremes(cf, lf) else {
        return Ok((String::new(), json!(null)));
    };
    let (cmix, lmix) = (cm.default_mix(), lm.default_mix());
    let drawn = [
        Drawn {
            label: CAMERA,
            model: cm,
            mix: &cmix,
        },
        Drawn {
            label: LIDAR,
            model: lm,
            mix: &lmix,
        },
    ];
    let mut md = format!(
        "\n## Fig. 7 analog: what RG-Attn changes\n\nClassification-head heatmaps of {CAMERA} and {LIDAR} on the val frame where {CAMERA} gains most over {LIDAR} and the one where it loses most (true minus false positives at IoU 0.5, {CAMERA} minus {LIDAR}). One PNG per model and anchor yaw, all on one colour scale (score 0 black, through red and yellow, to 1 white); ground truth green, each model's detections blue.\n\n| frame | world seed, frame | gain | pictures |\n|---|---|---|---|\n"
    );
    let mut value = serde_json::Map::new();
    for (name, key, (i, gain)) in [("gains most", "gain", best), ("loses most", "loss", worst)] {
        let s = &samples[i];
        let stem = format!("fig7_{key}");
        let paths = write(out, &stem, s, &drawn)?;
        let files: Vec<String> = paths
            .iter()
            .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect();
        md += &format!(
            "| {CAMERA} {name} | {}, {} | {gain:+} | {} |\n",
            s.seed,
            s.frame,
            files.iter().map(|f| format!("`{f}`")).collect::<Vec<_>>().join(" ")
        );
        value.insert(
            key.to_string(),
            json!({"seed": s.seed, "frame": s.frame, "net_hits_gain": gain,
                CAMERA: net_hits(&cf[i]), LIDAR: net_hits(&lf[i]), "files": files}),
        );
    }
    Ok((md, serde_json::Value::Object(value)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::boxes::{Box3, Detection};

    fn frame(frame: u64, hits: usize, misses: usize) -> FrameDetections {
        let car = |x: f64| Box3 {
            x,
            y: 0.0,
            z: 0.8,
            l: 4.0,
            w: 1.8,
            h: 1.5,
            yaw: 0.0,
        };
        let gt: Vec<Box3> = (0..4).map(|k| car(10.0 * k as f64)).collect();
        let mut detections: Vec<Detection> = (0..hits)
            .map(|k| Detection {
                bbox: gt[k],
                score: 0.9,
            })
            .collect();
        detections.extend((0..misses).map(|k| Detection {
            bbox: car(-20.0 - 10.0 * k as f64),
            score: 0.8,
        }));
        FrameDetections {
            seed: 1,
            frame,
            agent: "ego".into(),
            detections,
            gt,
        }
    }

    #[test]
    fn the_frames_of_largest_gain_and_loss_are_picked() {
        assert_eq!(net_hits(&frame(0, 3, 1)), 2);
        let camera = [frame(0, 2, 0), frame(1, 4, 0), frame(2, 1, 2), frame(3, 4, 0)];
        let lidar = [frame(0, 2, 0), frame(1, 1, 0), frame(2, 3, 0), frame(3, 1, 0)];
        // Gains 0, +3, -4, +3: the first +3 and the -4.
        assert_eq!(extremes(&camera, &lidar), Some(((1, 3), (2, -4))));
        assert_eq!(extremes(&[], &[]), None);
    }
}
