//! The 3D semantic texture: per region, a label texture in the region's UV space (one class id
//! per texel, [`SemanticMap`]), from the first of these that the scene carries:
//! 1. StyleCity's `seg_texture_index.png` beside an OBJ ([`Source::SegTexture`], read when the
//!    scene opens);
//! 2. glTF `EXT_mesh_features` feature IDs, from a feature ID texture or a `_FEATURE_ID_n`
//!    attribute, whose `EXT_structural_metadata` property table gives each feature a class name
//!    (a STRING or ENUM property, the first named class, classification, semantic, label,
//!    category or type, else the first such property), mapped by the user's class map, else by
//!    [`crate::labels::NAME_TABLE`] ([`Source::MeshFeatures`]);
//! 3. the demo city's atlases: a material's `extras.stylecity_semantic.index` names the texture of
//!    its label image ([`Source::CityAtlases`]);
//! 4. material and mesh names, by the class map, else the name table ([`Source::Names`]);
//! 5. the heuristic ([`Source::Heuristic`]) for every triangle that none of these labels.
//!
//! The heuristic looks at each triangle and at the texels it covers. Geometry: a face whose
//! normal is within 37° of the up direction is ground (road) when it lies no higher than
//! [`GROUND_BAND`] above the ground level (the height with the most upward-facing area), else
//! roof (building); any other face is a façade (building). Colour, per texel: vegetation hues make plant, saturated blue on the ground makes
//! water. It cannot tell windows, lights, people or cars (their terms then re-match up the
//! hierarchy), and mistakes a green roof for plant and a grey canal for road.
//!
//! Per-triangle sources (feature ID attributes, names, the heuristic) are drawn into the label
//! texture at the texels whose centres the triangle covers in UV space, then grown by two
//! texels so that the gutters and thin triangles that cover no centre are labelled too. A texture
//! coordinate set other than the base colour's, and `KHR_texture_transform` on a feature ID
//! texture, are not supported: such features are ignored, with a warning.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use glam::Vec3;
use serde_json::Value;
use stylecity_tiles::gltf::GltfAsset;

use super::{hue_sat, Class};
use crate::error::{Error, Result};
use crate::scene::{RenderScene, SemanticMap, Wrap};

/// Where a region's labels came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Source {
    /// StyleCity's `seg_texture_index.png` beside an OBJ.
    SegTexture,
    /// glTF `EXT_mesh_features` feature IDs, named through `EXT_structural_metadata`.
    MeshFeatures,
    /// The demo city's label atlases (`extras.stylecity_semantic`).
    CityAtlases,
    /// Material and mesh names, by the class map or the name table.
    Names,
    /// The geometry-and-colour guess, for triangles no other source labels.
    Heuristic,
}

impl Source {
    /// Snake-case name, as the summary line's `labels=` lists it.
    pub fn name(self) -> &'static str {
        match self {
            Source::SegTexture => "seg_texture",
            Source::MeshFeatures => "mesh_features",
            Source::CityAtlases => "city_atlases",
            Source::Names => "names",
            Source::Heuristic => "heuristic",
        }
    }
}

/// The height above the ground level, as a share of the scene's height (at least half a
/// metre), below which an upward face is ground.
pub const GROUND_BAND: f32 = 0.03;

/// The user's names for classes (`--class-map JSON`: an object of names, or feature ids as
/// strings, to class names or ids, e.g. `{"Vegetation": "plant", "12": 6}`), looked up without
/// case before the name table.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ClassMap(BTreeMap<String, Class>);

