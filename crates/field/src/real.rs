//! The float type every kernel is generic over, so the same code runs in
//! `f32` (training, rendering) and `f64` (finite-difference gradient checks).

use std::fmt::Debug;
use std::iter::Sum;
use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub, SubAssign};

/// A real number type: `f32` or `f64`.
pub trait Real:
    Copy
    + Send
    + Sync
    + Debug
    + Default
    + PartialOrd
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + DivAssign
    + Sum
{
    const ZERO: Self;
    const ONE: Self;
    const HALF: Self;
    const TWO: Self;
    const PI: Self;

    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn from_usize(x: usize) -> Self {
        Self::from_f64(x as f64)
    }
    fn exp(self) -> Self;
    /// `e^x - 1`, accurate near 0.
    fn exp_m1(self) -> Self;
    fn ln(self) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    fn floor(self) -> Self;
    fn atan2(self, x: Self) -> Self;
    fn asin(self) -> Self;
    fn max(self, o: Self) -> Self;
    fn min(self, o: Self) -> Self;
    /// Fused `self * a + b` (one rounding). Only fast where the CPU has FMA
    /// and the caller was compiled for it; kernels use `madd`.
    fn mul_add(self, a: Self, b: Self) -> Self;
    fn is_finite(self) -> bool;
    /// `floor(self)` as an integer, saturating.
    fn floor_i64(self) -> i64;
    /// Truncation towards zero as `i32`, saturating (NaN gives 0).
    fn trunc_i32(self) -> i32;
    /// `floor(clamp(self, 0, hi))` as `i32` for `0 <= hi < 2^31` (NaN
    /// gives 0); written so it vectorises.
    fn floor_clamped_i32(self, hi: Self) -> i32;
    fn from_i32(i: i32) -> Self;
}

macro_rules! impl_real {
    ($t:ty) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const HALF: Self = 0.5;
            const TWO: Self = 2.0;
            const PI: Self = std::f64::consts::PI as $t;

            #[inline(always)]
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline(always)]
            fn exp_m1(self) -> Self {
                <$t>::exp_m1(self)
            }
            #[inline(always)]
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn floor(self) -> Self {
                <$t>::floor(self)
            }
            #[inline(always)]
            fn atan2(self, x: Self) -> Self {
                <$t>::atan2(self, x)
            }
            #[inline(always)]
            fn asin(self) -> Self {
                <$t>::asin(self)
            }
            #[inline(always)]
            fn max(self, o: Self) -> Self {
                <$t>::max(self, o)
            }
            #[inline(always)]
            fn min(self, o: Self) -> Self {
                <$t>::min(self, o)
            }
            #[inline(always)]
            fn mul_add(self, a: Self, b: Self) -> Self {
                <$t>::mul_add(self, a, b)
            }
            #[inline(always)]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
            #[inline(always)]
            fn trunc_i32(self) -> i32 {
                self as i32
            }
            #[inline(always)]
            fn floor_clamped_i32(self, hi: Self) -> i32 {
                // `max` returns the non-NaN operand, so `c` is finite and in
                // [0, hi]; truncation is the floor there.
                let c = self.max(0.0).min(hi);
                // SAFETY: `c` is finite and in [0, hi] with hi < 2^31.
                unsafe { c.to_int_unchecked::<i32>() }
            }
            #[inline(always)]
            fn from_i32(i: i32) -> Self {
                i as $t
            }
            #[inline(always)]
            fn floor_i64(self) -> i64 {
                // Truncate, then step down for negative non-integers: no
                // libm call (x86-64 without SSE4.1 has no floor
                // instruction). Saturates; NaN gives 0.
                let i = self as i64;
                if (i as $t) > self {
                    i - 1
                } else {
                    i
                }
            }
        }
    };
}

impl_real!(f32);
impl_real!(f64);

/// `a * b + c`, fused when `FMA` (the caller runs with the `fma` target
/// feature), else two roundings. Results differ in the last bits between
/// the two; each is deterministic.
#[inline(always)]
pub fn madd<T: Real, const FMA: bool>(a: T, b: T, c: T) -> T {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Whether this CPU has AVX2 and FMA (checked once; the answer is cached
/// by std).
#[inline]
pub fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `v` seen as `f32` values when `T` is `f32` (for the kernels written for
/// `f32`), else `None`. `V` is `T` or `[T; 3]`.
#[inline(always)]
pub(crate) fn as_f32<T: Real, V: Elem<T>>(v: &[V]) -> Option<&[V::F32]> {
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        // SAFETY: `T` is `f32`, so `V` and `V::F32` are the same type.
        Some(unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<V::F32>(), v.len()) })
    } else {
        None
    }
}

/// [`as_f32`] for a mutable slice.
#[inline(always)]
pub(crate) fn as_f32_mut<T: Real, V: Elem<T>>(v: &mut [V]) -> Option<&mut [V::F32]> {
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        // SAFETY: `T` is `f32`, so `V` and `V::F32` are the same type.
        Some(unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<V::F32>(), v.len()) })
    } else {
        None
    }
}

/// A slice element built from `T`: `T` itself or a point `[T; 3]`, with
/// its `f32` counterpart.
pub(crate) trait Elem<T> {
    type F32;
}
impl<T: Real> Elem<T> for T {
    type F32 = f32;
}
impl<T: Real> Elem<T> for [T; 3] {
    type F32 = [f32; 3];
}
