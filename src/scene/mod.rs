//! Scenes as the rasteriser sees them: textured triangle chunks in one local frame.
//!
//! Every glTF/GLB, OBJ or 3D Tiles scene becomes a list of [`Chunk`]s. Positions are world
//! coordinates (3D Tiles: tile transforms, RTC centres and the Y-up → Z-up turn applied by
//! `stylecity_tiles`) minus one f64 scene origin, stored as f32: city tilesets sit millions of
//! metres from the Earth's centre, where f32 world coordinates would be decimetres apart.
//! [`texture`] holds a region's original texture as distillation and the content views read it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use bytemuck::{Pod, Zeroable};
use glam::Vec3;
use serde_json::Value;
use stylecity_tiles::{mesh, Filter, GltfAsset, ObjScene, Refine, Scene, Tileset, TriangleMesh};

use crate::bake::charts::UvTriangle;
use crate::error::{Error, Result};

pub mod seam;
pub mod texture;

/// Most triangles in one chunk: the unit of frustum culling and of GPU upload.
pub const CHUNK_TRIANGLES: usize = 1 << 16;

/// One vertex as the G-buffer pipeline reads it (`glsl/raster/gbuffer.vert`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct RasterVertex {
    /// Scene-local position (world minus [`RenderScene::origin`]).
    pub position: [f32; 3],
    /// Base-colour texture coordinate, glTF convention: (0, 0) is the image's top-left corner.
    pub uv: [f32; 2],
    /// Semantic class; the G-buffer takes the first vertex's value for the whole triangle.
    pub semantic: u32,
}

/// An axis-aligned box in scene-local coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Lowest corner (smallest x, y and z).
    pub min: Vec3,
    /// Highest corner (largest x, y and z).
    pub max: Vec3,
}

impl Aabb {
    /// The box of nothing: inverted (min +∞, max −∞), so that a union with it changes nothing and
    /// [`Aabb::is_empty`] holds.
    pub const EMPTY: Aabb = Aabb {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };

    /// The smallest box holding every point; [`Aabb::EMPTY`] for none.
    pub fn of_points(points: impl IntoIterator<Item = Vec3>) -> Aabb {
        let mut b = Aabb::EMPTY;
        for p in points {
            b.min = b.min.min(p);
            b.max = b.max.max(p);
        }
        b
    }

    /// The smallest box holding both boxes.
    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb {
            min: self.min.min(o.min),
            max: self.max.max(o.max),
        }
    }

    /// Midpoint of the box.
    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    /// Extent along each axis, in scene units (negative for an empty box).
    pub fn size(&self) -> Vec3 {
        self.max - self.min
    }

    /// Whether the box holds no point (min above max on some axis).
    pub fn is_empty(&self) -> bool {
        self.min.cmpgt(self.max).any()
    }
}

/// Triangles of one texture, drawn with one call.
#[derive(Clone, Debug)]
pub struct Chunk {
    /// Vertices of this chunk's triangles, scene-local.
    pub vertices: Vec<RasterVertex>,
    /// Three per triangle, into `vertices`.
    pub indices: Vec<u32>,
    /// Index into [`RenderScene::regions`].
    pub region: u32,
    /// Scene-wide id of this chunk's first triangle; the G-buffer's triangle id is this plus the
    /// triangle's place in the chunk.
    pub triangle_base: u32,
    /// Box around the chunk's vertices, which frustum culling tests.
    pub bounds: Aabb,
}

impl Chunk {
    /// Triangles in the chunk, at most [`CHUNK_TRIANGLES`].
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }

    /// Bytes the chunk takes on the GPU (vertex and index buffers).
    pub fn gpu_bytes(&self) -> u64 {
        (std::mem::size_of_val(self.vertices.as_slice()) + self.indices.len() * 4) as u64
    }
}

/// How a texture coordinate outside [0, 1] is folded back (the glTF sampler's wrap modes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Wrap {
    /// The texture tiles the plane (glTF `REPEAT`, 10497, the default).
    #[default]
    Repeat,
    /// Every other tile is mirrored (glTF `MIRRORED_REPEAT`, 33648).
    MirroredRepeat,
    /// Coordinates are clamped to the edge texels (glTF `CLAMP_TO_EDGE`, 33071).
    ClampToEdge,
}

