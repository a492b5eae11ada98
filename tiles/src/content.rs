//! Tile content containers: b3dm, cmpt, glTF/GLB, and i3dm/pnts (carried, not decoded), each
//! possibly gzip-compressed (detected by magic bytes, as some servers and tools store them).

use crate::error::{Error, Result};
use crate::glb::u32_at;
use crate::gltf::GltfAsset;
use crate::mesh::{self, Mat4};
use crate::paths;
use std::io::Read;
use std::path::Path;

/// The most a gzip-compressed content may inflate to; guards against compression bombs.
pub(crate) const MAX_INFLATED: u64 = 1 << 31;

/// Cesium's readers take these values in a header length field as a sign of one of the two
/// pre-1.0 b3dm layouts, because there they are the first bytes of the JSON or GLB.
const LEGACY_B3DM_SENTINEL: u32 = 570_425_344;

/// What a content file decodes to.
pub enum ContentData {
    /// A glTF or GLB document (`.glb`, `.gltf` content of 3D Tiles 1.1).
    Gltf(GltfAsset),
    /// Batched 3D Model: the header's tables are kept byte for byte.
    B3dm {
        /// Feature table JSON + binary and batch table JSON + binary, verbatim.
        tables: Vec<u8>,
        /// Their four lengths from the header.
        table_lengths: [u32; 4],
        /// `RTC_CENTER` from the feature table, a translation applied before the tile transform.
        rtc_center: Option<[f64; 3]>,
        asset: GltfAsset,
    },
    /// Composite: inner tiles in order.
    Cmpt(Vec<ContentData>),
    /// Instanced models and point clouds: carried through untouched.
    Opaque {
        kind: &'static str,
        bytes: Vec<u8>,
        /// The model an i3dm names by URI (`gltfFormat` 0), below the tileset root; it is copied
        /// along with the tile.
        external: Option<String>,
    },
}

/// A decoded content file.
pub struct Content {
    /// Path below the tileset root.
    pub rel: String,
    /// Whether the file was gzip-compressed (it is written back compressed).
    pub gzip: bool,
    pub data: ContentData,
}

impl ContentData {
    pub fn kind(&self) -> &'static str {
        match self {
            ContentData::Gltf(a) if a.is_glb() => "glb",
            ContentData::Gltf(_) => "gltf",
            ContentData::B3dm { .. } => "b3dm",
            ContentData::Cmpt(_) => "cmpt",
            ContentData::Opaque { kind, .. } => kind,
        }
    }

    /// Every glTF asset inside, with the transform that takes its Y-up model space to the tile's
    /// frame (RTC centre, then the Y-up → Z-up turn unless the tileset says glTF is Z-up).
    pub fn assets(&self, gltf_z_up: bool) -> Vec<(&GltfAsset, Mat4)> {
        let up = if gltf_z_up {
            mesh::IDENTITY
        } else {
            mesh::Y_UP_TO_Z_UP
        };
        let mut out = Vec::new();
        let mut stack = vec![self];
        while let Some(c) = stack.pop() {
            match c {
                ContentData::Gltf(a) => {
                    let rtc = a.rtc_center().map_or(mesh::IDENTITY, mesh::translation);
                    out.push((a, mesh::mul(&rtc, &up)));
                }
                ContentData::B3dm {
                    rtc_center, asset, ..
                } => {
                    let rtc = asset
                        .rtc_center()
                        .or(*rtc_center)
                        .map_or(mesh::IDENTITY, mesh::translation);
                    out.push((asset, mesh::mul(&rtc, &up)));
                }
                ContentData::Cmpt(inner) => stack.extend(inner.iter().rev()),
                ContentData::Opaque { .. } => {}
            }
        }
        out
    }
}

impl ContentData {
    /// Models that i3dm tiles here reference by URI, in order.
    pub fn external_models(&self) -> Vec<&str> {
        match self {
            ContentData::Opaque {
                external: Some(e), ..
            } => vec![e.as_str()],
            ContentData::Cmpt(inner) => inner
                .iter()
                .flat_map(ContentData::external_models)
                .collect(),
            _ => Vec::new(),
        }
    }
}

pub fn gunzip_if_needed(bytes: Vec<u8>, what: &str) -> Result<(Vec<u8>, bool)> {
    if !bytes.starts_with(&[0x1f, 0x8b]) {
        return Ok((bytes, false));
    }
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(&bytes[..])
        .take(MAX_INFLATED + 1)
        .read_to_end(&mut out)
        .map_err(|e| Error::malformed(what, format!("bad gzip data: {e}")))?;
    if out.len() as u64 > MAX_INFLATED {
        return Err(Error::unsupported(
            what,
            "content that inflates past 2 GiB",
            "split the tile",
        ));
    }
    Ok((out, true))
}

