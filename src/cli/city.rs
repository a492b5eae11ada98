//! `stylecity city`: write the procedural demo city.

use std::path::PathBuf;

use serde_json::{json, Map};
use stylecity::city::{generate, CityConfig};

use super::{summary, Global};

#[derive(clap::Args)]
pub struct CityArgs {
    /// Folder to write city.gltf, city.bin and the atlas PNGs into (created if missing).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = CityConfig::default().seed)]
    seed: u64,
    /// City blocks, in a near-square grid.
    #[arg(long, default_value_t = CityConfig::default().blocks)]
    blocks: u32,
    /// Side of the façade and ground atlases in texels (power of two); props get half.
    #[arg(long, default_value_t = CityConfig::default().texture_size)]
    texture_size: u32,
}

pub fn run(global: &Global, args: &CityArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let cfg = CityConfig {
        seed: args.seed,
        blocks: args.blocks,
        texture_size: args.texture_size,
    };
    let r = generate(&cfg, &args.out)?;
    let mut m = Map::new();
    m.insert("gltf".into(), json!(r.gltf.display().to_string()));
    m.insert("triangles".into(), json!(r.triangles));
    m.insert("buildings".into(), json!(r.buildings));
    m.insert("trees".into(), json!(r.trees));
    m.insert("cars".into(), json!(r.cars));
    m.insert("textures".into(), json!(r.textures));
    m.insert("texels".into(), json!(r.texels));
    m.insert("bytes".into(), json!(r.bytes));
    m.insert(
        "seconds".into(),
        json!((started.elapsed().as_secs_f64() * 100.0).round() / 100.0),
    );
    summary(global, &m);
    Ok(())
}