impl Wrap {
    /// Folds texel index `i` into `0..n`.
    pub fn fold(self, i: i64, n: u32) -> u32 {
        let n = n as i64;
        (match self {
            Wrap::Repeat => i.rem_euclid(n),
            Wrap::ClampToEdge => i.clamp(0, n - 1),
            Wrap::MirroredRepeat => {
                let m = i.rem_euclid(2 * n);
                if m >= n {
                    2 * n - 1 - m
                } else {
                    m
                }
            }
        }) as u32
    }

    /// A texture coordinate folded into [0, 1] the way the sampler folds it: the point of the
    /// texture it shows, which is what the neural field is asked about.
    pub fn fold_uv(self, v: f32) -> f32 {
        match self {
            Wrap::Repeat => {
                let f = v - v.floor();
                // `v - floor(v)` rounds up to 1 for tiny negative v; 1 and 0 are the same place.
                if f >= 1.0 {
                    0.0
                } else {
                    f
                }
            }
            Wrap::ClampToEdge => v.clamp(0.0, 1.0),
            Wrap::MirroredRepeat => {
                let m = v.rem_euclid(2.0);
                if m > 1.0 {
                    2.0 - m
                } else {
                    m
                }
            }
        }
    }

    fn from_gl(code: Option<u64>) -> Wrap {
        match code {
            Some(33071) => Wrap::ClampToEdge,
            Some(33648) => Wrap::MirroredRepeat,
            _ => Wrap::Repeat,
        }
    }
}

/// One distinct base-colour texture: a region of the neural field.
#[derive(Clone, Debug, PartialEq)]
pub struct RegionInfo {
    /// The document that holds the image, below the scene root (for a 3D Tiles composite with
    /// several models, `content#k` names the k-th).
    pub file: String,
    /// Image index in that document (glTF) or texture index (OBJ).
    pub image: usize,
    /// Texture width in texels.
    pub width: u32,
    /// Texture height in texels.
    pub height: u32,
    /// Wrap modes in u and v.
    pub wrap: [Wrap; 2],
    /// The geometric error of the tile that holds it (metres its surface may be off the
    /// finest one's); 0 outside tilesets.
    pub geometric_error: f64,
}

/// Which tiles of a 3D Tiles set a scene takes (other scenes are one level of detail).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Detail {
    /// The finest detail, which views train: every leaf, and every tile whose children add to
    /// it rather than replace it.
    Finest,
    /// The tiles with content that finer tiles replace (REPLACE-refined, not leaves): what
    /// `bake::lod` bakes from the finest detail.
    Replaced,
    /// What a viewer shows with every tile refined down to this depth and no further: tiles
    /// with content at that depth, and shallower leaves and ADD-refined tiles.
    Level(u32),
}

impl Detail {
    pub(crate) fn takes(self, tile: &stylecity_tiles::Tile) -> bool {
        let kept = tile.leaf || tile.refine == Refine::Add;
        match self {
            Detail::Finest => kept,
            Detail::Replaced => !kept,
            Detail::Level(d) => tile.level == d || (tile.level < d && kept),
        }
    }
}

/// A label texture in a region's UV space (StyleCity's `seg_texture_index.png`): the class of
/// a texel is its first channel.
#[derive(Clone, Debug, PartialEq)]
pub struct SemanticMap {
    /// Width in texels (that of the region's texture, or any other: lookups go by UV).
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// One class id per texel ([`crate::labels::Class`]), row-major from the top row.
    pub labels: Vec<u8>,
}

impl SemanticMap {
    /// Takes each pixel's red channel as its class id.
    pub fn from_image(img: &image::RgbaImage) -> SemanticMap {
        SemanticMap {
            width: img.width(),
            height: img.height(),
            labels: img.pixels().map(|p| p.0[0]).collect(),
        }
    }

