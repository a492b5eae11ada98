//! The embedded default scene: a seeded procedural city block written as textured glTF 2.0.
//!
//! `generate` lays out a grid of city blocks (about 200 m across for the default four) between
//! two-lane roads with lane markings and zebra crossings, raised sidewalks with kerbs, street
//! trees, lamps, pedestrians and parked cars, buildings of varied footprints and heights (a shop
//! floor, windowed upper floors, flat roofs with rooftop plant), small parks, and a canal with
//! stone quays along the +z side. Y is up, units are metres, the city is centred on the origin.
//!
//! # Files
//! `DIR/city.gltf`, `DIR/city.bin`, and per atlas (`facade`, `ground`, `props`) a base-colour
//! PNG (RGB8) and a semantic PNG (`*_semantic.png`, 8-bit grey) with the same UV layout. Each
//! atlas is a grid of cells; every face maps into one cell only and each cell is surrounded by a
//! gutter holding copies of its edge texels, so bilinear filtering and mip levels do not bleed.
//! Walls, roads and paving repeat their cell in whole pieces (one quad per repeat) rather than
//! through texture wrapping, which an atlas cannot do.
//!
//! # Semantic classes
//! One class id per texel of the semantic PNGs:
//!
//! | id | class    | painted on                                                    |
//! |----|----------|---------------------------------------------------------------|
//! | 0  | sky      | nothing in the atlases (the background of rendered views)     |
//! | 1  | building | walls, sills, roofs, rooftop plant, doors                     |
//! | 2  | window   | window glass and frames, lit or not, shop windows             |
//! | 3  | road     | asphalt and markings, sidewalks, kerbs, courtyards, quays     |
//! | 4  | person   | pedestrians                                                   |
//! | 5  | plant    | trees (trunks and crowns), grass                              |
//! | 6  | car      | cars                                                          |
//! | 7  | water    | the canal                                                     |
//! | 8  | lights   | street lamps, illuminated shop signs                          |
//!
//! The glTF says where to find them: each material's `extras.stylecity_semantic.index` is the
//! texture index of its atlas's semantic image (sampled with a nearest-filter sampler), and
//! `asset.extras.stylecity_semantic_classes` maps class names to ids.
//!
//! # As 3D Tiles
//! [`generate_tiles`] writes the same city as a 3D Tiles 1.1 set shaped like a photogrammetry
//! export: a quadtree of GLB tiles, each with textures of its own (see `tileset.rs`).
//!
//! # Determinism
//! All randomness comes from one ChaCha8 generator seeded with `CityConfig::seed`, and the texture
//! noise is an integer hash, so the same configuration gives byte-identical files.

mod charts;
mod gltf;
mod layout;
mod mesh;
pub mod texture;
mod tileset;

use std::path::{Component, Path, PathBuf};

use crate::error::{Error, Result};
use texture::{Atlas, AtlasLayout};
pub use tileset::{generate_tiles, TilesConfig, TilesReport, TILESET_FILE};

pub use crate::labels::Class;

/// What to generate.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CityConfig {
    /// Everything random follows from this.
    pub seed: u64,
    /// City blocks, laid out in a near-square grid (unused grid places become parks).
    pub blocks: u32,
    /// Side of the façade and ground atlases in texels (a power of two); props get half.
    pub texture_size: u32,
}

impl Default for CityConfig {
    fn default() -> Self {
        CityConfig {
            seed: 1,
            blocks: 4,
            texture_size: 1024,
        }
    }
}

impl CityConfig {
    /// The most city blocks `--blocks` accepts.
    pub const MAX_BLOCKS: u32 = 64;

    /// Says what is wrong with a configuration, and what would work.
    pub fn validate(&self) -> Result<()> {
        if self.blocks == 0 || self.blocks > Self::MAX_BLOCKS {
            return Err(Error::InvalidInput(format!(
                "--blocks {} is out of range: use 1 to {}",
                self.blocks,
                Self::MAX_BLOCKS
            )));
        }
        if !self.texture_size.is_power_of_two() || !(128..=8192).contains(&self.texture_size) {
            return Err(Error::InvalidInput(format!(
                "--texture-size {} is not a power of two from 128 to 8192",
                self.texture_size
            )));
        }
        Ok(())
    }
}

