//! Fixture builders shared by the integration tests: GLB, b3dm, cmpt and tileset folders made
//! in code, so the tests need no committed binaries.
#![allow(dead_code)]

use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// A folder of Debian's `assimp-testmodels` (real third-party samples), which the tests marked
/// `#[ignore = "needs assimp-testmodels ..."]` read; `tools/test.sh` runs them with `--ignored`.
/// A missing folder fails the test: one that passed without its data would prove nothing.
pub fn assimp_models(sub: &str) -> PathBuf {
    let dir = Path::new("/usr/share/assimp/models").join(sub);
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    assert!(
        dir.is_dir(),
        "{} is missing: apt-get install assimp-testmodels (tools/setup.sh does){}",
        dir.display(),
        if ci { "; CI must install it" } else { "" }
    );
    dir
}

/// A fresh empty folder in Cargo's temp space for integration tests, one per test name.
pub fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn write(dir: &Path, rel: &str, bytes: &[u8]) {
    let p = dir.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, bytes).unwrap();
}

/// A small RGBA PNG with a pattern that depends on `seed`.
pub fn png(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let img = image::RgbaImage::from_fn(w, h, |x, y| {
        image::Rgba([x as u8 ^ seed, y as u8, seed, 255])
    });
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

pub struct Spec {
    /// glTF primitive mode.
    pub mode: u32,
    /// Positions as int16 (KHR_mesh_quantization) with an 8-byte stride.
    pub quantized: bool,
    pub texture_transform: bool,
    /// Image in the BIN chunk; otherwise `image_uri` is used.
    pub embedded_image: bool,
    pub image_uri: Option<String>,
}

impl Default for Spec {
    fn default() -> Self {
        Spec {
            mode: 4,
            quantized: false,
            texture_transform: false,
            embedded_image: true,
            image_uri: None,
        }
    }
}

fn pad4(v: &mut Vec<u8>) {
    v.resize(v.len().next_multiple_of(4), 0);
}

/// A quad (4 vertices) as one primitive, with normals, UVs, u16 indices, one base-colour
/// texture, and an unknown extension at the root and on the material.
pub fn gltf_parts(spec: &Spec) -> (Value, Vec<u8>) {
    let pos: [[f32; 3]; 4] = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ];
    let uv: [[f32; 2]; 4] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    let idx: &[u16] = match spec.mode {
        5 => &[0, 1, 3, 2],
        6 => &[0, 1, 2, 3],
        _ => &[0, 1, 2, 0, 2, 3],
    };
    let mut bin = Vec::new();
    let mut views = Vec::new();
    let mut view = |bin: &mut Vec<u8>, data: Vec<u8>, stride: Option<usize>| {
        pad4(bin);
        let mut v = json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": data.len()});
        if let Some(s) = stride {
            v["byteStride"] = json!(s);
        }
        bin.extend(data);
        views.push(v);
        views.len() - 1
    };
    let (pos_view, pos_acc) = if spec.quantized {
        let mut d = Vec::new();
        for p in pos {
            for c in p {
                d.extend(((c * 100.0) as i16).to_le_bytes());
            }
            d.extend([0, 0]);
        }
        let v = view(&mut bin, d, Some(8));
        (
            v,
            json!({"bufferView": v, "componentType": 5122, "count": 4, "type": "VEC3", "min": [0, 0, 0], "max": [100, 100, 0]}),
        )
    } else {
        let d = pos.iter().flatten().flat_map(|f| f.to_le_bytes()).collect();
        let v = view(&mut bin, d, None);
        (
            v,
            json!({"bufferView": v, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, 0.0]}),
        )
    };
    let _ = pos_view;
    let nrm = view(
        &mut bin,
        [[0f32, 0.0, 1.0]; 4]
            .iter()
            .flatten()
            .flat_map(|f| f.to_le_bytes())
            .collect(),
        None,
    );
    let uvv = view(
        &mut bin,
        uv.iter().flatten().flat_map(|f| f.to_le_bytes()).collect(),
        None,
    );
    let idv = view(
        &mut bin,
        idx.iter().flat_map(|i| i.to_le_bytes()).collect(),
        None,
    );
    let mut image = json!({});
    if spec.embedded_image {
        let v = view(&mut bin, png(8, 4, 7), None);
        image = json!({"bufferView": v, "mimeType": "image/png"});
    } else if let Some(uri) = &spec.image_uri {
        image = json!({"uri": uri});
    }
    pad4(&mut bin);
    let mut info = json!({"index": 0});
    let mut used = vec!["EXT_stylecity_unknown"];
    let mut required = Vec::new();
    if spec.texture_transform {
        info["extensions"] = json!({"KHR_texture_transform": {"offset": [0.5, 0.25], "scale": [0.5, 0.5], "rotation": 0.0}});
        used.push("KHR_texture_transform");
    }
    if spec.quantized {
        used.push("KHR_mesh_quantization");
        required.push("KHR_mesh_quantization");
    }
    let mut doc = json!({
        "asset": {"version": "2.0", "generator": "stylecity-tiles tests"},
        "extensionsUsed": used,
        "extensions": {"EXT_stylecity_unknown": {"keep": [1, 2, 3]}},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "translation": [10.0, 0.0, 0.0]}],
        "meshes": [{"name": "quad", "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2},
            "indices": 3, "material": 0, "mode": spec.mode
        }]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": info}, "extensions": {"EXT_stylecity_unknown": {"x": 1}}}],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{}],
        "images": [image],
        "accessors": [
            pos_acc,
            {"bufferView": nrm, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": uvv, "componentType": 5126, "count": 4, "type": "VEC2"},
            {"bufferView": idv, "componentType": 5123, "count": idx.len(), "type": "SCALAR"}
        ],
        "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}]
    });
    if !required.is_empty() {
        doc["extensionsRequired"] = json!(required);
    }
    (doc, bin)
}

