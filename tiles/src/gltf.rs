//! glTF 2.0 and GLB: reading meshes and base-colour images, and writing the document back with
//! only its images replaced.
//!
//! The document is kept twice: as a `serde_json::Value` (key order preserved) that is what gets
//! written back, so unknown extensions and extras survive untouched, and as a typed
//! `gltf_json::Root` for reading. Accessors are read here with bounds checks of our own so that
//! no input can make us index out of range.

use crate::error::{Error, Result};
use crate::glb;
use crate::ktx2;
use crate::mesh::{self, Mat4, TriangleMesh};
use crate::paths;
use base64::Engine as _;
use gltf_json::validation::Checked;
use gltf_json::Root;
use serde::Deserialize;
use serde_json::Value;
use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Required extensions whose meaning this reader implements (or which do not change geometry or
/// the base-colour texture). Anything else required makes `meshes()` refuse the file.
const SUPPORTED_REQUIRED: &[&str] = &[
    "KHR_texture_transform",
    "KHR_mesh_quantization",
    "KHR_materials_unlit",
    "KHR_materials_emissive_strength",
    "CESIUM_RTC",
    "EXT_meshopt_compression",
    "KHR_draco_mesh_compression",
    "KHR_texture_basisu",
    "EXT_texture_webp",
];

/// What to do with glTF 1.0 (a verified conversion: CesiumMilkTruck of assimp-testmodels).
pub(crate) const GLTF1_HINT: &str =
    "only glTF 2.0 is read; convert it first, for example with `npx gltf-pipeline -i IN -o OUT.glb`";

/// The most elements an accessor without a buffer view may declare (its data is all zeros, so
/// nothing in the file bounds it).
const MAX_SYNTHETIC_ELEMENTS: u64 = 1 << 26;

/// Image encodings we can decode and re-encode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Png,
    Jpeg,
    Webp,
    /// `KHR_texture_basisu`'s KTX2, with the codec and options it was written with.
    Ktx2(ktx2::Kind),
}

impl ImageFormat {
    /// Sniffs the magic bytes; the declared mime type is often wrong in the wild. `None` is an
    /// encoding we do not read; a KTX2 file whose header we cannot read is an error, since
    /// keeping it unchanged would hide a broken texture.
    pub fn sniff(bytes: &[u8], what: &str) -> Result<Option<Self>> {
        Ok(if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(ImageFormat::Png)
        } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Some(ImageFormat::Jpeg)
        } else if bytes.len() >= 12 && &bytes[0..4] == b"RIFF" && &bytes[8..12] == b"WEBP" {
            Some(ImageFormat::Webp)
        } else if bytes.starts_with(ktx2::MAGIC) {
            Some(ImageFormat::Ktx2(ktx2::kind(bytes, what)?))
        } else {
            None
        })
    }

    pub fn mime(self) -> &'static str {
        match self {
            ImageFormat::Png => "image/png",
            ImageFormat::Jpeg => "image/jpeg",
            ImageFormat::Webp => "image/webp",
            ImageFormat::Ktx2(_) => "image/ktx2",
        }
    }

    /// The `image` crate's name for it; `None` for KTX2, which `ktx2` reads.
    fn image_format(self) -> Option<image::ImageFormat> {
        match self {
            ImageFormat::Png => Some(image::ImageFormat::Png),
            ImageFormat::Jpeg => Some(image::ImageFormat::Jpeg),
            ImageFormat::Webp => Some(image::ImageFormat::WebP),
            ImageFormat::Ktx2(_) => None,
        }
    }
}

pub fn decode_image(bytes: &[u8], what: &str) -> Result<image::RgbaImage> {
    let fmt = ImageFormat::sniff(bytes, what)?.ok_or_else(|| {
        Error::unsupported(
            what,
            "this image encoding",
            "PNG, JPEG, WebP and KTX2 (Basis Universal) images are decoded",
        )
    })?;
    let Some(fmt) = fmt.image_format() else {
        return ktx2::decode(bytes, what);
    };
    let (w, h) = image_dimensions(bytes, what)?;
    if w > ktx2::MAX_SIDE || h > ktx2::MAX_SIDE {
        return Err(Error::unsupported(
            what,
            format!("a {w}×{h} texture"),
            format!(
                "textures up to {0}×{0} texels are read (as for KTX2): downscale it, for \
                 example with `gltf-transform resize --width 8192 --height 8192 IN OUT`",
                ktx2::MAX_SIDE
            ),
        ));
    }
    image_reader(bytes, fmt)
        .decode()
        .map(|i| i.to_rgba8())
        .map_err(|source| Error::Image {
            what: what.to_string(),
            source,
        })
}

/// A reader of `bytes` in `fmt`, with room for the largest texture read (16384² texels of
/// RGBA16, 2 GiB) where the `image` crate's default stops at 512 MiB, about 11.6k² of RGBA8.
/// The dimensions are checked before decoding, so a header's lie allocates nothing.
pub fn image_reader(
    bytes: &[u8],
    fmt: image::ImageFormat,
) -> image::ImageReader<std::io::Cursor<&[u8]>> {
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(ktx2::MAX_SIDE);
    limits.max_image_height = Some(ktx2::MAX_SIDE);
    limits.max_alloc = Some((ktx2::MAX_SIDE as u64).pow(2) * 8);
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), fmt);
    reader.limits(limits);
    reader
}

/// Width and height from the image header alone.
pub fn image_dimensions(bytes: &[u8], what: &str) -> Result<(u32, u32)> {
    let fmt = ImageFormat::sniff(bytes, what)?.ok_or_else(|| {
        Error::unsupported(
            what,
            "this image encoding",
            "PNG, JPEG, WebP and KTX2 (Basis Universal) images are read",
        )
    })?;
    let Some(fmt) = fmt.image_format() else {
        return ktx2::dimensions(bytes, what);
    };
    image::ImageReader::with_format(std::io::Cursor::new(bytes), fmt)
        .into_dimensions()
        .map_err(|source| Error::Image {
            what: what.to_string(),
            source,
        })
}

