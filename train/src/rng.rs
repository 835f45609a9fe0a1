//! Seeded randomness. The CPU device's `set_seed` errors in candle 0.11, so every random draw
//! (weights, sampler, views, τ, noise) comes from a ChaCha8 stream keyed by (seed, stream,
//! index): results depend on nothing else (not thread count, not prefetch depth).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Stream tags.
pub const PERMUTATION: u64 = 1;
/// Stream tag: the synthesized view of sampler item n (index n).
pub const VIEW: u64 = 2;
/// Stream tag: generative time and noise of a training step (index = step).
pub const NOISE: u64 = 3;
/// Stream tag: initial weights (index = the parameter's position in `PolicyConfig::param_shapes`).
pub const INIT: u64 = 4;
/// Stream tag: eval's sampling noise (index = bank frame index).
pub const EVAL: u64 = 5;
/// Stream tag: `eval --diagnose`'s pure-noise probes (index = bank frame index).
pub const DIAGNOSE: u64 = 6;
/// Stream tag: `--hole-augment`'s draws (index = batch · 2^20 + position in the batch).
pub const HOLES: u64 = 7;

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator for `(seed, stream, index)`.
pub fn rng_for(seed: u64, stream: u64, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix64(splitmix64(seed ^ splitmix64(stream)) ^ index))
}

/// A standard normal draw (Box–Muller; one of the pair is used).
pub fn normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `n` standard normal draws as f32.
pub fn normals(rng: &mut impl Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| normal(rng) as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_normal() {
        let a: Vec<u32> = (0..4).map(|_| rng_for(7, VIEW, 3).random()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(
            rng_for(7, VIEW, 3).random::<u64>(),
            rng_for(7, VIEW, 4).random::<u64>()
        );
        let mut r = rng_for(0, NOISE, 0);
        let x: Vec<f64> = (0..20_000).map(|_| normal(&mut r)).collect();
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / x.len() as f64;
        // Standard error of the mean is 1/√20000 ≈ 0.007.
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}