    /// The class at the texel nearest to `uv` (labels are not interpolated).
    pub fn label_at(&self, uv: [f32; 2], wrap: [Wrap; 2]) -> u8 {
        let x = wrap[0].fold(
            (uv[0] as f64 * self.width as f64).floor() as i64,
            self.width,
        );
        let y = wrap[1].fold(
            (uv[1] as f64 * self.height as f64).floor() as i64,
            self.height,
        );
        self.labels[(y * self.width + x) as usize]
    }
}

/// Where the region textures are decoded from.
enum Source {
    Gltf(Box<GltfAsset>),
    Obj(ObjScene),
    Tileset(Tileset),
    Memory(Vec<image::RgbaImage>),
}

/// A scene ready to rasterise.
pub struct RenderScene {
    path: PathBuf,
    /// World position of the local frame's zero.
    pub origin: [f64; 3],
    /// Unit up direction in the local frame: +Y for glTF and OBJ, +Z for 3D Tiles (the local
    /// vertical at the origin for Earth-centred tilesets).
    pub up: Vec3,
    /// The triangles, in chunks of one region and at most [`CHUNK_TRIANGLES`] each.
    pub chunks: Vec<Chunk>,
    regions: Vec<RegionInfo>,
    source: Source,
    /// Scene-local box around every chunk.
    pub bounds: Aabb,
    /// Per region, a label texture that gives the semantic class of every sample on it.
    pub semantic_maps: Vec<Option<SemanticMap>>,
    /// Meshes left out because they have no texture coordinates or no base-colour texture.
    pub skipped_meshes: usize,
    /// Triangles of those skipped meshes.
    pub skipped_triangles: usize,
}

/// A mesh with its region key, before the scene origin is known.
struct Pending {
    mesh: TriangleMesh,
    key: (String, usize),
    wrap: [Wrap; 2],
    geometric_error: f64,
}

/// Texture → image and wrap modes of a glTF document, read through its JSON form so that this
/// crate need not name `gltf_json` types.
fn gltf_wraps(asset: &GltfAsset, material: Option<usize>) -> [Wrap; 2] {
    let doc = asset.document();
    let Some(m) = material else {
        return [Wrap::Repeat; 2];
    };
    let mat = serde_json::to_value(doc.materials.get(m)).unwrap_or(Value::Null);
    let tex = mat["pbrMetallicRoughness"]["baseColorTexture"]["index"].as_u64();
    let sampler = tex
        .and_then(|t| doc.textures.get(t as usize))
        .and_then(|t| serde_json::to_value(t).ok())
        .and_then(|t| t["sampler"].as_u64())
        .and_then(|s| doc.samplers.get(s as usize))
        .and_then(|s| serde_json::to_value(s).ok())
        .unwrap_or(Value::Null);
    [
        Wrap::from_gl(sampler["wrapS"].as_u64()),
        Wrap::from_gl(sampler["wrapT"].as_u64()),
    ]
}

impl RenderScene {
    /// Reads a glTF/GLB, OBJ or 3D Tiles scene into chunks. Of a tileset it takes the finest
    /// detail: every leaf, and every tile refined by addition. The whole scene is read into
    /// host memory; only the GPU side streams.
    /// Meshes without UVs or a base-colour texture cannot be restyled and are skipped (counted
    /// in `skipped_meshes`); a scene with none left is an error.
    pub fn open(path: &Path) -> Result<RenderScene> {
        Self::open_detail(path, Detail::Finest, None)
    }

    /// [`RenderScene::open`] at another level of detail, optionally in the local frame of
    /// `origin` (another detail's [`RenderScene::origin`]) so that the two share coordinates.
    pub fn open_detail(
        path: &Path,
        detail: Detail,
        origin: Option<[f64; 3]>,
    ) -> Result<RenderScene> {
        let (scene, meshes) = Self::read(path, detail, origin)?;
        scene.ok_or_else(|| {
            Error::format(
                path,
                format!(
                    "no textured triangles among its {meshes} meshes: a triangle is restyled \
                     where its mesh has TEXCOORD_0 (`vt` in an OBJ) and a base-colour texture \
                     and its corners have finite positions and UVs (a warning above counts any \
                     left out for NaN or infinite values)"
                ),
            )
        })
    }

