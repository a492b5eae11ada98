//! 3D Tiles tilesets (1.0 and 1.1): the tile tree, external tilesets and implicit tiling, walked
//! lazily so that only the path being visited is in memory.

use crate::content::{self, Content};
use crate::error::{Error, Result};
use crate::gltf::GltfAsset;
use crate::implicit::{self, Subtree};
use crate::mesh::{self, Mat4, TriangleMesh};
use crate::paths;
use serde::Serialize;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Deepest implicit tree accepted: tile coordinates must fit in u32 and Morton codes in u64.
const MAX_IMPLICIT_LEVELS: u64 = 21;
/// Most levels per subtree: a full bitstream for more would be gigabytes.
const MAX_SUBTREE_LEVELS: u64 = 12;

/// A tile's bounding volume as the file gives it: in the tile's frame for box and sphere, in
/// WGS84 longitude/latitude radians and metres for region (which no transform affects).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BoundingVolume {
    Box([f64; 12]),
    Region([f64; 6]),
    Sphere([f64; 4]),
}

impl BoundingVolume {
    fn parse(v: &Value, what: &str) -> Result<Self> {
        let nums = |key: &str, n: usize| -> Option<Result<Vec<f64>>> {
            let a = v.get(key)?.as_array();
            Some(
                match a.map(|a| a.iter().filter_map(Value::as_f64).collect::<Vec<_>>()) {
                    Some(x) if x.len() == n => Ok(x),
                    _ => Err(Error::malformed(
                        what,
                        format!("boundingVolume.{key} must be {n} numbers"),
                    )),
                },
            )
        };
        if let Some(b) = nums("box", 12) {
            let b = b?;
            return Ok(BoundingVolume::Box(std::array::from_fn(|i| b[i])));
        }
        if let Some(r) = nums("region", 6) {
            let r = r?;
            return Ok(BoundingVolume::Region(std::array::from_fn(|i| r[i])));
        }
        if let Some(s) = nums("sphere", 4) {
            let s = s?;
            return Ok(BoundingVolume::Sphere(std::array::from_fn(|i| s[i])));
        }
        Err(Error::malformed(
            what,
            "boundingVolume has no box, region or sphere",
        ))
    }

