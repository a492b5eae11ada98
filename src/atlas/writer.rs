//! Writing a store from rows (ingest) or from tiles (baking) in bounded memory.
//!
//! Rows arrive top to bottom. Each level keeps only the one or two bands of tiles that the current
//! row falls in (a row near a tile edge also lands in the neighbour's border), writes a band out
//! as soon as its last row has arrived, and hands each pair of rows, box-filtered, to the next
//! level. Memory is therefore about two tile rows of level 0 plus as much again for all smaller
//! levels together, whatever the height.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use half::f16;

use crate::atlas::format::{Header, Layout, TexelFormat, MAX_TEXELS};
use crate::error::{Error, Result};

/// Tiling choices for a new store.
#[derive(Clone, Copy, Debug)]
pub struct WriterOptions {
    /// Payload side of a tile in texels: a power of two in 16..=4096 (256 by default).
    pub tile: u32,
    /// Border texels around each payload, 1..=tile/4 (2 by default, the least GPU sampling takes).
    pub border: u32,
    /// The most level-0 texels accepted (a guard against absurd declared sizes).
    pub max_texels: u64,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            tile: 256,
            border: 2,
            max_texels: MAX_TEXELS,
        }
    }
}

/// `path` with `.tmp` appended: where a file is written before the rename that publishes it.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".tmp");
    PathBuf::from(name)
}

/// A contiguous run of stored columns that copies contiguous source texels.
#[derive(Clone, Copy)]
struct Run {
    tx: u32,
    px: u32,
    src_x: u32,
    len: u32,
}

struct Band {
    ty: u32,
    last_row: u32,
    data: Vec<u8>,
}

/// One level's share of the writer.
struct LevelSink {
    width: u32,
    height: u32,
    tiles_y: u32,
    runs: Vec<Run>,
    band_bytes: usize,
    bands: Vec<Band>,
    spare: Option<Vec<u8>>,
    /// The even row waiting for its odd partner before the pair goes to the next level.
    pending: Vec<u8>,
    next_row: u32,
}

/// A store being written to `NAME.tmp` from level-0 rows ([`AtlasWriter::push_rows`]) or tiles
/// ([`AtlasWriter::push_tile`]), with every smaller level filtered on the way.
pub struct AtlasWriter {
    path: PathBuf,
    tmp: PathBuf,
    file: File,
    layout: Layout,
    sinks: Vec<LevelSink>,
    /// Tiles handed to `push_tile` for the current tile row, assembled into full rows.
    strip: Vec<u8>,
    next_tile_x: u32,
    finished: bool,
}

impl AtlasWriter {
    /// Starts `path.tmp`; [`AtlasWriter::finish`] renames it to `path`. Dropping the writer
    /// unfinished removes the temporary file.
    pub fn create(
        path: &Path,
        format: TexelFormat,
        width: u32,
        height: u32,
        options: WriterOptions,
    ) -> Result<AtlasWriter> {
        let header = Header {
            format,
            width,
            height,
            tile: options.tile,
            border: options.border,
        };
        let layout = Layout::new(header, options.max_texels).map_err(Error::InvalidInput)?;
        let tmp = temp_path(path);
        let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        // Sized up front (sparse) so that bands of different levels can land in any order.
        file.set_len(layout.file_len)
            .map_err(|e| Error::io(&tmp, e))?;
        let sinks = layout
            .levels
            .iter()
            .map(|l| LevelSink::new(&layout, l.width, l.height, l.tiles_x, l.tiles_y))
            .collect();
        Ok(AtlasWriter {
            path: path.to_path_buf(),
            tmp,
            file,
            layout,
            sinks,
            strip: Vec::new(),
            next_tile_x: 0,
            finished: false,
        })
    }

    /// Geometry of the store being written.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Bytes of one row of level 0 in the store's format.
    pub fn row_bytes(&self) -> usize {
        self.layout.header.width as usize * self.layout.bpp()
    }

    /// Level-0 rows received so far.
    pub fn rows_written(&self) -> u32 {
        self.sinks[0].next_row
    }

    /// Appends whole rows of level 0, in the store's texel format.
    pub fn push_rows(&mut self, rows: &[u8]) -> Result<()> {
        let rb = self.row_bytes();
        if !rows.len().is_multiple_of(rb) {
            return Err(Error::InvalidInput(format!(
                "{} bytes is not a whole number of {rb}-byte rows",
                rows.len()
            )));
        }
        if !self.strip.is_empty() || self.next_tile_x > 0 {
            return Err(Error::InvalidInput(
                "rows pushed in the middle of a row of tiles".into(),
            ));
        }
        for row in rows.chunks_exact(rb) {
            self.push_level_row(row)?;
        }
        Ok(())
    }