/// What `generate` wrote.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct CityReport {
    /// The written `city.gltf`, the file to open as the scene.
    pub gltf: PathBuf,
    /// Every file written, the glTF last.
    pub files: Vec<PathBuf>,
    /// Triangles of the whole mesh.
    pub triangles: u64,
    /// Buildings placed.
    pub buildings: u32,
    /// Trees placed: along the streets, in the parks and on the promenade.
    pub trees: u32,
    /// Parked cars placed.
    pub cars: u32,
    /// Pedestrians placed.
    pub people: u32,
    /// Street lamps placed.
    pub lamps: u32,
    /// Base-colour textures (one per atlas) and their texels, as `tiles info` counts them.
    pub textures: u64,
    /// Texels of the base-colour atlases together.
    pub texels: u64,
    /// Semantic label PNGs written, one per atlas, each the size of its base-colour image.
    pub semantic_textures: u64,
    /// Total size of all files written.
    pub bytes: u64,
}

/// The cell layout of each atlas at `texture_size`, in material order.
pub fn atlas_layouts(texture_size: u32) -> Vec<AtlasLayout> {
    Atlas::ALL
        .iter()
        .map(|&a| AtlasLayout::new(a, texture_size))
        .collect()
}

/// `dir/name`, refusing any name that could point outside `dir`.
fn inside(dir: &Path, name: &str) -> Result<PathBuf> {
    let rel = Path::new(name);
    if rel.components().count() != 1
        || !matches!(rel.components().next(), Some(Component::Normal(_)))
    {
        return Err(Error::InvalidInput(format!(
            "{name} is not a plain file name inside {}",
            dir.display()
        )));
    }
    Ok(dir.join(rel))
}

/// Generates the city described by `cfg` into `out_dir` (created if missing), replacing any
/// earlier city there. Every file is written atomically; the glTF comes last, so a crash never
/// leaves a glTF pointing at missing files.
pub fn generate(cfg: &CityConfig, out_dir: &Path) -> Result<CityReport> {
    cfg.validate()?;
    if out_dir.exists() && !out_dir.is_dir() {
        return Err(Error::InvalidInput(format!(
            "{} exists and is not a folder: pass a folder for the city",
            out_dir.display()
        )));
    }
    std::fs::create_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
    let layouts = atlas_layouts(cfg.texture_size);
    let (builder, counts) = layout::build(cfg.seed, cfg.blocks, &layouts);
    let mut images = Vec::new();
    let mut semantic = Vec::new();
    let mut texels = 0u64;
    for l in &layouts {
        let (rgb, label) = l.paint(cfg.seed);
        images.push(gltf::png(&l.file, l.size, &rgb, png::ColorType::Rgb)?);
        semantic.push(gltf::png(
            &l.semantic_file,
            l.size,
            &label,
            png::ColorType::Grayscale,
        )?);
        texels += l.size as u64 * l.size as u64;
    }
    images.extend(semantic);
    let encoded = gltf::encode(cfg, &builder, &layouts, images)?;
    let mut files = Vec::new();
    let mut bytes = 0u64;
    let mut write = |name: &str, data: &[u8]| -> Result<()> {
        let path = inside(out_dir, name)?;
        crate::io::write_atomic(&path, |w| std::io::Write::write_all(w, data))?;
        bytes += data.len() as u64;
        files.push(path);
        Ok(())
    };
    for (name, data) in &encoded.images {
        write(name, data)?;
    }
    write(gltf::BIN_FILE, &encoded.bin)?;
    write(gltf::GLTF_FILE, &encoded.gltf)?;
    Ok(CityReport {
        gltf: inside(out_dir, gltf::GLTF_FILE)?,
        files,
        triangles: builder.triangles(),
        buildings: counts.buildings,
        trees: counts.trees,
        cars: counts.cars,
        people: counts.people,
        lamps: counts.lamps,
        textures: layouts.len() as u64,
        texels,
        semantic_textures: layouts.len() as u64,
        bytes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_names_cannot_leave_the_folder() {
        let dir = Path::new("out");
        assert_eq!(inside(dir, "city.gltf").unwrap(), dir.join("city.gltf"));
        for bad in [
            "../city.gltf",
            "/etc/city.gltf",
            "a/city.gltf",
            "..",
            ".",
            "",
        ] {
            assert!(inside(dir, bad).is_err(), "{bad}");
        }
    }
}