    /// An axis-aligned box around the volume in world coordinates (Earth-centred for regions).
    /// Regions are sampled on a 5×5×2 grid, which slightly under-covers regions spanning many
    /// degrees; good enough for choosing tiles to load.
    pub fn world_aabb(&self, transform: &Mat4) -> ([f64; 3], [f64; 3]) {
        let mut pts = Vec::new();
        match self {
            BoundingVolume::Box(b) => {
                for i in 0..8 {
                    let s = |k: usize| if i >> k & 1 == 1 { 1.0 } else { -1.0 };
                    let p: [f64; 3] = std::array::from_fn(|d| {
                        b[d] + s(0) * b[3 + d] + s(1) * b[6 + d] + s(2) * b[9 + d]
                    });
                    pts.push(mesh::transform_point(transform, p));
                }
            }
            BoundingVolume::Sphere(s) => {
                let c = mesh::transform_point(transform, [s[0], s[1], s[2]]);
                let scale = (0..3)
                    .map(|col| {
                        (0..3)
                            .map(|r| transform[col * 4 + r].powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .fold(0.0, f64::max);
                let r = s[3] * scale;
                pts.push([c[0] - r, c[1] - r, c[2] - r]);
                pts.push([c[0] + r, c[1] + r, c[2] + r]);
            }
            BoundingVolume::Region(r) => {
                for i in 0..5 {
                    for j in 0..5 {
                        for h in [r[4], r[5]] {
                            let lon = r[0] + (r[2] - r[0]) * i as f64 / 4.0;
                            let lat = r[1] + (r[3] - r[1]) * j as f64 / 4.0;
                            pts.push(wgs84_to_ecef(lon, lat, h));
                        }
                    }
                }
            }
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in pts {
            for d in 0..3 {
                lo[d] = lo[d].min(p[d]);
                hi[d] = hi[d].max(p[d]);
            }
        }
        (lo, hi)
    }
}

fn wgs84_to_ecef(lon: f64, lat: f64, h: f64) -> [f64; 3] {
    const A: f64 = 6_378_137.0;
    const E2: f64 = 6.694_379_990_14e-3;
    let n = A / (1.0 - E2 * lat.sin().powi(2)).sqrt();
    [
        (n + h) * lat.cos() * lon.cos(),
        (n + h) * lat.cos() * lon.sin(),
        (n * (1.0 - E2) + h) * lat.sin(),
    ]
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Refine {
    Add,
    Replace,
}

/// One tile as the traversal yields it.
#[derive(Debug, Clone, Serialize)]
pub struct Tile {
    /// Where the tile is: its tileset file and JSON path, or its implicit coordinates.
    pub id: String,
    /// Depth from the root of the whole tree, external tilesets included.
    pub level: u32,
    /// Tile frame → world, all ancestors' transforms chained.
    pub transform: Mat4,
    pub bounding_volume: BoundingVolume,
    pub geometric_error: f64,
    pub refine: Refine,
    /// Content files (paths below the tileset root); external tilesets are walked, not listed.
    pub contents: Vec<String>,
    /// No child tiles and no external tileset below.
    pub leaf: bool,
    /// glTF content of this tileset is already Z-up (1.0 `asset.gltfUpAxis`).
    #[serde(skip)]
    gltf_z_up: bool,
}

/// Which tiles a traversal yields. Pruning filters never read below what they reject.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Filter {
    All,
    /// Tiles at exactly this level.
    Level(u32),
    Leaves,
    /// Tiles whose bounding volume meets this world-space box.
    Intersects {
        min: [f64; 3],
        max: [f64; 3],
    },
}

/// One open tileset file.
struct Doc {
    json: Value,
    rel: String,
    /// Tileset files from the root to this one, to refuse cycles.
    chain: Vec<String>,
    /// This file and the metadata schema it names, for copying verbatim.
    files: Vec<String>,
    z_up: bool,
}

struct ImplicitRoot {
    doc: Arc<Doc>,
    octree: bool,
    subtree_levels: u32,
    available_levels: u32,
    subtrees: String,
    contents: Vec<String>,
    volume: BoundingVolume,
    transform: Mat4,
    refine: Refine,
    geometric_error: f64,
    level: u32,
    id: String,
}

impl ImplicitRoot {
    fn branching(&self) -> u64 {
        if self.octree {
            8
        } else {
            4
        }
    }
}

enum Pending {
    Explicit {
        doc: Arc<Doc>,
        pointer: String,
        parent: Mat4,
        level: u32,
        refine: Refine,
    },
    /// An implicit tile at (level, x, y, z), in a subtree rooted at `root_of` whose availability
    /// is loaded (or `None`: this tile is a subtree root whose file is read when it is visited).
    Implicit {
        imp: Arc<ImplicitRoot>,
        at: [u32; 4],
        subtree: Option<(Arc<Subtree>, [u32; 4])>,
    },
}

/// A 3D Tiles tileset.
pub struct Tileset {
    root: PathBuf,
    doc: Arc<Doc>,
}

impl Tileset {
    pub fn open(path: &Path) -> Result<Self> {
        let root = path.parent().unwrap_or(Path::new("")).to_path_buf();
        let rel = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let doc = Arc::new(read_doc(&root, &rel, Vec::new())?);
        Ok(Tileset { root, doc })
    }

    /// The folder every URI is confined to.
    pub fn root_dir(&self) -> &Path {
        &self.root
    }

    /// The root tileset's file name.
    pub fn file_name(&self) -> &str {
        &self.doc.rel
    }

    /// `asset.version` ("1.0", "1.1", ...).
    pub fn version(&self) -> Option<&str> {
        self.doc.json["asset"]["version"].as_str()
    }

    pub fn json(&self) -> &Value {
        &self.doc.json
    }

    /// Walks the tree depth-first, reading external tilesets and subtrees as it reaches them.
    pub fn tiles(&self, filter: Filter) -> Tiles<'_> {
        Tiles {
            set: self,
            filter,
            stack: vec![Pending::Explicit {
                doc: self.doc.clone(),
                pointer: "/root".into(),
                parent: mesh::IDENTITY,
                level: 0,
                refine: Refine::Replace,
            }],
            resources: self.doc.files.clone(),
        }
    }

    /// Reads and decodes one content file of a tile.
    pub fn load_content(&self, rel: &str) -> Result<Content> {
        let bytes = paths::read(&paths::join(&self.root, rel))?;
        let (bytes, gzip) = content::gunzip_if_needed(bytes, rel)?;
        Ok(Content {
            rel: rel.to_string(),
            gzip,
            data: content::parse(bytes, &self.root, rel)?,
        })
    }

    /// The tile's triangle meshes with world transforms (tile transform × RTC × Y-up→Z-up × node).
    pub fn tile_meshes(&self, tile: &Tile) -> Result<Vec<TriangleMesh>> {
        let mut out = Vec::new();
        for rel in &tile.contents {
            let c = self.load_content(rel)?;
            for (_, meshes) in self.content_meshes(tile, &c)? {
                out.extend(meshes);
            }
        }
        Ok(out)
    }

    /// The triangle meshes of one of the tile's contents, with world transforms, per model in
    /// the order of `content.data.assets`: a mesh's image indices refer to its own model.
    pub fn content_meshes<'c>(
        &self,
        tile: &Tile,
        content: &'c Content,
    ) -> Result<Vec<(&'c GltfAsset, Vec<TriangleMesh>)>> {
        let mut out = Vec::new();
        for (asset, to_tile) in content.data.assets(tile.gltf_z_up) {
            let frame = mesh::mul(&tile.transform, &to_tile);
            let mut meshes = asset.meshes()?;
            for m in &mut meshes {
                m.transform = mesh::mul(&frame, &m.transform);
            }
            out.push((asset, meshes));
        }
        Ok(out)
    }
}

fn read_doc(root: &Path, rel: &str, mut chain: Vec<String>) -> Result<Doc> {
    if chain.iter().any(|c| c == rel) {
        chain.push(rel.to_string());
        return Err(Error::Cycle {
            chain: chain.join(" -> "),
        });
    }
    chain.push(rel.to_string());
    let bytes = paths::read(&paths::join(root, rel))?;
    let (bytes, _) = content::gunzip_if_needed(bytes, rel)?;
    let json: Value = serde_json::from_slice(&bytes).map_err(|e| Error::json(rel, e))?;
    if !json["root"].is_object() {
        return Err(Error::malformed(
            rel,
            "a tileset needs a \"root\" tile object",
        ));
    }
    if !json["asset"]["version"].is_string() {
        return Err(Error::malformed(rel, "a tileset needs asset.version"));
    }
    let mut files = vec![rel.to_string()];
    if let Some(schema) = json["schemaUri"].as_str() {
        files.push(paths::resolve(rel, schema, rel)?);
    }
    let z_up = json["asset"]["gltfUpAxis"]
        .as_str()
        .is_some_and(|a| a.eq_ignore_ascii_case("z"));
    Ok(Doc {
        json,
        rel: rel.to_string(),
        chain,
        files,
        z_up,
    })
}

fn is_tileset_uri(rel: &str) -> bool {
    rel.to_ascii_lowercase().ends_with(".json")
}

/// A lazy depth-first walk over a tileset. Yields `Err` once and stops when a file is bad.
pub struct Tiles<'a> {
    set: &'a Tileset,
    filter: Filter,
    stack: Vec<Pending>,
    resources: Vec<String>,
}

impl Tiles<'_> {
    /// Tileset and subtree files read so far (paths below the root), for copying them verbatim.
    pub fn take_resources(&mut self) -> Vec<String> {
        std::mem::take(&mut self.resources)
    }

