//! Implicit tiling (3D Tiles 1.1 and the earlier `3DTILES_implicit_tiling` extension): subtree
//! files, availability bitstreams, Morton indexing and the subdivision of bounding volumes.

use crate::error::{Error, Result};
use crate::glb::u32_at;
use crate::paths;
use crate::tileset::BoundingVolume;
use serde_json::Value;
use std::path::Path;

/// Availability of tiles, contents or child subtrees: one constant, or one bit per item.
#[derive(Debug, Clone)]
pub enum Availability {
    Constant(bool),
    Bits(Vec<u8>),
}

impl Availability {
    /// Bit `i`, least significant bit first within each byte, as the spec orders them. The length
    /// was checked when the subtree was read.
    pub fn get(&self, i: u64) -> bool {
        match self {
            Availability::Constant(c) => *c,
            Availability::Bits(b) => b
                .get((i / 8) as usize)
                .is_some_and(|byte| byte >> (i % 8) & 1 == 1),
        }
    }
}

/// One subtree: which tiles, contents and child subtrees exist.
#[derive(Debug, Clone)]
pub struct Subtree {
    pub tiles: Availability,
    pub contents: Vec<Availability>,
    pub child_subtrees: Availability,
    /// External buffer files it read (JSON subtrees keep their bitstreams in such files).
    pub files: Vec<String>,
}

/// Interleaves the bits of x, y (and z for octrees) into a Morton index.
pub fn morton(coords: &[u32]) -> u64 {
    let mut out = 0u64;
    // 64 bits hold 32 levels of a quadtree and 21 of an octree; deeper coordinates were refused
    // when the tileset was read.
    for bit in 0..(64 / coords.len().max(1) as u32).min(32) {
        for (d, c) in coords.iter().enumerate() {
            out |= (((*c as u64) >> bit) & 1) << (bit * coords.len() as u32 + d as u32);
        }
    }
    out
}

/// How many tiles the levels above `level` of a subtree hold: (n^level − 1) / (n − 1).
pub fn level_offset(branching: u64, level: u32) -> u64 {
    (0..level).fold(0u64, |acc, l| {
        acc.saturating_add(branching.saturating_pow(l))
    })
}

/// Reads a `.subtree` (binary) or JSON subtree at `rel` below `root`, checking that every
/// bitstream has the bits the subtree's shape needs.
pub fn read_subtree(root: &Path, rel: &str, branching: u64, levels: u32) -> Result<Subtree> {
    let bytes = paths::read(&paths::join(root, rel))?;
    parse_subtree(&bytes, root, rel, branching, levels)
}

pub fn parse_subtree(
    bytes: &[u8],
    root: &Path,
    rel: &str,
    branching: u64,
    levels: u32,
) -> Result<Subtree> {
    let bad = |msg: String| Error::malformed(rel, msg);
    let (json_bytes, bin): (&[u8], &[u8]) = if bytes.starts_with(b"subt") {
        let u64_at = |at: usize| -> Option<u64> {
            Some(u32_at(bytes, at)? as u64 | (u32_at(bytes, at + 4)? as u64) << 32)
        };
        let (Some(jl), Some(bl)) = (u64_at(8), u64_at(16)) else {
            return Err(bad("subtree header is cut off".into()));
        };
        let json_end = jl.checked_add(24).filter(|&e| e <= bytes.len() as u64);
        let bin_end = json_end
            .and_then(|j| j.checked_add(bl))
            .filter(|&e| e <= bytes.len() as u64);
        let (Some(je), Some(be)) = (json_end, bin_end) else {
            return Err(bad(format!(
                "subtree header declares {jl} JSON + {bl} binary bytes but the file has {}",
                bytes.len()
            )));
        };
        (&bytes[24..je as usize], &bytes[je as usize..be as usize])
    } else {
        (bytes, &[])
    };
    let json: Value = serde_json::from_slice(json_bytes).map_err(|e| Error::json(rel, e))?;
    let mut buffers: Vec<Vec<u8>> = Vec::new();
    let mut files = Vec::new();
    for (i, b) in json["buffers"].as_array().into_iter().flatten().enumerate() {
        let len = b["byteLength"].as_u64().unwrap_or(0);
        let data = match b["uri"].as_str() {
            Some(uri) => {
                let p = paths::resolve(rel, uri, &format!("{rel}: buffer {i}"))?;
                let data = paths::read(&paths::join(root, &p))?;
                files.push(p);
                data
            }
            None => bin.to_vec(),
        };
        if (data.len() as u64) < len {
            return Err(bad(format!(
                "buffer {i} declares {len} bytes but has {}",
                data.len()
            )));
        }
        buffers.push(data);
    }
    let views = json["bufferViews"].as_array().cloned().unwrap_or_default();
    let avail = |v: &Value, bits: u64, name: &str| -> Result<Availability> {
        if let Some(c) = v["constant"].as_u64() {
            return Ok(Availability::Constant(c == 1));
        }
        // 1.1 says `bitstream`; the pre-1.1 extension said `bufferView`.
        let Some(vi) = v["bitstream"].as_u64().or(v["bufferView"].as_u64()) else {
            return Err(bad(format!("{name} has neither constant nor bitstream")));
        };
        let view = views
            .get(vi as usize)
            .ok_or_else(|| bad(format!("{name}: buffer view {vi} does not exist")))?;
        let buf = buffers
            .get(view["buffer"].as_u64().unwrap_or(u64::MAX) as usize)
            .ok_or_else(|| {
                bad(format!(
                    "{name}: buffer view {vi} points at a missing buffer"
                ))
            })?;
        let off = view["byteOffset"].as_u64().unwrap_or(0);
        let len = view["byteLength"].as_u64().unwrap_or(0);
        let data = off
            .checked_add(len)
            .and_then(|e| buf.get(off as usize..e as usize))
            .ok_or_else(|| bad(format!("{name}: buffer view {vi} runs past its buffer")))?;
        if len.saturating_mul(8) < bits {
            return Err(bad(format!(
                "{name} bitstream has {} bits, needs {bits}",
                len * 8
            )));
        }
        Ok(Availability::Bits(data.to_vec()))
    };
    let tile_bits = level_offset(branching, levels);
    let child_bits = branching.saturating_pow(levels);
    let tiles = avail(&json["tileAvailability"], tile_bits, "tileAvailability")?;
    let contents = match &json["contentAvailability"] {
        Value::Array(a) => a
            .iter()
            .map(|c| avail(c, tile_bits, "contentAvailability"))
            .collect::<Result<_>>()?,
        Value::Null => Vec::new(),
        one => vec![avail(one, tile_bits, "contentAvailability")?],
    };
    let child_subtrees = avail(
        &json["childSubtreeAvailability"],
        child_bits,
        "childSubtreeAvailability",
    )?;
    Ok(Subtree {
        tiles,
        contents,
        child_subtrees,
        files,
    })
}

