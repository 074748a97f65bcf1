//! Counter-based randomness: every random number is a pure function of a key
//! (seed, purpose, index, sub-index), so results never depend on call order
//! or thread count.

/// What a random number is for; part of every key so that streams for
/// different purposes never overlap.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    Layout = 1,
    Trajectory = 2,
    DepthNoise = 3,
    ColorNoise = 4,
    Exposure = 5,
}

/// The splitmix64 finaliser: a bijective 64-bit mixer.
#[inline]
pub const fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of the key (seed, purpose, a, b).
#[inline]
pub fn hash4(seed: u64, purpose: Purpose, a: u64, b: u64) -> u64 {
    let h = splitmix64(seed ^ 0x6E65_7774_6F6E_5343); // "newtonSC"
    let h = splitmix64(h ^ purpose as u64);
    let h = splitmix64(h ^ a);
    splitmix64(h ^ b)
}

/// Uniform in [0, 1) from 53 random bits.
#[inline]
pub fn unit_f64(x: u64) -> f64 {
    (x >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Standard normal sample for the key (seed, purpose, a, b) (Box-Muller on
/// two derived hashes).
#[inline]
pub fn gaussian(seed: u64, purpose: Purpose, a: u64, b: u64) -> f64 {
    let h = hash4(seed, purpose, a, b);
    let u1 = ((h >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64); // (0, 1]
    let u2 = unit_f64(splitmix64(h ^ 0xA5A5_A5A5_5A5A_5A5A));
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A keyed stream: draw `i` is `hash4(seed, purpose, stream, i)`. Used by the
/// scene builders, which consume draws in a fixed program order.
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
        let v = hash4(self.seed, self.purpose, self.stream, self.counter);
        self.counter += 1;
        v
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * unit_f64(self.next_u64())
    }

    /// Uniform index in 0..n (n > 0).
    pub fn index(&mut self, n: usize) -> usize {
        ((unit_f64(self.next_u64()) * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// True with probability p.
    pub fn chance(&mut self, p: f64) -> bool {
        unit_f64(self.next_u64()) < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_moments() {
        let n = 200_000u64;
        let (mut s, mut s2) = (0.0, 0.0);
        for i in 0..n {
            let g = gaussian(7, Purpose::DepthNoise, i, 3);
            s += g;
            s2 += g * g;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
    }

    #[test]
    fn keys_are_independent_of_order() {
        let a: Vec<u64> = (0..10).map(|i| hash4(1, Purpose::Layout, 2, i)).collect();
        let b: Vec<u64> = (0..10).rev().map(|i| hash4(1, Purpose::Layout, 2, i)).collect();
        assert_eq!(a, b.into_iter().rev().collect::<Vec<_>>());
        assert_ne!(hash4(1, Purpose::Layout, 2, 0), hash4(1, Purpose::Trajectory, 2, 0));
    }
}
