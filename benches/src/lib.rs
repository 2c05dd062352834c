//! Criterion benchmarks live in `benches/`; this library holds what several of them share.

/// `len` deterministic pseudo-random values in `[-0.5, 0.5)` (xorshift32 from `seed`).
pub fn values(len: usize, seed: u32) -> Vec<f32> {
    let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 8) as f32 / (1 << 24) as f32 - 0.5
        })
        .collect()
}
