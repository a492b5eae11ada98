//! The perceptual loss (default configuration: content relu4_2, mean/std style at relu2_1,
//! relu3_1, relu4_1) on this device, unmasked (`eval`) and masked (`eval_masked`, half the image
//! masked out), at 64² and 128². `cargo bench --bench loss` prints one `key=value` line per size
//! and mode: ms per evaluation (forward, loss, backward to the image, readback), best of two.
//! Uses the real weights when cached, else VGG-shaped random ones (the speed is the same).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::gpu::Context;
use stylecity::loss::{LossConfig, PerceptualLoss};
use stylecity::vgg::weights::{Conv3x3, Preprocess, VggWeights, VGG19_CONVS};

fn random_weights(rng: &mut ChaCha8Rng) -> anyhow::Result<VggWeights> {
    let convs = VGG19_CONVS
        .iter()
        .map(|&spec| {
            let a = (6.0 / (spec.in_channels * 9) as f32).sqrt();
            Conv3x3 {
                spec,
                weight: (0..spec.out_channels * spec.in_channels * 9)
                    .map(|_| rng.gen_range(-a..a))
                    .collect(),
                bias: (0..spec.out_channels)
                    .map(|_| rng.gen_range(0.0..0.1))
                    .collect(),
            }
        })
        .collect();
    Ok(VggWeights::new(convs, Preprocess::CaffeBgr)?)
}

fn main() -> anyhow::Result<()> {
    let ctx = Context::new()?;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (weights, source) = match VggWeights::load_default() {
        Ok(w) => (w, "cache"),
        Err(_) => (random_weights(&mut rng)?, "random"),
    };
    for size in [64u32, 128] {
        let n = (size * size) as usize;
        let mut image = || -> Vec<f32> { (0..n * 3).map(|_| rng.gen_range(0.0..1.0)).collect() };
        let (z, content, style) = (image(), image(), image());
        // The upper half is sky: weight zero; a soft edge row of coverage 0.5.
        let mask: Vec<f32> = (0..n)
            .map(|p| match (p / size as usize) as u32 {
                y if y < size / 2 => 0.0,
                y if y == size / 2 => 0.5,
                _ => 1.0,
            })
            .collect();
        let mut loss = PerceptualLoss::new(&ctx, &weights, size, size, LossConfig::default())?;
        let st = loss.style_targets(&style, size, size)?;
        let ct = loss.content_targets(&content)?;
        for masked in [false, true] {
            let mut best = f64::INFINITY;
            let mut total = 0.0;
            // The first evaluation also JIT-compiles the loss kernels: not timed.
            for round in 0..3 {
                let t = Instant::now();
                let v = if masked {
                    loss.eval_masked(&z, &mask, &ct, &st)?
                } else {
                    loss.eval(&z, &ct, &st)?
                };
                if round > 0 {
                    best = best.min(t.elapsed().as_secs_f64());
                }
                anyhow::ensure!(v.grad.iter().all(|g| g.is_finite()), "non-finite gradient");
                total = v.total;
            }
            println!(
                "loss={} size={size} weights={source} ms_per_eval={:.1} total={total:.4e}",
                if masked { "masked" } else { "plain" },
                best * 1000.0,
            );
        }
    }
    Ok(())
}
