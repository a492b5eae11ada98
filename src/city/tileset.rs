//! The city as a 3D Tiles 1.1 set shaped like a photogrammetry export (`stylecity city --tiles`).
//!
//! # Shape
//! The city's ground rectangle is cut into `tiles_per_side`² leaf tiles; each coarser level
//! merges 2×2 tiles into one, for `lod_levels` levels in all, REPLACE-refined. When the coarsest
//! level has more than one tile, a root without content holds them. Every tile with content is
//! one GLB holding one mesh with one material and textures of its own: a JPEG base colour and a
//! same-UV PNG of class ids (`extras.stylecity_semantic`, as in the glTF city), both
//! `tile_texture_size`² and baked from the city's atlases by [`super::charts`]. Each tile's faces
//! are clipped to its footprint, so tiles do not overlap. Coarser tiles cover four times the
//! area in the same texture size (half the texel density) and leave out the props (cars,
//! people, lamps, trees) no taller than their geometric error, which halves per level (a tile's
//! side over 16). Bounding volumes are `box`es around a tile's content and its children's.
//!
//! # Files
//! `DIR/tileset.json` and `DIR/tiles/LEVEL/COL_ROW.glb` (LEVEL from the root; COL counts along
//! +x, ROW along +z of the city). Tile frames are Z-up metres: east = city +x, north = city −z,
//! up = city +y, which is what the glTF Y-up → 3D Tiles Z-up turn makes of the GLBs' city
//! coordinates. With an origin, the root `transform` places that frame east-north-up at a WGS84
//! latitude and longitude, as georeferenced sets do; without one the frame is the world.
//!
//! # Writing
//! Tiles are written one at a time, children before their parent, so memory holds one tile
//! texture and the city's atlases, never the whole city's textures. Everything goes into a
//! temporary folder beside `DIR` that replaces `DIR` when complete.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use super::charts::{bake_tile, Footprint, SourceAtlas, TileMesh, TileTexture};
use super::{atlas_layouts, layout, CityConfig, Class};
use crate::error::{Error, Result};
use stylecity_tiles::paths;

/// File name of the tileset document in the output folder.
pub const TILESET_FILE: &str = "tileset.json";

/// How to cut the city into tiles.
#[derive(Clone, Debug, PartialEq)]
pub struct TilesConfig {
    /// Leaf tiles along each side of the city (a power of two).
    pub tiles_per_side: u32,
    /// Levels of detail with content, the leaves included.
    pub lod_levels: u32,
    /// Side of every tile's textures in texels.
    pub tile_texture_size: u32,
    /// WGS84 latitude and longitude in degrees and height in metres of the city's origin, for
    /// an east-north-up root transform; `None` leaves the tileset in a plain local frame.
    pub origin: Option<[f64; 3]>,
}

impl Default for TilesConfig {
    fn default() -> Self {
        TilesConfig {
            tiles_per_side: 8,
            lod_levels: 2,
            tile_texture_size: 512,
            origin: None,
        }
    }
}

impl TilesConfig {
    /// The most leaf tiles per side `--tiles-per-side` accepts (256² leaves).
    pub const MAX_TILES_PER_SIDE: u32 = 256;

    /// Says what is wrong with a configuration, and what would work.
    pub fn validate(&self) -> Result<()> {
        let n = self.tiles_per_side;
        if !n.is_power_of_two() || n > Self::MAX_TILES_PER_SIDE {
            return Err(Error::InvalidInput(format!(
                "--tiles-per-side {n} is not a power of two from 1 to {}",
                Self::MAX_TILES_PER_SIDE
            )));
        }
        let most = n.ilog2() + 1;
        if self.lod_levels == 0 || self.lod_levels > most {
            return Err(Error::InvalidInput(format!(
                "--lod-levels {} is out of range: with --tiles-per-side {n} use 1 to {most}",
                self.lod_levels
            )));
        }
        if !(32..=8192).contains(&self.tile_texture_size) {
            return Err(Error::InvalidInput(format!(
                "--tile-texture-size {} is out of range: use 32 to 8192",
                self.tile_texture_size
            )));
        }
        if let Some([lat, lon, h]) = self.origin {
            if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) || !h.is_finite()
            {
                return Err(Error::InvalidInput(format!(
                    "--origin {lat},{lon},{h} is not a latitude in -90..90 and a longitude in \
                     -180..180 (degrees) with a height in metres"
                )));
            }
        }
        Ok(())
    }
}

