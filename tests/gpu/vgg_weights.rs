//! Seeded random VGG-19 weights, for the GPU tests (through `common`) and the benches.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::vgg::weights::{Conv3x3, Preprocess, VggWeights, VGG19_CONVS};

/// VGG-19-shaped weights, seeded random, scaled (He-like) so that activations stay O(1) through
/// the 13 convolutions. A unit affine (RGB, 0-1 scaled by 1) keeps finite differences on pixels
/// well-conditioned.
pub fn random_weights(seed: u64) -> VggWeights {
    let uniform = |seed: u64, n: usize, lo: f32, hi: f32| -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.gen_range(lo..hi)).collect()
    };
    let convs = VGG19_CONVS
        .iter()
        .enumerate()
        .map(|(i, &spec)| {
            let a = (6.0 / (spec.in_channels * 9) as f32).sqrt();
            let seed = seed + 2 * i as u64;
            Conv3x3 {
                spec,
                weight: uniform(seed, spec.out_channels * spec.in_channels * 9, -a, a),
                bias: uniform(seed + 1, spec.out_channels, -0.05, 0.1),
            }
        })
        .collect();
    VggWeights::new(convs, Preprocess::TorchvisionRgb).expect("VGG-19 shapes")
}
