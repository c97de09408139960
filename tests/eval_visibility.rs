//! `v2x eval`'s recall by LiDAR visibility and its `--crop-partners`
//! diagnostic, on real dair_like frames.

mod common;
use common::eval_dair;
use serde_json::Value;

fn strata_total(r: &Value, group: &str) -> u64 {
    r["recall_by_visibility"][group]
        .as_object()
        .unwrap()
        .values()
        .map(|s| s["num_gt"].as_u64().unwrap())
        .sum()
}

fn stratum(r: &Value, group: &str, key: &str) -> (u64, f64) {
    let s = &r["recall_by_visibility"][group][key];
    (s["num_gt"].as_u64().unwrap_or(0), s["recall50"].as_f64().unwrap_or(0.0))
}

#[test]
fn recall_strata_partition_the_gt_and_the_partner_crop_reaches_early_fusion() {
    let tmp = tempfile::tempdir().unwrap();
    let single = eval_dair(&tmp.path().join("single"), "single_lidar", "0..6", &[]);
    let early = eval_dair(&tmp.path().join("early"), "early", "0..6", &[]);
    let cropped = eval_dair(&tmp.path().join("cropped"), "early", "0..6", &["--crop-partners"]);
    assert_eq!(early["partners_cropped_to_own_grid"], false);
    assert_eq!(cropped["partners_cropped_to_own_grid"], true);
    let num_gt = early["ap"]["num_gt"].as_u64().unwrap();
    for r in [&single, &early, &cropped] {
        // Every scored box lands in exactly one stratum of each split.
        assert_eq!(strata_total(r, "by_source"), num_gt);
        assert_eq!(strata_total(r, "by_points"), num_gt);
        let seen_by_partner = stratum(r, "by_source", "both").0 + stratum(r, "by_source", "partners_only").0;
        assert_eq!(strata_total(r, "by_partner_grid"), seen_by_partner);
        assert!(r["recall_by_visibility"]["score_threshold"].as_f64().is_some());
    }
    // The ego's own detector cannot find what its LiDAR never hit.
    let (n, recall) = stratum(&single, "by_source", "partners_only");
    assert!(n > 0, "the RSU sees vehicles the ego does not");
    assert_eq!(recall, 0.0);
    // Early fusion finds most of them.
    assert!(stratum(&early, "by_source", "partners_only").1 > 0.5);
    assert!(stratum(&early, "by_partner_grid", "outside").0 > 0);
    // The crop reaches the detector: the RSU's points beyond its own grid are
    // gone, so the detections change. (What it costs depends on the frames:
    // on these six, with the recipe's early weights, nothing outside the RSU's
    // grid; on unseen worlds 101 and 202 a quarter of the recall there,
    // docs/results.md, "Who saw each box".)
    let frames = |dir: &str| common::json(&tmp.path().join(dir).join("detections.json"));
    let (full, crop) = (frames("early"), frames("cropped"));
    let (full, crop) = (full.as_array().unwrap(), crop.as_array().unwrap());
    assert_eq!(full.len(), crop.len());
    let field = |frames: &[Value], key: &str| frames.iter().map(|f| f[key].clone()).collect::<Vec<_>>();
    assert!(
        field(full, "gt") == field(crop, "gt"),
        "the crop leaves the ground truth alone"
    );
    let changed = full
        .iter()
        .zip(crop)
        .filter(|(a, b)| a["detections"] != b["detections"])
        .count();
    assert!(changed > 0, "the crop changed no frame's detections");
}