/// What `generate_tiles` wrote.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct TilesReport {
    /// The written `tileset.json`, the file to open as the scene.
    pub tileset: PathBuf,
    /// Tiles in the tree, the content-less root included, and the tree's depth.
    pub tiles: u64,
    /// Depth of the tree: the levels with content, plus one for a content-less root.
    pub levels: u32,
    /// Tiles without children.
    pub leaves: u64,
    /// Base-colour textures (one per content tile) and their texels, as `tiles info` counts
    /// them; every tile also has a semantic texture of the same size.
    pub textures: u64,
    /// Texels of the base-colour textures together.
    pub texels: u64,
    /// Triangles over the content of every tile, all levels included.
    pub triangles: u64,
    /// Total size of the files written.
    pub bytes: u64,
}

/// An axis-aligned box in the tile frame (Z up).
#[derive(Clone, Copy)]
struct Bounds {
    lo: [f64; 3],
    hi: [f64; 3],
}

impl Bounds {
    const EMPTY: Bounds = Bounds {
        lo: [f64::INFINITY; 3],
        hi: [f64::NEG_INFINITY; 3],
    };

    fn add_city_point(&mut self, p: [f32; 3]) {
        let q = [p[0] as f64, -p[2] as f64, p[1] as f64];
        self.union(&Bounds { lo: q, hi: q });
    }

    fn union(&mut self, o: &Bounds) {
        for d in 0..3 {
            self.lo[d] = self.lo[d].min(o.lo[d]);
            self.hi[d] = self.hi[d].max(o.hi[d]);
        }
    }

    /// A 3D Tiles `box`: centre and three half-axes.
    fn json(&self) -> Value {
        let c: [f64; 3] = std::array::from_fn(|d| 0.5 * (self.lo[d] + self.hi[d]));
        let h: [f64; 3] = std::array::from_fn(|d| 0.5 * (self.hi[d] - self.lo[d]));
        json!({"box": [c[0], c[1], c[2], h[0], 0.0, 0.0, 0.0, h[1], 0.0, 0.0, 0.0, h[2]]})
    }
}

/// The east-north-up frame at `[lat°, lon°, h]` in Earth-centred coordinates, column-major.
fn enu_transform([lat, lon, h]: [f64; 3]) -> [f64; 16] {
    const A: f64 = 6_378_137.0;
    const E2: f64 = 6.694_379_990_14e-3;
    let (phi, lambda) = (lat.to_radians(), lon.to_radians());
    let (sp, cp, sl, cl) = (phi.sin(), phi.cos(), lambda.sin(), lambda.cos());
    let n = A / (1.0 - E2 * sp * sp).sqrt();
    let p = [
        (n + h) * cp * cl,
        (n + h) * cp * sl,
        (n * (1.0 - E2) + h) * sp,
    ];
    [
        -sl,
        cl,
        0.0,
        0.0,
        -sp * cl,
        -sp * sl,
        cp,
        0.0,
        cp * cl,
        cp * sl,
        sp,
        0.0,
        p[0],
        p[1],
        p[2],
        1.0,
    ]
}

/// The class table every file carries.
fn classes() -> Value {
    Value::Object(
        Class::ALL
            .iter()
            .map(|c| (c.name().to_string(), json!(*c as u8)))
            .collect(),
    )
}

fn jpeg(tex: &TileTexture, what: &Path) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let side = tex.size as u16;
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(&tex.rgb, side, side, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| Error::format(what, format!("JPEG: {e}")))?;
    Ok(out)
}

fn png_grey(tex: &TileTexture, what: &Path) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let err = |e: png::EncodingError| Error::format(what, format!("PNG: {e}"));
    let mut enc = png::Encoder::new(&mut out, tex.size, tex.size);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(err)?;
    w.write_image_data(&tex.label).map_err(err)?;
    w.finish().map_err(err)?;
    Ok(out)
}

