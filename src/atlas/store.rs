//! Reading a store through a read-only memory map.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use memmap2::{Mmap, UncheckedAdvice};

use crate::atlas::format::{Header, Layout, Level, TexelFormat, HEADER_BYTES};
use crate::error::{Error, Result};

/// An open store. Only the pages of the tiles that are read become resident, and
/// [`Atlas::release_tile_row`] hands them back, so a long sequential pass stays bounded too.
pub struct Atlas {
    path: PathBuf,
    layout: Layout,
    map: Mmap,
}

impl Atlas {
    /// Opens and checks a store. The header is read and validated before anything is mapped; a
    /// file shorter than its header says is refused here rather than faulting later.
    pub fn open(path: &Path) -> Result<Atlas> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut head = [0u8; HEADER_BYTES];
        let got = (len as usize).min(HEADER_BYTES);
        file.read_exact_at(&mut head[..got], 0)
            .map_err(|e| Error::io(path, e))?;
        let layout = Layout::decode_header(path, &head[..got])?;
        if len < layout.file_len {
            return Err(Error::format(
                path,
                format!(
                    "truncated .atlas store: the file has {len} bytes, its header needs {}",
                    layout.file_len
                ),
            ));
        }
        // SAFETY: the map is read-only. Like every file map it assumes no other process
        // truncates the file while it is open; stores are published by rename and never
        // rewritten in place, so a reader keeps the inode it opened.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        Ok(Atlas {
            path: path.to_path_buf(),
            layout,
            map,
        })
    }

    /// File the store was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Geometry of the store: levels, tile pitch and byte offsets.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Format, level-0 size, tile side and border as stored in the header.
    pub fn header(&self) -> &Header {
        &self.layout.header
    }

    /// How each texel is stored.
    pub fn format(&self) -> TexelFormat {
        self.layout.header.format
    }

    /// All mip levels, level 0 (full size) first.
    pub fn levels(&self) -> &[Level] {
        &self.layout.levels
    }

    /// Level `level`, or an input error naming the levels there are.
    pub fn level(&self, level: u32) -> Result<&Level> {
        self.layout.levels.get(level as usize).ok_or_else(|| {
            Error::InvalidInput(format!(
                "{}: no level {level}; it has levels 0..{}",
                self.path.display(),
                self.layout.levels.len()
            ))
        })
    }

    /// The stored texels of one tile, border included: `pitch`² texels, row-major.
    pub fn tile(&self, level: u32, tx: u32, ty: u32) -> Result<&[u8]> {
        let l = self.level(level)?;
        if tx >= l.tiles_x || ty >= l.tiles_y {
            return Err(Error::InvalidInput(format!(
                "tile ({tx}, {ty}) is outside the {}x{} tiles of level {level}",
                l.tiles_x, l.tiles_y
            )));
        }
        let at = self.layout.tile_offset(level as usize, tx, ty) as usize;
        Ok(&self.map[at..at + self.layout.tile_bytes as usize])
    }

    /// Copies the `w`×`h` texels at (`x0`, `y0`) of `level` into `out` (row-major, cleared first),
    /// reading only the tiles the region overlaps.
    pub fn read_region(
        &self,
        level: u32,
        x0: u32,
        y0: u32,
        w: u32,
        h: u32,
        out: &mut Vec<u8>,
    ) -> Result<()> {
        let l = *self.level(level)?;
        if x0 as u64 + w as u64 > l.width as u64 || y0 as u64 + h as u64 > l.height as u64 {
            return Err(Error::InvalidInput(format!(
                "region {w}x{h} at ({x0}, {y0}) is outside level {level} ({}x{})",
                l.width, l.height
            )));
        }
        let (t, b, pitch, bpp) = (
            self.layout.header.tile,
            self.layout.header.border as usize,
            self.layout.pitch as usize,
            self.layout.bpp(),
        );
        out.clear();
        out.resize(w as usize * h as usize * bpp, 0);
        if w == 0 || h == 0 {
            return Ok(());
        }
        let out_row = w as usize * bpp;
        for ty in y0 / t..=(y0 + h - 1) / t {
            for tx in x0 / t..=(x0 + w - 1) / t {
                let tile = self.tile(level, tx, ty)?;
                let (ax, bx) = ((tx * t).max(x0), ((tx + 1) * t).min(x0 + w));
                let (ay, by) = ((ty * t).max(y0), ((ty + 1) * t).min(y0 + h));
                let n = (bx - ax) as usize * bpp;
                for y in ay..by {
                    let py = (y - ty * t) as usize + b;
                    let px = (ax - tx * t) as usize + b;
                    let src = (py * pitch + px) * bpp;
                    let dst = (y - y0) as usize * out_row + (ax - x0) as usize * bpp;
                    out[dst..dst + n].copy_from_slice(&tile[src..src + n]);
                }
            }
        }
        Ok(())
    }

    /// One texel of `level` (coordinates inside the level).
    pub fn texel(&self, level: u32, x: u32, y: u32) -> Result<&[u8]> {
        let t = self.layout.header.tile;
        let (b, pitch, bpp) = (
            self.layout.header.border,
            self.layout.pitch,
            self.layout.bpp(),
        );
        let tile = self.tile(level, x / t, y / t)?;
        let at = (((y % t + b) * pitch + x % t + b) as usize) * bpp;
        Ok(&tile[at..at + bpp])
    }

    /// Drops this process's resident pages of tile row `ty` of `level`; they stay in the page
    /// cache, and reading them again simply maps them again.
    pub fn release_tile_row(&self, level: u32, ty: u32) -> Result<()> {
        let l = *self.level(level)?;
        let at = self.layout.tile_offset(level as usize, 0, ty) as usize;
        self.release(at, l.tiles_x as usize * self.layout.tile_stride as usize)
    }

    /// Drops this process's resident pages of one tile (see [`Atlas::release_tile_row`]).
    pub fn release_tile(&self, level: u32, tx: u32, ty: u32) -> Result<()> {
        self.tile(level, tx, ty)?;
        let at = self.layout.tile_offset(level as usize, tx, ty) as usize;
        self.release(at, self.layout.tile_stride as usize)
    }

    fn release(&self, at: usize, len: usize) -> Result<()> {
        // SAFETY: the map is a read-only shared file mapping, so MADV_DONTNEED only discards
        // clean pages; the next access reads the same bytes back from the file, and borrowed
        // slices stay valid.
        unsafe {
            self.map
                .unchecked_advise_range(UncheckedAdvice::DontNeed, at, len)
        }
        .map_err(|e| Error::io(&self.path, e))
    }
}
