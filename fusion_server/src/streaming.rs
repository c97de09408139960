//! Streaming AP (Li, Wang and Ramanan, "Towards Streaming Perception", ECCV
//! 2020), sans-IO: in realtime, a detection output is worth only what it
//! says about the world when it is needed. Each frame is due at the fusion
//! server at capture time + the ego link's deadline; its ground truth is
//! matched against the newest output (of that frame or an earlier one)
//! ready by then, however old, or against nothing when no output is ready
//! yet. A frame the server skipped, or one whose own output came after its
//! due time, is thus scored with older boxes.
//!
//! Old boxes are moved into the ego's frame at the scored frame with the
//! ego's own poses (odometry, which the ego always has). The objects' own
//! motion since is not compensated in the streaming AP itself (the paper's
//! definition); the forecast AP beside it moves each object on with a
//! constant velocity, as the paper's forecasting stage does: the velocity
//! between the scored output and the newest earlier output that was also
//! ready by the frame's due time (`motion::extrapolate`, matched in the
//! world frame), so a forecast uses nothing the server did not have by then.

use nalgebra::Isometry3;
use perception::ap::Evaluation;
use perception::boxes::{Box3, Detection};
use perception::eval::FrameDetections;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// A frame to score: when it is due, its ground truth and the ego's pose.
#[derive(Debug, Clone, PartialEq)]
pub struct DueFrame {
    pub frame: u64,
    pub capture_us: u64,
    pub due_us: u64,
    pub gt: Vec<Box3>,
    pub ego_to_world: Isometry3<f64>,
}

/// A detection output: the frame it was computed from and when it was ready.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReadyOutput<'a> {
    pub frame: u64,
    pub ready_us: u64,
    pub detections: &'a [Detection],
}

/// Which output stood for a frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamedFrame {
    pub frame: u64,
    /// The frame whose output was scored (`None`: no output was ready).
    pub source: Option<u64>,
    /// How much older the source's data was than the frame, milliseconds.
    pub age_ms: Option<f64>,
}

/// The frames as scored: detections (moved into each frame's ego frame) and
/// ground truth, with the source of each.
#[derive(Debug, Clone, PartialEq)]
pub struct Streamed {
    pub frames: Vec<FrameDetections>,
    pub sources: Vec<StreamedFrame>,
}

/// report.json's streaming block: the streaming AP over every assembled
/// frame, how many had no output ready, how old the scored outputs were,
/// and the AP of the same outputs forecast to each frame's capture time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamingReport {
    pub ap: Evaluation,
    /// The same frames and outputs, each output's objects moved on with a
    /// constant velocity to the frame's capture time ([`Motion::Forecast`]).
    /// Absent from reports written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub forecast_ap: Option<Evaluation>,
    pub frames_without_output: usize,
    /// Mean age of the scored outputs' data, over frames with an output.
    pub mean_age_ms: f64,
    pub frames: Vec<StreamedFrame>,
}

impl StreamingReport {
    /// From the frames as streamed and, when computed, as forecast.
    pub fn new(s: Streamed, forecast: Option<&Streamed>) -> StreamingReport {
        let ages: Vec<f64> = s.sources.iter().filter_map(|f| f.age_ms).collect();
        StreamingReport {
            ap: perception::eval::score(&s.frames),
            forecast_ap: forecast.map(|f| perception::eval::score(&f.frames)),
            frames_without_output: s.sources.len() - ages.len(),
            mean_age_ms: if ages.is_empty() {
                0.0
            } else {
                ages.iter().sum::<f64>() / ages.len() as f64
            },
            frames: s.sources,
        }
    }
}

/// What happens to an output's objects between its frame and the frame it
/// stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Motion {
    /// They stay where they were (streaming AP as the paper defines it).
    Still,
    /// They move on with the velocity between this output and the newest
    /// earlier output also ready by the frame's due time.
    Forecast,
}

