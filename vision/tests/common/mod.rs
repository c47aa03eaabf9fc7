//! Tensor comparisons shared by the vision integration tests.

use candle_core::Tensor;

/// Largest `|t|` over all of `t`.
pub fn largest_magnitude(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Largest `|a - b|` over all elements.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    largest_magnitude(&(a - b).unwrap())
}