impl ClassMap {
    /// Reads a class map from a JSON file (`--class-map`); see [`ClassMap::from_json`].
    pub fn load(path: &Path) -> Result<ClassMap> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let json: Value = serde_json::from_str(&text)
            .map_err(|e| Error::format(path, format!("the class map is not JSON: {e}")))?;
        Self::from_json(&json).map_err(|m| Error::format(path, m))
    }

    /// Parses a class map object; keys are lower-cased, values are class names (any case) or ids
    /// 0-8. The error says which entry is wrong.
    pub fn from_json(json: &Value) -> std::result::Result<ClassMap, String> {
        let obj = json
            .as_object()
            .ok_or("the class map is an object of names to classes")?;
        let mut out = BTreeMap::new();
        for (k, v) in obj {
            let class = match v {
                Value::String(s) => Class::ALL
                    .into_iter()
                    .find(|c| c.name() == s.to_lowercase()),
                Value::Number(n) => n.as_u64().and_then(|n| Class::from_id(n.min(255) as u8)),
                _ => None,
            };
            let class = class.ok_or(format!(
                "class map entry {k:?}: {v} is not a class (sky, building, window, road, person, plant, car, water, lights, or 0-8)"
            ))?;
            out.insert(k.to_lowercase(), class);
        }
        Ok(ClassMap(out))
    }

    /// The class of a name: the user's entry, else the name table.
    pub fn class_of(&self, name: &str) -> Option<Class> {
        self.0
            .get(&name.to_lowercase())
            .copied()
            .or_else(|| Class::from_name(name))
    }
}

/// Every region's label texture and where it came from.
pub struct SceneLabels {
    /// One label texture per region, by region id.
    pub maps: Vec<SemanticMap>,
    /// Per region, the sources that drew into its label texture.
    pub sources: Vec<BTreeSet<Source>>,
}

impl SceneLabels {
    /// The sources used, in order, joined by '+' (the summary line's `labels=`).
    pub fn summary(&self) -> String {
        let all: BTreeSet<Source> = self.sources.iter().flatten().copied().collect();
        let names: Vec<&str> = all.into_iter().map(Source::name).collect();
        names.join("+")
    }

    /// Gives the scene these labels (the G-buffer's semantic channel reads them).
    pub fn apply(&self, scene: &mut RenderScene) {
        scene.semantic_maps = self.maps.iter().cloned().map(Some).collect();
    }
}

/// A label texture being drawn: 0 where nothing has been drawn yet.
struct Canvas {
    width: u32,
    height: u32,
    labels: Vec<u8>,
}

impl Canvas {
    fn new(width: u32, height: u32) -> Canvas {
        Canvas {
            width,
            height,
            labels: vec![0; width as usize * height as usize],
        }
    }

    /// The texels whose centres the UV triangle covers, folded by `wrap`. A triangle that
    /// repeats the texture more than four times over covers every texel once instead.
    fn covered(&self, uv: [[f32; 2]; 3], wrap: [Wrap; 2]) -> Vec<usize> {
        let (w, h) = (self.width as f64, self.height as f64);
        let p = uv.map(|[u, v]| [u as f64 * w, v as f64 * h]);
        let lo = |d: usize| p.iter().map(|q| q[d]).fold(f64::INFINITY, f64::min);
        let hi = |d: usize| p.iter().map(|q| q[d]).fold(f64::NEG_INFINITY, f64::max);
        let (x0, x1) = ((lo(0) - 0.5).floor() as i64, (hi(0) - 0.5).ceil() as i64);
        let (y0, y1) = ((lo(1) - 0.5).floor() as i64, (hi(1) - 0.5).ceil() as i64);
        if ((x1 - x0 + 1) as f64) * ((y1 - y0 + 1) as f64) > 4.0 * w * h {
            return (0..self.labels.len()).collect();
        }
        let area =
            (p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]);
        let mut out = Vec::new();
        if area == 0.0 {
            return out;
        }
        for y in y0..=y1 {
            for x in x0..=x1 {
                let c = [x as f64 + 0.5, y as f64 + 0.5];
                let edge = |a: [f64; 2], b: [f64; 2]| {
                    ((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])) / area
                };
                let (e0, e1, e2) = (edge(p[1], p[2]), edge(p[2], p[0]), edge(p[0], p[1]));
                if e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0 {
                    let (fx, fy) = (wrap[0].fold(x, self.width), wrap[1].fold(y, self.height));
                    out.push((fy * self.width + fx) as usize);
                }
            }
        }
        out
    }

    /// Draws `class` at the texels the UV triangle covers.
    fn draw(&mut self, uv: [[f32; 2]; 3], wrap: [Wrap; 2], class: u8) {
        for i in self.covered(uv, wrap) {
            self.labels[i] = class;
        }
    }

    /// Grows the drawn labels into undrawn 4-neighbours, `times` times.
    fn grow(&mut self, times: u32) {
        let (w, h) = (self.width as usize, self.height as usize);
        for _ in 0..times {
            let before = self.labels.clone();
            for y in 0..h {
                for x in 0..w {
                    if before[y * w + x] != 0 {
                        continue;
                    }
                    let around = [
                        (x > 0).then(|| y * w + x - 1),
                        (x + 1 < w).then(|| y * w + x + 1),
                        (y > 0).then(|| (y - 1) * w + x),
                        (y + 1 < h).then(|| (y + 1) * w + x),
                    ];
                    if let Some(l) = around
                        .into_iter()
                        .flatten()
                        .map(|i| before[i])
                        .find(|&l| l != 0)
                    {
                        self.labels[y * w + x] = l;
                    }
                }
            }
        }
    }

    fn into_map(self) -> SemanticMap {
        SemanticMap {
            width: self.width,
            height: self.height,
            labels: self.labels,
        }
    }
}