pub fn gzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    // Writing into a Vec cannot fail.
    let _ = enc.write_all(bytes);
    enc.finish().unwrap_or_default()
}

/// Reads `RTC_CENTER` from a feature table, stored either as a JSON array or as a byte offset
/// into the binary part (three little-endian float32).
fn rtc_center(ft_json: &[u8], ft_bin: &[u8], what: &str) -> Result<Option<[f64; 3]>> {
    if ft_json.iter().all(|b| b.is_ascii_whitespace() || *b == 0) {
        return Ok(None);
    }
    let v: serde_json::Value = serde_json::from_slice(ft_json)
        .map_err(|e| Error::json(format!("{what}: feature table"), e))?;
    let rtc = &v["RTC_CENTER"];
    if let Some(a) = rtc.as_array() {
        let c: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
        return match c[..] {
            [x, y, z] => Ok(Some([x, y, z])),
            _ => Err(Error::malformed(what, "RTC_CENTER is not three numbers")),
        };
    }
    if let Some(off) = rtc["byteOffset"].as_u64() {
        let f = |i: u64| {
            let at = usize::try_from(off + 4 * i).ok()?;
            u32_at(ft_bin, at).map(|b| f32::from_bits(b) as f64)
        };
        return match (f(0), f(1), f(2)) {
            (Some(x), Some(y), Some(z)) => Ok(Some([x, y, z])),
            _ => Err(Error::malformed(
                what,
                "RTC_CENTER points past the feature table binary",
            )),
        };
    }
    Ok(None)
}

/// Composites may nest; real ones go one or two deep, and a bound keeps a crafted file from
/// exhausting the stack.
const MAX_CMPT_DEPTH: u32 = 8;

/// Parses content bytes (already inflated). `root` and `rel` locate external glTF resources.
pub fn parse(bytes: Vec<u8>, root: &Path, rel: &str) -> Result<ContentData> {
    parse_nested(bytes, root, rel, 0)
}

fn parse_nested(bytes: Vec<u8>, root: &Path, rel: &str, depth: u32) -> Result<ContentData> {
    let magic = bytes.get(0..4).unwrap_or(&[]);
    let header_len = |min: usize| -> Result<usize> {
        let len =
            u32_at(&bytes, 8).ok_or_else(|| Error::malformed(rel, "header is cut off"))? as usize;
        if len > bytes.len() || len < min {
            return Err(Error::malformed(
                rel,
                format!(
                    "header says {len} bytes but the file has {}; the file is truncated or damaged",
                    bytes.len()
                ),
            ));
        }
        Ok(len)
    };
    match magic {
        b"glTF" => Ok(ContentData::Gltf(GltfAsset::from_bytes(&bytes, root, rel)?)),
        b"b3dm" => {
            let len = header_len(28)?;
            let f = |i: usize| u32_at(&bytes, 12 + 4 * i).unwrap_or(0);
            let (ftj, ftb, btj, btb) = (f(0), f(1), f(2), f(3));
            if btj >= LEGACY_B3DM_SENTINEL || btb >= LEGACY_B3DM_SENTINEL {
                return Err(Error::unsupported(
                    rel,
                    "the pre-1.0 b3dm header",
                    "upgrade the tileset with `npx 3d-tiles-tools upgrade`",
                ));
            }
            let tables_end = [ftj, ftb, btj, btb]
                .iter()
                .try_fold(28u64, |acc, &l| acc.checked_add(l as u64))
                .filter(|&e| e <= len as u64)
                .ok_or_else(|| {
                    Error::malformed(
                        rel,
                        format!(
                            "b3dm table lengths {ftj}+{ftb}+{btj}+{btb} run past its {len} bytes"
                        ),
                    )
                })? as usize;
            let ft_json = &bytes[28..28 + ftj as usize];
            let ft_bin = &bytes[28 + ftj as usize..28 + (ftj + ftb) as usize];
            let rtc_center = rtc_center(ft_json, ft_bin, rel)?;
            let asset = GltfAsset::from_bytes(&bytes[tables_end..len], root, rel)?;
            Ok(ContentData::B3dm {
                tables: bytes[28..tables_end].to_vec(),
                table_lengths: [ftj, ftb, btj, btb],
                rtc_center,
                asset,
            })
        }
        b"cmpt" => {
            if depth >= MAX_CMPT_DEPTH {
                return Err(Error::unsupported(
                    rel,
                    format!("composites nested more than {MAX_CMPT_DEPTH} deep"),
                    "flatten the composite tile",
                ));
            }
            let len = header_len(16)?;
            let count = u32_at(&bytes, 12).unwrap_or(0);
            let mut at = 16usize;
            let mut inner = Vec::new();
            for i in 0..count {
                let inner_len = u32_at(&bytes, at + 8)
                    .map(|l| l as usize)
                    .filter(|&l| l >= 12 && at + l <= len)
                    .ok_or_else(|| {
                        Error::malformed(
                            rel,
                            format!("cmpt inner tile {i} of {count} runs past the composite"),
                        )
                    })?;
                inner.push(parse_nested(
                    bytes[at..at + inner_len].to_vec(),
                    root,
                    rel,
                    depth + 1,
                )?);
                at += inner_len;
            }
            Ok(ContentData::Cmpt(inner))
        }
        b"i3dm" | b"pnts" => {
            header_len(12)?;
            let (kind, external) = if magic == b"i3dm" {
                ("i3dm", i3dm_uri(&bytes, rel)?)
            } else {
                ("pnts", None)
            };
            Ok(ContentData::Opaque {
                kind,
                bytes,
                external,
            })
        }
        _ if bytes.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'{') => {
            Ok(ContentData::Gltf(GltfAsset::from_bytes(&bytes, root, rel)?))
        }
        _ => Err(Error::unsupported(
            rel,
            format!("content with magic {:?}", String::from_utf8_lossy(magic)),
            "tile contents are read as b3dm, cmpt, glb, gltf, i3dm or pnts",
        )),
    }
}