/// For every frame in `due` (ascending), the newest output of a frame no
/// later than it that was ready by its due time, its objects moved as
/// `motion` says. `seed` and `agent` label the scored frames.
pub fn stream(due: &[DueFrame], outputs: &[ReadyOutput], motion: Motion, seed: u64, agent: &str) -> Streamed {
    let pose: BTreeMap<u64, (&Isometry3<f64>, u64)> =
        due.iter().map(|d| (d.frame, (&d.ego_to_world, d.capture_us))).collect();
    let by_frame: BTreeMap<u64, &ReadyOutput> = outputs.iter().map(|o| (o.frame, o)).collect();
    let mut by_ready: Vec<&ReadyOutput> = outputs.iter().collect();
    by_ready.sort_by_key(|o| (o.ready_us, o.frame));
    let mut ready = BTreeSet::new();
    let mut next = 0;
    let mut frames = Vec::with_capacity(due.len());
    let mut sources = Vec::with_capacity(due.len());
    for d in due {
        while next < by_ready.len() && by_ready[next].ready_us <= d.due_us {
            ready.insert(by_ready[next].frame);
            next += 1;
        }
        let source = ready
            .range(..=d.frame)
            .next_back()
            .copied()
            .filter(|g| pose.contains_key(g));
        let (detections, age_ms) = match source {
            None => (Vec::new(), None),
            Some(g) => {
                let (g_pose, g_capture) = pose[&g];
                let to_now = d.ego_to_world.inverse() * g_pose;
                let forecast = match motion {
                    Motion::Still => None,
                    Motion::Forecast => {
                        let prev = ready.range(..g).next_back().filter(|p| pose.contains_key(p));
                        Some(forecast(
                            prev.map(|p| (pose[p], by_frame[p])),
                            (pose[&g], by_frame[&g]),
                            d.capture_us,
                        ))
                    }
                };
                let moved = forecast
                    .as_deref()
                    .unwrap_or(by_frame[&g].detections)
                    .iter()
                    .map(|x| Detection {
                        bbox: perception::coop::move_box(&x.bbox, &to_now),
                        score: x.score,
                    })
                    .collect();
                (moved, Some(d.capture_us.saturating_sub(g_capture) as f64 / 1e3))
            }
        };
        frames.push(FrameDetections {
            seed,
            frame: d.frame,
            agent: agent.to_string(),
            detections,
            gt: d.gt.clone(),
        });
        sources.push(StreamedFrame {
            frame: d.frame,
            source,
            age_ms,
        });
    }
    Streamed { frames, sources }
}

