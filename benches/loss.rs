//! The perceptual loss (default configuration: content relu4_2, mean/std style at relu2_1,
//! relu3_1, relu4_1) on this device, unmasked (`eval` without a mask) and masked (half the image
//! masked out), at 64² and 128². `cargo bench --bench loss` prints one `key=value` line per size
//! and mode: ms per evaluation (forward, loss, backward to the image, readback), best of two.
//! Uses the real weights when cached, else VGG-shaped random ones (the speed is the same).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::loss::{LossConfig, PerceptualLoss};

mod common;

fn main() -> anyhow::Result<()> {
    let (ctx, weights, source) = common::setup()?;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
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
        let st = loss.style_targets(&style, size, size, None)?;
        let ct = loss.content_targets(&content)?;
        for masked in [false, true] {
            let mut best = f64::INFINITY;
            let mut total = 0.0;
            // The first evaluation also JIT-compiles the loss kernels: not timed.
            for round in 0..3 {
                let t = Instant::now();
                let v = loss.eval(&z, masked.then_some(mask.as_slice()), None, &ct, &st)?;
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
