//! How a sender spends its BEV map's byte budget when it picks the lossy
//! stage itself (`model.auto_codecs` with `model.budget_bytes = "auto"`;
//! sans-IO: a budget in, a form out).
//!
//! A form is a lossy stage (none: f32 values; f16; int8; the learned
//! codec's latent) and a number of cells. The rule: the form that carries
//! the most cells within the budget; of forms carrying equally many (every
//! cell: the map fits dense in several), the most precise (f32, f16, int8,
//! latent in that order). Cells come before precision because at a fixed
//! byte count a coarser value buys 2-4x the cells, and a cell not sent is
//! empty at the receiver while an int8 value is within max|x| / 254 of the
//! original. The latent carries the whole map or nothing (the learned codec
//! encodes dense maps; sparse latents are untrained), so it is chosen only
//! where it fits and no value form sends every cell.

use crate::select::{CellSelector, Rule};
use sim::scenario::channel::CodecId;

/// How the next map leaves.
#[derive(Debug, Clone, PartialEq)]
pub enum Plan {
    /// Values (dense, or the cells `selector` picks), through `lossy`
    /// at the sender (`None`: f32, as the model made them).
    Values {
        lossy: Option<CodecId>,
        selector: CellSelector,
    },
    /// The learned codec's latent of the whole map.
    Latent,
}

/// The forms a sender may choose from, most precise first.
#[derive(Debug, Clone, PartialEq)]
pub struct FormLadder {
    /// Value stages: `None` (f32) always, then f16 and int8 where allowed.
    values: Vec<Option<CodecId>>,
    /// Bytes of the whole map's latent, where the learned codec is allowed.
    latent_bytes: Option<u64>,
}

impl FormLadder {
    /// The ladder of the stages `allowed` (`model.auto_codecs`, in any
    /// order); `latent_bytes` is the latent's size when `allowed` names the
    /// autoencoder (ignored otherwise).
    pub fn new(allowed: &[CodecId], latent_bytes: Option<u64>) -> FormLadder {
        let mut values = vec![None];
        for stage in [CodecId::F16, CodecId::Int8] {
            if allowed.contains(&stage) {
                values.push(Some(stage));
            }
        }
        FormLadder {
            values,
            latent_bytes: latent_bytes.filter(|_| allowed.contains(&CodecId::Autoencoder)),
        }
    }

