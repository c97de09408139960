//! Late fusion of stale boxes with motion compensation (the idea of
//! DAIR-V2X's time-compensated late fusion): a partner's boxes captured
//! `dt` before the frame being fused are moved on by the velocity each
//! object had between the partner's last two box sets.
//!
//! Both sides' own motion is compensated by the poses: every box set is
//! placed in the world with the pose its sender had when it captured it,
//! so a parked car seen by a moving partner has no velocity, and the
//! detector then moves the extrapolated boxes into the ego's current frame
//! with the ego's current pose, as it does any partner's boxes.
//! Sans-IO: box sets and times in, boxes out.

use nalgebra::{Isometry3, Point3};
use perception::boxes::Detection;

/// The fastest an object is taken to move, m/s: a box of the newer set
/// farther than this times the sets' time apart from every box of the older
/// one is a new object, not a fast one.
pub const MAX_SPEED_MPS: f64 = 40.0;

/// What a detector's box centres wander from frame to frame on a still
/// object, metres; added to the matching gate so close sets still match.
pub const CENTRE_NOISE_M: f64 = 0.5;

/// At most this many boxes of each set are matched (the most confident;
/// a detector keeps far fewer), so a message claiming many boxes cannot
/// make matching quadratic in it.
pub const MAX_MATCHED: usize = 512;

/// The boxes one sender detected in one frame.
#[derive(Debug, Clone, Copy)]
pub struct BoxSet<'a> {
    /// When the sender captured the frame, microseconds of run time.
    pub capture_us: u64,
    /// The sender's pose then (agent -> world), as its message carried it.
    pub pose: &'a wire::Pose,
    /// The boxes, in the sender's frame.
    pub boxes: &'a [Detection],
}

impl BoxSet<'_> {
    /// Box centres in the world frame.
    fn world_centres(&self) -> Vec<Point3<f64>> {
        let to_world = self.pose.to_isometry();
        self.boxes
            .iter()
            .map(|d| to_world * Point3::new(d.bbox.x, d.bbox.y, d.bbox.z))
            .collect()
    }
}