/// `last`'s detections (in the ego frame at its frame, whose pose and
/// capture time come with it) moved on to `to_us` with the world-frame
/// velocity each object had since `prev`; still in `last`'s ego frame.
fn forecast(
    prev: Option<((&Isometry3<f64>, u64), &ReadyOutput)>,
    last: ((&Isometry3<f64>, u64), &ReadyOutput),
    to_us: u64,
) -> Vec<Detection> {
    let prev_pose = prev.map(|((pose, _), _)| wire::Pose::from_isometry(pose));
    let last_pose = wire::Pose::from_isometry(last.0.0);
    let prev_set = prev
        .zip(prev_pose.as_ref())
        .map(|(((_, capture_us), o), pose)| crate::motion::BoxSet {
            capture_us,
            pose,
            boxes: o.detections,
        });
    let last_set = crate::motion::BoxSet {
        capture_us: last.0.1,
        pose: &last_pose,
        boxes: last.1.detections,
    };
    crate::motion::extrapolate(prev_set.as_ref(), &last_set, to_us)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn car(x: f64) -> Box3 {
        Box3 {
            x,
            y: 0.0,
            z: 0.0,
            l: 4.0,
            w: 2.0,
            h: 1.5,
            yaw: 0.0,
        }
    }

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity())
    }

    /// Frames 0..n at 10 Hz, each due 100 ms after capture, with one car at
    /// ego-frame x = `car_x(f)` and the ego at world x = `ego_x(f)`.
    fn due_frames(n: u64, car_x: impl Fn(u64) -> f64, ego_x: impl Fn(u64) -> f64) -> Vec<DueFrame> {
        (0..n)
            .map(|f| DueFrame {
                frame: f,
                capture_us: f * 100_000,
                due_us: f * 100_000 + 100_000,
                gt: vec![car(car_x(f))],
                ego_to_world: at(ego_x(f)),
            })
            .collect()
    }

    #[test]
    fn each_frame_takes_the_newest_output_ready_by_its_due_time() {
        // Ego drives +x at 10 m/s, 10 Hz, frames due 100 ms after capture; one
        // parked car at world x = 20 (ego-frame x = 20 - ego x).
        let due = due_frames(6, |f| 20.0 - f as f64, |f| f as f64);
        let dets: Vec<Vec<Detection>> = (0..6)
            .map(|f| {
                vec![Detection {
                    bbox: car(20.0 - f as f64),
                    score: 0.9,
                }]
            })
            .collect();
        // Frame 0 ready at 250 ms (too late for frames 0 and 1, due at 100
        // and 200), frame 3 at 390 ms (before its own due time, 400), frame 4
        // at 600 ms (after its own due time, 500; exactly frame 5's).
        let outputs = [
            ReadyOutput {
                frame: 0,
                ready_us: 250_000,
                detections: &dets[0],
            },
            ReadyOutput {
                frame: 3,
                ready_us: 390_000,
                detections: &dets[3],
            },
            ReadyOutput {
                frame: 4,
                ready_us: 600_000,
                detections: &dets[4],
            },
        ];
        let s = stream(&due, &outputs, Motion::Still, 7, "ego");
        let src: Vec<Option<u64>> = s.sources.iter().map(|x| x.source).collect();
        assert_eq!(src, vec![None, None, Some(0), Some(3), Some(3), Some(4)]);
        assert_eq!(s.sources[2].age_ms, Some(200.0));
        assert_eq!(s.sources[4].age_ms, Some(100.0));
        // Frame 2 scores frame 0's box, moved by the ego's 2 m of driving: it
        // lands exactly on the parked car.
        assert!(s.frames[0].detections.is_empty());
        let b = &s.frames[2].detections[0].bbox;
        assert!((b.x - 18.0).abs() < 1e-12, "{b:?}");
        assert_eq!(s.frames[5].gt, vec![car(15.0)]);
        // A parked car and odometry: every frame with an output finds its car,
        // the two without miss it; AP50 = 4 of 6 objects found at precision 1.
        let e = perception::eval::score(&s.frames);
        assert_eq!((e.num_gt, e.num_detections), (6, 4));
        assert!(e.ap50 > 0.6 && e.ap50 < 0.7, "{}", e.ap50);
    }

    #[test]
    fn a_forecast_moves_each_object_on_with_its_velocity_between_ready_outputs() {
        // A parked ego at the origin, 10 Hz, frames due 100 ms after capture,
        // every output ready 150 ms after its capture (too late for its own
        // frame: each frame scores the previous one's output). One car drives
        // +x at 20 m/s: world x = 10 + 2 f.
        let due = due_frames(5, |f| 10.0 + 2.0 * f as f64, |_| 0.0);
        let dets: Vec<Vec<Detection>> = (0..5)
            .map(|f| {
                vec![Detection {
                    bbox: car(10.0 + 2.0 * f as f64),
                    // Frame 0's box, a miss wherever it stands in, ranks last.
                    score: if f == 0 { 0.5 } else { 0.9 },
                }]
            })
            .collect();
        let outputs: Vec<ReadyOutput> = (0..5)
            .map(|f| ReadyOutput {
                frame: f,
                ready_us: f * 100_000 + 150_000,
                detections: &dets[f as usize],
            })
            .collect();
        let still = stream(&due, &outputs, Motion::Still, 7, "ego");
        let ahead = stream(&due, &outputs, Motion::Forecast, 7, "ego");
        assert_eq!(still.sources, ahead.sources);
        let src: Vec<Option<u64>> = ahead.sources.iter().map(|x| x.source).collect();
        assert_eq!(src, vec![None, Some(0), Some(1), Some(2), Some(3)]);
        // Frame 2 scores frame 1's output (car at 12; the car is at 14 by now).
        // Still, it stays at 12 (IoU of two 4 m boxes 2 m apart: 1/3, a miss
        // at 0.5). Forecast from frames 0 -> 1 (20 m/s) over 100 ms: 14, a hit.
        let x = |s: &Streamed, f: usize| s.frames[f].detections[0].bbox.x;
        assert!((x(&still, 2) - 12.0).abs() < 1e-9);
        for f in 2..5 {
            assert!(
                (x(&ahead, f) - (10.0 + 2.0 * f as f64)).abs() < 1e-9,
                "frame {f}: {}",
                x(&ahead, f)
            );
        }
        // Frame 1 scores frame 0's output, with no earlier output to give a
        // velocity: unmoved (at 10, the car at 12: a miss either way).
        assert!((x(&still, 1) - 10.0).abs() < 1e-9 && (x(&ahead, 1) - 10.0).abs() < 1e-9);
        let (e_still, e_ahead) = (
            perception::eval::score(&still.frames),
            perception::eval::score(&ahead.frames),
        );
        // 5 cars; forecast finds 3 (frames 2-4) at precision 1 before its one
        // miss: AP50 3/5. Still finds none.
        assert_eq!(e_ahead.num_gt, 5);
        assert!(e_still.ap50 < 1e-9, "{}", e_still.ap50);
        assert!((e_ahead.ap50 - 0.6).abs() < 1e-6, "{}", e_ahead.ap50);
    }
}