/// One tile's GLB: one mesh, one material, its base colour and semantic images embedded. The
/// base colour is encoded here and nowhere else, so that another encoding (KTX2) is one change.
fn tile_glb(name: &str, mesh: &TileMesh, tex: &TileTexture, what: &Path) -> Result<Vec<u8>> {
    const ARRAY_BUFFER: u32 = 34962;
    const ELEMENT_ARRAY_BUFFER: u32 = 34963;
    let mut bin: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut view = |bin: &mut Vec<u8>, data: &[u8], target: Option<u32>| {
        while !bin.len().is_multiple_of(4) {
            bin.push(0);
        }
        let mut v = json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": data.len()});
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        bin.extend_from_slice(data);
        views.push(v);
        views.len() - 1
    };
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in &mesh.positions {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let n = mesh.positions.len();
    let position = view(
        &mut bin,
        bytemuck::cast_slice(&mesh.positions),
        Some(ARRAY_BUFFER),
    );
    let normal = view(
        &mut bin,
        bytemuck::cast_slice(&mesh.normals),
        Some(ARRAY_BUFFER),
    );
    let uv = view(
        &mut bin,
        bytemuck::cast_slice(&mesh.uvs),
        Some(ARRAY_BUFFER),
    );
    let index = view(
        &mut bin,
        bytemuck::cast_slice(&mesh.indices),
        Some(ELEMENT_ARRAY_BUFFER),
    );
    let base = view(&mut bin, &jpeg(tex, what)?, None);
    let semantic = view(&mut bin, &png_grey(tex, what)?, None);
    const FLOAT: u32 = 5126;
    let accessors = json!([
        {"bufferView": position, "componentType": FLOAT, "count": n, "type": "VEC3", "min": lo, "max": hi},
        {"bufferView": normal, "componentType": FLOAT, "count": n, "type": "VEC3"},
        {"bufferView": uv, "componentType": FLOAT, "count": n, "type": "VEC2"},
        {"bufferView": index, "componentType": 5125, "count": mesh.indices.len(), "type": "SCALAR"},
    ]);
    let doc = json!({
        "asset": {
            "version": "2.0",
            "generator": concat!("stylecity ", env!("CARGO_PKG_VERSION"), " city generator"),
            "extras": {"stylecity_semantic_classes": classes()},
        },
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "meshes": [{"name": name, "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2},
            "indices": 3,
            "material": 0,
            "mode": 4,
        }]}],
        "materials": [{
            "name": name,
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0},
                "metallicFactor": 0.0,
                "roughnessFactor": 0.9,
            },
            "extras": {"stylecity_semantic": {"index": 1}},
        }],
        "textures": [{"sampler": 0, "source": 0}, {"sampler": 1, "source": 1}],
        "images": [
            {"bufferView": base, "mimeType": "image/jpeg", "name": format!("{name} colour")},
            {"bufferView": semantic, "mimeType": "image/png", "name": format!("{name} semantic")},
        ],
        "samplers": [
            {"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071},
            // Class ids must never be blended.
            {"magFilter": 9728, "minFilter": 9728, "wrapS": 33071, "wrapT": 33071},
        ],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}],
    });
    let json =
        serde_json::to_vec(&doc).map_err(|e| Error::InvalidInput(format!("glTF JSON: {e}")))?;
    stylecity_tiles::glb::write(&json, Some(&bin), &what.display().to_string())
        .map_err(|e| Error::format(what, e.to_string()))
}

/// Everything the tile writer needs, and what it has written so far.
struct Writer<'a> {
    cfg: &'a TilesConfig,
    builder: &'a super::mesh::Builder,
    sources: Vec<SourceAtlas>,
    /// The city's ground rectangle: x and z, low and high.
    lo: [f32; 2],
    hi: [f32; 2],
    /// Charts touching each leaf cell, row-major by (row along z, column along x).
    cells: Vec<Vec<u32>>,
    /// Tree levels above the coarsest content level (1 with a content-less root).
    offset: u32,
    dir: PathBuf,
    report: TilesReport,
}

