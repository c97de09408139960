//! Which cells of a map confidence-selected sparse sharing keeps (the
//! Where2comm idea): the most confident ones. One ranking for the sender
//! (`agent::select`, which sends them) and for training
//! (`CoopDetector::forward` with `AgentInput::keep_fraction`, which zeroes
//! the rest), so a model is trained on exactly the maps it will receive.

/// How many of `cells` cells a share `fraction` keeps: ceil(fraction x
/// cells), at least one (the wire has no empty tensors), at most all.
pub fn cells_of_fraction(fraction: f64, cells: usize) -> usize {
    ((fraction * cells as f64).ceil() as usize).clamp(1, cells.max(1))
}

/// The `k` highest of `scores` as strictly increasing indices (at least one,
/// at most all); ties go to the lower index.
pub fn most_confident(scores: &[f32], k: usize) -> Vec<u32> {
    let mut order: Vec<u32> = (0..scores.len() as u32).collect();
    let k = k.clamp(1, scores.len().max(1));
    if k < order.len() {
        let by_score = |a: &u32, b: &u32| scores[*b as usize].total_cmp(&scores[*a as usize]).then(a.cmp(b));
        order.select_nth_unstable_by(k - 1, by_score);
        order.truncate(k);
    }
    order.sort_unstable();
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_most_confident_cells_in_index_order_ties_to_the_lower_index() {
        let s = [0.1, 0.9, 0.5, 0.9, 0.0, 0.5];
        assert_eq!(most_confident(&s, 2), vec![1, 3]);
        assert_eq!(most_confident(&s, 3), vec![1, 2, 3]);
        assert_eq!(most_confident(&s, 0), vec![1], "at least one");
        assert_eq!(most_confident(&s, 99).len(), 6);
        assert_eq!(
            (
                cells_of_fraction(0.25, 10),
                cells_of_fraction(1e-9, 10),
                cells_of_fraction(1.0, 10)
            ),
            (3, 1, 10)
        );
    }
}