/// Bounding volume of tile (level, x, y, z) inside the implicit root's volume.
pub fn subdivide(
    root: &BoundingVolume,
    octree: bool,
    level: u32,
    xyz: [u32; 3],
    what: &str,
) -> Result<BoundingVolume> {
    let dim = (1u64 << level.min(62)) as f64;
    let frac = |i: u32| (i as f64 + 0.5) / dim * 2.0 - 1.0;
    match root {
        BoundingVolume::Box(b) => {
            let mut out = *b;
            let splits = if octree { 3 } else { 2 };
            for (axis, &coord) in xyz.iter().enumerate() {
                let half = &b[3 + 3 * axis..6 + 3 * axis];
                if axis < splits {
                    for k in 0..3 {
                        out[k] += half[k] * frac(coord);
                        out[3 + 3 * axis + k] = half[k] / dim;
                    }
                }
            }
            Ok(BoundingVolume::Box(out))
        }
        BoundingVolume::Region(r) => {
            let lerp = |a: f64, b: f64, i: u32, n: f64| {
                (
                    a + (b - a) * i as f64 / n,
                    a + (b - a) * (i as f64 + 1.0) / n,
                )
            };
            let (w, e) = lerp(r[0], r[2], xyz[0], dim);
            let (s, n) = lerp(r[1], r[3], xyz[1], dim);
            let (lo, hi) = if octree {
                lerp(r[4], r[5], xyz[2], dim)
            } else {
                (r[4], r[5])
            };
            Ok(BoundingVolume::Region([w, s, e, n, lo, hi]))
        }
        BoundingVolume::Sphere(_) => Err(Error::malformed(
            what,
            "implicit tiling needs a box or region bounding volume, not a sphere",
        )),
    }
}

/// Fills `{level}`, `{x}`, `{y}`, `{z}` in a template URI.
pub fn expand(template: &str, level: u32, xyz: [u32; 3]) -> String {
    template
        .replace("{level}", &level.to_string())
        .replace("{x}", &xyz[0].to_string())
        .replace("{y}", &xyz[1].to_string())
        .replace("{z}", &xyz[2].to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_interleaves() {
        assert_eq!(morton(&[1, 0]), 1);
        assert_eq!(morton(&[0, 1]), 2);
        assert_eq!(morton(&[3, 3]), 15);
        assert_eq!(morton(&[1, 1, 1]), 7);
        assert_eq!(morton(&[2, 0, 0]), 8);
        assert_eq!(level_offset(4, 2), 5);
        assert_eq!(level_offset(8, 2), 9);
    }

    #[test]
    fn boxes_split_along_their_axes() {
        let root =
            BoundingVolume::Box([0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0]);
        let BoundingVolume::Box(b) = subdivide(&root, false, 1, [1, 0, 0], "t").unwrap() else {
            panic!("not a box")
        };
        assert_eq!(
            b,
            [1.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0]
        );
    }
}
