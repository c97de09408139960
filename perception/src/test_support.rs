//! Helpers the unit tests of several modules share.

use crate::boxes::Box3;
use candle_core::Tensor;

/// A 4 x 2 x 1.5 m car on the x axis at `x`, facing along it.
pub fn car_at(x: f64) -> Box3 {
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

/// The largest magnitude in a tensor.
pub fn max_abs(t: &Tensor) -> f32 {
    t.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

/// The largest absolute difference between two tensors of one shape.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    max_abs(&(a - b).unwrap())
}

/// The largest absolute difference relative to the reference's largest
/// magnitude (at least 1): a tolerance for sums of many products.
pub fn relative_diff(a: &Tensor, reference: &Tensor) -> f32 {
    max_abs_diff(a, reference) / max_abs(reference).max(1.0)
}
