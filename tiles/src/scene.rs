//! The entry points the CLI uses: open any supported scene, summarise it, copy it with its
//! base-colour textures passed through a callback.

use crate::content::{self, ContentData};
use crate::error::{Error, Result};
use crate::gltf::{self, GltfAsset, ImageFormat};
use crate::obj::ObjScene;
use crate::paths;
use crate::tileset::{Filter, Tileset};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::path::{Path, PathBuf};

/// Any scene this crate reads.
pub enum Scene {
    Gltf(Box<GltfAsset>),
    Obj(ObjScene),
    Tileset(Tileset),
}

/// What `tiles info` prints.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Summary {
    /// "gltf", "glb", "obj" or "3dtiles".
    pub format: String,
    /// glTF `asset.version` or tileset `asset.version`.
    pub version: Option<String>,
    pub tiles: u64,
    /// Index = level.
    pub tiles_per_level: Vec<u64>,
    pub leaves: u64,
    /// Content files by container (b3dm, glb, gltf, cmpt, i3dm, pnts).
    pub contents: BTreeMap<String, u64>,
    pub triangles: u64,
    pub non_triangle_primitives: u64,
    /// Triangles without a base-colour texture or texture coordinates: not restyled.
    pub untextured_triangles: u64,
    /// Base-colour textures (distinct images per file).
    pub textures: u64,
    pub texels: u64,
    /// glTF extensions used by any content, and tileset extensions.
    pub extensions: BTreeSet<String>,
}

impl Summary {
    /// The one-line `key=value` form that every command prints last.
    pub fn line(&self) -> String {
        let mut s = format!("format={}", self.format);
        if let Some(v) = &self.version {
            s += &format!(" version={v}");
        }
        if self.format == "3dtiles" {
            let levels: Vec<String> = self.tiles_per_level.iter().map(u64::to_string).collect();
            s += &format!(
                " tiles={} levels={} tiles_per_level={} leaves={}",
                self.tiles,
                levels.len(),
                levels.join(","),
                self.leaves
            );
            for (k, v) in &self.contents {
                s += &format!(" {k}={v}");
            }
        }
        s += &format!(
            " triangles={} textures={} texels={}",
            self.triangles, self.textures, self.texels
        );
        if self.untextured_triangles > 0 {
            s += &format!(" untextured_triangles={}", self.untextured_triangles);
        }
        if self.non_triangle_primitives > 0 {
            s += &format!(" non_triangle_primitives={}", self.non_triangle_primitives);
        }
        if !self.extensions.is_empty() {
            s += &format!(
                " extensions={}",
                self.extensions
                    .iter()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(",")
            );
        }
        s
    }

    fn add(&mut self, st: gltf::AssetStats) {
        self.triangles += st.triangles;
        self.non_triangle_primitives += st.non_triangle_primitives;
        self.untextured_triangles += st.untextured_triangles;
        self.textures += st.textures;
        self.texels += st.texels;
        self.extensions.extend(st.extensions);
    }
}

/// How a path is to be read.
fn kind_of(path: &Path) -> Result<&'static str> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    Ok(match ext.as_str() {
        "glb" | "gltf" => "gltf",
        "obj" => "obj",
        "json" => {
            // tileset.json and model.gltf-as-.json are told apart by their top-level keys.
            let bytes = paths::read(path)?;
            let (bytes, _) = content::gunzip_if_needed(bytes, &path.display().to_string())?;
            let v: serde_json::Value = serde_json::from_slice(&bytes)
                .map_err(|e| Error::json(path.display().to_string(), e))?;
            if v.get("root").is_some() {
                "tileset"
            } else {
                "gltf"
            }
        }
        _ => {
            let head = paths::read(path)?;
            if head.starts_with(crate::glb::MAGIC) {
                "gltf"
            } else {
                return Err(Error::unsupported(
                    path.display().to_string(),
                    "this file type",
                    "open a .gltf, .glb, .obj or tileset .json file (or a folder holding tileset.json)",
                ));
            }
        }
    })
}

/// A scene's main file: a folder stands for its `tileset.json`.
pub fn main_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("tileset.json")
    } else {
        path.to_path_buf()
    }
}

impl Scene {
    /// Opens a glTF/GLB, OBJ or tileset (file, or folder holding `tileset.json`).
    pub fn open(path: &Path) -> Result<Scene> {
        let path = main_file(path);
        Ok(match kind_of(&path)? {
            "gltf" => Scene::Gltf(Box::new(GltfAsset::open(&path)?)),
            "obj" => Scene::Obj(ObjScene::open(&path)?),
            _ => Scene::Tileset(Tileset::open(&path)?),
        })
    }