/// Encodes in `fmt`: PNG and WebP losslessly, JPEG at quality 95 (JPEG has no alpha), KTX2 as
/// the kind it names.
pub fn encode_image(img: &image::RgbaImage, fmt: ImageFormat, what: &str) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let err = |source| Error::Image {
        what: what.to_string(),
        source,
    };
    match fmt {
        ImageFormat::Png => img
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .map_err(err)?,
        ImageFormat::Jpeg => {
            let rgb = image::DynamicImage::ImageRgba8(img.clone()).to_rgb8();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95)
                .encode_image(&rgb)
                .map_err(err)?
        }
        ImageFormat::Webp => image::codecs::webp::WebPEncoder::new_lossless(&mut out)
            .encode(
                img.as_raw(),
                img.width(),
                img.height(),
                image::ExtendedColorType::Rgba8,
            )
            .map_err(err)?,
        ImageFormat::Ktx2(kind) => return ktx2::encode(img, kind, what),
    }
    Ok(out)
}

fn parse_data_uri(uri: &str, what: &str) -> Result<Option<Vec<u8>>> {
    let Some(rest) = uri.strip_prefix("data:") else {
        return Ok(None);
    };
    let (meta, payload) = rest
        .split_once(',')
        .ok_or_else(|| Error::malformed(what, "data URI without a comma"))?;
    if !meta.ends_with(";base64") {
        return Err(Error::unsupported(
            what,
            "a data URI that is not base64",
            "embed binary data as base64",
        ));
    }
    base64::engine::general_purpose::STANDARD
        .decode(payload.trim())
        .map(Some)
        .map_err(|e| Error::malformed(what, format!("bad base64 in data URI: {e}")))
}

fn data_uri(mime: &str, bytes: &[u8]) -> String {
    format!(
        "data:{mime};base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    )
}

/// Per-asset figures for the scene summary, gathered without decoding geometry or pixels.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct AssetStats {
    /// Triangles over every mesh instance in the default scene.
    pub triangles: u64,
    /// Primitives in point or line modes: not restyled, only counted.
    pub non_triangle_primitives: u64,
    /// Triangles without a base-colour texture or its texture coordinates: drawn as they are,
    /// not restyled.
    pub untextured_triangles: u64,
    /// Distinct images used as base-colour textures.
    pub textures: u64,
    /// Pixels in those images.
    pub texels: u64,
    pub extensions: BTreeSet<String>,
}

/// KHR_texture_transform's offset, rotation and scale.
type UvTransform = ([f32; 2], f32, [f32; 2]);

/// A glTF document with its buffers loaded.
pub struct GltfAsset {
    /// Path of the file that the document's relative URIs start from, relative to `root`.
    rel: String,
    root: PathBuf,
    json: Value,
    doc: Root,
    glb: bool,
    /// Bytes of each buffer; `None` for buffers with no data (EXT_meshopt_compression fallbacks).
    buffers: Vec<Option<Vec<u8>>>,
    /// EXT_meshopt_compression views, decoded on first use so that `copy` and `stats`, which
    /// never read geometry, never pay for it.
    meshopt: Vec<OnceLock<Vec<u8>>>,
}

/// Files produced by writing an asset back: the main bytes and resources at paths relative to the
/// output root.
pub(crate) struct Rewrite {
    pub main: Vec<u8>,
    pub files: Vec<(String, Vec<u8>)>,
}

