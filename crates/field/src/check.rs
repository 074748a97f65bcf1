//! Finite differences for gradient checks (run in `f64`).
//!
//! [`derivative`] is the 4-point central stencil
//! `(-f(x+2h) + 8f(x+h) - 8f(x-h) + f(x-2h)) / 12h`, truncation error
//! O(h^4), with `h = 1e-5` (scaled by `|x|` when larger than 1). In f64
//! its round-off is about `1.5 · 1e-16 · |f| / h ≈ 2e-11 · |f|`; the step
//! is this small because the chain has kinks (ReLU, |·|) that a larger
//! stencil can straddle. [`rel_error`] is `|a - b| / max(|a|, |b|, floor)`.
//! The tests in this crate require `rel_error < 1e-6` with
//! `floor = 1e-4`: gradients of size 1e-4 and up agree to 1e-6 relative,
//! smaller ones (exact zeros included, whose numerical derivative is pure
//! round-off) to 1e-10 absolute, for losses of order 1.

/// Numerical derivative of `f` at `x` (4-point central stencil).
pub fn derivative(mut f: impl FnMut(f64) -> f64, x: f64) -> f64 {
    let h = 1e-5 * x.abs().max(1.0);
    (-f(x + 2.0 * h) + 8.0 * f(x + h) - 8.0 * f(x - h) + f(x - 2.0 * h)) / (12.0 * h)
}

/// `|a - b| / max(|a|, |b|, floor)`.
pub fn rel_error(a: f64, b: f64, floor: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(floor)
}

/// The floor of [`rel_error`]'s denominator in the gradient checks.
pub const FLOOR: f64 = 1e-4;

/// The tolerance the gradient checks use.
pub const TOLERANCE: f64 = 1e-6;