    /// [`RenderScene::open_detail`], with `None` where that detail has no textured triangle
    /// (a photogrammetry set's coarse levels may be untextured), rather than an error.
    pub fn open_textured(
        path: &Path,
        detail: Detail,
        origin: Option<[f64; 3]>,
    ) -> Result<Option<RenderScene>> {
        Ok(Self::read(path, detail, origin)?.0)
    }

    /// The scene at `detail`, or `None` with the number of meshes skipped when none is
    /// textured.
    fn read(
        path: &Path,
        detail: Detail,
        origin: Option<[f64; 3]>,
    ) -> Result<(Option<RenderScene>, usize)> {
        let scene = Scene::open(path)?;
        // Other scenes are one level of detail, which nothing replaces.
        if detail == Detail::Replaced && !matches!(scene, Scene::Tileset(_)) {
            return Ok((None, 0));
        }
        let mut pending = Vec::new();
        let mut sizes: BTreeMap<(String, usize), (u32, u32)> = BTreeMap::new();
        let (source, up) = match scene {
            Scene::Gltf(asset) => {
                let file = path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                for m in asset.meshes()? {
                    let wrap = gltf_wraps(&asset, m.material);
                    if let Some(i) = m.base_color_image {
                        let key = (file.clone(), i);
                        if !sizes.contains_key(&key) {
                            let img = asset.image_bytes(i)?;
                            let what = format!("{file}: image {i}");
                            let dims = stylecity_tiles::gltf::image_dimensions(&img, &what)?;
                            sizes.insert(key.clone(), dims);
                        }
                        pending.push(Pending {
                            mesh: m,
                            key,
                            wrap,
                            geometric_error: 0.0,
                        });
                    } else {
                        pending.push(Pending {
                            mesh: m,
                            key: (String::new(), usize::MAX),
                            wrap,
                            geometric_error: 0.0,
                        });
                    }
                }
                (Source::Gltf(asset), Vec3::Y)
            }
            Scene::Obj(obj) => {
                for m in obj.meshes.clone() {
                    let tex = m.material.and_then(|i| obj.materials.get(i)?.texture);
                    let key = match tex {
                        Some(t) => {
                            let k = (obj.obj.clone(), t);
                            if !sizes.contains_key(&k) {
                                let bytes = obj.texture_bytes(t)?;
                                let dims = stylecity_tiles::gltf::image_dimensions(
                                    &bytes,
                                    &obj.textures[t],
                                )?;
                                sizes.insert(k.clone(), dims);
                            }
                            k
                        }
                        None => (String::new(), usize::MAX),
                    };
                    pending.push(Pending {
                        mesh: m,
                        key,
                        wrap: [Wrap::Repeat; 2],
                        geometric_error: 0.0,
                    });
                }
                (Source::Obj(obj), Vec3::Y)
            }
            Scene::Tileset(set) => {
                Self::gather_tiles(&set, detail, &mut pending, &mut sizes)?;
                (Source::Tileset(set), Vec3::Z)
            }
        };
        let meshes = pending.len();
        let Some(mut scene) = Self::build(path, pending, &sizes, (source, up, origin)) else {
            return Ok((None, meshes));
        };
        scene.load_obj_semantics()?;
        Ok((Some(scene), meshes))
    }

    /// StyleCity's OBJ samples carry one atlas and a label texture in the same UV space.
    fn load_obj_semantics(&mut self) -> Result<()> {
        let Source::Obj(obj) = &self.source else {
            return Ok(());
        };
        let Some(rel) = &obj.semantic_texture else {
            return Ok(());
        };
        if self.regions.len() != 1 {
            log::warn!(
                "{}: {rel} ignored: it labels one atlas, but the OBJ uses {} textures",
                self.path.display(),
                self.regions.len()
            );
            return Ok(());
        }
        let file = obj.root_dir().join(rel);
        let bytes = std::fs::read(&file).map_err(|e| Error::io(&file, e))?;
        let img = stylecity_tiles::gltf::decode_image(&bytes, rel)?;
        self.semantic_maps[0] = Some(SemanticMap::from_image(&img));
        Ok(())
    }