impl Writer<'_> {
    /// Boundary `i` of `n` leaf cells along axis `k` (shared by every level, so edges meet).
    fn edge(&self, k: usize, i: u32) -> f32 {
        let n = self.cfg.tiles_per_side;
        if i == n {
            return self.hi[k];
        }
        self.lo[k] + (self.hi[k] - self.lo[k]) * i as f32 / n as f32
    }

    /// Geometric error of content level `k` (0 = coarsest): a sixteenth of the tile's side.
    fn error(&self, k: u32) -> f64 {
        let side = (self.hi[0] - self.lo[0]).max(self.hi[1] - self.lo[1]) as f64;
        let across = (self.cfg.tiles_per_side >> (self.cfg.lod_levels - 1 - k)) as f64;
        side / across / 16.0
    }

    /// Writes tile `(col, row)` of content level `k` and everything below it; returns its JSON
    /// and bounds, or `None` if nothing at all lies in it.
    fn tile(&mut self, k: u32, col: u32, row: u32) -> Result<Option<(Value, Bounds)>> {
        let leaf = k + 1 == self.cfg.lod_levels;
        let mut children = Vec::new();
        let mut bounds = Bounds::EMPTY;
        if !leaf {
            for (dc, dr) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                if let Some((child, b)) = self.tile(k + 1, 2 * col + dc, 2 * row + dr)? {
                    children.push(child);
                    bounds.union(&b);
                }
            }
        }
        let span = 1 << (self.cfg.lod_levels - 1 - k);
        let (c0, r0) = (col * span, row * span);
        let n = self.cfg.tiles_per_side;
        let footprint = Footprint {
            lo: [self.edge(0, c0), self.edge(1, r0)],
            hi: [self.edge(0, c0 + span), self.edge(1, r0 + span)],
            last: [c0 + span == n, r0 + span == n],
        };
        let mut ids: Vec<u32> = (r0..r0 + span)
            .flat_map(|r| (c0..c0 + span).map(move |c| (r * n + c) as usize))
            .flat_map(|cell| self.cells[cell].iter().copied())
            .collect();
        ids.sort_unstable();
        ids.dedup();
        let error = self.error(k);
        let keep =
            |c: &super::mesh::Chart| leaf || c.group.height().is_none_or(|h| h as f64 > error);
        let baked = bake_tile(
            self.builder,
            &ids,
            &footprint,
            keep,
            &self.sources,
            self.cfg.tile_texture_size,
        )?;
        let level = k + self.offset;
        let mut node = json!({"geometricError": error, "refine": "REPLACE"});
        if let Some((mesh, tex)) = baked {
            for &p in &mesh.positions {
                bounds.add_city_point(p);
            }
            let rel = format!("tiles/{level}/{col}_{row}.glb");
            let path = self.dir.join(&rel);
            let glb = tile_glb(&format!("tile {level}/{col}_{row}"), &mesh, &tex, &path)?;
            std::fs::write(&path, &glb).map_err(|e| Error::io(&path, e))?;
            let r = &mut self.report;
            r.bytes += glb.len() as u64;
            r.textures += 1;
            r.texels += tex.size as u64 * tex.size as u64;
            r.triangles += mesh.indices.len() as u64 / 3;
            node["content"] = json!({"uri": rel});
        } else if children.is_empty() {
            return Ok(None);
        }
        self.report.tiles += 1;
        if children.is_empty() {
            self.report.leaves += 1;
        } else {
            node["children"] = Value::Array(children);
        }
        node["boundingVolume"] = bounds.json();
        Ok(Some((node, bounds)))
    }
}

/// Whether `dir` may be replaced: missing, empty, or a tiled city written earlier.
fn replaceable(dir: &Path) -> Result<bool> {
    if !dir.exists() {
        return Ok(true);
    }
    if !dir.is_dir() {
        return Ok(false);
    }
    let mut entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    if entries.next().is_none() {
        return Ok(true);
    }
    let Ok(bytes) = std::fs::read(dir.join(TILESET_FILE)) else {
        return Ok(false);
    };
    let doc: Value = serde_json::from_slice(&bytes).unwrap_or_default();
    Ok(doc["asset"]["extras"]["stylecity_city"].is_object())
}

/// Generates the city described by `city` as a tileset cut as `tiles` describes into `out_dir`,
/// replacing an earlier tiled city there (never a folder holding anything else).
pub fn generate_tiles(
    city: &CityConfig,
    tiles: &TilesConfig,
    out_dir: &Path,
) -> Result<TilesReport> {
    city.validate()?;
    tiles.validate()?;
    if !replaceable(out_dir)? {
        return Err(Error::InvalidInput(format!(
            "{} exists and is not a tiled city written by `stylecity city --tiles`: pass a new \
             or empty folder",
            out_dir.display()
        )));
    }
    let partial = paths::beside(out_dir, "partial")?;
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
    }
    let result = write_all(city, tiles, out_dir, &partial);
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&partial);
    }
    result
}