/// The glTF URI of an i3dm whose `gltfFormat` is 0, resolved below the root.
fn i3dm_uri(bytes: &[u8], rel: &str) -> Result<Option<String>> {
    let f = |i: usize| u32_at(bytes, 12 + 4 * i).map(|v| v as u64);
    let (Some(ftj), Some(ftb), Some(btj), Some(btb), Some(format)) = (f(0), f(1), f(2), f(3), f(4))
    else {
        return Err(Error::malformed(rel, "i3dm header is cut off"));
    };
    if format != 0 {
        return Ok(None);
    }
    let len = u32_at(bytes, 8).unwrap_or(0) as u64;
    let start = 32 + ftj + ftb + btj + btb;
    let uri = bytes
        .get(start.min(len) as usize..len as usize)
        .filter(|_| start <= len)
        .ok_or_else(|| Error::malformed(rel, "i3dm table lengths run past the tile"))?;
    // The URI is padded with spaces or zeros up to the 8-byte boundary.
    let uri = String::from_utf8_lossy(uri);
    let uri = uri.trim_end_matches(['\0', ' ']);
    paths::resolve(rel, uri, &format!("{rel}: i3dm glTF URI")).map(Some)
}

fn header(magic: &[u8; 4], version: u32, len: usize, rel: &str) -> Result<Vec<u8>> {
    let len = u32::try_from(len).map_err(|_| {
        Error::unsupported(
            rel,
            format!("a {len}-byte tile"),
            "tile lengths are 32-bit; split the tile",
        )
    })?;
    let mut h = magic.to_vec();
    h.extend_from_slice(&version.to_le_bytes());
    h.extend_from_slice(&len.to_le_bytes());
    Ok(h)
}

/// Serialises content in its original container. `glbs` supplies, in the order of
/// [`ContentData::assets`], the new bytes of each glTF asset.
pub fn write(
    data: &ContentData,
    glbs: &mut impl Iterator<Item = Vec<u8>>,
    rel: &str,
) -> Result<Vec<u8>> {
    let missing = || Error::malformed(rel, "fewer rewritten assets than the content holds");
    Ok(match data {
        ContentData::Gltf(_) => glbs.next().ok_or_else(missing)?,
        ContentData::B3dm {
            tables,
            table_lengths,
            ..
        } => {
            let g = glbs.next().ok_or_else(missing)?;
            // The tables are unchanged, so the GLB starts where it did (on the 8-byte boundary the
            // original writer chose); the tile is padded to end on one too.
            let total = (28 + tables.len() + g.len()).next_multiple_of(8);
            let mut out = header(b"b3dm", 1, total, rel)?;
            for l in table_lengths {
                out.extend_from_slice(&l.to_le_bytes());
            }
            out.extend_from_slice(tables);
            out.extend_from_slice(&g);
            out.resize(total, 0);
            out
        }
        ContentData::Cmpt(inner) => {
            let mut body = Vec::new();
            // Inner b3dm and cmpt come out 8-byte padded; i3dm and pnts keep their own length.
            for c in inner {
                body.append(&mut write(c, glbs, rel)?);
            }
            let count = inner.len() as u32;
            let mut out = header(b"cmpt", 1, 16 + body.len(), rel)?;
            out.extend_from_slice(&count.to_le_bytes());
            out.append(&mut body);
            out
        }
        ContentData::Opaque { bytes, .. } => bytes.clone(),
    })
}