/// Labels every region of `scene` from the first source that has them (module documentation).
pub fn label_scene(scene: &RenderScene, class_map: &ClassMap) -> Result<SceneLabels> {
    let regions = scene.regions().to_vec();
    let mut maps: Vec<Option<SemanticMap>> = scene.semantic_maps.clone();
    maps.resize(regions.len(), None);
    let mut sources: Vec<BTreeSet<Source>> = maps
        .iter()
        .map(|m| m.iter().map(|_| Source::SegTexture).collect())
        .collect();
    let mut canvases: Vec<Canvas> = regions
        .iter()
        .map(|r| Canvas::new(r.width, r.height))
        .collect();
    if let Some(asset) = open_gltf(scene)? {
        let file = scene
            .path()
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let region_of = |image: usize| {
            regions
                .iter()
                .position(|r| r.file == file && r.image == image)
        };
        for (r, done) in mesh_features(&asset, class_map, &region_of, &mut canvases)? {
            if maps[r].is_none() && done {
                sources[r].insert(Source::MeshFeatures);
            }
        }
        for (r, map) in city_atlases(&asset, &region_of)? {
            if maps[r].is_none() && sources[r].is_empty() {
                maps[r] = Some(map);
                sources[r].insert(Source::CityAtlases);
            }
        }
        for mesh in asset.meshes().map_err(tiles_err(scene.path()))? {
            let (Some(image), Some(uvs)) = (mesh.base_color_image, &mesh.uvs) else {
                continue;
            };
            let Some(r) = region_of(image) else { continue };
            if maps[r].is_some() || sources[r].contains(&Source::MeshFeatures) {
                continue;
            }
            let material = mesh
                .material
                .and_then(|m| asset.document().materials.get(m));
            let names = [material.and_then(|m| m.name.clone()), mesh.name.clone()];
            let Some(class) = names.iter().flatten().find_map(|n| class_map.class_of(n)) else {
                continue;
            };
            sources[r].insert(Source::Names);
            for t in mesh.indices.chunks_exact(3) {
                let uv = [0, 1, 2].map(|k| uvs[t[k] as usize]);
                canvases[r].draw(uv, regions[r].wrap, class as u8);
            }
        }
    }
    heuristic(scene, &maps, &mut canvases, &mut sources)?;
    let maps = maps
        .into_iter()
        .zip(canvases)
        .map(|(m, mut c)| {
            m.unwrap_or_else(|| {
                c.grow(2);
                c.into_map()
            })
        })
        .collect();
    Ok(SceneLabels { maps, sources })
}

fn tiles_err(path: &Path) -> impl Fn(stylecity_tiles::Error) -> Error + '_ {
    move |e| Error::format(path, e.to_string())
}

/// The scene's glTF document, when the scene is one glTF or GLB file.
fn open_gltf(scene: &RenderScene) -> Result<Option<GltfAsset>> {
    let ext = scene
        .path()
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase());
    if !matches!(ext.as_deref(), Some("gltf" | "glb")) {
        return Ok(None);
    }
    GltfAsset::open(scene.path())
        .map(Some)
        .map_err(tiles_err(scene.path()))
}

/// The base-colour image of each material.
fn material_images(asset: &GltfAsset) -> Vec<Option<usize>> {
    let doc = asset.document();
    doc.materials
        .iter()
        .map(|m| {
            let t = m.pbr_metallic_roughness.base_color_texture.as_ref()?;
            Some(doc.textures.get(t.index.value())?.source.value())
        })
        .collect()
}

