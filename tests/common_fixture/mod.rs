//! Helpers shared by the tests that read the `pi05-tiny` golden fixture.

use std::path::PathBuf;

use candle_core::Tensor;

/// A file of `tests/fixtures/pi05-tiny`.
pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/pi05-tiny")
        .join(name)
}

/// Largest absolute element-wise difference of two tensors of the same shape.
pub fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}
