//! The `.field` file: everything needed to bake a field or resume training it.
//!
//! ```text
//! magic    8 bytes  "SCFIELD\0"
//! version  u32 LE   4
//! hlen     u32 LE   length of the JSON header
//! header   hlen     {"config": FieldConfig, "params": N, "optimizer_step": null | t}
//! params   N f32 LE
//! m, v     N f32 LE each, only when optimizer_step is set
//! crc32    u32 LE   of every byte before it
//! ```
//!
//! Version 2 let the configuration give every region its own grid (`region_grids`). Version 3
//! moved the grid's vertices from the cell corners to the cell centres (`hash_grid.glsl`): the
//! same parameters mean another field, and a dense level has other entries, so versions 1
//! and 2 are refused by their number rather than misread. Version 4 gave a region's grid a
//! resolution per axis (`RegionGrid::finest`), so a non-square texture's levels differ from
//! what version 3 made of the same configuration.

use std::io::{Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::field::{Field, FieldConfig, OptimizerState};

const MAGIC: &[u8; 8] = b"SCFIELD\0";
const VERSION: u32 = 4;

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
    let mut reader = Reader::open(path)?;
    let n = reader.floats();
    let arrays = if reader.step().is_some() { 3 } else { 1 };
    let mut read = (0..arrays)
        .map(|_| {
            let mut out = vec![0.0f32; n];
            reader.read(&mut out).map(|()| out)
        })
        .collect::<Result<Vec<_>>>()?
        .into_iter();
    let params = read.next().expect("one array at least");
    let (config, step) = (reader.config().clone(), reader.step());
    reader.finish()?;
    let optimizer = step.map(|step| OptimizerState {
        step,
        m: read.next().expect("moments with a step"),
        v: read.next().expect("moments with a step"),
    });
    Ok(Field {
        config,
        params,
        optimizer,
    })
}

/// A `.field` file read front to back into wherever its arrays go (a `Vec`, or the pages of a
/// memory-mapped store): its header checked on opening, its values as they are read, and its
/// checksum at [`Reader::finish`].
pub(super) struct Reader<'a> {
    path: &'a Path,
    reader: std::io::BufReader<std::fs::File>,
    crc: crc32fast::Hasher,
    header: Header,
    bytes: Vec<u8>,
    /// Whether a parameter, and whether a moment, read so far was NaN or infinite: refused at
    /// [`Reader::finish`], after the checksum, so that corruption is named as such.
    non_finite: [bool; 2],
    /// Floats read so far, to tell the parameters from the moments.
    read: usize,
}

impl<'a> Reader<'a> {
    pub(super) fn open(path: &'a Path) -> Result<Self> {
        let bad = |msg: String| Error::format(path, msg);
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let size = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut reader = Reader {
            path,
            reader: std::io::BufReader::with_capacity(CHUNK * 4, file),
            crc: crc32fast::Hasher::new(),
            header: Header {
                config: FieldConfig::default(),
                params: 0,
                optimizer_step: None,
            },
            bytes: Vec::new(),
            non_finite: [false; 2],
            read: 0,
        };
        let mut start = [0u8; 16];
        if size < 20 {
            return Err(bad("not a stylecity .field file (bad magic)".into()));
        }
        reader.take(&mut start)?;
        if &start[..8] != MAGIC {
            return Err(bad("not a stylecity .field file (bad magic)".into()));
        }
        let version = u32::from_le_bytes(start[8..12].try_into().expect("4 bytes"));
        if version != VERSION {
            return Err(bad(format!(
                "field file version {version}; this build reads version {VERSION} (re-run \
                 `stylecity field fit` or `stylecity stylize` with this build)"
            )));
        }
        let hlen = u32::from_le_bytes(start[12..16].try_into().expect("4 bytes")) as u64;
        if 16 + hlen > size - 4 {
            return Err(bad(format!(
                "truncated: header of {hlen} bytes, file of {size}"
            )));
        }
        let mut header = vec![0u8; hlen as usize];
        reader.take(&mut header)?;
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
        reader.header = header;
        Ok(reader)
    }

    fn take(&mut self, buf: &mut [u8]) -> Result<()> {
        self.reader
            .read_exact(buf)
            .map_err(|e| Error::io(self.path, e))?;
        self.crc.update(buf);
        Ok(())
    }

    pub(super) fn config(&self) -> &FieldConfig {
        &self.header.config
    }

    /// Adam's step when the file holds moments.
    pub(super) fn step(&self) -> Option<u64> {
        self.header.optimizer_step
    }

    /// Floats in each array: the parameters, and m and v when there are moments.
    pub(super) fn floats(&self) -> usize {
        self.header.params as usize
    }

    /// The next `out.len()` floats of the file, within one array: the parameters first, then
    /// m and v.
    pub(super) fn read(&mut self, out: &mut [f32]) -> Result<()> {
        let mut bytes = std::mem::take(&mut self.bytes);
        bytes.resize(CHUNK * 4, 0);
        for chunk in out.chunks_mut(CHUNK) {
            let len = chunk.len() * 4;
            self.take(&mut bytes[..len])?;
            for (o, c) in chunk.iter_mut().zip(bytes[..len].chunks_exact(4)) {
                *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            }
            let array = (self.read >= self.floats()) as usize;
            self.non_finite[array] |= chunk.iter().any(|p| !p.is_finite());
            self.read += chunk.len();
        }
        self.bytes = bytes;
        Ok(())
    }

    /// Checks the checksum, then the values, once every array has been read.
    pub(super) fn finish(mut self) -> Result<()> {
        let mut stored = [0u8; 4];
        self.reader
            .read_exact(&mut stored)
            .map_err(|e| Error::io(self.path, e))?;
        if self.crc.finalize() != u32::from_le_bytes(stored) {
            return Err(Error::format(
                self.path,
                "checksum mismatch: the file is corrupt",
            ));
        }
        for (bad, what) in self
            .non_finite
            .into_iter()
            .zip(["parameters", "Adam's moments"])
        {
            if bad {
                return Err(Error::format(
                    self.path,
                    format!("{what} contain NaN or infinity"),
                ));
            }
        }
        Ok(())
    }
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
        for version in [3, 5] {
            let mut other = bytes.clone();
            other[8] = version;
            check(&other, &format!("version {version}"));
        }
        let mut flipped = bytes.clone();
        let last = flipped.len() - 20;
        flipped[last] ^= 0x40;
        check(&flipped, "checksum");
        check(b"PK\x03\x04 not a field at all", "bad magic");
    }

    #[test]
    fn field_file_keeps_per_region_grids() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("regions.field");
        let config = FieldConfig {
            regions: 3,
            region_grids: vec![
                RegionGrid {
                    finest: [40, 40],
                    log2_table: 8,
                },
                RegionGrid {
                    finest: [17, 5],
                    log2_table: 5,
                },
                RegionGrid {
                    finest: [120, 300],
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