fn write_all(
    city: &CityConfig,
    tiles: &TilesConfig,
    out_dir: &Path,
    partial: &Path,
) -> Result<TilesReport> {
    let layouts = atlas_layouts(city.texture_size);
    let (builder, _) = layout::build(city.seed, city.blocks, &layouts);
    let sources = layouts
        .iter()
        .map(|l| SourceAtlas::paint(l, city.seed))
        .collect();
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for c in &builder.charts {
        for p in &c.outline {
            for (k, axis) in [(0, 0), (1, 2)] {
                lo[k] = lo[k].min(p[axis]);
                hi[k] = hi[k].max(p[axis]);
            }
        }
    }
    let n = tiles.tiles_per_side;
    let mut cells = vec![Vec::new(); (n * n) as usize];
    let cell_of = |k: usize, x: f32| {
        (((x - lo[k]) / (hi[k] - lo[k]) * n as f32).floor() as i64).clamp(0, n as i64 - 1) as u32
    };
    for (i, c) in builder.charts.iter().enumerate() {
        let (mut a, mut b) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for p in &c.outline {
            for (k, axis) in [(0, 0), (1, 2)] {
                a[k] = a[k].min(p[axis]);
                b[k] = b[k].max(p[axis]);
            }
        }
        // One cell of slack on each side: the cell boundaries are rounded floats.
        let (c0, c1) = (
            cell_of(0, a[0]).saturating_sub(1),
            (cell_of(0, b[0]) + 1).min(n - 1),
        );
        let (r0, r1) = (
            cell_of(1, a[1]).saturating_sub(1),
            (cell_of(1, b[1]) + 1).min(n - 1),
        );
        for r in r0..=r1 {
            for col in c0..=c1 {
                cells[(r * n + col) as usize].push(i as u32);
            }
        }
    }
    let coarsest = n >> (tiles.lod_levels - 1);
    let offset = u32::from(coarsest > 1);
    for level in offset..tiles.lod_levels + offset {
        let d = partial.join(format!("tiles/{level}"));
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    let mut w = Writer {
        cfg: tiles,
        builder: &builder,
        sources,
        lo,
        hi,
        cells,
        offset,
        dir: partial.to_path_buf(),
        report: TilesReport {
            tileset: out_dir.join(TILESET_FILE),
            tiles: 0,
            levels: tiles.lod_levels + offset,
            leaves: 0,
            textures: 0,
            texels: 0,
            triangles: 0,
            bytes: 0,
        },
    };
    let mut tops = Vec::new();
    let mut bounds = Bounds::EMPTY;
    for row in 0..coarsest {
        for col in 0..coarsest {
            if let Some((t, b)) = w.tile(0, col, row)? {
                tops.push(t);
                bounds.union(&b);
            }
        }
    }
    let mut root = if offset == 1 {
        w.report.tiles += 1;
        json!({
            "boundingVolume": bounds.json(),
            "geometricError": 2.0 * w.error(0),
            "refine": "REPLACE",
            "children": tops,
        })
    } else {
        tops.pop().ok_or_else(|| {
            Error::InvalidInput("the city has no faces to write as tiles".to_string())
        })?
    };
    if let Some(origin) = tiles.origin {
        root["transform"] = json!(enu_transform(origin));
    }
    let error = 2.0 * root["geometricError"].as_f64().unwrap_or(0.0);
    let doc = json!({
        "asset": {
            "version": "1.1",
            "generator": concat!("stylecity ", env!("CARGO_PKG_VERSION"), " city generator"),
            "extras": {
                "stylecity_city": {
                    "seed": city.seed,
                    "blocks": city.blocks,
                    "texture_size": city.texture_size,
                    "tiles_per_side": tiles.tiles_per_side,
                    "lod_levels": tiles.lod_levels,
                    "tile_texture_size": tiles.tile_texture_size,
                },
                "stylecity_semantic_classes": classes(),
            },
        },
        "geometricError": error,
        "root": root,
    });
    let mut json = serde_json::to_vec_pretty(&doc)
        .map_err(|e| Error::InvalidInput(format!("tileset JSON: {e}")))?;
    json.push(b'\n');
    let path = partial.join(TILESET_FILE);
    std::fs::write(&path, &json).map_err(|e| Error::io(&path, e))?;
    let mut report = w.report;
    report.bytes += json.len() as u64;
    // The old set, if any, steps aside only once the new one is complete.
    paths::replace_dir(partial, out_dir)?;
    Ok(report)
}