    /// Counts everything, reading each content once but decoding no geometry or pixels.
    pub fn summary(&self) -> Result<Summary> {
        let mut s = Summary::default();
        match self {
            Scene::Gltf(a) => {
                s.format = if a.is_glb() { "glb" } else { "gltf" }.into();
                s.version = a.document().asset.version.clone().into();
                s.add(a.stats()?);
            }
            Scene::Obj(o) => {
                s.format = "obj".into();
                s.triangles = o.meshes.iter().map(|m| m.triangle_count() as u64).sum();
                s.untextured_triangles = o
                    .meshes
                    .iter()
                    .filter(|m| {
                        m.uvs.is_none()
                            || m.material
                                .and_then(|i| o.materials.get(i)?.texture)
                                .is_none()
                    })
                    .map(|m| m.triangle_count() as u64)
                    .sum();
                s.textures = o.textures.len() as u64;
                for i in 0..o.textures.len() {
                    let (w, h) = gltf::image_dimensions(&o.texture_bytes(i)?, &o.textures[i])?;
                    s.texels += w as u64 * h as u64;
                }
            }
            Scene::Tileset(t) => {
                s.format = "3dtiles".into();
                s.version = t.version().map(str::to_string);
                for e in t.json()["extensionsUsed"].as_array().into_iter().flatten() {
                    if let Some(e) = e.as_str() {
                        s.extensions.insert(e.to_string());
                    }
                }
                let mut seen = HashSet::new();
                for tile in t.tiles(Filter::All) {
                    let tile = tile?;
                    s.tiles += 1;
                    let l = tile.level as usize;
                    if s.tiles_per_level.len() <= l {
                        s.tiles_per_level.resize(l + 1, 0);
                    }
                    s.tiles_per_level[l] += 1;
                    s.leaves += tile.leaf as u64;
                    for rel in &tile.contents {
                        if !seen.insert(rel.clone()) {
                            continue;
                        }
                        let c = t.load_content(rel)?;
                        *s.contents.entry(c.data.kind().to_string()).or_default() += 1;
                        if let ContentData::Cmpt(inner) = &c.data {
                            for i in inner {
                                *s.contents.entry(format!("cmpt.{}", i.kind())).or_default() += 1;
                            }
                        }
                        for (asset, _) in c.data.assets(false) {
                            s.add(asset.stats()?);
                        }
                    }
                }
            }
        }
        Ok(s)
    }
}

/// Which image the texture callback is looking at.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ImageId {
    /// The file holding the document that uses the image, below the scene root.
    pub file: String,
    /// Image index in that document (glTF), or texture index (OBJ).
    pub image: usize,
    /// The image's own file, when it is not embedded.
    pub uri: Option<String>,
    /// The encoding it had, which the replacement is written in.
    pub format: ImageFormat,
}

/// An error from the texture callback, kept as the cause of [`Error::Callback`].
pub type CallbackError = Box<dyn std::error::Error + Send + Sync>;

/// What `copy` did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct CopyReport {
    pub files_written: u64,
    pub bytes_written: u64,
    /// Base-colour images passed through the callback.
    pub images_replaced: u64,
    /// Base-colour images in encodings we cannot decode (e.g. GIF), left as they were.
    pub images_kept: u64,
}

struct Writer<'a, 'f> {
    out_root: PathBuf,
    written: HashSet<String>,
    report: CopyReport,
    callback: &'a mut (dyn FnMut(&ImageId, image::RgbaImage) -> Result<image::RgbaImage, CallbackError>
                 + 'f),
}

impl Writer<'_, '_> {
    fn write(&mut self, rel: &str, bytes: &[u8]) -> Result<()> {
        // Shared resources (one texture used by many tiles) are written once, first use wins.
        if !self.written.insert(rel.to_string()) {
            return Ok(());
        }
        paths::write_atomic(&paths::join(&self.out_root, rel), bytes)?;
        self.report.files_written += 1;
        self.report.bytes_written += bytes.len() as u64;
        Ok(())
    }

    fn copy_verbatim(&mut self, in_root: &Path, rel: &str) -> Result<()> {
        if self.written.contains(rel) {
            return Ok(());
        }
        let bytes = paths::read(&paths::join(in_root, rel))?;
        self.write(rel, &bytes)
    }