/// The demo city's label images: per region, the decoded image that its material's
/// `extras.stylecity_semantic.index` names.
fn city_atlases(
    asset: &GltfAsset,
    region_of: &dyn Fn(usize) -> Option<usize>,
) -> Result<Vec<(usize, SemanticMap)>> {
    let doc = asset.document();
    let images = material_images(asset);
    let mut out = Vec::new();
    for (m, material) in doc.materials.iter().enumerate() {
        let Some(extras) = &material.extras else {
            continue;
        };
        let extras: Value = serde_json::from_str(extras.get()).unwrap_or(Value::Null);
        let Some(tex) = extras["stylecity_semantic"]["index"].as_u64() else {
            continue;
        };
        let (Some(image), Some(texture)) = (images[m], doc.textures.get(tex as usize)) else {
            continue;
        };
        let Some(r) = region_of(image) else { continue };
        let img = asset
            .decode_image(texture.source.value())
            .map_err(|e| Error::InvalidInput(e.to_string()))?;
        out.push((r, SemanticMap::from_image(&img)));
    }
    Ok(out)
}

/// The class of each feature of each property table of `EXT_structural_metadata`.
fn feature_classes(asset: &GltfAsset, class_map: &ClassMap) -> Result<Vec<Vec<Option<Class>>>> {
    let doc = asset.document();
    let Some(meta) = doc
        .extensions
        .as_ref()
        .and_then(|e| e.others.get("EXT_structural_metadata"))
    else {
        return Ok(Vec::new());
    };
    let bad = |m: String| Error::InvalidInput(format!("EXT_structural_metadata: {m}"));
    let schema = &meta["schema"];
    let mut out = Vec::new();
    for (t, table) in meta["propertyTables"]
        .as_array()
        .into_iter()
        .flatten()
        .enumerate()
    {
        let count = table["count"].as_u64().unwrap_or(0) as usize;
        let class = &schema["classes"][table["class"].as_str().unwrap_or_default()];
        let properties = class["properties"].as_object();
        let usable = |(name, p): &(&String, &Value)| {
            let ty = p["type"].as_str().unwrap_or_default();
            let scalar = p.get("array").and_then(Value::as_bool) != Some(true);
            table["properties"].get(name.as_str()).is_some()
                && scalar
                && (ty == "STRING" || ty == "ENUM")
        };
        let candidates: Vec<(&String, &Value)> = properties
            .into_iter()
            .flatten()
            .filter(|e| usable(e))
            .collect();
        let preferred = [
            "class",
            "classification",
            "semantic",
            "label",
            "category",
            "type",
        ];
        let chosen = preferred
            .iter()
            .find_map(|want| candidates.iter().find(|(n, _)| n.to_lowercase() == *want))
            .or(candidates.first());
        let Some((name, prop)) = chosen else {
            out.push(vec![None; count]);
            continue;
        };
        let values = &table["properties"][name.as_str()];
        let view = |key: &str| -> Result<Vec<u8>> {
            let v = values[key]
                .as_u64()
                .ok_or_else(|| bad(format!("property table {t}: {name} has no {key}")))?;
            let (bytes, _) = asset.view(v as usize).map_err(|e| bad(e.to_string()))?;
            Ok(bytes.to_vec())
        };
        let names: Vec<String> = if prop["type"] == "STRING" {
            let data = view("values")?;
            let offsets = view("stringOffsets")?;
            let width = offset_width(values["stringOffsetType"].as_str().unwrap_or("UINT32"));
            let offset = |i: usize| read_uint(&offsets, i, width);
            (0..count)
                .map(|i| {
                    let (a, b) = (offset(i)?, offset(i + 1)?);
                    let s = data.get(a..b).ok_or_else(|| {
                        bad(format!(
                            "property table {t}: string {i} is outside its buffer view"
                        ))
                    })?;
                    Ok(String::from_utf8_lossy(s).into_owned())
                })
                .collect::<Result<_>>()?
        } else {
            let enum_def = &schema["enums"][prop["enumType"].as_str().unwrap_or_default()];
            let width = offset_width(enum_def["valueType"].as_str().unwrap_or("UINT16"));
            let data = view("values")?;
            let by_value: BTreeMap<u64, String> = enum_def["values"]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(|e| Some((e["value"].as_u64()?, e["name"].as_str()?.to_string())))
                .collect();
            (0..count)
                .map(|i| {
                    Ok(by_value
                        .get(&(read_uint(&data, i, width)? as u64))
                        .cloned()
                        .unwrap_or_default())
                })
                .collect::<Result<_>>()?
        };
        out.push(names.iter().map(|n| class_map.class_of(n)).collect());
    }
    Ok(out)
}