    /// Gives every sample on a region with a label texture the class found there.
    pub fn apply_semantic_maps(&self, gbuf: &mut crate::render::GBuffer) {
        if self.semantic_maps.iter().all(Option::is_none) {
            return;
        }
        for i in 0..gbuf.region.len() {
            let r = gbuf.region[i] as usize;
            if let Some(Some(map)) = self.semantic_maps.get(r) {
                gbuf.semantic[i] = map.label_at(gbuf.uv[i], self.regions[r].wrap);
            }
        }
    }

    fn gather_tiles(
        set: &Tileset,
        detail: Detail,
        pending: &mut Vec<Pending>,
        sizes: &mut BTreeMap<(String, usize), (u32, u32)>,
    ) -> Result<()> {
        for tile in set.tiles(Filter::All) {
            let tile = tile?;
            if !detail.takes(&tile) {
                continue;
            }
            // Image indices are per model: a tile's contents (3D Tiles 1.1 allows several, say
            // a textured glb beside an untextured one) and a composite's inner models each
            // resolve their own.
            for rel in &tile.contents {
                let content = set.load_content(rel)?;
                let models = set.content_meshes(&tile, &content)?;
                let several = models.len() > 1;
                for (k, (asset, meshes)) in models.into_iter().enumerate() {
                    let file = if several {
                        format!("{rel}#{k}")
                    } else {
                        rel.clone()
                    };
                    for m in meshes {
                        let wrap = gltf_wraps(asset, m.material);
                        let key = match m.base_color_image {
                            Some(i) => {
                                let k = (file.clone(), i);
                                if !sizes.contains_key(&k) {
                                    let bytes = asset.image_bytes(i)?;
                                    let dims = stylecity_tiles::gltf::image_dimensions(
                                        &bytes,
                                        &format!("{file}: image {i}"),
                                    )?;
                                    sizes.insert(k.clone(), dims);
                                }
                                k
                            }
                            None => (String::new(), usize::MAX),
                        };
                        pending.push(Pending {
                            mesh: m,
                            key,
                            wrap,
                            geometric_error: tile.geometric_error,
                        });
                    }
                }
            }
        }
        Ok(())
    }