    fn restyle(&mut self, id: ImageId, bytes: &[u8]) -> Result<Vec<u8>> {
        let what = format!("{}: image {}", id.file, id.image);
        let img = gltf::decode_image(bytes, &what)?;
        let before = img.clone();
        let new = (self.callback)(&id, img).map_err(|source| Error::Callback {
            what: what.clone(),
            source,
        })?;
        self.report.images_replaced += 1;
        // Unchanged texels keep their bytes: re-encoding JPEG or KTX2 would lose a little each
        // time, and Basis Universal's encoder is slow.
        if new == before {
            return Ok(bytes.to_vec());
        }
        gltf::encode_image(&new, id.format, &what)
    }

    /// Carries an i3dm's referenced model over unchanged, with its own resources.
    fn external_model(&mut self, in_root: &Path, rel: &str) -> Result<()> {
        if self.written.contains(rel) {
            return Ok(());
        }
        let bytes = paths::read(&paths::join(in_root, rel))?;
        let asset = GltfAsset::from_bytes(&bytes, in_root, rel)?;
        for (f, b) in asset.rewrite(&BTreeMap::new())?.files {
            self.write(&f, &b)?;
        }
        self.write(rel, &bytes)
    }

    /// Restyles an asset's base-colour images and writes its resources; returns its main bytes.
    fn asset(&mut self, asset: &GltfAsset, file: &str) -> Result<Vec<u8>> {
        let mut new = BTreeMap::new();
        for i in asset.base_color_images()? {
            let uri = asset.image_file(i)?;
            if uri.as_ref().is_some_and(|u| self.written.contains(u)) {
                continue;
            }
            let bytes = asset.image_bytes(i)?;
            let what = format!("{file}: image {i}");
            let Some(format) = ImageFormat::sniff(&bytes, &what)? else {
                self.report.images_kept += 1;
                continue;
            };
            let id = ImageId {
                file: file.to_string(),
                image: i,
                uri,
                format,
            };
            new.insert(i, self.restyle(id, &bytes)?);
        }
        let rw = asset.rewrite(&new)?;
        for (rel, bytes) in &rw.files {
            self.write(rel, bytes)?;
        }
        Ok(rw.main)
    }
}

/// Whether [`copy`] takes `output` for a file name rather than a folder: it has the extension
/// of the input's main file and is not a folder.
pub fn names_a_file(input: &Path, output: &Path) -> bool {
    let ext = output.extension();
    ext.is_some() && ext == main_file(input).extension() && !output.is_dir()
}

/// The file [`copy_replacing`] leaves in each folder it writes: its mark that the folder holds
/// one copied scene and nothing else, so that it may be replaced whole.
pub const REPLACEABLE_MARK: &str = ".stylecity-scene";

/// Errors unless [`copy_replacing`] may write `input` into the folder `output`: `output` is
/// missing, empty, or a copy it wrote before (its [`REPLACEABLE_MARK`]), not a symbolic link,
/// and the input's folder (which holds every file the scene names) is not `output` nor inside
/// it. Callers with hours of work before the copy check this first.
pub fn check_replacing(input: &Path, output: &Path) -> Result<()> {
    let root = main_file(input);
    let root = root.parent().filter(|p| !p.as_os_str().is_empty());
    let source =
        std::fs::canonicalize(root.unwrap_or(Path::new("."))).map_err(|e| Error::io(input, e))?;
    let what = output.display().to_string();
    paths::refuse_link(output)?;
    if let Ok(out) = std::fs::canonicalize(output) {
        if source.starts_with(&out) {
            return Err(Error::unsupported(
                what,
                "replacing a folder that holds the input scene",
                "choose an output folder outside the input's",
            ));
        }
    }
    let entries = match std::fs::read_dir(output) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(Error::io(output, e)),
    };
    let (mut any, mut marked) = (false, false);
    for entry in entries {
        let name = entry.map_err(|e| Error::io(output, e))?.file_name();
        any = true;
        marked |= name == REPLACEABLE_MARK;
    }
    if any && !marked {
        return Err(Error::unsupported(
            what,
            "replacing a folder this engine did not write",
            "it holds other files: move them, or choose another output folder",
        ));
    }
    Ok(())
}

