//! The project's one source of randomness: counter-based, so every draw is
//! a pure function of a key (the run's seed, what the draw is for, and one
//! to three counters) and no result depends on call order, thread count or
//! which stage draws it. The mixer is the SplitMix64 finaliser applied to
//! each key word in turn (a keyed hash, not a sequence). Every purpose has
//! its own [`Purpose`], so streams for different uses never share a key.
//!
//! The generator's purposes keep the numbers and domain word they always
//! had, so `recordings/room.mcap` regenerates byte for byte.

/// What a draw is for; part of every key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// The generator (`newton-scene`): where objects go...
    Layout = 1,
    /// ...the camera's path...
    Trajectory = 2,
    /// ...and the simulated sensor's depth noise, colour noise and
    /// exposure drift.
    DepthNoise = 3,
    ColorNoise = 4,
    Exposure = 5,
    /// Field training (`newton-field`): which training view a ray comes
    /// from...
    TrainView = 6,
    /// ...which pixel of it...
    TrainPixel = 7,
    /// ...the stratified jitter of its sample bins...
    Jitter = 8,
    /// ...parameter initialisation...
    Init = 9,
    /// ...and the jitter of the inverse-CDF draws that place a ray's fine
    /// samples from its proposal weights.
    Resample = 10,
    /// The trainer's seed of each model, from the run's seed and its id.
    ModelSeed = 11,
    /// The tracker's simulated odometry drift.
    Drift = 12,
    /// The trainer's pick of an older model to train beside the newest.
    Schedule = 13,
}

/// Mixed into the seed first: the word the generator always used
/// ("newtonSC").
const DOMAIN: u64 = 0x6E65_7774_6F6E_5343;

/// The SplitMix64 step: adds the golden gamma, then the finaliser (a
/// bijection on u64 with good avalanche).
#[inline(always)]
pub const fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// 64 random bits for the key (`seed`, `purpose`, `index`).
#[inline(always)]
pub fn bits<const N: usize>(seed: u64, purpose: Purpose, index: [u64; N]) -> u64 {
    let mut h = splitmix64(splitmix64(seed ^ DOMAIN) ^ purpose as u64);
    for word in index {
        h = splitmix64(h ^ word);
    }
    h
}

/// Uniform in [0, 1) from the top 53 of `bits`.
#[inline(always)]
pub fn unit(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Uniform in [0, 1) for the key.
#[inline(always)]
pub fn uniform<const N: usize>(seed: u64, purpose: Purpose, index: [u64; N]) -> f64 {
    unit(bits(seed, purpose, index))
}

/// Uniform integer in `0..n` for the key (0 for `n == 0`), by the
/// multiply-shift map (bias below 2^-32 for the sizes used here).
#[inline(always)]
pub fn below<const N: usize>(seed: u64, purpose: Purpose, index: [u64; N], n: u64) -> u64 {
    ((bits(seed, purpose, index) as u128 * n as u128) >> 64) as u64
}

/// Standard normal sample for the key (Box-Muller on two hashes derived
/// from it).
#[inline]
pub fn gaussian<const N: usize>(seed: u64, purpose: Purpose, index: [u64; N]) -> f64 {
    let h = bits(seed, purpose, index);
    let u1 = ((h >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64); // (0, 1]
    let u2 = unit(splitmix64(h ^ 0xA5A5_A5A5_5A5A_5A5A));
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A keyed sequence for code that consumes draws in a fixed program order
/// (the generator's scene builders): draw `i` is `bits(seed, purpose,
/// [stream, i])`.
#[derive(Debug, Clone)]
pub struct Stream {
    seed: u64,
    purpose: Purpose,
    stream: u64,
    counter: u64,
}

impl Stream {
    pub fn new(seed: u64, purpose: Purpose, stream: u64) -> Stream {
        Stream { seed, purpose, stream, counter: 0 }
    }

    pub fn next_u64(&mut self) -> u64 {
        let v = bits(self.seed, self.purpose, [self.stream, self.counter]);
        self.counter += 1;
        v
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * unit(self.next_u64())
    }

    /// Uniform index in 0..n (n > 0).
    pub fn index(&mut self, n: usize) -> usize {
        ((unit(self.next_u64()) * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// True with probability p.
    pub fn chance(&mut self, p: f64) -> bool {
        unit(self.next_u64()) < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_keyed() {
        let k = bits(1, Purpose::TrainPixel, [2, 3, 4]);
        assert_eq!(k, bits(1, Purpose::TrainPixel, [2, 3, 4]));
        assert_ne!(k, bits(1, Purpose::TrainPixel, [2, 3, 5]));
        assert_ne!(k, bits(1, Purpose::TrainView, [2, 3, 4]));
        assert_ne!(k, bits(2, Purpose::TrainPixel, [2, 3, 4]));
        assert_ne!(k, bits(1, Purpose::TrainPixel, [2, 3]));
        let a: Vec<u64> = (0..10).map(|i| bits(1, Purpose::Layout, [2, i])).collect();
        let b: Vec<u64> = (0..10).rev().map(|i| bits(1, Purpose::Layout, [2, i])).collect();
        assert_eq!(a, b.into_iter().rev().collect::<Vec<_>>());
    }

    #[test]
    fn the_generators_keys_are_the_ones_it_always_had() {
        // hash4(seed, purpose, a, b) of the generator before this crate.
        let old = |seed: u64, purpose: u64, a: u64, b: u64| {
            let h = splitmix64(seed ^ 0x6E65_7774_6F6E_5343);
            splitmix64(splitmix64(splitmix64(h ^ purpose) ^ a) ^ b)
        };
        assert_eq!(bits(7, Purpose::DepthNoise, [11, 13]), old(7, 3, 11, 13));
        assert_eq!(bits(0, Purpose::Exposure, [0, 1]), old(0, 5, 0, 1));
    }

    #[test]
    fn uniform_below_and_gaussian_have_their_moments() {
        let n = 200_000u64;
        let (mut mean, mut hist) = (0.0, [0usize; 10]);
        let (mut s, mut s2) = (0.0, 0.0);
        for i in 0..n {
            let u = uniform(7, Purpose::Jitter, [0, i, 0]);
            assert!((0.0..1.0).contains(&u));
            mean += u;
            hist[below(7, Purpose::TrainPixel, [0, i, 0], 10) as usize] += 1;
            let g = gaussian(7, Purpose::DepthNoise, [i, 3]);
            s += g;
            s2 += g * g;
        }
        assert!((mean / n as f64 - 0.5).abs() < 0.01);
        for h in hist {
            assert!((h as f64 - n as f64 / 10.0).abs() < 0.05 * n as f64 / 10.0, "{hist:?}");
        }
        let (m, var) = (s / n as f64, s2 / n as f64 - (s / n as f64).powi(2));
        assert!(m.abs() < 0.01 && (var - 1.0).abs() < 0.02, "mean {m}, var {var}");
        assert_eq!(below(1, Purpose::Init, [5], 0), 0);
    }
}
