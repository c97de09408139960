//! Reading back a training log (`<out>.log.jsonl`, one JSON object per
//! line, appended by every invocation of `v2x train` on the same output):
//! the validation curve and the wall time of a run that was resumed any
//! number of times, for its model card.

use serde_json::Value;

/// What a log says about the run so far.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogHistory {
    /// (step, AP30, AP50, AP70) per validation point, in step order, one per step.
    pub validations: Vec<(u64, f64, f64, f64)>,
    /// Seconds of every invocation together (each invocation's last
    /// `elapsed_s`; work redone after a resume counts twice, as it cost).
    pub wall_s: f64,
    /// Invocations seen: each starts with an `invocation_start` line (logs
    /// written before those lines: a step that repeats or an `elapsed_s`
    /// that goes down starts one).
    pub invocations: usize,
}

/// The history of the steps up to `up_to` (the step a resumed run starts
/// from: later lines were written by an invocation that stopped before its
/// next checkpoint, and are redone). Lines that are not JSON objects are
/// skipped (a line torn by a kill).
pub fn history(text: &str, up_to: u64) -> LogHistory {
    let mut h = LogHistory::default();
    let mut last_step: Option<u64> = None;
    let mut last_elapsed = 0f64;
    let mut segment_elapsed = 0f64;
    let mut marked = false;
    let mut vals = std::collections::BTreeMap::new();
    for line in text.lines() {
        let Ok(Value::Object(o)) = serde_json::from_str::<Value>(line) else {
            continue;
        };
        let Some(step) = o.get("step").and_then(Value::as_u64) else {
            continue;
        };
        if o.get("invocation_start").and_then(Value::as_bool) == Some(true) {
            h.wall_s += segment_elapsed;
            segment_elapsed = 0.0;
            h.invocations += 1;
            marked = true;
            last_step = None;
            continue;
        }
        if let Some(ap50) = o.get("val_ap50").and_then(Value::as_f64) {
            if step <= up_to {
                let ap = |k: &str| o.get(k).and_then(Value::as_f64).unwrap_or(f64::NAN);
                vals.insert(step, (step, ap("val_ap30"), ap50, ap("val_ap70")));
            }
            continue;
        }
        if let Some(e) = o.get("elapsed_s").and_then(Value::as_f64) {
            let new = match last_step {
                // The first step line after a marker belongs to its invocation.
                None => !marked,
                Some(l) => step <= l || e < last_elapsed,
            };
            if new {
                h.wall_s += segment_elapsed;
                segment_elapsed = 0.0;
                h.invocations += 1;
            }
            marked = false;
            segment_elapsed = segment_elapsed.max(e);
            last_step = Some(step);
            last_elapsed = e;
        }
    }
    h.wall_s += segment_elapsed;
    h.validations = vals.into_values().collect();
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_run_keeps_its_curve_and_adds_its_wall_time() {
        // First invocation: steps 1-5, validation at 2 and 4, killed after
        // step 5 (checkpoint at 4); second resumes at 4 and ends at 8.
        let mut log = String::new();
        for s in 1..=5 {
            log += &format!("{{\"step\": {s}, \"loss\": 1.0, \"elapsed_s\": {}}}\n", s as f64 * 10.0);
            if s % 2 == 0 {
                log += &format!(
                    "{{\"step\": {s}, \"val_ap30\": 0.5, \"val_ap50\": {}, \"val_ap70\": 0.1}}\n",
                    s as f64 / 10.0
                );
            }
        }
        log += "{\"step\": 4, \"checkpoint\": \"x\"}\n{\"step\": 5, \"lo"; // torn last line
        log += "\n";
        let first = history(&log, 4);
        assert_eq!(first.validations.iter().map(|v| v.0).collect::<Vec<_>>(), vec![2, 4]);
        assert_eq!((first.wall_s, first.invocations), (50.0, 1));
        for s in 5..=8 {
            log += &format!(
                "{{\"step\": {s}, \"loss\": 1.0, \"elapsed_s\": {}}}\n",
                (s - 4) as f64 * 12.0
            );
            if s % 2 == 0 {
                log += &format!(
                    "{{\"step\": {s}, \"val_ap30\": 0.5, \"val_ap50\": {}, \"val_ap70\": 0.1}}\n",
                    s as f64 / 10.0
                );
            }
        }
        let all = history(&log, 8);
        assert_eq!(
            all.validations.iter().map(|v| v.0).collect::<Vec<_>>(),
            vec![2, 4, 6, 8]
        );
        assert!((all.validations[3].2 - 0.8).abs() < 1e-12);
        assert_eq!((all.wall_s, all.invocations), (50.0 + 48.0, 2));
        assert_eq!(history("", 10), LogHistory::default());
        // Killed right after the checkpoint at step 4 and resumed at 5: no
        // step repeats, but the clock restarts; with the start marker that
        // v2x train writes, an invocation without a step line counts too.
        let mut log = String::new();
        for s in 1..=4 {
            log += &format!("{{\"step\": {s}, \"loss\": 1.0, \"elapsed_s\": {}}}\n", s as f64 * 10.0);
        }
        for s in 5..=6 {
            log += &format!(
                "{{\"step\": {s}, \"loss\": 1.0, \"elapsed_s\": {}}}\n",
                (s - 4) as f64 * 5.0
            );
        }
        let h = history(&log, 6);
        assert_eq!((h.wall_s, h.invocations), (40.0 + 10.0, 2));
        let marked =
            format!("{{\"step\": 0, \"invocation_start\": true}}\n{log}{{\"step\": 6, \"invocation_start\": true}}\n");
        let h = history(&marked, 6);
        assert_eq!((h.wall_s, h.invocations), (50.0, 3));
    }
}