pub fn glb(spec: &Spec) -> Vec<u8> {
    let (doc, bin) = gltf_parts(spec);
    glb_from(&doc, &bin)
}

pub fn glb_from(doc: &Value, bin: &[u8]) -> Vec<u8> {
    let mut j = serde_json::to_vec(doc).unwrap();
    j.resize(j.len().next_multiple_of(4), b' ');
    let total = 12 + 8 + j.len() + 8 + bin.len();
    let mut out = b"glTF".to_vec();
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((j.len() as u32).to_le_bytes());
    out.extend(0x4E4F534Au32.to_le_bytes());
    out.extend(j);
    out.extend((bin.len() as u32).to_le_bytes());
    out.extend(0x004E4942u32.to_le_bytes());
    out.extend(bin);
    out
}

fn padded_json(v: &Value, align_from: usize) -> Vec<u8> {
    let mut j = serde_json::to_vec(v).unwrap();
    while !(align_from + j.len()).is_multiple_of(8) {
        j.push(b' ');
    }
    j
}

/// A b3dm with an RTC_CENTER feature table and a batch table, both of which must survive a copy.
pub fn b3dm(glb: &[u8], rtc: [f64; 3]) -> Vec<u8> {
    let ft = padded_json(&json!({"BATCH_LENGTH": 1, "RTC_CENTER": rtc}), 28);
    let bt = padded_json(&json!({"name": ["building"]}), 28 + ft.len());
    let total = (28 + ft.len() + bt.len() + glb.len()).next_multiple_of(8);
    let mut out = b"b3dm".to_vec();
    for v in [1, total as u32, ft.len() as u32, 0, bt.len() as u32, 0] {
        out.extend(v.to_le_bytes());
    }
    out.extend(ft);
    out.extend(bt);
    out.extend(glb);
    out.resize(total, 0);
    out
}

/// A minimal point cloud tile (passed through untouched).
pub fn pnts() -> Vec<u8> {
    let ft = padded_json(
        &json!({"POINTS_LENGTH": 1, "POSITION": {"byteOffset": 0}}),
        28,
    );
    let total = 28 + ft.len() + 16;
    let mut out = b"pnts".to_vec();
    for v in [1, total as u32, ft.len() as u32, 16, 0, 0] {
        out.extend(v.to_le_bytes());
    }
    out.extend(ft);
    out.extend([0u8; 16]);
    out
}

pub fn cmpt(inner: &[Vec<u8>]) -> Vec<u8> {
    let total = 16 + inner.iter().map(Vec::len).sum::<usize>();
    let mut out = b"cmpt".to_vec();
    for v in [1, total as u32, inner.len() as u32] {
        out.extend(v.to_le_bytes());
    }
    for t in inner {
        out.extend(t);
    }
    out
}

pub fn gzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

pub fn tile(bv: Value, error: f64, content: Option<&str>, children: Vec<Value>) -> Value {
    let mut t = json!({"boundingVolume": bv, "geometricError": error});
    if let Some(c) = content {
        t["content"] = json!({"uri": c});
    }
    if !children.is_empty() {
        t["children"] = json!(children);
    }
    t
}

pub fn sphere() -> Value {
    json!({"sphere": [0.0, 0.0, 0.0, 10.0]})
}

/// An i3dm with one instance whose model is named by URI (`gltfFormat` 0).
pub fn i3dm_uri(uri: &str) -> Vec<u8> {
    let ft = padded_json(
        &json!({"INSTANCES_LENGTH": 1, "POSITION": {"byteOffset": 0}}),
        32,
    );
    let mut body = uri.as_bytes().to_vec();
    let total = (32 + ft.len() + 12 + body.len()).next_multiple_of(8);
    body.resize(total - 32 - ft.len() - 12, b' ');
    let mut out = b"i3dm".to_vec();
    for v in [1, total as u32, ft.len() as u32, 12, 0, 0, 0] {
        out.extend(v.to_le_bytes());
    }
    out.extend(ft);
    out.extend([0u8; 12]);
    out.extend(body);
    out
}