    /// Whether to look below a tile at `level` with this volume.
    fn descend(&self, level: u32, bv: &BoundingVolume, t: &Mat4) -> bool {
        match self.filter {
            Filter::Level(l) => level < l,
            Filter::Intersects { min, max } => {
                let (lo, hi) = bv.world_aabb(t);
                (0..3).all(|d| lo[d] <= max[d] && hi[d] >= min[d])
            }
            Filter::All | Filter::Leaves => true,
        }
    }

    fn accept(&self, tile: &Tile) -> bool {
        match self.filter {
            Filter::All => true,
            Filter::Level(l) => tile.level == l,
            Filter::Leaves => tile.leaf,
            Filter::Intersects { .. } => {
                self.descend(tile.level, &tile.bounding_volume, &tile.transform)
            }
        }
    }

    fn visit_explicit(
        &mut self,
        doc: Arc<Doc>,
        pointer: String,
        parent: Mat4,
        level: u32,
        refine: Refine,
    ) -> Result<Option<Tile>> {
        let what = format!("{}: tile {pointer}", doc.rel);
        let t = doc
            .json
            .pointer(&pointer)
            .ok_or_else(|| Error::malformed(&what, "tile is missing"))?;
        let transform = match t.get("transform") {
            None => parent,
            Some(m) => {
                let v: Vec<f64> = m
                    .as_array()
                    .map(|a| a.iter().filter_map(Value::as_f64).collect())
                    .unwrap_or_default();
                if v.len() != 16 {
                    return Err(Error::malformed(&what, "transform must be 16 numbers"));
                }
                mesh::mul(&parent, &std::array::from_fn(|i| v[i]))
            }
        };
        let refine = match t["refine"].as_str().map(str::to_ascii_uppercase).as_deref() {
            None => refine,
            Some("ADD") => Refine::Add,
            Some("REPLACE") => Refine::Replace,
            Some(other) => {
                return Err(Error::malformed(
                    &what,
                    format!("refine {other:?} is neither ADD nor REPLACE"),
                ))
            }
        };
        let bv = BoundingVolume::parse(&t["boundingVolume"], &what)?;
        let geometric_error = t["geometricError"]
            .as_f64()
            .ok_or_else(|| Error::malformed(&what, "geometricError is missing"))?;
        let implicit = t
            .get("implicitTiling")
            .or(t["extensions"].get("3DTILES_implicit_tiling"));
        let mut uris: Vec<&str> = Vec::new();
        for c in
            std::iter::once(&t["content"]).chain(t["contents"].as_array().into_iter().flatten())
        {
            // 1.0 before its release used `url`.
            if let Some(u) = c["uri"].as_str().or(c["url"].as_str()) {
                uris.push(u);
            }
        }
        if let Some(imp) = implicit {
            let imp = self.implicit_root(
                &doc,
                imp,
                &what,
                uris,
                bv,
                transform,
                refine,
                geometric_error,
                level,
                pointer,
            )?;
            return self.visit_implicit(Arc::new(imp), [0; 4], None);
        }
        let mut contents = Vec::new();
        let mut externals = Vec::new();
        for u in uris {
            let rel = paths::resolve(&doc.rel, u, &what)?;
            if is_tileset_uri(&rel) {
                externals.push(rel);
            } else {
                contents.push(rel);
            }
        }
        let children = t["children"].as_array().map_or(0, Vec::len);
        let leaf = children == 0 && externals.is_empty();
        if self.descend(level, &bv, &transform) {
            for rel in externals.into_iter().rev() {
                let ext = Arc::new(read_doc(&self.set.root, &rel, doc.chain.clone())?);
                self.resources.extend(ext.files.iter().cloned());
                self.stack.push(Pending::Explicit {
                    doc: ext,
                    pointer: "/root".into(),
                    parent: transform,
                    level: level + 1,
                    refine,
                });
            }
            for i in (0..children).rev() {
                self.stack.push(Pending::Explicit {
                    doc: doc.clone(),
                    pointer: format!("{pointer}/children/{i}"),
                    parent: transform,
                    level: level + 1,
                    refine,
                });
            }
        }
        Ok(Some(Tile {
            id: format!("{}#{pointer}", doc.rel),
            level,
            transform,
            bounding_volume: bv,
            geometric_error,
            refine,
            contents,
            leaf,
            gltf_z_up: doc.z_up,
        }))
    }