    /// Appends the payload of tile (`tx`, `ty`) of level 0, clipped to the image
    /// (`min(tile, width - tx*tile)` × `min(tile, height - ty*tile)` texels, row-major, in the
    /// store's format). Tiles must come in row-major order; one row of tiles is held in memory.
    pub fn push_tile(&mut self, tx: u32, ty: u32, data: &[u8]) -> Result<()> {
        let t = self.layout.header.tile;
        let (w, h) = (self.layout.header.width, self.layout.header.height);
        let expected_ty = self.rows_written() / t;
        if !self.rows_written().is_multiple_of(t) || ty != expected_ty || tx != self.next_tile_x {
            return Err(Error::InvalidInput(format!(
                "tile ({tx}, {ty}) out of order; the next tile is ({}, {expected_ty})",
                self.next_tile_x
            )));
        }
        let tiles_x = self.layout.levels[0].tiles_x;
        let tw = t.min(w - tx * t) as usize;
        let th = t.min(h - ty * t) as usize;
        let bpp = self.layout.bpp();
        if data.len() != tw * th * bpp {
            return Err(Error::InvalidInput(format!(
                "tile ({tx}, {ty}) has {} bytes; {tw}x{th} texels of {} need {}",
                data.len(),
                self.layout.header.format.name(),
                tw * th * bpp
            )));
        }
        let rb = self.row_bytes();
        self.strip.resize(rb * th, 0);
        let x0 = tx as usize * t as usize * bpp;
        for (r, src) in data.chunks_exact(tw * bpp).enumerate() {
            self.strip[r * rb + x0..r * rb + x0 + src.len()].copy_from_slice(src);
        }
        self.next_tile_x += 1;
        if self.next_tile_x == tiles_x {
            self.next_tile_x = 0;
            let strip = std::mem::take(&mut self.strip);
            for row in strip.chunks_exact(rb) {
                self.push_level_row(row)?;
            }
            self.strip = strip;
            self.strip.clear();
        }
        Ok(())
    }

    /// Writes the header and publishes the store under its name.
    pub fn finish(mut self) -> Result<Layout> {
        let h = self.layout.header.height;
        if self.rows_written() != h {
            return Err(Error::InvalidInput(format!(
                "store {} got {} of its {h} rows",
                self.path.display(),
                self.rows_written()
            )));
        }
        debug_assert!(self.sinks.iter().all(|s| s.bands.is_empty()));
        let io = |e| Error::io(&self.tmp, e);
        self.file
            .write_all_at(&self.layout.encode_header(), 0)
            .map_err(io)?;
        self.file.sync_all().map_err(io)?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        self.finished = true;
        Ok(self.layout.clone())
    }

    /// Feeds one row to level 0 and its box-filtered descendants to the levels below.
    fn push_level_row(&mut self, row: &[u8]) -> Result<()> {
        let format = self.layout.header.format;
        let mut carry: Option<Vec<u8>> = None;
        for level in 0..self.sinks.len() {
            let sink = &mut self.sinks[level];
            let current: &[u8] = match &carry {
                Some(r) => r,
                None if level == 0 => row,
                None => return Ok(()),
            };
            let y = sink.next_row;
            if y >= sink.height {
                return Err(Error::InvalidInput(format!(
                    "more than the {} rows of level {level}",
                    sink.height
                )));
            }
            sink.place_row(&self.layout, y, current);
            sink.next_row += 1;
            sink.flush_complete(&self.layout, level, &self.file, &self.tmp)?;
            let down = if y.is_multiple_of(2) && y + 1 < sink.height {
                sink.pending.clear();
                sink.pending.extend_from_slice(current);
                None
            } else {
                let above: &[u8] = if y.is_multiple_of(2) {
                    current
                } else {
                    &sink.pending
                };
                Some(downsample_rows(format, sink.width, above, current))
            };
            carry = down;
        }
        Ok(())
    }
}

