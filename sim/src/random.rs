//! Deterministic randomness: a seeded generator for scene layout and stateless hashes for
//! per-pixel noise and procedural textures (so the result never depends on thread scheduling).

/// SplitMix64's finaliser: a well-mixed 64-bit hash of `x`.
pub fn mix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// A uniform value in `[0, 1)` from a hash.
pub fn unit_f32(hash: u64) -> f32 {
    (hash >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// A standard normal value from two hashes (Box–Muller).
pub fn normal_f32(a: u64, b: u64) -> f32 {
    let u1 = unit_f32(a).max(1e-7);
    let u2 = unit_f32(b);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// An approximately standard normal value from one hash: the Irwin–Hall sum of four 16-bit
/// uniforms, centred and scaled to unit variance (cheap enough for per-pixel sensor noise).
pub fn approx_normal_f32(hash: u64) -> f32 {
    let sum: u32 = (0..4).map(|i| ((hash >> (16 * i)) & 0xFFFF) as u32).sum();
    // Each uniform has variance 1/12: four have 1/3.
    (sum as f32 / 65536.0 - 2.0) * 3f32.sqrt()
}

/// A seeded SplitMix64 generator for scene layout.
#[derive(Clone, Debug)]
pub struct Rng {
    state: u64,
}

impl Rng {
    /// A generator whose stream is a function of `seed` alone.
    pub fn new(seed: u64) -> Rng {
        Rng {
            state: mix64(seed ^ 0x5EED_5EED_5EED_5EED),
        }
    }

    /// A generator for the sub-stream `stream` of `seed`, independent of how much any other
    /// stream drew.
    pub fn stream(seed: u64, stream: u64) -> Rng {
        Rng::new(mix64(seed) ^ mix64(stream.wrapping_mul(0xA24B_AED4_963E_E407)))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.state)
    }

    /// Uniform in `[low, high)`.
    pub fn range(&mut self, low: f32, high: f32) -> f32 {
        low + (high - low) * unit_f32(self.next_u64())
    }

    /// Uniform integer in `[low, high]`.
    pub fn int(&mut self, low: u32, high: u32) -> u32 {
        low + (self.next_u64() % u64::from(high - low + 1)) as u32
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f32) -> bool {
        unit_f32(self.next_u64()) < p
    }

    /// Normal with the given mean and standard deviation.
    pub fn normal(&mut self, mean: f32, sigma: f32) -> f32 {
        let (a, b) = (self.next_u64(), self.next_u64());
        mean + sigma * normal_f32(a, b)
    }

    /// One element of a non-empty slice.
    pub fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[(self.next_u64() % items.len() as u64) as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4).map(|_| Rng::stream(7, 1).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(Rng::stream(7, 1).next_u64(), Rng::stream(7, 2).next_u64());
        assert_ne!(Rng::stream(7, 1).next_u64(), Rng::stream(8, 1).next_u64());
    }

    #[test]
    fn approximate_normal_values_have_unit_spread() {
        let values: Vec<f32> = (0..20_000u64)
            .map(|i| approx_normal_f32(mix64(i)))
            .collect();
        let mean = values.iter().sum::<f32>() / values.len() as f32;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / values.len() as f32;
        assert!(mean.abs() < 0.05, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
    }

    #[test]
    fn normal_values_have_unit_spread() {
        let mut rng = Rng::new(3);
        let values: Vec<f32> = (0..20_000).map(|_| rng.normal(0.0, 1.0)).collect();
        let mean = values.iter().sum::<f32>() / values.len() as f32;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / values.len() as f32;
        assert!(mean.abs() < 0.05, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
    }
}
