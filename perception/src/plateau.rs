//! Whether a training run reached its plateau: the validation AP50 gained
//! less than `min_gain` over the last `window` of the steps (the trust
//! issue's rule: 0.005 over the last fifth), read off the validation curve.

/// The rule.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlateauRule {
    /// The trailing share of the steps the gain is measured over.
    pub window: f64,
    /// Largest AP50 gain over the window that still counts as a plateau.
    pub min_gain: f64,
}

impl Default for PlateauRule {
    fn default() -> Self {
        PlateauRule {
            window: 0.2,
            min_gain: 0.005,
        }
    }
}

/// What the curve says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plateau {
    /// The validation point the window starts at (the last one at or
    /// before `(1 - window) * steps`) and the final one.
    pub from_step: u64,
    pub to_step: u64,
    /// AP50 at `to_step` minus AP50 at `from_step` (negative: it fell).
    pub gain: f64,
    pub reached: bool,
}

impl PlateauRule {
    /// Judges `curve` ((step, AP50) in step order, the last point the end
    /// of training) of a run of `steps`. `None` when the curve has no point
    /// at or before the window's start (too few validation points to tell).
    pub fn judge(&self, curve: &[(u64, f64)], steps: u64) -> Option<Plateau> {
        let &(to_step, last) = curve.last()?;
        let start = ((1.0 - self.window) * steps as f64).floor() as u64;
        let &(from_step, first) = curve.iter().rev().find(|(s, _)| *s <= start && *s < to_step)?;
        let gain = last - first;
        Some(Plateau {
            from_step,
            to_step,
            gain,
            reached: gain < self.min_gain,
        })
    }
}

impl Plateau {
    /// One line for a model card.
    pub fn sentence(&self, rule: &PlateauRule) -> String {
        if self.reached {
            format!(
                "reached: validation AP50 changed by {:+.4} between steps {} and {} (the last {:.0}% of the steps; a plateau is a gain below {})",
                self.gain,
                self.from_step,
                self.to_step,
                rule.window * 100.0,
                rule.min_gain
            )
        } else {
            format!(
                "NOT reached: validation AP50 still rose by {:+.4} between steps {} and {} (the last {:.0}% of the steps; a plateau is a gain below {})",
                self.gain,
                self.from_step,
                self.to_step,
                rule.window * 100.0,
                rule.min_gain
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flat_tail_is_a_plateau_a_rising_one_is_not() {
        let rule = PlateauRule::default();
        // Validation every 10% of 1000 steps.
        let rising: Vec<(u64, f64)> = (1..=10).map(|k| (k * 100, 0.5 + 0.01 * k as f64)).collect();
        let p = rule.judge(&rising, 1000).unwrap();
        assert_eq!((p.from_step, p.to_step), (800, 1000));
        assert!((p.gain - 0.02).abs() < 1e-12 && !p.reached);
        assert!(p.sentence(&rule).starts_with("NOT reached"), "{}", p.sentence(&rule));
        let mut flat = rising.clone();
        flat[9].1 = flat[7].1 + 0.004;
        let p = rule.judge(&flat, 1000).unwrap();
        assert!(p.reached && (p.gain - 0.004).abs() < 1e-12);
        // A fall counts as no gain.
        flat[9].1 = flat[7].1 - 0.03;
        assert!(rule.judge(&flat, 1000).unwrap().reached);
        // Points off the grid: the window starts at the last point at or before 80%.
        let sparse = [(300, 0.6), (700, 0.7), (1000, 0.704)];
        let p = rule.judge(&sparse, 1000).unwrap();
        assert_eq!(p.from_step, 700);
        assert!(p.reached);
        // Only the final point: nothing to judge.
        assert_eq!(rule.judge(&[(1000, 0.7)], 1000), None);
        assert_eq!(rule.judge(&[], 1000), None);
    }
}