    fn build(
        path: &Path,
        pending: Vec<Pending>,
        sizes: &BTreeMap<(String, usize), (u32, u32)>,
        (source, up, origin): (Source, Vec3, Option<[f64; 3]>),
    ) -> Option<RenderScene> {
        // The origin is the centre of the world box of every textured mesh, in f64.
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        let mut skipped_meshes = 0;
        let mut skipped_triangles = 0;
        let mut usable = Vec::new();
        let mut nonfinite_triangles = 0;
        for mut p in pending {
            if let Some(uvs) = &p.mesh.uvs {
                // A triangle with a NaN or infinite corner (position or UV) has no place in a
                // view or on a texture: it is left out, and counted.
                let finite: Vec<bool> = (p.mesh.positions.iter().zip(uvs))
                    .map(|(v, uv)| v.iter().chain(uv).all(|c| c.is_finite()))
                    .collect();
                let before = p.mesh.triangle_count();
                let kept: Vec<u32> = (p.mesh.indices.chunks_exact(3))
                    .filter(|t| t.iter().all(|&i| finite.get(i as usize) == Some(&true)))
                    .flatten()
                    .copied()
                    .collect();
                p.mesh.indices = kept;
                nonfinite_triangles += before - p.mesh.triangle_count();
            }
            if p.mesh.uvs.is_none() || p.key.1 == usize::MAX || p.mesh.indices.is_empty() {
                skipped_meshes += 1;
                skipped_triangles += p.mesh.triangle_count();
                continue;
            }
            // The kept triangles' vertices, each once (a vertex is in about six triangles).
            let mut used = vec![false; p.mesh.positions.len()];
            p.mesh.indices.iter().for_each(|&i| used[i as usize] = true);
            let kept = (p.mesh.positions.iter().zip(&used)).filter(|(_, &u)| u);
            for (v, _) in kept {
                let w = mesh::transform_point(&p.mesh.transform, v.map(f64::from));
                for d in 0..3 {
                    lo[d] = lo[d].min(w[d]);
                    hi[d] = hi[d].max(w[d]);
                }
            }
            usable.push(p);
        }
        skipped_triangles += nonfinite_triangles;
        if nonfinite_triangles > 0 {
            log::warn!(
                "{}: {nonfinite_triangles} triangles with NaN or infinite positions or UVs were \
                 left out",
                path.display()
            );
        }
        if usable.is_empty() {
            return None;
        }
        let origin: [f64; 3] = origin.unwrap_or(std::array::from_fn(|d| (lo[d] + hi[d]) * 0.5));
        // Regions in a stable order: sorted by (file, image).
        let regions: Vec<RegionInfo> = sizes
            .iter()
            .map(|((file, image), &(width, height))| RegionInfo {
                file: file.clone(),
                image: *image,
                width,
                height,
                wrap: [Wrap::Repeat; 2],
                geometric_error: 0.0,
            })
            .collect();
        let mut regions = regions;
        let region_of: BTreeMap<(String, usize), u32> = sizes
            .keys()
            .enumerate()
            .map(|(i, k)| (k.clone(), i as u32))
            .collect();
        let mut chunks = Vec::new();
        for p in usable {
            let region = region_of[&p.key];
            regions[region as usize].wrap = p.wrap;
            regions[region as usize].geometric_error = p.geometric_error;
            let uvs = p.mesh.uvs.as_ref().expect("checked above");
            let local: Vec<RasterVertex> = p
                .mesh
                .positions
                .iter()
                .zip(uvs)
                .map(|(v, uv)| {
                    let w = mesh::transform_point(&p.mesh.transform, v.map(f64::from));
                    RasterVertex {
                        position: std::array::from_fn(|d| (w[d] - origin[d]) as f32),
                        uv: *uv,
                        semantic: 0,
                    }
                })
                .collect();
            for tris in p.mesh.indices.chunks(CHUNK_TRIANGLES * 3) {
                chunks.push(chunk_of(&local, tris, region));
            }
        }
        let mut scene = RenderScene {
            path: path.to_path_buf(),
            origin,
            up,
            chunks,
            regions,
            source,
            bounds: Aabb::EMPTY,
            semantic_maps: Vec::new(),
            skipped_meshes,
            skipped_triangles,
        };
        scene.finish();
        Some(scene)
    }

    /// CRC-32 of the scene as read: its frame's origin, every region's texture (file, image,
    /// size) and every chunk's vertices and triangles. A re-export that changes any tile's
    /// geometry or any texture's size changes it, whether or not the main file changes; the
    /// texels themselves are not read for it.
    pub fn content_crc(&self) -> u32 {
        let mut h = crc32fast::Hasher::new();
        self.origin.iter().for_each(|o| h.update(&o.to_le_bytes()));
        for r in &self.regions {
            h.update(r.file.as_bytes());
            for v in [r.image as u64, r.width as u64, r.height as u64] {
                h.update(&v.to_le_bytes());
            }
        }
        for c in &self.chunks {
            h.update(&c.region.to_le_bytes());
            h.update(bytemuck::cast_slice(&c.indices));
            h.update(bytemuck::cast_slice(&c.vertices));
        }
        h.finalize()
    }

    /// Numbers the triangles, sums the bounds and settles the up direction.
    fn finish(&mut self) {
        let mut base = 0u32;
        let mut bounds = Aabb::EMPTY;
        for c in &mut self.chunks {
            c.triangle_base = base;
            base += c.triangle_count() as u32;
            bounds = bounds.union(&c.bounds);
        }
        self.bounds = bounds;
        self.semantic_maps.resize(self.regions.len(), None);
        // An Earth-centred tileset's vertical is the direction from the Earth's centre.
        let o = Vec3::new(
            self.origin[0] as f32,
            self.origin[1] as f32,
            self.origin[2] as f32,
        );
        if o.length() > 6.0e6 {
            self.up = o.normalize();
        }
    }