    /// The form for a budget of `budget` bytes for a map of `cells` cells
    /// of `channels` channels (at least one cell always goes).
    pub fn plan(&self, budget: u64, cells: u64, channels: u64) -> Plan {
        let at = |lossy: Option<CodecId>| CellSelector::at_stage(Rule::Bytes(budget), lossy.as_ref());
        // Cells the budget buys in a form (0: not even one).
        let fits = |lossy: Option<CodecId>| -> u64 {
            let s = at(lossy);
            if s.dense_bytes(cells, channels) <= budget {
                return cells;
            }
            let per_cell = s.bytes(1, channels) - s.bytes(0, channels);
            (budget.saturating_sub(s.bytes(0, channels)) / per_cell).min(cells)
        };
        // Strictly more cells displaces a form: equals keep the more precise one.
        let mut best = (self.values[0], fits(self.values[0]));
        for &lossy in &self.values[1..] {
            let n = fits(lossy);
            if n > best.1 {
                best = (lossy, n);
            }
        }
        if best.1 < cells && self.latent_bytes.is_some_and(|b| b <= budget) {
            return Plan::Latent;
        }
        if best.1 == 0 {
            // Not one cell fits any form: the sender still sends its most
            // confident cell, in the form where it costs least.
            let cheapest = self
                .values
                .iter()
                .copied()
                .min_by_key(|&lossy| at(lossy).bytes(1, channels));
            best.0 = cheapest.unwrap_or(None);
        }
        Plan::Values {
            lossy: best.0,
            selector: at(best.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small map: 8 channels x 100 cells. Dense it takes 3200 B at f32,
    /// 1600 B at f16, 832 B at int8 (800 + 8 f32 scales); a sparse cell
    /// costs 36 / 20 / 12 B (its index and values; int8 adds 32 B of
    /// scales per map).
    const CELLS: u64 = 100;
    const CHANNELS: u64 = 8;

    fn lossy_and_cells(p: &Plan, budget: u64) -> (Option<CodecId>, u64) {
        match p {
            Plan::Values { lossy, selector } => {
                let confidence: Vec<f32> = (0..CELLS).map(|i| i as f32 / CELLS as f32).collect();
                let picked = selector.cells(&confidence, 10, 10, CHANNELS).len() as u64;
                assert!(
                    picked == CELLS || selector.bytes(picked, CHANNELS) <= budget.max(selector.bytes(1, CHANNELS)),
                    "{picked} cells overspend {budget}"
                );
                (*lossy, picked)
            }
            Plan::Latent => (Some(CodecId::Autoencoder), CELLS),
        }
    }

    #[test]
    fn the_most_cells_win_and_equals_go_to_the_more_precise_stage() {
        let ladder = FormLadder::new(&[CodecId::Int8, CodecId::F16], None);
        let at = |b: u64| lossy_and_cells(&ladder.plan(b, CELLS, CHANNELS), b);
        // The dense f32 map fits: nothing is lost.
        assert_eq!(at(3200), (None, CELLS));
        // f32 no longer fits dense, f16 does: every cell at half precision.
        assert_eq!(at(3199), (Some(CodecId::F16), CELLS));
        assert_eq!(at(1600), (Some(CodecId::F16), CELLS));
        // Below the dense f16 map the dense int8 map still carries every cell.
        assert_eq!(at(1599), (Some(CodecId::Int8), CELLS));
        assert_eq!(at(832), (Some(CodecId::Int8), CELLS));
        // Below that, int8 cells (12 B each after 32 B of scales) outnumber
        // f16 (20 B) and f32 (36 B) ones: 800 B buy 64, 40, 22.
        assert_eq!(at(800), (Some(CodecId::Int8), 64));
        // A budget below one cell in every form still sends the most
        // confident one, where it costs least: f16 (20 B; int8 44 B with
        // its scales, f32 36 B).
        assert_eq!(at(10), (Some(CodecId::F16), 1));
        // One f16 cell fits 21 B where neither f32 (36 B) nor int8 (44 B) does.
        assert_eq!(at(21), (Some(CodecId::F16), 1));
    }

    #[test]
    fn without_allowed_stages_the_ladder_is_plain_selection() {
        let ladder = FormLadder::new(&[], Some(100));
        for budget in [10, 800, 3199, 3200, 10_000] {
            let plan = ladder.plan(budget, CELLS, CHANNELS);
            let want = CellSelector::at_stage(Rule::Bytes(budget), None);
            assert_eq!(
                plan,
                Plan::Values {
                    lossy: None,
                    selector: want
                },
                "{budget}: the latent is not allowed"
            );
        }
    }

    #[test]
    fn the_latent_goes_where_it_fits_and_no_value_form_sends_every_cell() {
        // A latent of 1/32 of the f32 map (8 channels -> 1/4 channel: here 100 B).
        let ladder = FormLadder::new(&[CodecId::Int8, CodecId::Autoencoder], Some(100));
        let at = |b: u64| lossy_and_cells(&ladder.plan(b, CELLS, CHANNELS), b);
        assert_eq!(at(832), (Some(CodecId::Int8), CELLS), "dense int8 beats the latent");
        assert_eq!(at(831), (Some(CodecId::Autoencoder), CELLS));
        assert_eq!(at(100), (Some(CodecId::Autoencoder), CELLS));
        // Below the latent: int8 cells ((99 - 32) / 12 = 5).
        assert_eq!(at(99), (Some(CodecId::Int8), 5));
    }
}
