//! The `.field` file: everything needed to bake a field or resume training it.
//!
//! ```text
//! magic    8 bytes  "SCFIELD\0"
//! version  u32 LE   2
//! hlen     u32 LE   length of the JSON header
//! header   hlen     {"config": FieldConfig, "params": N, "optimizer_step": null | t}
//! params   N f32 LE
//! m, v     N f32 LE each, only when optimizer_step is set
//! crc32    u32 LE   of every byte before it
//! ```
//!
//! Version 2 lets the configuration give every region its own grid (`region_grids`). A
//! version 1 file is a version 2 file whose regions share one grid, so both are read; a build
//! that reads only version 1 refuses version 2 by its number rather than misreading it.

use std::io::{Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::field::{Field, FieldConfig, OptimizerState};

const MAGIC: &[u8; 8] = b"SCFIELD\0";
const VERSION: u32 = 2;
/// The versions this build reads.
const READS: std::ops::RangeInclusive<u32> = 1..=VERSION;

#[derive(Serialize, Deserialize)]
struct Header {
    config: FieldConfig,
    params: u64,
    optimizer_step: Option<u64>,
}

/// Writes `field` to `path` atomically (a temporary file beside it, then a rename), streaming:
/// no second copy of the parameters is made.
pub fn save(field: &Field, path: &Path) -> Result<()> {
    let mut arrays: Vec<&[f32]> = vec![&field.params];
    if let Some(o) = &field.optimizer {
        arrays.extend([&o.m[..], &o.v[..]]);
    }
    let step = field.optimizer.as_ref().map(|o| o.step);
    save_arrays(&field.config, step, &arrays, path, &mut |_, _| {})
}

/// Floats written per chunk: no copy of an array is ever whole.
const CHUNK: usize = 1 << 14;

/// Writes a field file from its arrays (the parameters, then m and v when `step` is set)
/// wherever they are held, atomically; `written(array, floats)` is told each chunk once it is
/// on its way to disk, so that a memory-mapped store can drop its pages as it goes.
pub(super) fn save_arrays(
    config: &FieldConfig,
    step: Option<u64>,
    arrays: &[&[f32]],
    path: &Path,
    written: &mut dyn FnMut(usize, std::ops::Range<usize>),
) -> Result<()> {
    let n = config.layout().total as usize;
    assert_eq!(arrays.len(), if step.is_some() { 3 } else { 1 });
    assert!(
        arrays.iter().all(|a| a.len() == n),
        "arrays of the field's size"
    );
    let header = serde_json::to_vec(&Header {
        config: config.clone(),
        params: n as u64,
        optimizer_step: step,
    })
    .map_err(|e| Error::format(path, e.to_string()))?;
    crate::io::write_atomic(path, |f| {
        let mut crc = crc32fast::Hasher::new();
        let mut put = |bytes: &[u8]| {
            crc.update(bytes);
            f.write_all(bytes)
        };
        put(MAGIC)?;
        put(&VERSION.to_le_bytes())?;
        put(&(header.len() as u32).to_le_bytes())?;
        put(&header)?;
        let mut bytes = Vec::with_capacity(CHUNK * 4);
        for (i, array) in arrays.iter().enumerate() {
            // Little-endian on disk, whatever the host.
            for (k, chunk) in array.chunks(CHUNK).enumerate() {
                bytes.clear();
                bytes.extend(chunk.iter().flat_map(|p| p.to_le_bytes()));
                put(&bytes)?;
                written(i, k * CHUNK..k * CHUNK + chunk.len());
            }
        }
        f.write_all(&crc.finalize().to_le_bytes())
    })
}

/// Reads a `.field` file, refusing other versions, truncation and corruption with a clear error.
/// The file is read in chunks, so that the parameters (and moments) are the only whole copy.
pub fn load(path: &Path) -> Result<Field> {
    let bad = |msg: String| Error::format(path, msg);
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let size = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut reader = std::io::BufReader::with_capacity(CHUNK * 4, file);
    let mut crc = crc32fast::Hasher::new();
    let mut read = |buf: &mut [u8]| -> Result<()> {
        reader.read_exact(buf).map_err(|e| Error::io(path, e))?;
        crc.update(buf);
        Ok(())
    };
    let mut start = [0u8; 16];
    if size < 20 {
        return Err(bad("not a stylecity .field file (bad magic)".into()));
    }
    read(&mut start)?;
    if &start[..8] != MAGIC {
        return Err(bad("not a stylecity .field file (bad magic)".into()));
    }
    let version = u32::from_le_bytes(start[8..12].try_into().expect("4 bytes"));
    if !READS.contains(&version) {
        return Err(bad(format!(
            "field file version {version}; this build reads versions {} to {VERSION} (re-run \
             `stylecity field fit` or `stylecity stylize` with this build)",
            READS.start()
        )));
    }
    let hlen = u32::from_le_bytes(start[12..16].try_into().expect("4 bytes")) as u64;
    if 16 + hlen > size - 4 {
        return Err(bad(format!(
            "truncated: header of {hlen} bytes, file of {size}"
        )));
    }
    let mut header = vec![0u8; hlen as usize];
    read(&mut header)?;
    let header: Header =
        serde_json::from_slice(&header).map_err(|e| bad(format!("bad header: {e}")))?;
    header
        .config
        .validate()
        .map_err(|e| bad(format!("bad configuration: {e}")))?;
    let n = header.config.layout().total as u64;
    if header.params != n {
        return Err(bad(format!(
            "header says {} parameters, the configuration needs {n}",
            header.params
        )));
    }
    let arrays = if header.optimizer_step.is_some() {
        3
    } else {
        1
    };
    let expected = 16 + hlen + arrays * n * 4 + 4;
    if size != expected {
        return Err(bad(format!(
            "truncated or padded: {size} bytes, expected {expected}"
        )));
    }
    let mut floats = || -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(n as usize);
        let mut bytes = vec![0u8; CHUNK * 4];
        while out.len() < n as usize {
            let len = (n as usize - out.len()).min(CHUNK) * 4;
            read(&mut bytes[..len])?;
            out.extend(
                bytes[..len]
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
        }
        Ok(out)
    };
    let params = floats()?;
    let moments = match header.optimizer_step {
        Some(_) => Some((floats()?, floats()?)),
        None => None,
    };
    let computed = crc.finalize();
    let mut stored = [0u8; 4];
    reader
        .read_exact(&mut stored)
        .map_err(|e| Error::io(path, e))?;
    if computed != u32::from_le_bytes(stored) {
        return Err(bad("checksum mismatch: the file is corrupt".into()));
    }
    if params.iter().any(|p| !p.is_finite()) {
        return Err(bad("parameters contain NaN or infinity".into()));
    }
    let optimizer = header
        .optimizer_step
        .zip(moments)
        .map(|(step, (m, v))| OptimizerState { step, m, v });
    Ok(Field {
        config: header.config,
        params,
        optimizer,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::RegionGrid;

    fn small() -> Field {
        let config = FieldConfig {
            levels: 3,
            log2_table: 8,
            finest_resolution: 40,
            width: 16,
            hidden_layers: 1,
            ..Default::default()
        };
        let mut f = Field::init(config, 3).unwrap();
        let n = f.params.len();
        f.optimizer = Some(OptimizerState {
            step: 7,
            m: vec![0.5; n],
            v: vec![0.25; n],
        });
        f
    }

    #[test]
    fn field_file_round_trips_and_refuses_damage() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.field");
        let f = small();
        save(&f, &path).unwrap();
        assert_eq!(load(&path).unwrap(), f);

        let bytes = std::fs::read(&path).unwrap();
        let check = |data: &[u8], needle: &str| {
            let p = dir.path().join("bad.field");
            std::fs::write(&p, data).unwrap();
            let err = load(&p).unwrap_err().to_string();
            assert!(err.contains(needle), "{needle}: {err}");
        };
        check(&bytes[..bytes.len() - 9], "truncated");
        check(&bytes[..10], "bad magic");
        let mut v3 = bytes.clone();
        v3[8] = 3;
        check(&v3, "version 3");
        let mut flipped = bytes.clone();
        let last = flipped.len() - 20;
        flipped[last] ^= 0x40;
        check(&flipped, "checksum");
        check(b"PK\x03\x04 not a field at all", "bad magic");

        // A version 1 file (one grid for every region) is still read.
        let mut v1 = bytes.clone();
        v1[8] = 1;
        let body = v1.len() - 4;
        let crc = crc32fast::hash(&v1[..body]);
        v1[body..].copy_from_slice(&crc.to_le_bytes());
        let p = dir.path().join("v1.field");
        std::fs::write(&p, &v1).unwrap();
        assert_eq!(load(&p).unwrap(), f);
    }

    #[test]
    fn field_file_keeps_per_region_grids() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("regions.field");
        let config = FieldConfig {
            regions: 3,
            region_grids: vec![
                RegionGrid {
                    finest_resolution: 40,
                    log2_table: 8,
                },
                RegionGrid {
                    finest_resolution: 17,
                    log2_table: 5,
                },
                RegionGrid {
                    finest_resolution: 300,
                    log2_table: 10,
                },
            ],
            ..small().config
        };
        let f = Field::init(config, 5).unwrap();
        save(&f, &path).unwrap();
        let back = load(&path).unwrap();
        assert_eq!(back.config.region_grids, f.config.region_grids);
        assert_eq!(back, f);
    }
}
