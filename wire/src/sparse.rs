//! A BEV map sent sparse: only selected cells travel, as two tensors, the
//! cells' flat indices (`bev_cells`, u32 `[k]`, strictly increasing) and
//! their values channel-major (`bev_features`, f32 `[C, k]`, so a codec's
//! per-channel scale is still one per map channel). The receiver scatters
//! them into a dense `[C, H, W]` map whose other cells are empty (zero).
//! Bytes on the wire before codecs: k x (4 + 4 C).

/// Why a sparse map cannot be scattered: the sender lied or the map does
/// not fit the receiver's grid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SparseError {
    #[error("{values} values for {cells} cells of {channels} channels")]
    Count {
        values: usize,
        cells: usize,
        channels: usize,
    },
    #[error("cell {cell} at position {at} is outside the {cells}-cell grid or not after the one before")]
    Cell { cell: u32, at: usize, cells: usize },
}

/// The values of `cells` (flat indices into `H x W`) of a dense
/// channel-major map `dense` ([C, H, W] flattened, `hw` = H x W), `[C, k]`.
pub fn gather(dense: &[f32], hw: usize, cells: &[u32]) -> Vec<f32> {
    let channels = dense.len().checked_div(hw).unwrap_or(0);
    let mut out = Vec::with_capacity(channels * cells.len());
    for c in 0..channels {
        let plane = &dense[c * hw..(c + 1) * hw];
        out.extend(cells.iter().map(|&i| plane[i as usize]));
    }
    out
}

/// Whether `values` ([channels, k]) at `cells` fit a `channels x hw` map:
/// as many values as channels x cells, every cell inside the grid and
/// after the one before (so no cell is written twice). What [`scatter`]
/// checks, for a receiver that wants to know before it fuses.
pub fn check(values: usize, cells: &[u32], channels: usize, hw: usize) -> Result<(), SparseError> {
    let k = cells.len();
    if channels.checked_mul(hw).is_none() || Some(values) != channels.checked_mul(k) {
        return Err(SparseError::Count {
            values,
            cells: k,
            channels,
        });
    }
    let mut previous: Option<u32> = None;
    for (at, &cell) in cells.iter().enumerate() {
        if cell as usize >= hw || previous.is_some_and(|p| cell <= p) {
            return Err(SparseError::Cell { cell, at, cells: hw });
        }
        previous = Some(cell);
    }
    Ok(())
}

/// The dense `[channels, hw]` map of a sparse one: `values` ([channels, k])
/// at `cells`, zero elsewhere, after [`check`] (nothing is allocated
/// before it passes).
pub fn scatter(values: &[f32], cells: &[u32], channels: usize, hw: usize) -> Result<Vec<f32>, SparseError> {
    check(values.len(), cells, channels, hw)?;
    let k = cells.len();
    let mut dense = vec![0.0f32; channels * hw];
    for c in 0..channels {
        let plane = &mut dense[c * hw..(c + 1) * hw];
        for (&cell, &v) in cells.iter().zip(&values[c * k..(c + 1) * k]) {
            plane[cell as usize] = v;
        }
    }
    Ok(dense)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scattered_map_equals_the_dense_one_on_the_selected_cells_and_is_zero_elsewhere() {
        // 3 channels on a 4 x 5 grid, every value distinct.
        let (channels, hw) = (3, 20);
        let dense: Vec<f32> = (0..channels * hw).map(|i| i as f32 + 0.5).collect();
        let cells = [0u32, 7, 8, 19];
        let values = gather(&dense, hw, &cells);
        assert_eq!(values.len(), channels * cells.len());
        assert_eq!(&values[..4], &[0.5, 7.5, 8.5, 19.5]);
        assert_eq!(&values[4..8], &[20.5, 27.5, 28.5, 39.5]);
        let back = scatter(&values, &cells, channels, hw).unwrap();
        for c in 0..channels {
            for i in 0..hw {
                let want = if cells.contains(&(i as u32)) {
                    dense[c * hw + i]
                } else {
                    0.0
                };
                assert_eq!(back[c * hw + i], want, "channel {c} cell {i}");
            }
        }
    }

    #[test]
    fn lies_about_cells_or_counts_are_refused() {
        let v = [1.0f32; 6];
        assert_eq!(
            scatter(&v, &[1, 2], 2, 20).unwrap_err(),
            SparseError::Count {
                values: 6,
                cells: 2,
                channels: 2
            }
        );
        assert!(matches!(
            scatter(&v, &[1, 20, 3], 2, 20),
            Err(SparseError::Cell { cell: 20, at: 1, .. })
        ));
        assert!(matches!(
            scatter(&v, &[4, 4, 5], 2, 20),
            Err(SparseError::Cell { cell: 4, at: 1, .. })
        ));
        assert!(matches!(
            scatter(&v, &[5, 4, 6], 2, 20),
            Err(SparseError::Cell { cell: 4, at: 1, .. })
        ));
        // A channel count that overflows is a count error, not an allocation.
        assert!(matches!(
            scatter(&v, &[1, 2, 3], usize::MAX, 20),
            Err(SparseError::Count { .. })
        ));
    }
}