impl GltfAsset {
    /// Opens a `.gltf` or `.glb` file.
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = paths::read(path)?;
        let root = path.parent().unwrap_or(Path::new("")).to_path_buf();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        Self::from_bytes(&bytes, &root, &name)
    }

    /// Parses glTF JSON or GLB bytes. `rel` is the file's path below `root`; external URIs are
    /// resolved from it and never allowed outside `root`.
    pub fn from_bytes(bytes: &[u8], root: &Path, rel: &str) -> Result<Self> {
        let (json_bytes, bin, glb) = if bytes.starts_with(glb::MAGIC) {
            let g = glb::parse(bytes, rel)?;
            (g.json, g.bin, true)
        } else {
            (bytes, None, false)
        };
        let json: Value = serde_json::from_slice(json_bytes).map_err(|e| Error::json(rel, e))?;
        if !json.is_object() {
            return Err(Error::malformed(rel, "the glTF JSON is not an object"));
        }
        // glTF 1.0 keeps its objects in maps, where 2.0 has arrays: say so, not that the JSON
        // is wrong.
        // (1.0 files write the version as a string or as the number 1.)
        let version = &json["asset"]["version"];
        let version =
            (version.as_str().map(str::to_string)).or(version.as_f64().map(|v| v.to_string()));
        if let Some(v) = version.filter(|v| !v.starts_with('2')) {
            return Err(Error::unsupported(rel, format!("glTF {v}"), GLTF1_HINT));
        }
        let doc = Root::deserialize(&json).map_err(|e| Error::json(rel, e))?;
        let mut buffers = Vec::with_capacity(doc.buffers.len());
        for (i, b) in doc.buffers.iter().enumerate() {
            let what = format!("{rel}: buffer {i}");
            let data = match &b.uri {
                Some(uri) => Some(match parse_data_uri(uri, &what)? {
                    Some(d) => d,
                    None => {
                        let p = paths::resolve(rel, uri, &what)?;
                        paths::read(&paths::join(root, &p))?
                    }
                }),
                None if i == 0 && glb => Some(bin.map(<[u8]>::to_vec).ok_or_else(|| {
                    Error::malformed(&what, "buffer 0 has no URI but the GLB has no BIN chunk")
                })?),
                None => None,
            };
            if let Some(d) = &data {
                if (d.len() as u64) < b.byte_length.0 {
                    return Err(Error::malformed(
                        &what,
                        format!(
                            "declares {} bytes but has {}; the file is truncated",
                            b.byte_length.0,
                            d.len()
                        ),
                    ));
                }
            }
            buffers.push(data);
        }
        Ok(GltfAsset {
            rel: rel.to_string(),
            root: root.to_path_buf(),
            meshopt: (0..doc.buffer_views.len())
                .map(|_| OnceLock::new())
                .collect(),
            json,
            doc,
            glb,
            buffers,
        })
    }

    pub fn is_glb(&self) -> bool {
        self.glb
    }

    /// The typed document, for callers that need more than this crate extracts.
    pub fn document(&self) -> &Root {
        &self.doc
    }

    pub fn image_count(&self) -> usize {
        self.doc.images.len()
    }

    fn what(&self) -> &str {
        &self.rel
    }

    fn bad(&self, msg: impl Into<String>) -> Error {
        Error::malformed(self.what(), msg)
    }

    /// The bytes of buffer view `v` and its byte stride, bounds-checked.
    pub fn view(&self, v: usize) -> Result<(&[u8], Option<usize>)> {
        let view = self
            .doc
            .buffer_views
            .get(v)
            .ok_or_else(|| self.bad(format!("buffer view {v} does not exist")))?;
        let b = view.buffer.value();
        let data = match self.buffers.get(b) {
            // A fallback buffer with real bytes is used as is; the spec allows either.
            Some(Some(d)) => d,
            Some(None)
                if self.json["bufferViews"][v]["extensions"]["EXT_meshopt_compression"]
                    .is_object() =>
            {
                let d = match self.meshopt[v].get() {
                    Some(d) => d,
                    None => {
                        let d = self.decode_meshopt(v)?;
                        self.meshopt[v].get_or_init(|| d)
                    }
                };
                return Ok((d, view.byte_stride.map(|s| s.0)));
            }
            Some(None) => {
                return Err(self.bad(format!(
                    "buffer view {v} points at buffer {b}, which has no data"
                )))
            }
            None => return Err(self.bad(format!("buffer view {v} points at missing buffer {b}"))),
        };
        let start = view.byte_offset.map_or(0, |o| o.0);
        let end = start.checked_add(view.byte_length.0);
        let slice = end
            .and_then(|e| data.get(usize::try_from(start).ok()?..usize::try_from(e).ok()?))
            .ok_or_else(|| {
                self.bad(format!(
                    "buffer view {v} (bytes {start}+{}) runs past buffer {b} ({} bytes)",
                    view.byte_length.0,
                    data.len()
                ))
            })?;
        Ok((slice, view.byte_stride.map(|s| s.0)))
    }

    /// Decompresses an EXT_meshopt_compression buffer view with meshoptimizer's decoders, which
    /// check their input and report corrupt streams instead of reading out of bounds.
    fn decode_meshopt(&self, v: usize) -> Result<Vec<u8>> {
        let ext = &self.json["bufferViews"][v]["extensions"]["EXT_meshopt_compression"];
        let bad =
            |msg: String| self.bad(format!("buffer view {v} (EXT_meshopt_compression): {msg}"));
        let src_buf = ext["buffer"].as_u64().unwrap_or(u64::MAX);
        let src = match usize::try_from(src_buf)
            .ok()
            .and_then(|b| self.buffers.get(b))
        {
            Some(Some(d)) => d,
            _ => return Err(bad(format!("source buffer {src_buf} has no data"))),
        };
        let off = ext["byteOffset"].as_u64().unwrap_or(0);
        let len = ext["byteLength"].as_u64().unwrap_or(0);
        let src = off
            .checked_add(len)
            .and_then(|e| src.get(usize::try_from(off).ok()?..usize::try_from(e).ok()?))
            .ok_or_else(|| {
                bad(format!(
                    "compressed bytes {off}+{len} run past buffer {src_buf}"
                ))
            })?;
        let count = ext["count"].as_u64().unwrap_or(0) as usize;
        let stride = ext["byteStride"].as_u64().unwrap_or(0) as usize;
        let out_len = count
            .checked_mul(stride)
            .filter(|&n| n as u64 <= crate::content::MAX_INFLATED)
            .ok_or_else(|| bad(format!("{count} elements of {stride} bytes is too large")))?;
        let mode = ext["mode"].as_str().unwrap_or("");
        let filter = ext["filter"].as_str().unwrap_or("NONE");
        let shape_ok = match mode {
            "ATTRIBUTES" => stride > 0 && stride.is_multiple_of(4) && stride <= 256,
            "TRIANGLES" => (stride == 2 || stride == 4) && count.is_multiple_of(3),
            "INDICES" => stride == 2 || stride == 4,
            _ => return Err(bad(format!("unknown mode {mode:?}"))),
        };
        let filter_ok = match filter {
            "NONE" => true,
            "OCTAHEDRAL" | "COLOR" => mode == "ATTRIBUTES" && (stride == 4 || stride == 8),
            "QUATERNION" => mode == "ATTRIBUTES" && stride == 8,
            "EXPONENTIAL" => mode == "ATTRIBUTES",
            _ => return Err(bad(format!("unknown filter {filter:?}"))),
        };
        if !shape_ok || !filter_ok {
            return Err(bad(format!("byteStride {stride} and count {count} do not suit mode {mode} with filter {filter}")));
        }
        let mut out = vec![0u8; out_len];
        // SAFETY: `out` holds exactly count × stride bytes, as each decoder writes; `src` is a
        // live slice whose length is passed alongside it.
        let rc = unsafe {
            let dst = out.as_mut_ptr().cast();
            match mode {
                "ATTRIBUTES" => meshopt::ffi::meshopt_decodeVertexBuffer(
                    dst,
                    count,
                    stride,
                    src.as_ptr(),
                    src.len(),
                ),
                "TRIANGLES" => meshopt::ffi::meshopt_decodeIndexBuffer(
                    dst,
                    count,
                    stride,
                    src.as_ptr(),
                    src.len(),
                ),
                _ => meshopt::ffi::meshopt_decodeIndexSequence(
                    dst,
                    count,
                    stride,
                    src.as_ptr(),
                    src.len(),
                ),
            }
        };
        if rc != 0 {
            return Err(bad(format!(
                "the compressed stream is corrupt (decoder error {rc})"
            )));
        }
        // SAFETY: the filters rewrite count × stride bytes in place, the size of `out`; the
        // strides were checked against what each filter accepts.
        unsafe {
            let p = out.as_mut_ptr().cast();
            match filter {
                "OCTAHEDRAL" => meshopt::ffi::meshopt_decodeFilterOct(p, count, stride),
                "QUATERNION" => meshopt::ffi::meshopt_decodeFilterQuat(p, count, stride),
                "EXPONENTIAL" => meshopt::ffi::meshopt_decodeFilterExp(p, count, stride),
                "COLOR" => meshopt::ffi::meshopt_decodeFilterColor(p, count, stride),
                _ => {}
            }
        }
        let want = self.doc.buffer_views[v].byte_length.0;
        if (out.len() as u64) < want {
            return Err(bad(format!(
                "decodes to {} bytes but the view declares {want}",
                out.len()
            )));
        }
        Ok(out)
    }

    /// Reads accessor `a` as `f64` components (exact for every glTF component type), normalised
    /// when the accessor says so. Returns the values and the component count per element.
    pub fn read_accessor(&self, a: usize) -> Result<(Vec<f64>, usize)> {
        use gltf_json::accessor::{ComponentType as C, Type as T};
        let acc = self
            .doc
            .accessors
            .get(a)
            .ok_or_else(|| self.bad(format!("accessor {a} does not exist")))?;
        let bad = |msg: String| self.bad(format!("accessor {a}: {msg}"));
        let Checked::Valid(ct) = acc.component_type else {
            return Err(bad("invalid componentType".into()));
        };
        let Checked::Valid(ty) = acc.type_ else {
            return Err(bad("invalid type".into()));
        };
        let comps = match ty {
            T::Scalar => 1,
            T::Vec2 => 2,
            T::Vec3 => 3,
            T::Vec4 => 4,
            _ => return Err(bad("matrix accessors are not vertex data".into())),
        };
        let csize = match ct.0 {
            C::I8 | C::U8 => 1,
            C::I16 | C::U16 => 2,
            C::U32 | C::F32 => 4,
        };
        let norm = acc.normalized;
        let decode = |b: &[u8]| -> f64 {
            match ct.0 {
                C::I8 => {
                    let v = b[0] as i8 as f64;
                    if norm {
                        (v / 127.0).max(-1.0)
                    } else {
                        v
                    }
                }
                C::U8 => {
                    let v = b[0] as f64;
                    if norm {
                        v / 255.0
                    } else {
                        v
                    }
                }
                C::I16 => {
                    let v = i16::from_le_bytes([b[0], b[1]]) as f64;
                    if norm {
                        (v / 32767.0).max(-1.0)
                    } else {
                        v
                    }
                }
                C::U16 => {
                    let v = u16::from_le_bytes([b[0], b[1]]) as f64;
                    if norm {
                        v / 65535.0
                    } else {
                        v
                    }
                }
                C::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                C::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            }
        };
        let count = acc.count.0;
        let elem = comps * csize;
        let mut out = match acc.buffer_view {
            Some(v) => {
                let (data, stride) = self.view(v.value())?;
                let stride = stride.unwrap_or(elem);
                if stride < elem {
                    return Err(bad(format!(
                        "byteStride {stride} is smaller than an element ({elem})"
                    )));
                }
                let offset64 = acc.byte_offset.map_or(0, |o| o.0);
                let needed = match count {
                    0 => 0,
                    n => (n - 1)
                        .checked_mul(stride as u64)
                        .and_then(|x| x.checked_add(offset64))
                        .and_then(|x| x.checked_add(elem as u64))
                        .unwrap_or(u64::MAX),
                };
                if needed > data.len() as u64 {
                    return Err(bad(format!(
                        "{count} elements need {needed} bytes but its buffer view has {}",
                        data.len()
                    )));
                }
                // Fits in usize: it is below the view's length.
                let offset = offset64 as usize;
                let mut out = Vec::with_capacity(count as usize * comps);
                for i in 0..count as usize {
                    let at = offset + i * stride;
                    for c in 0..comps {
                        let s = at + c * csize;
                        out.push(decode(&data[s..s + csize]));
                    }
                }
                out
            }
            None => {
                if count > MAX_SYNTHETIC_ELEMENTS {
                    return Err(bad(format!(
                        "declares {count} elements with no buffer view; more than the {MAX_SYNTHETIC_ELEMENTS} allowed"
                    )));
                }
                vec![0.0; count as usize * comps]
            }
        };
        if let Some(sparse) = &acc.sparse {
            let n = sparse.count.0;
            let Checked::Valid(ict) = sparse.indices.component_type else {
                return Err(bad("invalid sparse index componentType".into()));
            };
            let isize = match ict.0 {
                C::U8 => 1,
                C::U16 => 2,
                C::U32 => 4,
                _ => return Err(bad("sparse indices must be unsigned".into())),
            };
            let (idata, _) = self.view(sparse.indices.buffer_view.value())?;
            let (vdata, _) = self.view(sparse.values.buffer_view.value())?;
            let ioff = sparse.indices.byte_offset.0 as usize;
            let voff = sparse.values.byte_offset.0 as usize;
            let fits = |off: usize, size: usize, len: usize| {
                n.checked_mul(size as u64)
                    .and_then(|x| x.checked_add(off as u64))
                    .is_some_and(|end| end <= len as u64)
            };
            if !fits(ioff, isize, idata.len()) || !fits(voff, elem, vdata.len()) {
                return Err(bad(format!(
                    "sparse data for {n} elements runs past its buffer views"
                )));
            }
            for k in 0..n as usize {
                let s = ioff + k * isize;
                let b = &idata[s..s + isize];
                let idx = match isize {
                    1 => b[0] as u64,
                    2 => u16::from_le_bytes([b[0], b[1]]) as u64,
                    _ => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as u64,
                };
                if idx >= count {
                    return Err(bad(format!(
                        "sparse index {idx} is past the accessor's {count} elements"
                    )));
                }
                for c in 0..comps {
                    let s = voff + k * elem + c * csize;
                    out[idx as usize * comps + c] = decode(&vdata[s..s + csize]);
                }
            }
        }
        Ok((out, comps))
    }

    fn read_vec<const N: usize>(&self, a: usize, what: &str) -> Result<Vec<[f32; N]>> {
        let (v, comps) = self.read_accessor(a)?;
        if comps != N {
            return Err(self.bad(format!(
                "{what} accessor {a} has {comps} components, expected {N}"
            )));
        }
        Ok(v.chunks_exact(N)
            .map(|c| std::array::from_fn(|i| c[i] as f32))
            .collect())
    }

    /// Index and tex-coord set of the material's base-colour texture, and its transform
    /// (offset, rotation, scale), if any.
    fn base_color(&self, material: usize) -> Option<(usize, u32, Option<UvTransform>)> {
        let info = self
            .doc
            .materials
            .get(material)?
            .pbr_metallic_roughness
            .base_color_texture
            .as_ref()?;
        let mut tex_coord = info.tex_coord;
        let transform = info
            .extensions
            .as_ref()
            .and_then(|e| e.texture_transform.as_ref())
            .map(|t| {
                if let Some(tc) = t.tex_coord {
                    tex_coord = tc;
                }
                (t.offset.0, t.rotation.0, t.scale.0)
            });
        Some((info.index.value(), tex_coord, transform))
    }

    /// Images that a texture draws from: its `source` and any `EXT_texture_webp` or
    /// `KHR_texture_basisu` source, so that restyling one does not leave another stale.
    fn texture_images(&self, texture: usize) -> Result<Vec<usize>> {
        let t = self
            .doc
            .textures
            .get(texture)
            .ok_or_else(|| self.bad(format!("texture {texture} does not exist")))?;
        let n = self.doc.images.len();
        let mut out = Vec::new();
        let src = t.source.value();
        // `source` may be left out when an extension supplies the image.
        if src != u32::MAX as usize {
            if src >= n {
                return Err(self.bad(format!(
                    "texture {texture} uses image {src}, which does not exist"
                )));
            }
            out.push(src);
        }
        for ext in ["EXT_texture_webp", "KHR_texture_basisu"] {
            let Some(i) = self.json["textures"][texture]["extensions"][ext]["source"].as_u64()
            else {
                continue;
            };
            let i = usize::try_from(i).unwrap_or(usize::MAX);
            if i >= n {
                return Err(self.bad(format!(
                    "texture {texture} uses {ext} image {i}, which does not exist"
                )));
            }
            if !out.contains(&i) {
                out.push(i);
            }
        }
        Ok(out)
    }

    /// Every image used as a base-colour texture by some material, in index order.
    pub fn base_color_images(&self) -> Result<BTreeSet<usize>> {
        let mut out = BTreeSet::new();
        for m in 0..self.doc.materials.len() {
            if let Some((t, _, _)) = self.base_color(m) {
                out.extend(self.texture_images(t)?);
            }
        }
        Ok(out)
    }

    /// The encoded bytes of image `i`.
    pub fn image_bytes(&self, i: usize) -> Result<Cow<'_, [u8]>> {
        let img = self
            .doc
            .images
            .get(i)
            .ok_or_else(|| self.bad(format!("image {i} does not exist")))?;
        let what = format!("{}: image {i}", self.rel);
        if let Some(v) = img.buffer_view {
            return Ok(Cow::Borrowed(self.view(v.value())?.0));
        }
        let uri = img
            .uri
            .as_ref()
            .ok_or_else(|| Error::malformed(&what, "an image with neither uri nor bufferView"))?;
        if let Some(d) = parse_data_uri(uri, &what)? {
            return Ok(Cow::Owned(d));
        }
        let p = paths::resolve(&self.rel, uri, &what)?;
        let file = paths::join(&self.root, &p);
        let bytes = paths::read_named(&file, &what, || format!("its file {uri:?}"))?;
        Ok(Cow::Owned(bytes))
    }

    /// The file image `i` lives in (below the root), if it is neither embedded nor a data URI.
    pub fn image_file(&self, i: usize) -> Result<Option<String>> {
        match self.doc.images.get(i).and_then(|img| img.uri.as_ref()) {
            Some(uri) if !uri.starts_with("data:") => {
                paths::resolve(&self.rel, uri, &format!("{}: image {i}", self.rel)).map(Some)
            }
            _ => Ok(None),
        }
    }

    /// Decodes image `i` to RGBA8.
    pub fn decode_image(&self, i: usize) -> Result<image::RgbaImage> {
        decode_image(&self.image_bytes(i)?, &format!("{}: image {i}", self.rel))
    }

    /// Node instances of the default scene (or of every root node when there is no scene), each
    /// with its world transform.
    fn instances(&self) -> Result<Vec<(usize, Mat4)>> {
        let nodes = &self.doc.nodes;
        let roots: Vec<usize> =
            match self
                .doc
                .scene
                .map(|s| s.value())
                .or(if self.doc.scenes.is_empty() {
                    None
                } else {
                    Some(0)
                }) {
                Some(s) => self
                    .doc
                    .scenes
                    .get(s)
                    .ok_or_else(|| self.bad(format!("scene {s} does not exist")))?
                    .nodes
                    .iter()
                    .map(|n| n.value())
                    .collect(),
                None => {
                    let mut is_child = vec![false; nodes.len()];
                    for n in nodes {
                        for c in n.children.iter().flatten() {
                            if let Some(f) = is_child.get_mut(c.value()) {
                                *f = true;
                            }
                        }
                    }
                    (0..nodes.len()).filter(|&i| !is_child[i]).collect()
                }
            };
        let mut out = Vec::new();
        // glTF node graphs are forests: a node met twice is a cycle or a shared child, either of
        // which could otherwise loop forever or multiply instances exponentially.
        let mut seen = vec![false; nodes.len()];
        let mut stack: Vec<(usize, Mat4)> = roots
            .into_iter()
            .rev()
            .map(|n| (n, mesh::IDENTITY))
            .collect();
        while let Some((n, parent)) = stack.pop() {
            let node = nodes
                .get(n)
                .ok_or_else(|| self.bad(format!("node {n} does not exist")))?;
            if std::mem::replace(&mut seen[n], true) {
                return Err(self.bad(format!(
                    "node {n} is reached twice (a cycle, or a node with two parents)"
                )));
            }
            let local = match node.matrix {
                Some(m) => m.map(f64::from),
                None => {
                    let t = node.translation.unwrap_or([0.0; 3]).map(f64::from);
                    let r = node
                        .rotation
                        .map_or([0.0, 0.0, 0.0, 1.0], |q| q.0.map(f64::from));
                    let s = node.scale.unwrap_or([1.0; 3]).map(f64::from);
                    mesh::trs(t, r, s)
                }
            };
            let world = mesh::mul(&parent, &local);
            if let Some(m) = node.mesh {
                out.push((m.value(), world));
            }
            for c in node.children.iter().flatten().rev() {
                stack.push((c.value(), world));
            }
        }
        Ok(out)
    }

    /// The `CESIUM_RTC` centre, which 3D Tiles 1.0 glTF content uses in place of b3dm's RTC_CENTER.
    pub fn rtc_center(&self) -> Option<[f64; 3]> {
        let c = self.json["extensions"]["CESIUM_RTC"]["center"].as_array()?;
        Some([
            c.first()?.as_f64()?,
            c.get(1)?.as_f64()?,
            c.get(2)?.as_f64()?,
        ])
    }

    fn primitive_mode(p: &gltf_json::mesh::Primitive) -> u32 {
        use gltf_json::mesh::Mode;
        match p.mode {
            Checked::Valid(Mode::Points) => 0,
            Checked::Valid(Mode::Lines) => 1,
            Checked::Valid(Mode::LineLoop) => 2,
            Checked::Valid(Mode::LineStrip) => 3,
            Checked::Valid(Mode::Triangles) => 4,
            Checked::Valid(Mode::TriangleStrip) => 5,
            Checked::Valid(Mode::TriangleFan) => 6,
            Checked::Invalid => u32::MAX,
        }
    }

    fn check_required(&self) -> Result<()> {
        for ext in &self.doc.extensions_required {
            if !SUPPORTED_REQUIRED.contains(&ext.as_str()) {
                let hint = if ext.starts_with("EXT_texture_") || ext.starts_with("KHR_texture_") {
                    "its textures are in a format this build does not decode: re-encode them as \
                     PNG, JPEG, WebP or KTX2 (for example `gltf-transform png IN OUT`)"
                } else {
                    "re-export the file without it; `tiles info` and `tiles copy` still work on \
                     it, since they do not decode geometry"
                };
                return Err(Error::unsupported(
                    self.what(),
                    format!("required extension {ext}"),
                    hint,
                ));
            }
        }
        Ok(())
    }

    /// Decodes a primitive's KHR_draco_mesh_compression stream, if it has one, with the map from
    /// glTF attribute names to Draco attribute ids.
    fn decode_draco(
        &self,
        p: &gltf_json::mesh::Primitive,
        what: &str,
    ) -> Result<Option<(draco_core::Mesh, serde_json::Map<String, Value>)>> {
        let ext = match p
            .extensions
            .as_ref()
            .and_then(|e| e.others.get("KHR_draco_mesh_compression"))
        {
            Some(e) => e,
            None => return Ok(None),
        };
        let bad = |msg: String| self.bad(format!("{what} (KHR_draco_mesh_compression): {msg}"));
        let view = ext["bufferView"]
            .as_u64()
            .ok_or_else(|| bad("no bufferView".into()))?;
        let bytes = self.view(usize::try_from(view).unwrap_or(usize::MAX))?.0;
        let mut mesh = draco_core::Mesh::new();
        draco_core::MeshDecoder::new()
            .decode(&mut draco_core::DecoderBuffer::new(bytes), &mut mesh)
            .map_err(|e| bad(format!("the Draco stream does not decode: {e}")))?;
        let attrs = ext["attributes"].as_object().cloned().unwrap_or_default();
        Ok(Some((mesh, attrs)))
    }

    /// Reads one vertex attribute, from its accessor or from the decoded Draco mesh.
    fn attribute<const N: usize>(
        &self,
        p: &gltf_json::mesh::Primitive,
        draco: Option<&(draco_core::Mesh, serde_json::Map<String, Value>)>,
        semantic: gltf_json::mesh::Semantic,
        what: &str,
    ) -> Result<Option<Vec<[f32; N]>>> {
        use gltf_json::mesh::Semantic;
        let Some(acc) = p.attributes.get(&Checked::Valid(semantic.clone())) else {
            return Ok(None);
        };
        let name = match &semantic {
            Semantic::Positions => "POSITION".to_string(),
            Semantic::Normals => "NORMAL".to_string(),
            Semantic::TexCoords(n) => format!("TEXCOORD_{n}"),
            other => format!("{other:?}"),
        };
        let draco_id = draco.and_then(|(m, ids)| Some((m, ids.get(&name)?.as_u64()?)));
        let Some((mesh, id)) = draco_id else {
            return self.read_vec::<N>(acc.value(), &name).map(Some);
        };
        let att = u32::try_from(id)
            .ok()
            .and_then(|id| mesh.attribute_by_unique_id(id))
            .ok_or_else(|| {
                self.bad(format!(
                    "{what}: Draco stream has no attribute {id} for {name}"
                ))
            })?;
        if att.num_components() as usize != N {
            return Err(self.bad(format!(
                "{what}: Draco {name} has {} components, expected {N}",
                att.num_components()
            )));
        }
        let mut v = att.read_f32s(mesh.num_points(), N);
        // Draco keeps integer attributes as integers; the accessor says how to normalise them.
        if let Some(a) = self.doc.accessors.get(acc.value()).filter(|a| a.normalized) {
            use gltf_json::accessor::ComponentType as C;
            let scale = match a.component_type {
                Checked::Valid(ct) => match ct.0 {
                    C::I8 => 127.0,
                    C::U8 => 255.0,
                    C::I16 => 32767.0,
                    C::U16 => 65535.0,
                    _ => 1.0,
                },
                Checked::Invalid => 1.0,
            };
            for x in &mut v {
                *x = (*x / scale).max(-1.0);
            }
        }
        Ok(Some(
            v.chunks_exact(N)
                .map(|c| std::array::from_fn(|i| c[i]))
                .collect(),
        ))
    }

    /// Every triangle primitive of every mesh instance, with world transforms in glTF's own (Y-up)
    /// space. Point and line primitives are skipped.
    pub fn meshes(&self) -> Result<Vec<TriangleMesh>> {
        self.check_required()?;
        let mut out = Vec::new();
        for (m, world) in self.instances()? {
            let mesh = self
                .doc
                .meshes
                .get(m)
                .ok_or_else(|| self.bad(format!("mesh {m} does not exist")))?;
            for (pi, p) in mesh.primitives.iter().enumerate() {
                let mode = Self::primitive_mode(p);
                if !(4..=6).contains(&mode) {
                    continue;
                }
                let what = format!("mesh {m} primitive {pi}");
                let draco = self.decode_draco(p, &what)?;
                let draco = draco.as_ref();
                use gltf_json::mesh::Semantic;
                let positions = self
                    .attribute::<3>(p, draco, Semantic::Positions, &what)?
                    .ok_or_else(|| self.bad(format!("{what} has no POSITION")))?;
                let n = positions.len();
                let normals = self.attribute::<3>(p, draco, Semantic::Normals, &what)?;
                let bc = p.material.and_then(|mat| self.base_color(mat.value()));
                let set = bc.as_ref().map_or(0, |(_, set, _)| *set);
                let mut uvs = self.attribute::<2>(p, draco, Semantic::TexCoords(set), &what)?;
                if let (Some(uv), Some((_, _, Some((o, r, s))))) = (&mut uvs, &bc) {
                    let (sin, cos) = r.sin_cos();
                    for t in uv.iter_mut() {
                        let [u, v] = *t;
                        *t = [
                            cos * s[0] * u + sin * s[1] * v + o[0],
                            -sin * s[0] * u + cos * s[1] * v + o[1],
                        ];
                    }
                }
                for (name, len) in [
                    ("NORMAL", normals.as_ref().map(Vec::len)),
                    ("TEXCOORD", uvs.as_ref().map(Vec::len)),
                ] {
                    if len.is_some_and(|l| l != n) {
                        return Err(self.bad(format!(
                            "{what}: {name} count differs from POSITION count {n}"
                        )));
                    }
                }
                let raw: Vec<u32> = match (draco, p.indices) {
                    (Some((dm, _)), _) => dm.faces().iter().flatten().map(|i| i.0).collect(),
                    (None, Some(ia)) => {
                        let (v, comps) = self.read_accessor(ia.value())?;
                        if comps != 1 {
                            return Err(self.bad(format!("{what}: indices are not scalars")));
                        }
                        v.into_iter().map(|x| x as u32).collect()
                    }
                    (None, None) => (0..n as u32).collect(),
                };
                if let Some(bad) = raw.iter().find(|&&i| i as usize >= n) {
                    return Err(self.bad(format!(
                        "{what}: index {bad} is out of range of {n} vertices"
                    )));
                }
                let base_color_image = match bc {
                    Some((t, _, _)) => self.texture_images(t)?.first().copied(),
                    None => None,
                };
                out.push(TriangleMesh {
                    name: mesh.name.clone(),
                    transform: world,
                    positions,
                    normals,
                    uvs,
                    indices: mesh::triangulate(mode, &raw),
                    material: p.material.map(|m| m.value()),
                    base_color_image,
                });
            }
        }
        Ok(out)
    }

    /// Counts for the summary, read from accessor counts and image headers only.
    pub fn stats(&self) -> Result<AssetStats> {
        let mut s = AssetStats {
            extensions: self.doc.extensions_used.iter().cloned().collect(),
            ..AssetStats::default()
        };
        for (m, _) in self.instances()? {
            let Some(mesh) = self.doc.meshes.get(m) else {
                return Err(self.bad(format!("mesh {m} does not exist")));
            };
            for p in &mesh.primitives {
                let mode = Self::primitive_mode(p);
                let count = match p.indices {
                    Some(i) => self.doc.accessors.get(i.value()).map(|a| a.count.0),
                    None => p
                        .attributes
                        .get(&Checked::Valid(gltf_json::mesh::Semantic::Positions))
                        .and_then(|a| self.doc.accessors.get(a.value()))
                        .map(|a| a.count.0),
                }
                .ok_or_else(|| {
                    self.bad(format!(
                        "mesh {m}: a primitive points at a missing accessor"
                    ))
                })?;
                if (4..=6).contains(&mode) {
                    let triangles = mesh::triangles_in(mode, count);
                    s.triangles += triangles;
                    let textured = p
                        .material
                        .and_then(|mat| self.base_color(mat.value()))
                        .is_some_and(|(_, set, _)| {
                            p.attributes.contains_key(&Checked::Valid(
                                gltf_json::mesh::Semantic::TexCoords(set),
                            ))
                        });
                    if !textured {
                        s.untextured_triangles += triangles;
                    }
                } else {
                    s.non_triangle_primitives += 1;
                }
            }
        }
        for i in self.base_color_images()? {
            s.textures += 1;
            let bytes = self.image_bytes(i)?;
            let what = format!("{}: image {i}", self.rel);
            // Encodings we cannot read count as textures with unknown size.
            if ImageFormat::sniff(&bytes, &what)?.is_some() {
                let (w, h) = image_dimensions(&bytes, &what)?;
                s.texels += w as u64 * h as u64;
            }
        }
        Ok(s)
    }

    /// Serialises the document with the given images replaced by new encoded bytes (same format
    /// as before). Bytes of every other buffer view are copied unchanged; only their offsets move.
    /// External buffers and untouched external images are carried over verbatim. Paths in
    /// `files` are relative to the root, with this asset written at `rel`.
    pub(crate) fn rewrite(&self, new_images: &BTreeMap<usize, Vec<u8>>) -> Result<Rewrite> {
        let mut json = self.json.clone();
        let mut files = Vec::new();
        // Replacement bytes per buffer view, for images stored in buffer views.
        let mut view_bytes: BTreeMap<usize, &[u8]> = BTreeMap::new();
        for (i, img) in self.doc.images.iter().enumerate() {
            let what = format!("{}: image {i}", self.rel);
            let new = new_images.get(&i);
            match (&img.buffer_view, &img.uri, new) {
                (Some(v), _, Some(bytes)) => {
                    let stored = *view_bytes.entry(v.value()).or_insert(bytes);
                    // The bytes are ours, so is the type: tools in the wild write `image/JPG`
                    // (assimp's glTF exporter), which the glTF validator counts as an error.
                    // Images that share a view get the type of the bytes it holds.
                    if let Some(fmt) = ImageFormat::sniff(stored, &what)? {
                        json["images"][i]["mimeType"] = Value::String(fmt.mime().into());
                    }
                }
                (None, Some(uri), new) => {
                    if uri.starts_with("data:") {
                        if let Some(bytes) = new {
                            let fmt = ImageFormat::sniff(bytes, &what)?
                                .map_or("application/octet-stream", ImageFormat::mime);
                            json["images"][i]["uri"] = Value::String(data_uri(fmt, bytes));
                        }
                    } else {
                        let p = paths::resolve(&self.rel, uri, &what)?;
                        let bytes = match new {
                            Some(b) => b.clone(),
                            None => paths::read(&paths::join(&self.root, &p))?,
                        };
                        files.push((p, bytes));
                    }
                }
                _ => {}
            }
        }
        let mut bin = None;
        for (b, buf) in self.doc.buffers.iter().enumerate() {
            let Some(data) = &self.buffers[b] else {
                continue;
            };
            let touched = view_bytes.keys().any(|&v| {
                self.doc
                    .buffer_views
                    .get(v)
                    .is_some_and(|bv| bv.buffer.value() == b)
            });
            let bytes: Cow<[u8]> = if touched {
                Cow::Owned(self.relayout(b, data, &view_bytes, &mut json)?)
            } else {
                Cow::Borrowed(data)
            };
            match &buf.uri {
                None => bin = Some(bytes.into_owned()),
                Some(uri) if uri.starts_with("data:") => {
                    if touched {
                        json["buffers"][b]["uri"] =
                            Value::String(data_uri("application/octet-stream", &bytes));
                    }
                }
                Some(uri) => {
                    let p = paths::resolve(&self.rel, uri, &format!("{}: buffer {b}", self.rel))?;
                    files.push((p, bytes.into_owned()));
                }
            }
        }
        let main = if self.glb {
            let text = serde_json::to_vec(&json).map_err(|e| Error::json(self.what(), e))?;
            glb::write(&text, bin.as_deref(), self.what())?
        } else {
            serde_json::to_vec_pretty(&json).map_err(|e| Error::json(self.what(), e))?
        };
        Ok(Rewrite { main, files })
    }

    /// Rebuilds buffer `b` with the views in `replace` swapped for new bytes. Every other byte
    /// range that something points at (buffer views, EXT_meshopt_compression sources) is copied
    /// verbatim, moved only by multiples of 16 so that every alignment rule still holds.
    fn relayout(
        &self,
        b: usize,
        data: &[u8],
        replace: &BTreeMap<usize, &[u8]>,
        json: &mut Value,
    ) -> Result<Vec<u8>> {
        // (start, end, JSON pointer of the byteOffset to patch)
        let mut keep: Vec<(u64, u64, String)> = Vec::new();
        for (v, view) in self.doc.buffer_views.iter().enumerate() {
            let off = view.byte_offset.map_or(0, |o| o.0);
            if view.buffer.value() == b && !replace.contains_key(&v) {
                keep.push((
                    off,
                    off.saturating_add(view.byte_length.0),
                    format!("/bufferViews/{v}/byteOffset"),
                ));
            }
            let mo = &self.json["bufferViews"][v]["extensions"]["EXT_meshopt_compression"];
            if mo["buffer"].as_u64() == Some(b as u64) {
                let o = mo["byteOffset"].as_u64().unwrap_or(0);
                let l = mo["byteLength"].as_u64().unwrap_or(0);
                keep.push((
                    o,
                    o.saturating_add(l),
                    format!("/bufferViews/{v}/extensions/EXT_meshopt_compression/byteOffset"),
                ));
            }
        }
        if let Some((s, e, _)) = keep.iter().find(|(_, e, _)| *e > data.len() as u64) {
            return Err(self.bad(format!(
                "a range {s}..{e} runs past buffer {b} ({} bytes)",
                data.len()
            )));
        }
        keep.sort_by_key(|k| k.0);
        let mut out: Vec<u8> = Vec::with_capacity(data.len());
        let mut i = 0;
        while i < keep.len() {
            // Overlapping ranges move together, as one segment.
            let seg_start = keep[i].0;
            let mut seg_end = keep[i].1;
            let mut j = i;
            while j < keep.len() && keep[j].0 < seg_end.max(seg_start + 1) {
                seg_end = seg_end.max(keep[j].1);
                j += 1;
            }
            let mut new_start = out.len() as u64;
            new_start += (seg_start % 16 + 16 - new_start % 16) % 16;
            out.resize(new_start as usize, 0);
            out.extend_from_slice(&data[seg_start as usize..seg_end as usize]);
            for (s, _, ptr) in &keep[i..j] {
                if let Some(slot) = json.pointer_mut(ptr) {
                    *slot = Value::from(s - seg_start + new_start);
                } else if let Some(parent) =
                    json.pointer_mut(ptr.rsplit_once('/').map_or("", |p| p.0))
                {
                    parent["byteOffset"] = Value::from(s - seg_start + new_start);
                }
            }
            i = j;
        }
        for (&v, bytes) in replace {
            if self
                .doc
                .buffer_views
                .get(v)
                .is_none_or(|bv| bv.buffer.value() != b)
            {
                continue;
            }
            out.resize(out.len().next_multiple_of(4), 0);
            json["bufferViews"][v]["byteOffset"] = Value::from(out.len());
            json["bufferViews"][v]["byteLength"] = Value::from(bytes.len());
            if let Some(o) = json["bufferViews"][v].as_object_mut() {
                // An image view has no stride; drop one a writer may have left.
                o.remove("byteStride");
            }
            out.extend_from_slice(bytes);
        }
        json["buffers"][b]["byteLength"] = Value::from(out.len());
        out.resize(out.len().next_multiple_of(4), 0);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_round_trip_in_their_own_format() {
        let img = image::RgbaImage::from_fn(7, 5, |x, y| {
            image::Rgba([x as u8 * 30, y as u8 * 40, 200, 255])
        });
        for fmt in [ImageFormat::Png, ImageFormat::Webp, ImageFormat::Jpeg] {
            let bytes = encode_image(&img, fmt, "t").unwrap();
            assert_eq!(ImageFormat::sniff(&bytes, "t").unwrap(), Some(fmt));
            assert_eq!(image_dimensions(&bytes, "t").unwrap(), (7, 5));
            let back = decode_image(&bytes, "t").unwrap();
            let err = img
                .as_raw()
                .iter()
                .zip(back.as_raw())
                .map(|(a, b)| (*a as i32 - *b as i32).abs())
                .max()
                .unwrap();
            // PNG and WebP are lossless here; JPEG only close.
            assert!(
                if fmt == ImageFormat::Jpeg {
                    err < 40
                } else {
                    err == 0
                },
                "{fmt:?}: {err}"
            );
        }
        assert!(decode_image(b"GIF89a....", "t").is_err());
        // Past the `image` crate's default 512 MiB: 11600² RGBA8 is 538 MB.
        let big = image::RgbaImage::from_pixel(11_600, 11_600, image::Rgba([9, 8, 7, 255]));
        let png = encode_image(&big, ImageFormat::Png, "t").unwrap();
        drop(big);
        assert_eq!(
            decode_image(&png, "t").unwrap().get_pixel(11_599, 3).0,
            [9, 8, 7, 255]
        );
        // A header that claims more than a GPU samples is refused before anything is decoded,
        // naming the size: a PNG of 20000² (its IHDR patched, its pixels never there).
        let mut claims = encode_image(&image::RgbaImage::new(1, 1), ImageFormat::Png, "t").unwrap();
        claims[16..24].copy_from_slice(&[0, 0, 0x4e, 0x20, 0, 0, 0x4e, 0x20]);
        let mut crc = flate2::Crc::new();
        crc.update(&claims[12..29]);
        claims[29..33].copy_from_slice(&crc.sum().to_be_bytes());
        let e = decode_image(&claims, "t").unwrap_err().to_string();
        assert!(e.contains("20000×20000") && e.contains("16384"), "{e}");
        assert!(decode_image(b"\x89PNG\r\n\x1a\n broken", "t").is_err());
    }
}
