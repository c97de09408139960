//! Which level-0 cells a sender of BEV features shares (`model.select =
//! "confidence"`, the Where2comm idea): its own occupancy confidence per
//! cell ranks them, and a fraction of the cells, a confidence threshold
//! (optionally on the Gaussian-smoothed map) or a byte budget per frame
//! decides how many go. Sans-IO: a confidence map in, sorted cell indices
//! out; `wire::sparse` lays them out.

use sim::scenario::channel::{CodecId, ResolvedLink};
use sim::scenario::{BudgetBytes, ModelConfig, Select};

/// How many cells to keep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// This share of the cells, (0, 1].
    Fraction(f64),
    /// Cells whose confidence (smoothed by a Gaussian of `sigma_cells`
    /// first, if given) is at least `at_least`.
    Threshold { at_least: f64, sigma_cells: Option<f64> },
    /// As many cells as fit this many bytes (indices and values at the
    /// selector's lossy stage, before the link's lossless ones).
    Bytes(u64),
    /// A byte budget per frame from the receiver's reports
    /// (`agent::budget::CellBudget`): [`CellSelector::sized`] gives each
    /// frame's selector; unsized, every cell goes.
    Auto,
}

/// A sender's cell selection on its link.
#[derive(Debug, Clone, PartialEq)]
pub struct CellSelector {
    pub rule: Rule,
    /// Bytes one value takes after the lossy stage (the link's, or the
    /// sender's own with `model.auto_codecs`; f32 4, f16 2, int8 1).
    value_bytes: u64,
    /// Fixed bytes of that stage per map (int8: one f32 scale per channel).
    scale_bytes_per_channel: u64,
}

impl CellSelector {
    /// The selector of a scenario's model on `link` (`None`: every cell goes, dense).
    pub fn of(model: &ModelConfig, link: &ResolvedLink) -> Option<CellSelector> {
        if model.select == Select::All {
            return None;
        }
        let rule = match (model.select_fraction, model.select_threshold, model.budget_bytes) {
            (Some(f), _, _) => Rule::Fraction(f),
            (_, Some(t), _) => Rule::Threshold {
                at_least: t,
                sigma_cells: model.select_smoothing_cells,
            },
            (_, _, Some(BudgetBytes::Bytes(b))) => Rule::Bytes(b),
            (_, _, Some(BudgetBytes::Auto(_))) => Rule::Auto,
            // Validation refuses the rest (no rule).
            _ => return None,
        };
        Some(CellSelector::at_stage(rule, link.codec.first()))
    }

    /// A selector sizing cells at the lossy stage `first` (a chain's first
    /// codec; `None` or a lossless one: f32 values).
    pub(crate) fn at_stage(rule: Rule, first: Option<&CodecId>) -> CellSelector {
        let (value_bytes, scale_bytes_per_channel) = match first {
            Some(CodecId::F16) => (2, 0),
            Some(CodecId::Int8) => (1, 4),
            _ => (4, 0),
        };
        CellSelector {
            rule,
            value_bytes,
            scale_bytes_per_channel,
        }
    }

    /// This selector's rule, sizing cells at the lossy stage `first` instead.
    pub fn at(&self, first: Option<&CodecId>) -> CellSelector {
        CellSelector::at_stage(self.rule, first)
    }

    /// This selector with a budget of `bytes` for this frame's cells.
    pub fn sized(&self, bytes: u64) -> CellSelector {
        CellSelector {
            rule: Rule::Bytes(bytes),
            ..self.clone()
        }
    }

    /// Bytes `cells` cells of `channels` channels take at the lossy stage:
    /// a 4-byte index and a value per channel each, plus the stage's scales.
    pub fn bytes(&self, cells: u64, channels: u64) -> u64 {
        cells * (4 + channels * self.value_bytes) + channels * self.scale_bytes_per_channel
    }

    /// Bytes the dense map (`channels` x `cells`) takes at the same stage.
    pub fn dense_bytes(&self, cells: u64, channels: u64) -> u64 {
        cells * channels * self.value_bytes + channels * self.scale_bytes_per_channel
    }

    /// The cells to send of an `h x w` map with `channels` channels whose
    /// per-cell confidence is `confidence` (row-major): strictly
    /// increasing flat indices, at least one (the wire has no empty
    /// tensors), highest confidence first when not all fit (ties: lower
    /// index first).
    pub fn cells(&self, confidence: &[f32], h: usize, w: usize, channels: u64) -> Vec<u32> {
        let n = confidence.len();
        let rank = perception::selection::most_confident;
        match self.rule {
            Rule::Fraction(f) => rank(confidence, perception::selection::cells_of_fraction(f, n)),
            Rule::Auto => rank(confidence, n),
            // A budget the dense map fits sends it whole (dense, no indices).
            Rule::Bytes(b) if self.dense_bytes(n as u64, channels) <= b => rank(confidence, n),
            Rule::Bytes(b) => {
                let fixed = channels * self.scale_bytes_per_channel;
                let per_cell = 4 + channels * self.value_bytes;
                rank(confidence, (b.saturating_sub(fixed) / per_cell) as usize)
            }
            Rule::Threshold { at_least, sigma_cells } => {
                let smoothed;
                let scores = match sigma_cells {
                    Some(sigma) => {
                        smoothed = gaussian_smooth(confidence, h, w, sigma);
                        &smoothed[..]
                    }
                    None => confidence,
                };
                let above: Vec<u32> = (0..n as u32)
                    .filter(|&i| scores[i as usize] as f64 >= at_least)
                    .collect();
                if above.is_empty() { rank(scores, 1) } else { above }
            }
        }
    }
}

