//! Field training samples/s and bake texels/s on this device, for the default configuration
//! (16 levels × 2 features, 2^19 table, 64-wide MLP with 2 hidden layers) and a small one.
//! `cargo bench --bench field` prints one `key=value` line per configuration, with the JAX peer's
//! samples/s for the same step (`benches/peers/field_step.py`) and the ratio.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::field::{AdamConfig, Batch, Evaluator, Field, FieldConfig, Trainer};
use stylecity::gpu::Context;

#[path = "common/peer.rs"]
mod peer;

fn run(
    ctx: &std::sync::Arc<Context>,
    name: &str,
    config: FieldConfig,
    steps: u32,
) -> anyhow::Result<()> {
    let batch = 16384usize;
    let field = Field::init(config.clone(), 1)?;
    let mut trainer = Trainer::new(ctx, &field, batch as u32, AdamConfig::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let region = vec![0u32; batch];
    let mut make = || {
        let uv: Vec<[f32; 2]> = (0..batch).map(|_| [rng.gen(), rng.gen()]).collect();
        let target: Vec<[f32; 3]> = uv.iter().map(|p| [p[0], p[1], 0.5]).collect();
        (uv, target)
    };
    let (uv, target) = make();
    let b = Batch {
        uv: &uv,
        region: &region,
        target: &target,
        ranges: &[],
    };
    // The first step includes the JIT compilation of the kernels on lavapipe.
    trainer.step(&b)?;
    let t = Instant::now();
    for _ in 0..steps {
        trainer.step(&b)?;
    }
    let train_s = t.elapsed().as_secs_f64();
    let loss = trainer.last_loss(batch)?;
    assert!(loss.is_finite());

    let samples_per_s = steps as f64 * batch as f64 / train_s;
    let peer_args = [
        format!("--name={name}"),
        format!("--levels={}", config.levels),
        format!("--features={}", config.features),
        format!("--log2-table={}", config.log2_table),
        format!("--base={}", config.base_resolution),
        format!("--finest={}", config.finest_resolution),
        format!("--width={}", config.width),
        format!("--hidden={}", config.hidden_layers),
        format!("--batch={batch}"),
        format!("--steps={}", steps.max(5)),
    ];
    let peer = peer::run("field_step.py", &peer_args);

    let trained = trainer.download()?;
    let texels = 512 * 512;
    let mut eval = Evaluator::new(ctx, &trained, texels as u32)?;
    let centres: Vec<[f32; 2]> = (0..texels)
        .map(|i| [(i % 512) as f32 / 512.0, (i / 512) as f32 / 512.0])
        .collect();
    let regions = vec![0; texels];
    eval.eval(&centres[..1024], &regions[..1024])?;
    let t = Instant::now();
    let rgb = eval.eval(&centres, &regions)?;
    let bake_s = t.elapsed().as_secs_f64();
    assert!(rgb.iter().flatten().all(|v| v.is_finite()));
    println!(
        "config={name} params={} batch={batch} steps={steps} train_samples_per_s={samples_per_s:.0} bake_texels_per_s={:.0} {}",
        trained.params.len(),
        texels as f64 / bake_s,
        peer::report(&peer, &[("config", name)], "train_samples_per_s", samples_per_s, true),
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let ctx = Context::new()?;
    run(
        &ctx,
        "small",
        FieldConfig {
            levels: 8,
            log2_table: 14,
            finest_resolution: 512,
            width: 16,
            hidden_layers: 1,
            ..FieldConfig::default()
        },
        10,
    )?;
    run(
        &ctx,
        "default",
        FieldConfig {
            finest_resolution: 512,
            ..FieldConfig::default()
        },
        3,
    )?;
    Ok(())
}