    #[allow(clippy::too_many_arguments)]
    fn implicit_root(
        &self,
        doc: &Arc<Doc>,
        imp: &Value,
        what: &str,
        uris: Vec<&str>,
        volume: BoundingVolume,
        transform: Mat4,
        refine: Refine,
        geometric_error: f64,
        level: u32,
        pointer: String,
    ) -> Result<ImplicitRoot> {
        let octree = match imp["subdivisionScheme"].as_str() {
            Some("QUADTREE") => false,
            Some("OCTREE") => true,
            other => {
                return Err(Error::malformed(
                    what,
                    format!(
                        "implicitTiling.subdivisionScheme {other:?} is neither QUADTREE nor OCTREE"
                    ),
                ))
            }
        };
        let subtree_levels = imp["subtreeLevels"]
            .as_u64()
            .filter(|l| (1..=MAX_SUBTREE_LEVELS).contains(l));
        // 1.1 counts levels; the earlier extension gave the deepest level's index.
        let available = imp["availableLevels"]
            .as_u64()
            .or(imp["maximumLevel"].as_u64().map(|m| m + 1));
        let (Some(subtree_levels), Some(available)) = (
            subtree_levels,
            available.filter(|l| (1..=MAX_IMPLICIT_LEVELS).contains(l)),
        ) else {
            return Err(Error::malformed(
                what,
                format!("implicitTiling needs subtreeLevels in 1..={MAX_SUBTREE_LEVELS} and availableLevels in 1..={MAX_IMPLICIT_LEVELS}"),
            ));
        };
        let subtrees = imp["subtrees"]["uri"]
            .as_str()
            .or(imp["subtrees"]["url"].as_str())
            .ok_or_else(|| Error::malformed(what, "implicitTiling.subtrees.uri is missing"))?;
        Ok(ImplicitRoot {
            doc: doc.clone(),
            octree,
            subtree_levels: subtree_levels as u32,
            available_levels: available as u32,
            subtrees: subtrees.to_string(),
            contents: uris.into_iter().map(str::to_string).collect(),
            volume,
            transform,
            refine,
            geometric_error,
            level,
            id: format!("{}#{pointer}", doc.rel),
        })
    }