/// `map` (`h x w`, row-major) convolved with a normalised Gaussian of
/// standard deviation `sigma` cells (kernel radius 3 sigma), separably,
/// zero beyond the edges.
pub fn gaussian_smooth(map: &[f32], h: usize, w: usize, sigma: f64) -> Vec<f32> {
    let radius = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-radius..=radius)
        .map(|d| (-(d * d) as f64 / (2.0 * sigma * sigma)).exp())
        .collect::<Vec<f64>>()
        .iter()
        .map(|&v| v as f32)
        .collect();
    let total: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|v| v / total).collect();
    let pass = |src: &[f32], along_rows: bool| -> Vec<f32> {
        let mut out = vec![0.0f32; src.len()];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let mut acc = 0.0;
                for (k, &g) in kernel.iter().enumerate() {
                    let d = k as isize - radius;
                    let (yy, xx) = if along_rows { (y, x + d) } else { (y + d, x) };
                    if (0..h as isize).contains(&yy) && (0..w as isize).contains(&xx) {
                        acc += g * src[yy as usize * w + xx as usize];
                    }
                }
                out[y as usize * w + x as usize] = acc;
            }
        }
        out
    };
    pass(&pass(map, true), false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn selector(rule: Rule, first_codec: Option<CodecId>) -> CellSelector {
        CellSelector::at_stage(rule, first_codec.as_ref())
    }

    /// A 4 x 5 confidence map: cell i has confidence i / 20, except cell 3
    /// (0.99) and cell 17 (0.0).
    fn map() -> Vec<f32> {
        let mut m: Vec<f32> = (0..20).map(|i| i as f32 / 20.0).collect();
        (m[3], m[17]) = (0.99, 0.0);
        m
    }

    #[test]
    fn a_fraction_keeps_the_most_confident_cells_in_index_order() {
        let s = selector(Rule::Fraction(0.2), None);
        // 20 cells x 0.2 = 4: cell 3 (0.99), then 19, 18, 16 (17 is 0).
        assert_eq!(s.cells(&map(), 4, 5, 8), vec![3, 16, 18, 19]);
        // A fraction that rounds to no cell still sends one.
        assert_eq!(selector(Rule::Fraction(0.001), None).cells(&map(), 4, 5, 8), vec![3]);
        assert_eq!(selector(Rule::Fraction(1.0), None).cells(&map(), 4, 5, 8).len(), 20);
    }

    #[test]
    fn ties_go_to_the_lower_index() {
        let flat = vec![0.5f32; 10];
        assert_eq!(selector(Rule::Fraction(0.3), None).cells(&flat, 2, 5, 1), vec![0, 1, 2]);
    }

    #[test]
    fn a_threshold_keeps_every_cell_at_or_above_it() {
        let s = selector(
            Rule::Threshold {
                at_least: 0.8,
                sigma_cells: None,
            },
            None,
        );
        assert_eq!(s.cells(&map(), 4, 5, 8), vec![3, 16, 18, 19]);
        let none = selector(
            Rule::Threshold {
                at_least: 1.0,
                sigma_cells: None,
            },
            None,
        );
        assert_eq!(none.cells(&map(), 4, 5, 8), vec![3], "nothing above: the best one");
    }

    #[test]
    fn a_byte_budget_buys_whole_cells_at_the_links_lossy_stage() {
        // 8 channels of f32: 4 + 32 = 36 bytes a cell; 150 bytes buy 4.
        let raw = selector(Rule::Bytes(150), None);
        assert_eq!(raw.cells(&map(), 4, 5, 8), vec![3, 16, 18, 19]);
        assert!(raw.bytes(4, 8) <= 150 && raw.bytes(5, 8) > 150);
        // int8: 4 + 8 = 12 bytes a cell after 32 bytes of scales; 150 bytes buy 9.
        let int8 = selector(Rule::Bytes(150), Some(CodecId::Int8));
        assert_eq!(int8.cells(&map(), 4, 5, 8).len(), 9);
        assert!(int8.bytes(9, 8) <= 150 && int8.bytes(10, 8) > 150);
        // A budget the dense map fits (20 x 32 B = 640 B) sends every cell,
        // though 640 B of sparse cells would be only 17 of them.
        assert_eq!(selector(Rule::Bytes(640), None).cells(&map(), 4, 5, 8).len(), 20);
        assert_eq!(selector(Rule::Bytes(639), None).cells(&map(), 4, 5, 8).len(), 17);
    }

    #[test]
    fn smoothing_spreads_a_peak_and_keeps_the_mass() {
        let mut m = vec![0.0f32; 81];
        m[40] = 1.0; // the centre of 9 x 9
        let s = gaussian_smooth(&m, 9, 9, 1.0);
        let total: f32 = s.iter().sum();
        assert!((total - 1.0).abs() < 1e-3, "{total}");
        assert!(s[40] > s[41] && s[41] > s[42] && (s[41] - s[39]).abs() < 1e-7 && (s[31] - s[41]).abs() < 1e-7);
        // A lone confident cell among weak ones falls below a threshold once smoothed.
        let t = selector(
            Rule::Threshold {
                at_least: 0.5,
                sigma_cells: Some(1.0),
            },
            None,
        );
        assert_eq!(t.cells(&m, 9, 9, 1), vec![40], "only the best cell, as nothing passes");
    }
}
