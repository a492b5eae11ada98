//! Procedural city generation time: `cargo bench --bench city`.
//!
//! Generates the default city and a larger one (16 blocks, 2048² atlases) into a temporary
//! folder, three times each, and prints the fastest run with the scene's size.

use std::time::Instant;

use stylecity::city::{generate, CityConfig};

fn main() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let configs = [
        CityConfig::default(),
        CityConfig {
            blocks: 16,
            texture_size: 2048,
            ..CityConfig::default()
        },
    ];
    for cfg in configs {
        let mut best = f64::INFINITY;
        let mut report = None;
        for _ in 0..3 {
            let t = Instant::now();
            report = Some(generate(&cfg, dir.path())?);
            best = best.min(t.elapsed().as_secs_f64());
        }
        let r = report.expect("three runs");
        println!(
            "bench=city blocks={} texture_size={} seconds={best:.3} triangles={} buildings={} texels={} bytes={}",
            cfg.blocks, cfg.texture_size, r.triangles, r.buildings, r.texels, r.bytes
        );
    }
    Ok(())
}