    /// A scene built in memory (tests, benchmarks, generated scenes): `chunks` index into
    /// `textures`, whose regions are named `memory` / image index. Triangle bases and bounds are
    /// recomputed here.
    pub fn from_chunks(mut chunks: Vec<Chunk>, textures: Vec<image::RgbaImage>) -> Result<Self> {
        if let Some(c) = chunks.iter().find(|c| c.region as usize >= textures.len()) {
            return Err(Error::InvalidInput(format!(
                "chunk region {} but only {} textures",
                c.region,
                textures.len()
            )));
        }
        for c in &mut chunks {
            if let Some(bad) = c.indices.iter().find(|&&i| i as usize >= c.vertices.len()) {
                return Err(Error::InvalidInput(format!(
                    "chunk index {bad} out of range of {} vertices",
                    c.vertices.len()
                )));
            }
            c.bounds = Aabb::of_points(c.vertices.iter().map(|v| Vec3::from(v.position)));
        }
        let regions = textures
            .iter()
            .enumerate()
            .map(|(i, t)| RegionInfo {
                file: "memory".into(),
                image: i,
                width: t.width(),
                height: t.height(),
                wrap: [Wrap::Repeat; 2],
                geometric_error: 0.0,
            })
            .collect();
        let mut scene = RenderScene {
            path: PathBuf::from("memory"),
            origin: [0.0; 3],
            up: Vec3::Y,
            chunks,
            regions,
            source: Source::Memory(textures),
            bounds: Aabb::EMPTY,
            semantic_maps: Vec::new(),
            skipped_meshes: 0,
            skipped_triangles: 0,
        };
        scene.finish();
        Ok(scene)
    }

    /// Keeps only the triangles of `regions` (ascending, distinct scene region ids), which
    /// become regions `0..regions.len()` in that order: a render-farm shard's part of the scene
    /// ([`crate::job`]). The origin and up direction stay the whole scene's, so that a view plan
    /// made on the whole scene still applies.
    pub fn retain_regions(&mut self, regions: &[u32]) -> Result<()> {
        if !regions.windows(2).all(|w| w[0] < w[1])
            || regions
                .last()
                .is_some_and(|&r| r as usize >= self.regions.len())
        {
            return Err(Error::InvalidInput(format!(
                "a shard's regions must be ascending ids below {}",
                self.regions.len()
            )));
        }
        let new_id: BTreeMap<u32, u32> = regions
            .iter()
            .enumerate()
            .map(|(i, &r)| (r, i as u32))
            .collect();
        self.chunks.retain(|c| new_id.contains_key(&c.region));
        for c in &mut self.chunks {
            c.region = new_id[&c.region];
        }
        pick(&mut self.regions, regions);
        pick(&mut self.semantic_maps, regions);
        if let Source::Memory(textures) = &mut self.source {
            pick(textures, regions);
        }
        self.finish();
        Ok(())
    }

    /// Each region's bounds: the union of its chunks'.
    pub fn region_bounds(&self) -> Vec<Aabb> {
        let mut out = vec![Aabb::EMPTY; self.regions.len()];
        for c in &self.chunks {
            out[c.region as usize] = out[c.region as usize].union(&c.bounds);
        }
        out
    }

    /// The file the scene was opened from (`memory` for one built by [`RenderScene::from_chunks`]).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every region, by region id (the chunks' `region`).
    pub fn regions(&self) -> &[RegionInfo] {
        &self.regions
    }

    /// The UV triangles of one region: its charts, which distillation samples and baking fills.
    pub fn uv_triangles(&self, region: u32) -> Vec<UvTriangle> {
        self.chunks
            .iter()
            .filter(|c| c.region == region)
            .flat_map(|c| {
                c.indices
                    .chunks_exact(3)
                    .map(|t| t.iter().map(|&i| c.vertices[i as usize].uv))
                    .map(|mut t| std::array::from_fn(|_| t.next().expect("three corners")))
            })
            .collect()
    }

    /// Triangles over all chunks; scene triangle ids run from 0 to this.
    pub fn triangle_count(&self) -> usize {
        self.chunks.iter().map(Chunk::triangle_count).sum()
    }