    fn visit_implicit(
        &mut self,
        imp: Arc<ImplicitRoot>,
        at: [u32; 4],
        subtree: Option<(Arc<Subtree>, [u32; 4])>,
    ) -> Result<Option<Tile>> {
        let [l, x, y, z] = at;
        let xyz = [x, y, z];
        let what = format!("{} implicit tile {l}/{x}/{y}/{z}", imp.id);
        let n = imp.branching();
        let (subtree, sroot) = match subtree {
            Some(s) => s,
            None => {
                let rel = paths::resolve(
                    &imp.doc.rel,
                    &implicit::expand(&imp.subtrees, l, xyz),
                    &what,
                )?;
                let s = implicit::read_subtree(&self.set.root, &rel, n, imp.subtree_levels)?;
                self.resources.push(rel);
                self.resources.extend(s.files.iter().cloned());
                (Arc::new(s), at)
            }
        };
        let local_level = l - sroot[0];
        let local = |c: [u32; 4], lvl: u32| -> Vec<u32> {
            let dims = if imp.octree { 3 } else { 2 };
            (1..=dims).map(|d| c[d] - (sroot[d] << lvl)).collect()
        };
        let bit =
            implicit::level_offset(n, local_level) + implicit::morton(&local(at, local_level));
        if !subtree.tiles.get(bit) {
            return Ok(None);
        }
        let mut contents = Vec::new();
        for (i, template) in imp.contents.iter().enumerate() {
            if subtree.contents.get(i).is_some_and(|a| a.get(bit)) {
                let rel = paths::resolve(&imp.doc.rel, &implicit::expand(template, l, xyz), &what)?;
                contents.push(rel);
            }
        }
        let bv = implicit::subdivide(&imp.volume, imp.octree, l, xyz, &what)?;
        let mut children = Vec::new();
        if l + 1 < imp.available_levels {
            for c in (0..n as u32).rev() {
                let child = [
                    l + 1,
                    2 * x + (c & 1),
                    2 * y + (c >> 1 & 1),
                    2 * z + (c >> 2 & 1),
                ];
                if local_level + 1 < imp.subtree_levels {
                    let cbit = implicit::level_offset(n, local_level + 1)
                        + implicit::morton(&local(child, local_level + 1));
                    if subtree.tiles.get(cbit) {
                        children.push(Pending::Implicit {
                            imp: imp.clone(),
                            at: child,
                            subtree: Some((subtree.clone(), sroot)),
                        });
                    }
                } else if subtree
                    .child_subtrees
                    .get(implicit::morton(&local(child, imp.subtree_levels)))
                {
                    children.push(Pending::Implicit {
                        imp: imp.clone(),
                        at: child,
                        subtree: None,
                    });
                }
            }
        }
        let leaf = children.is_empty();
        let level = imp.level + l;
        if self.descend(level, &bv, &imp.transform) {
            self.stack.extend(children);
        }
        Ok(Some(Tile {
            id: format!(
                "{}/{l}/{x}/{y}{}",
                imp.id,
                if imp.octree {
                    format!("/{z}")
                } else {
                    String::new()
                }
            ),
            level,
            transform: imp.transform,
            bounding_volume: bv,
            geometric_error: imp.geometric_error / (1u64 << l) as f64,
            refine: imp.refine,
            contents,
            leaf,
            gltf_z_up: imp.doc.z_up,
        }))
    }
}

impl Iterator for Tiles<'_> {
    type Item = Result<Tile>;

    fn next(&mut self) -> Option<Result<Tile>> {
        while let Some(p) = self.stack.pop() {
            let visited = match p {
                Pending::Explicit {
                    doc,
                    pointer,
                    parent,
                    level,
                    refine,
                } => self.visit_explicit(doc, pointer, parent, level, refine),
                Pending::Implicit { imp, at, subtree } => self.visit_implicit(imp, at, subtree),
            };
            match visited {
                Ok(Some(tile)) if self.accept(&tile) => return Some(Ok(tile)),
                Ok(_) => {}
                Err(e) => {
                    self.stack.clear();
                    return Some(Err(e));
                }
            }
        }
        None
    }
}