fn offset_width(ty: &str) -> usize {
    match ty {
        "UINT8" | "INT8" => 1,
        "UINT16" | "INT16" => 2,
        "UINT64" | "INT64" => 8,
        _ => 4,
    }
}

fn read_uint(bytes: &[u8], i: usize, width: usize) -> Result<usize> {
    let b = bytes.get(i * width..(i + 1) * width).ok_or_else(|| {
        Error::InvalidInput(format!(
            "EXT_structural_metadata: value {i} is outside its buffer view"
        ))
    })?;
    Ok(b.iter().rev().fold(0usize, |v, &x| (v << 8) | x as usize))
}

/// Draws every `EXT_mesh_features` feature ID set that has classes into its region's canvas;
/// returns the regions drawn.
fn mesh_features(
    asset: &GltfAsset,
    class_map: &ClassMap,
    region_of: &dyn Fn(usize) -> Option<usize>,
    canvases: &mut [Canvas],
) -> Result<Vec<(usize, bool)>> {
    let doc = asset.document();
    let tables = feature_classes(asset, class_map)?;
    let images = material_images(asset);
    let bad = |m: String| Error::InvalidInput(format!("EXT_mesh_features: {m}"));
    let mut drawn = Vec::new();
    for (mi, mesh) in doc.meshes.iter().enumerate() {
        for (pi, p) in mesh.primitives.iter().enumerate() {
            let Some(ext) = p
                .extensions
                .as_ref()
                .and_then(|e| e.others.get("EXT_mesh_features"))
            else {
                continue;
            };
            let image = p
                .material
                .and_then(|m| images.get(m.value()).copied().flatten());
            let Some(r) = image.and_then(region_of) else {
                continue;
            };
            // The feature id's class: the property table's, else the class map's entry for it.
            for ids in ext["featureIds"].as_array().into_iter().flatten() {
                let table = ids["propertyTable"]
                    .as_u64()
                    .and_then(|t| tables.get(t as usize));
                let null = ids["nullFeatureId"].as_u64();
                let class_of = |id: u64| -> u8 {
                    if Some(id) == null {
                        return 0;
                    }
                    let class = match table {
                        Some(t) => t.get(id as usize).copied().flatten(),
                        None => class_map.0.get(&id.to_string()).copied(),
                    };
                    class.map_or(0, |c| c as u8)
                };
                if let Some(tex) = ids.get("texture") {
                    if tex["texCoord"].as_u64().unwrap_or(0) != 0 {
                        log::warn!("mesh {mi} primitive {pi}: a feature ID texture on TEXCOORD_{} is ignored", tex["texCoord"]);
                        continue;
                    }
                    let t = tex["index"]
                        .as_u64()
                        .and_then(|t| doc.textures.get(t as usize))
                        .ok_or_else(|| bad(format!("mesh {mi} primitive {pi}: no such texture")))?;
                    let img = asset
                        .decode_image(t.source.value())
                        .map_err(|e| bad(e.to_string()))?;
                    let channels: Vec<usize> = match tex["channels"].as_array() {
                        Some(c) => c
                            .iter()
                            .filter_map(|v| v.as_u64())
                            .map(|v| v as usize)
                            .collect(),
                        None => vec![0],
                    };
                    let id_at = |x: u32, y: u32| {
                        let px = img.get_pixel(x, y).0;
                        channels
                            .iter()
                            .rev()
                            .fold(0u64, |v, &c| (v << 8) | px[c.min(3)] as u64)
                    };
                    // The feature texture in the region's UV space, at the texture's own size.
                    let mut canvas = Canvas::new(img.width(), img.height());
                    for y in 0..img.height() {
                        for x in 0..img.width() {
                            canvas.labels[(y * img.width() + x) as usize] = class_of(id_at(x, y));
                        }
                    }
                    canvases[r] = canvas;
                    drawn.push((r, true));
                } else if let Some(attr) = ids["attribute"].as_u64() {
                    let semantic = format!("_FEATURE_ID_{attr}");
                    let acc = |name: &str| {
                        p.attributes.iter().find_map(|(k, v)| {
                            let key = serde_json::to_value(k).ok()?;
                            (key.as_str() == Some(name)).then(|| v.value())
                        })
                    };
                    let (Some(fa), Some(ua)) = (acc(&semantic), acc("TEXCOORD_0")) else {
                        log::warn!("mesh {mi} primitive {pi}: {semantic} or TEXCOORD_0 is missing; its features are ignored");
                        continue;
                    };
                    let (fid, _) = asset.read_accessor(fa).map_err(|e| bad(e.to_string()))?;
                    let (uv, _) = asset.read_accessor(ua).map_err(|e| bad(e.to_string()))?;
                    let idx: Vec<u32> = match p.indices {
                        Some(i) => asset
                            .read_accessor(i.value())
                            .map_err(|e| bad(e.to_string()))?
                            .0
                            .iter()
                            .map(|&v| v as u32)
                            .collect(),
                        None => (0..fid.len() as u32).collect(),
                    };
                    let n = fid.len().min(uv.len() / 2);
                    for t in idx.chunks_exact(3) {
                        if t.iter().any(|&i| i as usize >= n) {
                            return Err(bad(format!(
                                "mesh {mi} primitive {pi}: index out of range"
                            )));
                        }
                        let corner = |k: usize| {
                            [
                                uv[2 * t[k] as usize] as f32,
                                uv[2 * t[k] as usize + 1] as f32,
                            ]
                        };
                        let label = class_of(fid[t[0] as usize] as u64);
                        canvases[r].draw(
                            [corner(0), corner(1), corner(2)],
                            [Wrap::Repeat; 2],
                            label,
                        );
                    }
                    drawn.push((r, true));
                }
            }
        }
    }
    Ok(drawn)
}