/// [`copy`] into the folder `output` as a whole: the scene is written into a folder beside it
/// ([`paths::beside`]), which then takes its place ([`paths::replace_dir`]), so that a reader,
/// or a crash, finds the earlier scene there or the new one, never a mix of the two or of
/// another scene's files. For folders that hold one scene and nothing else, such as a
/// stylize run's `scene/`; what [`check_replacing`] refuses is refused.
pub fn copy_replacing(
    input: &Path,
    output: &Path,
    callback: &mut dyn FnMut(&ImageId, image::RgbaImage) -> Result<image::RgbaImage, CallbackError>,
) -> Result<CopyReport> {
    check_replacing(input, output)?;
    let partial = paths::beside(output, "partial")?;
    paths::remove_any(&partial)?;
    let copied = copy(input, &partial, callback).and_then(|report| {
        paths::write_atomic(&partial.join(REPLACEABLE_MARK), b"")?;
        paths::replace_dir(&partial, output)?;
        Ok(report)
    });
    if copied.is_err() {
        let _ = paths::remove_any(&partial);
    }
    copied
}

/// Reads the scene at `input` and writes it to `output` in the same form, every base-colour image
/// replaced by what `callback` returns for it (re-encoded in its original format). Geometry bytes
/// are copied unchanged. `output` is a folder, or a file name with the input's extension.
/// Writing into the input's own folder is refused, so that nothing is overwritten while read.
pub fn copy(
    input: &Path,
    output: &Path,
    callback: &mut dyn FnMut(&ImageId, image::RgbaImage) -> Result<image::RgbaImage, CallbackError>,
) -> Result<CopyReport> {
    let input = main_file(input);
    let in_root = input.parent().unwrap_or(Path::new("")).to_path_buf();
    let in_name = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let (out_root, out_name) = if names_a_file(&input, output) {
        let name = output
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        (output.parent().unwrap_or(Path::new("")).to_path_buf(), name)
    } else {
        (output.to_path_buf(), in_name.clone())
    };
    let canon = |p: &Path| {
        std::fs::canonicalize(if p.as_os_str().is_empty() {
            Path::new(".")
        } else {
            p
        })
        .ok()
    };
    if canon(&out_root).is_some() && canon(&out_root) == canon(&in_root) {
        return Err(Error::unsupported(
            output.display().to_string(),
            "writing into the input's own folder",
            "choose an output folder other than the input's",
        ));
    }
    let mut w = Writer {
        out_root,
        written: HashSet::new(),
        report: CopyReport::default(),
        callback,
    };
    match Scene::open(&input)? {
        Scene::Gltf(asset) => {
            let main = w.asset(&asset, &in_name)?;
            w.write(&out_name, &main)?;
        }
        Scene::Obj(obj) => {
            for i in 0..obj.textures.len() {
                let rel = obj.textures[i].clone();
                let bytes = obj.texture_bytes(i)?;
                let Some(format) = ImageFormat::sniff(&bytes, &rel)? else {
                    w.report.images_kept += 1;
                    w.write(&rel, &bytes)?;
                    continue;
                };
                let id = ImageId {
                    file: obj.obj.clone(),
                    image: i,
                    uri: Some(rel.clone()),
                    format,
                };
                let new = w.restyle(id, &bytes)?;
                w.write(&rel, &new)?;
            }
            let obj_bytes = paths::read(&input)?;
            w.write(&out_name, &obj_bytes)?;
            for rel in obj.mtllibs.iter().chain(obj.semantic_texture.iter()) {
                w.copy_verbatim(obj.root_dir(), rel)?;
            }
        }
        Scene::Tileset(set) => {
            let mut tiles = set.tiles(Filter::All);
            let mut done = HashSet::new();
            while let Some(tile) = tiles.next() {
                let tile = tile?;
                for rel in tile.contents {
                    if !done.insert(rel.clone()) {
                        continue;
                    }
                    let c = set.load_content(&rel)?;
                    let before = w.report.images_replaced;
                    let mut mains = Vec::new();
                    for (asset, _) in c.data.assets(false) {
                        mains.push(w.asset(asset, &rel)?);
                    }
                    if w.report.images_replaced == before {
                        // Nothing restyled (untextured, or i3dm/pnts): the file goes over as it was.
                        w.copy_verbatim(&in_root, &rel)?;
                    } else {
                        let mut bytes = content::write(&c.data, &mut mains.into_iter(), &rel)?;
                        if c.gzip {
                            bytes = content::gzip(&bytes);
                        }
                        w.write(&rel, &bytes)?;
                    }
                    for model in c.data.external_models() {
                        w.external_model(&in_root, model)?;
                    }
                }
                for rel in tiles.take_resources() {
                    w.copy_verbatim(&in_root, &rel)?;
                }
            }
            for rel in tiles.take_resources() {
                w.copy_verbatim(&in_root, &rel)?;
            }
        }
    }
    Ok(w.report)
}
