//! Encodes the built city as glTF 2.0: one JSON file, one binary buffer, and two PNGs per atlas.

use serde_json::{json, Value};

use super::mesh::{Builder, Group};
use super::texture::{Atlas, AtlasLayout};
use super::{CityConfig, Class};
use crate::error::{Error, Result};

pub const GLTF_FILE: &str = "city.gltf";
pub const BIN_FILE: &str = "city.bin";

const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const LINEAR: u32 = 9729;
const NEAREST: u32 = 9728;
const LINEAR_MIPMAP_LINEAR: u32 = 9987;
const CLAMP_TO_EDGE: u32 = 33071;

/// The encoded files: the glTF JSON, its buffer, and `(file name, PNG bytes)` per image.
pub struct Encoded {
    pub gltf: Vec<u8>,
    pub bin: Vec<u8>,
    pub images: Vec<(String, Vec<u8>)>,
}

pub fn png(
    name: &str,
    size: u32,
    pixels: &[u8],
    colour: png::ColorType,
) -> Result<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let err = |e: png::EncodingError| Error::format(name, format!("PNG: {e}"));
    let mut enc = png::Encoder::new(&mut out, size, size);
    enc.set_color(colour);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(err)?;
    w.write_image_data(pixels).map_err(err)?;
    w.finish().map_err(err)?;
    Ok((name.to_string(), out))
}

/// Appends `data` as a new buffer view and returns its index.
fn view(bin: &mut Vec<u8>, views: &mut Vec<Value>, data: &[u8], target: u32) -> usize {
    // Every component here is 4 bytes, so 4-byte alignment satisfies glTF's rule.
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    views.push(json!({
        "buffer": 0,
        "byteOffset": bin.len(),
        "byteLength": data.len(),
        "target": target,
    }));
    bin.extend_from_slice(data);
    views.len() - 1
}

pub fn encode(
    cfg: &CityConfig,
    builder: &Builder,
    layouts: &[AtlasLayout],
    images: Vec<(String, Vec<u8>)>,
) -> Result<Encoded> {
    let mut bin = Vec::new();
    let mut views = Vec::new();
    let mut accessors = Vec::new();
    let mut meshes: Vec<(Group, Vec<Value>)> = Vec::new();
    for (&(group, atlas), part) in &builder.parts {
        let mut attribute =
            |data: &[u8], count: usize, ty: &str, bounds: Option<(Value, Value)>| {
                let v = view(&mut bin, &mut views, data, ARRAY_BUFFER);
                let mut a = json!({
                    "bufferView": v,
                    "componentType": FLOAT,
                    "count": count,
                    "type": ty,
                });
                if let Some((min, max)) = bounds {
                    a["min"] = min;
                    a["max"] = max;
                }
                accessors.push(a);
                accessors.len() - 1
            };
        let n = part.positions.len();
        let (mut min, mut max) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in &part.positions {
            for i in 0..3 {
                min[i] = min[i].min(p[i]);
                max[i] = max[i].max(p[i]);
            }
        }
        let position = attribute(
            bytemuck::cast_slice(&part.positions),
            n,
            "VEC3",
            Some((json!(min), json!(max))),
        );
        let normal = attribute(bytemuck::cast_slice(&part.normals), n, "VEC3", None);
        let uv = attribute(bytemuck::cast_slice(&part.uvs), n, "VEC2", None);
        let iv = view(
            &mut bin,
            &mut views,
            bytemuck::cast_slice(&part.indices),
            ELEMENT_ARRAY_BUFFER,
        );
        accessors.push(json!({
            "bufferView": iv,
            "componentType": UNSIGNED_INT,
            "count": part.indices.len(),
            "type": "SCALAR",
        }));
        let primitive = json!({
            "attributes": {"POSITION": position, "NORMAL": normal, "TEXCOORD_0": uv},
            "indices": accessors.len() - 1,
            "material": Atlas::ALL.iter().position(|&a| a == atlas),
            "mode": 4,
        });
        match meshes.last_mut() {
            Some((g, prims)) if *g == group => prims.push(primitive),
            _ => meshes.push((group, vec![primitive])),
        }
    }
    let atlases = layouts.len();
    // Images and textures: the base colours first, then the semantic labels in the same order.
    let mut materials = Vec::new();
    let mut textures = vec![Value::Null; 2 * atlases];
    let mut gltf_images = vec![Value::Null; 2 * atlases];
    for (a, l) in layouts.iter().enumerate() {
        let (base, semantic) = (a, atlases + a);
        gltf_images[base] = json!({"uri": l.file, "mimeType": "image/png", "name": l.atlas.name()});
        gltf_images[semantic] = json!({
            "uri": l.semantic_file,
            "mimeType": "image/png",
            "name": format!("{}_semantic", l.atlas.name()),
        });
        textures[base] = json!({"sampler": 0, "source": base});
        textures[semantic] = json!({"sampler": 1, "source": semantic});
        materials.push(json!({
            "name": l.atlas.name(),
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": base},
                "metallicFactor": 0.0,
                "roughnessFactor": 0.9,
            },
            "extras": {"stylecity_semantic": {"index": semantic}},
        }));
    }
    let classes: serde_json::Map<String, Value> = Class::ALL
        .iter()
        .map(|c| (c.name().to_string(), json!(*c as u8)))
        .collect();
    let children: Vec<usize> = (1..=meshes.len()).collect();
    let mut nodes = vec![json!({"name": "city", "children": children})];
    let mut gltf_meshes = Vec::new();
    for (i, (group, prims)) in meshes.into_iter().enumerate() {
        nodes.push(json!({"name": group.name(), "mesh": i}));
        gltf_meshes.push(json!({"name": group.name(), "primitives": prims}));
    }
    let doc = json!({
        "asset": {
            "version": "2.0",
            "generator": concat!("stylecity ", env!("CARGO_PKG_VERSION"), " city generator"),
            "extras": {
                "stylecity_city": {
                    "seed": cfg.seed,
                    "blocks": cfg.blocks,
                    "texture_size": cfg.texture_size,
                },
                "stylecity_semantic_classes": classes,
            },
        },
        "scene": 0,
        "scenes": [{"name": "city", "nodes": [0]}],
        "nodes": nodes,
        "meshes": gltf_meshes,
        "materials": materials,
        "textures": textures,
        "images": gltf_images,
        "samplers": [
            {"magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR, "wrapS": CLAMP_TO_EDGE, "wrapT": CLAMP_TO_EDGE},
            // Class ids must never be blended.
            {"magFilter": NEAREST, "minFilter": NEAREST, "wrapS": CLAMP_TO_EDGE, "wrapT": CLAMP_TO_EDGE},
        ],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"uri": BIN_FILE, "byteLength": bin.len()}],
    });
    let mut gltf = serde_json::to_vec_pretty(&doc)
        .map_err(|e| Error::InvalidInput(format!("glTF JSON: {e}")))?;
    gltf.push(b'\n');
    Ok(Encoded { gltf, bin, images })
}