/// The heuristic (module documentation), for the texels of every region that no source
/// labelled (a region labelled by names in part gets it for its other triangles).
fn heuristic(
    scene: &RenderScene,
    maps: &[Option<SemanticMap>],
    canvases: &mut [Canvas],
    sources: &mut [BTreeSet<Source>],
) -> Result<()> {
    let todo: Vec<usize> = (0..canvases.len())
        .filter(|&r| maps[r].is_none() && !sources[r].contains(&Source::MeshFeatures))
        .collect();
    if todo.is_empty() {
        return Ok(());
    }
    let up = scene.up.normalize_or_zero();
    let heights = scene
        .chunks
        .iter()
        .flat_map(|c| c.vertices.iter().map(|v| Vec3::from(v.position).dot(up)));
    let (low, high) = heights.fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), y| {
        (l.min(y), h.max(y))
    });
    let band = (GROUND_BAND * (high - low)).max(0.5);
    // The ground level: the height bin (a quarter of the band) holding the most upward-facing
    // area, which in a city is the streets, not a canal bed or the roofs.
    let bin = band / 4.0;
    let mut area_at: BTreeMap<i64, f32> = BTreeMap::new();
    for c in &scene.chunks {
        for t in c.indices.chunks_exact(3) {
            let p = [0, 1, 2].map(|k| Vec3::from(c.vertices[t[k] as usize].position));
            let cross = (p[1] - p[0]).cross(p[2] - p[0]);
            if cross.normalize_or_zero().dot(up).abs() > 0.8 {
                let height = (p[0] + p[1] + p[2]).dot(up) / 3.0 - low;
                *area_at.entry((height / bin).floor() as i64).or_default() += cross.length();
            }
        }
    }
    let ground_bin = area_at
        .iter()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(&k, _)| k);
    let ground_level = (ground_bin as f32 + 0.5) * bin;
    let regions = scene.regions().to_vec();
    for r in todo {
        let texture = scene.decode_region_texture(r)?;
        let canvas = &mut canvases[r];
        let width = canvas.width as usize;
        let (sx, sy) = (
            texture.width() as f32 / canvas.width as f32,
            texture.height() as f32 / canvas.height as f32,
        );
        // Texels that several triangles share (an atlas cell used by a road and by a kerb's
        // side) take the class with the most surface: each triangle votes with its area per
        // texel covered.
        let mut votes = vec![[0.0f32; 9]; canvas.labels.len()];
        for c in scene.chunks.iter().filter(|c| c.region as usize == r) {
            for t in c.indices.chunks_exact(3) {
                let v = [0, 1, 2].map(|k| c.vertices[t[k] as usize]);
                let p = v.map(|v| Vec3::from(v.position));
                let cross = (p[1] - p[0]).cross(p[2] - p[0]);
                let upward = cross.normalize_or_zero().dot(up).abs() > 0.8;
                let height = (p[0] + p[1] + p[2]).dot(up) / 3.0 - low;
                let ground = upward && height < ground_level + band;
                let base = if ground { Class::Road } else { Class::Building };
                let texels = canvas.covered(v.map(|v| v.uv), regions[r].wrap);
                let weight = 0.5 * cross.length() / texels.len().max(1) as f32;
                for i in texels {
                    let tx = ((((i % width) as f32) + 0.5) * sx) as u32;
                    let ty = ((((i / width) as f32) + 0.5) * sy) as u32;
                    let px = texture
                        .get_pixel(tx.min(texture.width() - 1), ty.min(texture.height() - 1))
                        .0;
                    let (hue, sat) = hue_sat([px[0], px[1], px[2]].map(|v| v as f32 / 255.0));
                    let class = if (65.0..=170.0).contains(&hue) && sat >= 0.2 {
                        Class::Plant
                    } else if ground && (190.0..=250.0).contains(&hue) && sat >= 0.3 {
                        Class::Water
                    } else {
                        base
                    };
                    votes[i][class as usize] += weight.max(f32::MIN_POSITIVE);
                }
            }
        }
        let mut drew = false;
        for (label, v) in canvas.labels.iter_mut().zip(&votes) {
            let best = (1..9).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap_or(1);
            // Texels that names labelled keep their class.
            if *label == 0 && v[best] > 0.0 {
                *label = best as u8;
                drew = true;
            }
        }
        if drew {
            sources[r].insert(Source::Heuristic);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn class_maps_name_classes_by_name_or_id() {
        let json = serde_json::json!({"Vegetation": "plant", "12": 6, "Hull": "Building"});
        let map = ClassMap::from_json(&json).unwrap();
        assert_eq!(map.class_of("vegetation"), Some(Class::Plant));
        assert_eq!(map.class_of("12"), Some(Class::Car));
        assert_eq!(map.class_of("HULL"), Some(Class::Building));
        // Not in the map: the name table.
        assert_eq!(map.class_of("street_lamp"), Some(Class::Lights));
        let err = ClassMap::from_json(&serde_json::json!({"x": "boat"})).unwrap_err();
        assert!(err.contains("boat"), "{err}");
    }

    #[test]
    fn triangles_draw_the_texel_centres_they_cover() {
        let mut c = Canvas::new(4, 4);
        // The lower-left half of the texture, diagonal included.
        c.draw([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]], [Wrap::Repeat; 2], 5);
        let drawn: Vec<u8> = c.labels.clone();
        assert_eq!(drawn, [5, 0, 0, 0, 5, 5, 0, 0, 5, 5, 5, 0, 5, 5, 5, 5]);
        c.grow(1);
        assert_eq!(c.labels[1], 5);
        assert_eq!(c.labels[3], 0);
        // Repeating far past the texture: every texel once.
        let c = Canvas::new(2, 2);
        let all = c.covered([[0.0, 0.0], [0.0, 9.0], [9.0, 9.0]], [Wrap::Repeat; 2]);
        assert_eq!(all, [0, 1, 2, 3]);
        // A repeat of a small triangle folds back onto the same texels.
        let c = Canvas::new(4, 4);
        let near = c.covered([[0.0, 0.0], [0.0, 0.5], [0.5, 0.5]], [Wrap::Repeat; 2]);
        let far = c.covered([[2.0, 0.0], [2.0, 0.5], [2.5, 0.5]], [Wrap::Repeat; 2]);
        assert_eq!(near, far);
    }
}
