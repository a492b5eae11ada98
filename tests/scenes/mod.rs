//! Scenes written in-test: a 3D Tiles 1.1 set whose one tile holds an untextured glb (a
//! material with only a base-colour factor, no images) beside a textured one.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

/// Triangles of each box.
pub const BOX_TRIANGLES: usize = 12;

/// A box of `size` at `centre` with a [0, 1]² UV square on every face: positions, UVs, indices.
fn box_mesh(centre: [f32; 3], size: f32) -> (Vec<[f32; 3]>, Vec<[f32; 2]>, Vec<u16>) {
    let (mut pos, mut uv, mut idx) = (Vec::new(), Vec::new(), Vec::new());
    for axis in 0..3 {
        for sign in [-1.0f32, 1.0] {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            let base = pos.len() as u16;
            for (u, v) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)] {
                let mut p = centre;
                p[axis] += sign * size * 0.5;
                p[a] += (u - 0.5) * size;
                p[b] += (v - 0.5) * size;
                pos.push(p);
                uv.push([u, v]);
            }
            let quad = if sign > 0.0 {
                [0, 1, 2, 0, 2, 3]
            } else {
                [0, 2, 1, 0, 3, 2]
            };
            idx.extend(quad.iter().map(|&i| base + i));
        }
    }
    (pos, uv, idx)
}

fn pad4(bin: &mut Vec<u8>) {
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
}

/// A GLB of one box; with `texture`, its material samples that PNG, else it has only a
/// base-colour factor.
pub fn box_glb(centre: [f32; 3], texture: Option<&[u8]>) -> Vec<u8> {
    let (pos, uv, idx) = box_mesh(centre, 2.0);
    let mut bin = Vec::new();
    let mut views = Vec::new();
    let mut view = |bin: &mut Vec<u8>, bytes: &[u8]| {
        let at = bin.len();
        bin.extend_from_slice(bytes);
        pad4(bin);
        views.push(json!({"buffer": 0, "byteOffset": at, "byteLength": bytes.len()}));
        views.len() - 1
    };
    let vp = view(&mut bin, bytemuck::cast_slice(&pos));
    let vu = view(&mut bin, bytemuck::cast_slice(&uv));
    let vi = view(&mut bin, bytemuck::cast_slice(&idx));
    let vt = texture.map(|png| view(&mut bin, png));
    let lo: Vec<f32> = (0..3).map(|d| centre[d] - 1.0).collect();
    let hi: Vec<f32> = (0..3).map(|d| centre[d] + 1.0).collect();
    let mut doc = json!({
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": bin.len()}],
        "bufferViews": views,
        "accessors": [
            {"bufferView": vp, "componentType": 5126, "count": pos.len(), "type": "VEC3",
             "min": lo, "max": hi},
            {"bufferView": vu, "componentType": 5126, "count": uv.len(), "type": "VEC2"},
            {"bufferView": vi, "componentType": 5123, "count": idx.len(), "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1},
                                    "indices": 2, "material": 0}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    });
    match vt {
        Some(v) => {
            doc["materials"] =
                json!([{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]);
            doc["textures"] = json!([{"source": 0}]);
            doc["images"] = json!([{"bufferView": v, "mimeType": "image/png"}]);
        }
        None => {
            doc["materials"] =
                json!([{"pbrMetallicRoughness": {"baseColorFactor": [0.6, 0.5, 0.4, 1.0]}}]);
        }
    }
    let json = serde_json::to_vec(&doc).expect("json");
    stylecity_tiles::glb::write(&json, Some(&bin), "test box").expect("glb")
}

/// A `w`×`h` PNG of smooth colour ramps.
pub fn ramp_png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 255 / w.max(2)) as u8,
            (y * 255 / h.max(2)) as u8,
            ((x + y) * 127 / (w + h)) as u8,
        ])
    });
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .expect("png");
    bytes
}

fn tile(contents: &[&str], children: Vec<Value>) -> Value {
    json!({
        "boundingVolume": {"box": [0, 0, 0, 8, 0, 0, 0, 8, 0, 0, 0, 8]},
        "geometricError": if children.is_empty() { 0.0 } else { 4.0 },
        "refine": "ADD",
        "contents": contents.iter().map(|uri| json!({"uri": uri})).collect::<Vec<_>>(),
        "children": children,
    })
}

/// Writes the mixed set into `dir` and returns its tileset.json. The root tile lists the
/// untextured glb first, then a textured one (`texture` is its PNG); a child tile holds a
/// second textured glb of another size, so that the set has two textures.
pub fn mixed_tileset(dir: &Path) -> PathBuf {
    let files: [(&str, Vec<u8>); 3] = [
        ("plain.glb", box_glb([-4.0, 0.0, 0.0], None)),
        (
            "textured.glb",
            box_glb([0.0, 0.0, 0.0], Some(&ramp_png(64, 48))),
        ),
        (
            "child.glb",
            box_glb([4.0, 0.0, 0.0], Some(&ramp_png(16, 16))),
        ),
    ];
    for (name, bytes) in &files {
        std::fs::write(dir.join(name), bytes).expect("write glb");
    }
    let set = json!({
        "asset": {"version": "1.1"},
        "geometricError": 8.0,
        "root": tile(&["plain.glb", "textured.glb"], vec![tile(&["child.glb"], vec![])]),
    });
    let path = dir.join("tileset.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&set).expect("json")).expect("write");
    path
}
