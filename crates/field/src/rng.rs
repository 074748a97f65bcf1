//! Counter-based random numbers: every draw is a pure function of
//! `(seed, stream, a, b, c)`, so which thread computes it, and in which
//! order, cannot change it. The mixer is the SplitMix64 finaliser applied
//! to each key word in turn (a keyed hash, not a sequence).

/// What a draw is for; keeps the streams of different uses apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Which training view a ray comes from.
    View = 1,
    /// Which pixel of that view.
    Pixel = 2,
    /// Stratified jitter of a ray's sample bins.
    Jitter = 3,
    /// Parameter initialisation.
    Init = 4,
    /// Stratified jitter of the inverse-CDF draws that place a ray's fine
    /// samples from its proposal weights.
    Resample = 5,
}

/// The SplitMix64 output function (a bijection on u64 with good avalanche).
#[inline(always)]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// 64 random bits for the key `(seed, stream, a, b, c)`.
#[inline]
pub fn bits(seed: u64, stream: Stream, a: u64, b: u64, c: u64) -> u64 {
    let mut h = mix64(seed.wrapping_add(GOLDEN));
    h = mix64(h ^ (stream as u64).wrapping_mul(GOLDEN));
    h = mix64(h.wrapping_add(a).wrapping_mul(GOLDEN));
    h = mix64(h.wrapping_add(b).wrapping_mul(GOLDEN));
    mix64(h.wrapping_add(c).wrapping_mul(GOLDEN))
}

/// Uniform in [0, 1) with 53 bits.
#[inline]
pub fn uniform(seed: u64, stream: Stream, a: u64, b: u64, c: u64) -> f64 {
    (bits(seed, stream, a, b, c) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Uniform integer in `0..n` (`n > 0`; 0 for `n == 0`), by the
/// multiply-shift map (bias below 2^-32 for the sizes used here).
#[inline]
pub fn below(seed: u64, stream: Stream, a: u64, b: u64, c: u64, n: u64) -> u64 {
    ((bits(seed, stream, a, b, c) as u128 * n as u128) >> 64) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_keyed_and_roughly_uniform() {
        assert_eq!(bits(1, Stream::Pixel, 2, 3, 4), bits(1, Stream::Pixel, 2, 3, 4));
        assert_ne!(bits(1, Stream::Pixel, 2, 3, 4), bits(1, Stream::Pixel, 2, 3, 5));
        assert_ne!(bits(1, Stream::Pixel, 2, 3, 4), bits(1, Stream::View, 2, 3, 4));
        assert_ne!(bits(1, Stream::Pixel, 2, 3, 4), bits(2, Stream::Pixel, 2, 3, 4));
        let n = 100_000;
        let mut hist = [0usize; 10];
        let mut mean = 0.0;
        for i in 0..n {
            let u = uniform(7, Stream::Jitter, 0, i, 0);
            assert!((0.0..1.0).contains(&u));
            mean += u;
            hist[below(7, Stream::Pixel, 0, i, 0, 10) as usize] += 1;
        }
        assert!((mean / n as f64 - 0.5).abs() < 0.01);
        for h in hist {
            assert!((h as f64 - n as f64 / 10.0).abs() < 0.05 * n as f64 / 10.0, "{hist:?}");
        }
    }
}