/// `last`'s boxes as they would stand at `to_us`: each box matched to the
/// nearest unmatched box of `prev` (nearest pairs first, within the gate
/// of [`MAX_SPEED_MPS`]) moves on with the world-frame velocity between the
/// two; an unmatched box stays where it was. Returned in `last`'s agent
/// frame, so the caller places them with `last.pose` like any message's
/// boxes. Without an older set (or with sets not apart in time) the boxes
/// come back unchanged.
pub fn extrapolate(prev: Option<&BoxSet>, last: &BoxSet, to_us: u64) -> Vec<Detection> {
    let Some(prev) = prev.filter(|p| p.capture_us < last.capture_us) else {
        return last.boxes.to_vec();
    };
    let span_s = (last.capture_us - prev.capture_us) as f64 * 1e-6;
    let ahead_s = to_us.saturating_sub(last.capture_us) as f64 * 1e-6;
    let gate = MAX_SPEED_MPS * span_s + CENTRE_NOISE_M;
    let (now, before) = (last.world_centres(), prev.world_centres());
    let most_confident = |set: &BoxSet| -> Vec<bool> {
        let mut order: Vec<usize> = (0..set.boxes.len()).collect();
        order.sort_by(|&a, &b| set.boxes[b].score.total_cmp(&set.boxes[a].score).then(a.cmp(&b)));
        let mut keep = vec![false; set.boxes.len()];
        for &i in order.iter().take(MAX_MATCHED) {
            keep[i] = true;
        }
        keep
    };
    let (match_now, match_before) = (most_confident(last), most_confident(prev));
    // Every pair within the gate, nearest first; each box matches once.
    let mut pairs: Vec<(f64, usize, usize)> = now
        .iter()
        .enumerate()
        .filter(|&(i, _)| match_now[i])
        .flat_map(|(i, a)| {
            before
                .iter()
                .enumerate()
                .filter(|&(j, _)| match_before[j])
                .map(move |(j, b)| ((a.xy() - b.xy()).norm(), i, j))
        })
        .filter(|&(d, _, _)| d <= gate)
        .collect();
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    let mut shift = vec![nalgebra::Vector3::zeros(); now.len()];
    let (mut used_now, mut used_before) = (vec![false; now.len()], vec![false; before.len()]);
    for (_, i, j) in pairs {
        if used_now[i] || used_before[j] {
            continue;
        }
        (used_now[i], used_before[j]) = (true, true);
        let mut v = (now[i] - before[j]) / span_s;
        v.z = 0.0;
        shift[i] = v * ahead_s;
    }
    let to_agent: Isometry3<f64> = last.pose.to_isometry().inverse();
    last.boxes
        .iter()
        .zip(now.iter().zip(&shift))
        .map(|(d, (c, s))| {
            let moved = to_agent * (c + s);
            let mut e = *d;
            (e.bbox.x, e.bbox.y, e.bbox.z) = (moved.x, moved.y, moved.z);
            e
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::boxes::Box3;

    fn det(x: f64, y: f64) -> Detection {
        Detection {
            bbox: Box3 {
                x,
                y,
                z: 0.8,
                l: 4.5,
                w: 1.9,
                h: 1.6,
                yaw: 0.3,
            },
            score: 0.9,
        }
    }

    fn pose(x: f64, y: f64, yaw: f64) -> wire::Pose {
        wire::Pose::from_isometry(&Isometry3::new(
            nalgebra::Vector3::new(x, y, 0.0),
            nalgebra::Vector3::new(0.0, 0.0, yaw),
        ))
    }

    fn set<'a>(capture_us: u64, pose: &'a wire::Pose, boxes: &'a [Detection]) -> BoxSet<'a> {
        BoxSet {
            capture_us,
            pose,
            boxes,
        }
    }

    fn close(a: &Detection, x: f64, y: f64) -> bool {
        (a.bbox.x - x).abs() < 1e-9 && (a.bbox.y - y).abs() < 1e-9
    }

    #[test]
    fn a_moving_object_moves_on_with_its_velocity() {
        let p = pose(10.0, 0.0, 0.0);
        let (a, b) = ([det(5.0, 0.0)], [det(6.0, 0.0)]);
        let prev = set(0, &p, &a);
        let last = set(100_000, &p, &b);
        // 10 m/s for 200 ms more: 2 m further along x.
        let out = extrapolate(Some(&prev), &last, 300_000);
        assert!(close(&out[0], 8.0, 0.0), "{out:?}");
        assert_eq!((out[0].bbox.z, out[0].bbox.yaw, out[0].score), (0.8, 0.3, 0.9));
    }

    #[test]
    fn the_senders_own_motion_is_not_taken_for_the_objects() {
        // A parked car at world (15, 3); the sender drives 1 m along x and
        // turns by 0.1 rad between its frames.
        let (p0, p1) = (pose(10.0, 0.0, 0.0), pose(11.0, 0.0, 0.1));
        let in_frame = |p: &wire::Pose| {
            let c = p.to_isometry().inverse() * Point3::new(15.0, 3.0, 0.8);
            det(c.x, c.y)
        };
        let (a, b) = ([in_frame(&p0)], [in_frame(&p1)]);
        let prev = set(0, &p0, &a);
        let last = set(100_000, &p1, &b);
        let out = extrapolate(Some(&prev), &last, 400_000);
        assert!((out[0].bbox.x - b[0].bbox.x).abs() < 1e-9 && (out[0].bbox.y - b[0].bbox.y).abs() < 1e-9);
    }

    #[test]
    fn nearest_pairs_match_first_and_new_objects_stay() {
        let p = pose(0.0, 0.0, 0.0);
        // Two cars 6 m apart, both moving +1 m per 100 ms; a third appears
        // 30 m away (beyond the 4.5 m gate).
        let (a, b) = (
            [det(0.0, 0.0), det(6.0, 0.0)],
            [det(7.0, 0.0), det(1.0, 0.0), det(40.0, 0.0)],
        );
        let prev = set(0, &p, &a);
        let last = set(100_000, &p, &b);
        let out = extrapolate(Some(&prev), &last, 200_000);
        assert!(
            close(&out[0], 8.0, 0.0) && close(&out[1], 2.0, 0.0) && close(&out[2], 40.0, 0.0),
            "{out:?}"
        );
    }

    #[test]
    fn only_the_most_confident_boxes_are_matched() {
        let p = pose(0.0, 0.0, 0.0);
        // 600 boxes 10 m apart, each moving +1 m; the 88 least confident stay put.
        let scored = |dx: f64| -> Vec<Detection> {
            (0..600)
                .map(|i| Detection {
                    score: 1.0 - i as f64 / 1000.0,
                    ..det(i as f64 * 10.0 + dx, 0.0)
                })
                .collect()
        };
        let (a, b) = (scored(0.0), scored(1.0));
        let prev = set(0, &p, &a);
        let last = set(100_000, &p, &b);
        let out = extrapolate(Some(&prev), &last, 200_000);
        assert_eq!(out.len(), 600);
        let moved = out
            .iter()
            .zip(&b)
            .filter(|(o, b)| (o.bbox.x - b.bbox.x - 1.0).abs() < 1e-9)
            .count();
        assert_eq!(moved, MAX_MATCHED);
    }

    #[test]
    fn without_an_older_set_the_boxes_stay() {
        let p = pose(3.0, 4.0, 1.0);
        let b = [det(6.0, 2.0)];
        let last = set(100_000, &p, &b);
        let out = extrapolate(None, &last, 300_000);
        assert!(close(&out[0], 6.0, 2.0));
        let same_time = BoxSet { ..last };
        assert!(close(&extrapolate(Some(&same_time), &last, 300_000)[0], 6.0, 2.0));
    }
}