    /// Decodes region `r`'s original texture (explicit file reads and decoding).
    pub fn decode_region_texture(&self, r: usize) -> Result<image::RgbaImage> {
        let info = self
            .regions
            .get(r)
            .ok_or_else(|| Error::InvalidInput(format!("region {r} of {}", self.regions.len())))?;
        match &self.source {
            Source::Gltf(a) => Ok(a.decode_image(info.image)?),
            Source::Obj(o) => Ok(o.decode_texture(info.image)?),
            Source::Memory(t) => Ok(t[r].clone()),
            Source::Tileset(set) => {
                let (rel, k) = match info.file.rsplit_once('#') {
                    Some((rel, k)) if k.parse::<usize>().is_ok() => {
                        (rel.to_string(), k.parse().unwrap_or(0))
                    }
                    _ => (info.file.clone(), 0),
                };
                let content = set.load_content(&rel)?;
                let assets = content.data.assets(false);
                let (asset, _) = assets.get(k).ok_or_else(|| {
                    Error::format(&self.path, format!("{} has no model {k}", rel))
                })?;
                Ok(asset.decode_image(info.image)?)
            }
        }
    }

    /// The area of each triangle, indexed by scene triangle id (coverage weights).
    pub fn triangle_areas(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.triangle_count());
        for c in &self.chunks {
            for t in c.indices.chunks_exact(3) {
                let p = |i: u32| Vec3::from(c.vertices[i as usize].position);
                let (a, b, d) = (p(t[0]), p(t[1]), p(t[2]));
                out.push((b - a).cross(d - a).length() * 0.5);
            }
        }
        out
    }
}

/// Keeps the entries of `v` at `regions` (ascending, in range), in that order.
fn pick<T>(v: &mut Vec<T>, regions: &[u32]) {
    let mut all: Vec<Option<T>> = std::mem::take(v).into_iter().map(Some).collect();
    *v = regions
        .iter()
        .filter_map(|&r| all.get_mut(r as usize).and_then(Option::take))
        .collect();
}

/// A chunk of the triangles `tris` (indices into `local`), with only the vertices they use.
fn chunk_of(local: &[RasterVertex], tris: &[u32], region: u32) -> Chunk {
    let mut remap: BTreeMap<u32, u32> = BTreeMap::new();
    let mut vertices = Vec::new();
    let indices = tris
        .iter()
        .map(|&i| {
            *remap.entry(i).or_insert_with(|| {
                vertices.push(local[i as usize]);
                vertices.len() as u32 - 1
            })
        })
        .collect();
    let bounds = Aabb::of_points(
        vertices
            .iter()
            .map(|v: &RasterVertex| Vec3::from(v.position)),
    );
    Chunk {
        vertices,
        indices,
        region,
        triangle_base: 0,
        bounds,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One triangle per region at x = region id, and a texture per region of that colour.
    fn three_regions() -> RenderScene {
        let chunks = (0..3u32)
            .map(|r| {
                let v = |x: f32, y: f32| RasterVertex {
                    position: [r as f32 + x, y, 0.0],
                    uv: [x, y],
                    semantic: 0,
                };
                chunk_of(&[v(0.0, 0.0), v(1.0, 0.0), v(0.0, 1.0)], &[0, 1, 2], r)
            })
            .collect();
        let textures = (0..3u8)
            .map(|r| image::RgbaImage::from_pixel(2 + r as u32, 2, image::Rgba([r, 0, 0, 255])))
            .collect();
        RenderScene::from_chunks(chunks, textures).unwrap()
    }

    #[test]
    fn retain_regions_renumbers_and_keeps_the_frame() {
        let mut s = three_regions();
        let origin = s.origin;
        s.retain_regions(&[0, 2]).unwrap();
        assert_eq!(s.regions().len(), 2);
        assert_eq!(
            s.chunks.iter().map(|c| c.region).collect::<Vec<_>>(),
            [0, 1]
        );
        // The kept region's texture and size follow it to its new id.
        assert_eq!(s.regions()[1].width, 4);
        assert_eq!(s.decode_region_texture(1).unwrap().get_pixel(0, 0).0[0], 2);
        assert_eq!(s.origin, origin);
        assert_eq!(s.bounds.min.x, 0.0);
        assert_eq!(s.bounds.max.x, 3.0);
        assert_eq!(s.region_bounds().len(), 2);

        let mut s = three_regions();
        assert!(s.retain_regions(&[2, 0]).is_err());
        assert!(s.retain_regions(&[3]).is_err());
    }
}
