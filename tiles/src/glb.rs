//! The GLB container: a 12-byte header, a JSON chunk and an optional BIN chunk.

use crate::error::{Error, Result};

pub const MAGIC: &[u8; 4] = b"glTF";
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;

/// The two chunks of a GLB, borrowed from the file bytes.
pub struct Glb<'a> {
    pub json: &'a [u8],
    pub bin: Option<&'a [u8]>,
}

pub(crate) fn u32_at(bytes: &[u8], at: usize) -> Option<u32> {
    let b = bytes.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// Parses a GLB. `bytes` may run past the GLB's declared length (padding inside b3dm or cmpt).
pub fn parse<'a>(bytes: &'a [u8], what: &str) -> Result<Glb<'a>> {
    let bad =
        |msg: String| Error::malformed(what, format!("{msg}; the GLB is damaged, re-export it"));
    if bytes.len() < 12 || &bytes[0..4] != MAGIC {
        return Err(bad("no GLB header (magic \"glTF\")".into()));
    }
    let version = u32_at(bytes, 4).unwrap_or(0);
    if version != 2 {
        return Err(Error::unsupported(
            what,
            format!("GLB version {version}"),
            crate::gltf::GLTF1_HINT,
        ));
    }
    let length = u32_at(bytes, 8).unwrap_or(0) as usize;
    if length > bytes.len() {
        return Err(bad(format!(
            "header says {length} bytes but only {} are there (truncated)",
            bytes.len()
        )));
    }
    let body = &bytes[..length];
    let mut at = 12;
    let mut json = None;
    let mut bin = None;
    while at < body.len() {
        let (Some(len), Some(kind)) = (u32_at(body, at), u32_at(body, at + 4)) else {
            return Err(bad(format!("chunk header at byte {at} is cut off")));
        };
        let start = at + 8;
        let end = start
            .checked_add(len as usize)
            .filter(|&e| e <= body.len())
            .ok_or_else(|| {
                bad(format!(
                    "chunk at byte {at} declares {len} bytes, past the end of the GLB ({} bytes)",
                    body.len()
                ))
            })?;
        let data = &body[start..end];
        match kind {
            CHUNK_JSON if json.is_none() && at == 12 => json = Some(data),
            CHUNK_JSON => return Err(bad("a second JSON chunk, or JSON not first".into())),
            CHUNK_BIN if bin.is_none() => bin = Some(data),
            CHUNK_BIN => return Err(bad("more than one BIN chunk".into())),
            // The spec says readers ignore chunks of unknown types.
            _ => {}
        }
        // Chunks are 4-byte aligned; a writer that forgot the padding still ends at the GLB end.
        at = end.saturating_add(3) & !3;
    }
    let json = json.ok_or_else(|| bad("no JSON chunk".into()))?;
    Ok(Glb { json, bin })
}

/// Writes a GLB: JSON padded with spaces and BIN with zeros to 4 bytes, as the glTF spec asks,
/// and the JSON padded 4 more where needed so that the whole GLB ends on an 8-byte boundary, as
/// 3D Tiles asks of a GLB inside b3dm and i3dm. (The BIN chunk may only exceed its buffer by 3
/// bytes, so the extra padding goes in the JSON.)
pub fn write(json: &[u8], bin: Option<&[u8]>, what: &str) -> Result<Vec<u8>> {
    let pad4 = |n: usize| (4 - n % 4) % 4;
    let bin_len = bin.map(|b| b.len() + pad4(b.len()));
    let mut json_len = json.len() + pad4(json.len());
    let mut total = 12 + 8 + json_len + bin_len.map_or(0, |l| 8 + l);
    if !total.is_multiple_of(8) {
        json_len += 4;
        total += 4;
    }
    if u32::try_from(total).is_err() {
        return Err(Error::unsupported(
            what,
            format!("a {total}-byte GLB"),
            "GLB lengths are 32-bit; split the content or write .gltf with external buffers",
        ));
    }
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json_len as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(json);
    out.resize(20 + json_len, b' ');
    if let (Some(bin), Some(bin_len)) = (bin, bin_len) {
        out.extend_from_slice(&(bin_len as u32).to_le_bytes());
        out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
        out.extend_from_slice(bin);
        out.resize(out.len() + pad4(bin.len()), 0);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_glbs_parse_back_and_end_on_8_bytes() {
        for (j, b) in [
            (1usize, None),
            (4, Some(3usize)),
            (5, Some(8)),
            (8, Some(0)),
        ] {
            let json = vec![b'{'; j];
            let bin = b.map(|n| vec![7u8; n]);
            let out = write(&json, bin.as_deref(), "t").unwrap();
            assert_eq!(out.len() % 8, 0);
            assert_eq!(u32_at(&out, 8), Some(out.len() as u32));
            let g = parse(&out, "t").unwrap();
            assert_eq!(&g.json[..j], &json[..]);
            assert!(g.json[j..].iter().all(|&c| c == b' '));
            if let Some(n) = b {
                let got = g.bin.unwrap();
                assert_eq!(&got[..n], &vec![7u8; n][..]);
                assert!(got.len() - n <= 3);
            }
        }
    }
}