impl Drop for AtlasWriter {
    fn drop(&mut self) {
        if !self.finished {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

impl LevelSink {
    fn new(layout: &Layout, width: u32, height: u32, tiles_x: u32, tiles_y: u32) -> LevelSink {
        let (t, b, pitch) = (layout.header.tile, layout.header.border, layout.pitch);
        let mut runs: Vec<Run> = Vec::new();
        for tx in 0..tiles_x {
            for px in 0..pitch {
                let x = (tx as i64 * t as i64 + px as i64 - b as i64).clamp(0, width as i64 - 1);
                let x = x as u32;
                match runs.last_mut() {
                    Some(r) if r.tx == tx && r.src_x + r.len == x => r.len += 1,
                    _ => runs.push(Run {
                        tx,
                        px,
                        src_x: x,
                        len: 1,
                    }),
                }
            }
        }
        LevelSink {
            width,
            height,
            tiles_y,
            runs,
            band_bytes: tiles_x as usize * layout.tile_stride as usize,
            bands: Vec::new(),
            spare: None,
            pending: Vec::new(),
            next_row: 0,
        }
    }

    /// Copies source row `y` into every stored row of every band that shows it.
    fn place_row(&mut self, layout: &Layout, y: u32, row: &[u8]) {
        let (t, b, pitch) = (
            layout.header.tile as i64,
            layout.header.border as i64,
            layout.pitch as i64,
        );
        let (h, bpp, stride) = (
            self.height as i64,
            layout.bpp(),
            layout.tile_stride as usize,
        );
        let first = (y as i64 / t - 1).max(0);
        let last = (y as i64 / t + 1).min(self.tiles_y as i64 - 1);
        for ty in first..=last {
            let start = ty * t - b;
            // Rows above the image repeat row 0; rows below it repeat the last row.
            let lo = if y == 0 { 0 } else { y as i64 - start };
            let hi = if y as i64 == h - 1 {
                pitch - 1
            } else {
                y as i64 - start
            };
            let (lo, hi) = (lo.max(0), hi.min(pitch - 1));
            if lo > hi {
                continue;
            }
            let band = match self.bands.iter().position(|band| band.ty == ty as u32) {
                Some(i) => &mut self.bands[i],
                None => {
                    let mut data = self.spare.take().unwrap_or_default();
                    data.clear();
                    data.resize(self.band_bytes, 0);
                    self.bands.push(Band {
                        ty: ty as u32,
                        last_row: (start + pitch - 1).min(h - 1) as u32,
                        data,
                    });
                    self.bands.last_mut().expect("just pushed")
                }
            };
            for py in lo..=hi {
                for run in &self.runs {
                    let dst = run.tx as usize * stride
                        + (py as usize * pitch as usize + run.px as usize) * bpp;
                    let src = run.src_x as usize * bpp;
                    let n = run.len as usize * bpp;
                    band.data[dst..dst + n].copy_from_slice(&row[src..src + n]);
                }
            }
        }
    }

    /// Writes out the bands whose last row has arrived.
    fn flush_complete(
        &mut self,
        layout: &Layout,
        level: usize,
        file: &File,
        tmp: &Path,
    ) -> Result<()> {
        let done = self.next_row;
        while let Some(i) = self.bands.iter().position(|b| b.last_row < done) {
            let band = self.bands.swap_remove(i);
            file.write_all_at(&band.data, layout.tile_offset(level, 0, band.ty))
                .map_err(|e| Error::io(tmp, e))?;
            self.spare = Some(band.data);
        }
        Ok(())
    }
}

/// The 2×2 box filter: each output texel averages texels (2x, 2x+1) of both rows, clamping the
/// right neighbour at an odd width's last column.
pub fn downsample_rows(format: TexelFormat, width: u32, a: &[u8], b: &[u8]) -> Vec<u8> {
    let bpp = format.bytes_per_texel();
    let w = width as usize;
    let w2 = w.div_ceil(2);
    let mut out = Vec::with_capacity(w2 * bpp);
    for x in 0..w2 {
        let x0 = 2 * x * bpp;
        let x1 = (2 * x + 1).min(w - 1) * bpp;
        match format {
            TexelFormat::Rgba8 | TexelFormat::Rgb8 => {
                for c in 0..bpp {
                    let s =
                        a[x0 + c] as u32 + a[x1 + c] as u32 + b[x0 + c] as u32 + b[x1 + c] as u32;
                    out.push(((s + 2) / 4) as u8);
                }
            }
            TexelFormat::Rgba16f => {
                let h = |r: &[u8], at: usize| f32::from(f16::from_le_bytes([r[at], r[at + 1]]));
                for c in 0..4 {
                    let o = 2 * c;
                    let s = h(a, x0 + o) + h(a, x1 + o) + h(b, x0 + o) + h(b, x1 + o);
                    out.extend(f16::from_f32(s * 0.25).to_le_bytes());
                }
            }
        }
    }
    out
}
