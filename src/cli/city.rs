//! `stylecity city`: write the procedural demo city, as glTF or as a 3D Tiles set.

use std::path::PathBuf;

use serde_json::{json, Map};
use stylecity::city::{generate, generate_tiles, CityConfig, TilesConfig};

use super::{summary, Global};

#[derive(clap::Args)]
pub struct CityArgs {
    /// Folder to write city.gltf, city.bin and the atlas PNGs into (created if missing); with
    /// --tiles, the tileset's own folder (replaced whole).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = CityConfig::default().seed)]
    seed: u64,
    /// City blocks, in a near-square grid.
    #[arg(long, default_value_t = CityConfig::default().blocks)]
    blocks: u32,
    /// Side of the façade and ground atlases in texels (power of two); props get half. With
    /// --tiles, the atlases the tile textures are baked from.
    #[arg(long, default_value_t = CityConfig::default().texture_size)]
    texture_size: u32,
    /// Write a 3D Tiles 1.1 set shaped like a photogrammetry export: a quadtree of GLB tiles,
    /// each with textures of its own, REPLACE-refined levels of detail.
    #[arg(long)]
    tiles: bool,
    /// Leaf tiles along each side of the city (power of two).
    #[arg(long, requires = "tiles", default_value_t = TilesConfig::default().tiles_per_side)]
    tiles_per_side: u32,
    /// Levels of detail with content, the leaves included.
    #[arg(long, requires = "tiles", default_value_t = TilesConfig::default().lod_levels)]
    lod_levels: u32,
    /// Side of every tile's base-colour and semantic textures, in texels.
    #[arg(long, requires = "tiles", default_value_t = TilesConfig::default().tile_texture_size)]
    tile_texture_size: u32,
    /// Georeference the set: LAT,LON[,HEIGHT] (degrees, metres) of the city's centre, written as
    /// an east-north-up root transform. Without it the set is in a plain local frame.
    #[arg(long, requires = "tiles", value_delimiter = ',')]
    origin: Option<Vec<f64>>,
}

pub fn run(global: &Global, args: &CityArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let cfg = CityConfig {
        seed: args.seed,
        blocks: args.blocks,
        texture_size: args.texture_size,
    };
    let mut m = Map::new();
    if args.tiles {
        let origin = match args.origin.as_deref() {
            None => None,
            Some(&[lat, lon]) => Some([lat, lon, 0.0]),
            Some(&[lat, lon, h]) => Some([lat, lon, h]),
            Some(other) => anyhow::bail!(
                "--origin takes LAT,LON or LAT,LON,HEIGHT, not {} numbers",
                other.len()
            ),
        };
        let tiles = TilesConfig {
            tiles_per_side: args.tiles_per_side,
            lod_levels: args.lod_levels,
            tile_texture_size: args.tile_texture_size,
            origin,
        };
        let r = generate_tiles(&cfg, &tiles, &args.out)?;
        m.insert("tileset".into(), json!(r.tileset.display().to_string()));
        m.insert("tiles".into(), json!(r.tiles));
        m.insert("levels".into(), json!(r.levels));
        m.insert("leaves".into(), json!(r.leaves));
        m.insert("triangles".into(), json!(r.triangles));
        m.insert("textures".into(), json!(r.textures));
        m.insert("texels".into(), json!(r.texels));
        m.insert("bytes".into(), json!(r.bytes));
    } else {
        let r = generate(&cfg, &args.out)?;
        m.insert("gltf".into(), json!(r.gltf.display().to_string()));
        m.insert("triangles".into(), json!(r.triangles));
        m.insert("buildings".into(), json!(r.buildings));
        m.insert("trees".into(), json!(r.trees));
        m.insert("cars".into(), json!(r.cars));
        m.insert("textures".into(), json!(r.textures));
        m.insert("texels".into(), json!(r.texels));
        m.insert("bytes".into(), json!(r.bytes));
    }
    m.insert(
        "seconds".into(),
        json!((started.elapsed().as_secs_f64() * 100.0).round() / 100.0),
    );
    summary(global, &m);
    Ok(())
}
