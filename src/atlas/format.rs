//! The `.atlas` header and the geometry it implies (see the module doc of [`crate::atlas`]).

use std::path::Path;

use half::f16;

use crate::error::{Error, Result};

/// First eight bytes of every store file.
pub const MAGIC: [u8; 8] = *b"SCATLAS\x1a";
/// File-format version this build writes and the only one it reads.
pub const VERSION: u32 = 1;
/// Length of the encoded header in bytes, its FNV-1a checksum included (the rest of the first
/// page up to [`PAGE`] is zero).
pub const HEADER_BYTES: usize = 128;
/// Tiles start here, and every tile starts on a page boundary, so that reading one tile maps only
/// that tile's pages.
pub const PAGE: u64 = 4096;
/// The largest side the store accepts. Together with [`MAX_TEXELS`] this bounds what a lying
/// header can make us map or write.
pub const MAX_SIDE: u32 = 1 << 18;
/// The most texels of level 0 a store may hold by default (65536², 16 GiB as RGBA8).
pub const MAX_TEXELS: u64 = 1 << 32;

/// How one texel is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TexelFormat {
    /// Four bytes per texel: 8-bit RGBA, unsigned normalised.
    Rgba8,
    /// Three bytes per texel: 8-bit RGB, no alpha (decoded with alpha 1).
    Rgb8,
    /// Four little-endian IEEE half floats.
    Rgba16f,
}

impl TexelFormat {
    /// Stored bytes of one texel: 4, 3 or 8.
    pub fn bytes_per_texel(self) -> usize {
        match self {
            TexelFormat::Rgba8 => 4,
            TexelFormat::Rgb8 => 3,
            TexelFormat::Rgba16f => 8,
        }
    }

    /// Lower-case name as the CLI and JSON reports spell it (`rgba8`, `rgb8`, `rgba16f`).
    pub fn name(self) -> &'static str {
        match self {
            TexelFormat::Rgba8 => "rgba8",
            TexelFormat::Rgb8 => "rgb8",
            TexelFormat::Rgba16f => "rgba16f",
        }
    }

    /// Reads a format name (case-insensitive), the inverse of [`TexelFormat::name`]; anything else
    /// is an input error.
    pub fn parse(name: &str) -> Result<TexelFormat> {
        match name.to_ascii_lowercase().as_str() {
            "rgba8" => Ok(TexelFormat::Rgba8),
            "rgb8" => Ok(TexelFormat::Rgb8),
            "rgba16f" => Ok(TexelFormat::Rgba16f),
            other => Err(Error::InvalidInput(format!(
                "unknown texel format {other:?}; use rgba8, rgb8 or rgba16f"
            ))),
        }
    }

    fn code(self) -> u32 {
        match self {
            TexelFormat::Rgba8 => 0,
            TexelFormat::Rgb8 => 1,
            TexelFormat::Rgba16f => 2,
        }
    }

    fn from_code(code: u32) -> Option<TexelFormat> {
        match code {
            0 => Some(TexelFormat::Rgba8),
            1 => Some(TexelFormat::Rgb8),
            2 => Some(TexelFormat::Rgba16f),
            _ => None,
        }
    }

    /// Encodes RGBA colours (8-bit formats clamp to \[0,1\] and round) into this format's bytes,
    /// appending to `out`; the baker hands field output to the store writer this way.
    pub fn encode(self, colors: &[[f32; 4]], out: &mut Vec<u8>) {
        let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        for c in colors {
            match self {
                TexelFormat::Rgba8 => out.extend(c.iter().map(|&v| q(v))),
                TexelFormat::Rgb8 => out.extend(c[..3].iter().map(|&v| q(v))),
                TexelFormat::Rgba16f => {
                    for &v in c {
                        out.extend(f16::from_f32(v).to_le_bytes());
                    }
                }
            }
        }
    }

    /// Decodes one texel to RGBA in \[0,1\] (RGB8 gets alpha 1).
    pub fn decode(self, texel: &[u8]) -> [f32; 4] {
        let u = |b: u8| b as f32 / 255.0;
        match self {
            TexelFormat::Rgba8 => [u(texel[0]), u(texel[1]), u(texel[2]), u(texel[3])],
            TexelFormat::Rgb8 => [u(texel[0]), u(texel[1]), u(texel[2]), 1.0],
            TexelFormat::Rgba16f => {
                std::array::from_fn(|i| f16::from_le_bytes([texel[2 * i], texel[2 * i + 1]]).into())
            }
        }
    }
}

/// The fixed part of a store: everything else is computed from it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// How each texel is stored.
    pub format: TexelFormat,
    /// Width of level 0 in texels.
    pub width: u32,
    /// Height of level 0 in texels.
    pub height: u32,
    /// Payload side of a tile in texels (a power of two).
    pub tile: u32,
    /// Texels duplicated from the neighbours (or clamped at the image edge) around each payload.
    pub border: u32,
}

/// Where everything of one mip level lives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Level {
    /// Width of this level in texels.
    pub width: u32,
    /// Height of this level in texels.
    pub height: u32,
    /// Tile columns: `ceil(width / tile)`.
    pub tiles_x: u32,
    /// Tile rows: `ceil(height / tile)`.
    pub tiles_y: u32,
    /// Index of this level's first tile among all tiles of the store.
    pub first_tile: u64,
}

/// The geometry a header implies.
#[derive(Clone, Debug)]
pub struct Layout {
    /// The header this layout was derived from.
    pub header: Header,
    /// Every mip level, level 0 (full size) first, down to 1×1.
    pub levels: Vec<Level>,
    /// Side of a stored tile: payload plus a border on each side.
    pub pitch: u32,
    /// Bytes of texels in one tile.
    pub tile_bytes: u64,
    /// Bytes from one tile to the next: `tile_bytes` rounded up to whole pages.
    pub tile_stride: u64,
    /// Tiles over all levels together.
    pub total_tiles: u64,
    /// Bytes the file must hold: the header page plus every tile at `tile_stride`.
    pub file_len: u64,
}

/// Width and height of each level: halve with rounding up until 1×1.
pub fn level_sizes(width: u32, height: u32) -> Vec<(u32, u32)> {
    let mut sizes = vec![(width, height)];
    let (mut w, mut h) = (width, height);
    while w > 1 || h > 1 {
        w = w.div_ceil(2);
        h = h.div_ceil(2);
        sizes.push((w, h));
    }
    sizes
}

impl Layout {
    /// Checks the header's values and derives the layout; `max_texels` bounds level 0.
    pub fn new(header: Header, max_texels: u64) -> std::result::Result<Layout, String> {
        let Header {
            width,
            height,
            tile,
            border,
            ..
        } = header;
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(format!(
                "size {width}x{height} is outside 1..={MAX_SIDE} on each side"
            ));
        }
        if width as u64 * height as u64 > max_texels {
            return Err(format!(
                "size {width}x{height} is {} texels, more than the limit of {max_texels}",
                width as u64 * height as u64
            ));
        }
        if !tile.is_power_of_two() || !(16..=4096).contains(&tile) {
            return Err(format!(
                "tile size {tile} is not a power of two in 16..=4096"
            ));
        }
        if !(1..=tile / 4).contains(&border) {
            return Err(format!("border {border} is outside 1..={}", tile / 4));
        }
        let pitch = tile + 2 * border;
        let tile_bytes = pitch as u64 * pitch as u64 * header.format.bytes_per_texel() as u64;
        let tile_stride = tile_bytes.div_ceil(PAGE) * PAGE;
        let mut levels = Vec::new();
        let mut total_tiles = 0u64;
        for (w, h) in level_sizes(width, height) {
            let level = Level {
                width: w,
                height: h,
                tiles_x: w.div_ceil(tile),
                tiles_y: h.div_ceil(tile),
                first_tile: total_tiles,
            };
            total_tiles += level.tiles_x as u64 * level.tiles_y as u64;
            levels.push(level);
        }
        // Bounded by MAX_SIDE and the tile limits, so this cannot overflow.
        let file_len = PAGE + total_tiles * tile_stride;
        Ok(Layout {
            header,
            levels,
            pitch,
            tile_bytes,
            tile_stride,
            total_tiles,
            file_len,
        })
    }

    /// Bytes per texel of the store's format.
    pub fn bpp(&self) -> usize {
        self.header.format.bytes_per_texel()
    }

    /// Byte offset of tile (`tx`, `ty`) of `level` in the file.
    pub fn tile_offset(&self, level: usize, tx: u32, ty: u32) -> u64 {
        let l = &self.levels[level];
        PAGE + (l.first_tile + ty as u64 * l.tiles_x as u64 + tx as u64) * self.tile_stride
    }

    /// The header bytes, checksum last.
    pub fn encode_header(&self) -> [u8; HEADER_BYTES] {
        let h = &self.header;
        let mut b = [0u8; HEADER_BYTES];
        b[0..8].copy_from_slice(&MAGIC);
        let words = [
            VERSION,
            h.format.code(),
            h.width,
            h.height,
            h.tile,
            h.border,
            self.levels.len() as u32,
            0,
        ];
        for (i, w) in words.iter().enumerate() {
            b[8 + 4 * i..12 + 4 * i].copy_from_slice(&w.to_le_bytes());
        }
        let longs = [PAGE, self.tile_stride, self.total_tiles, self.file_len];
        for (i, v) in longs.iter().enumerate() {
            b[40 + 8 * i..48 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
        let sum = fnv1a(&b[..HEADER_BYTES - 8]);
        b[HEADER_BYTES - 8..].copy_from_slice(&sum.to_le_bytes());
        b
    }

    /// Parses and checks a header: magic, version, checksum, values, and that every derived
    /// quantity the header also states agrees with the one computed here.
    pub fn decode_header(path: &Path, b: &[u8]) -> Result<Layout> {
        let bad = |msg: String| Error::format(path, format!("not a usable .atlas store: {msg}"));
        if b.len() < HEADER_BYTES {
            return Err(bad(format!(
                "{} bytes is shorter than the {HEADER_BYTES}-byte header",
                b.len()
            )));
        }
        if b[0..8] != MAGIC {
            return Err(bad("wrong magic bytes".into()));
        }
        let word = |i: usize| u32::from_le_bytes(b[8 + 4 * i..12 + 4 * i].try_into().unwrap());
        let long = |i: usize| u64::from_le_bytes(b[40 + 8 * i..48 + 8 * i].try_into().unwrap());
        if word(0) != VERSION {
            return Err(bad(format!(
                "format version {} (this build reads version {VERSION})",
                word(0)
            )));
        }
        let stored_sum = u64::from_le_bytes(b[HEADER_BYTES - 8..HEADER_BYTES].try_into().unwrap());
        if fnv1a(&b[..HEADER_BYTES - 8]) != stored_sum {
            return Err(bad(
                "header checksum mismatch (the header is corrupt)".into()
            ));
        }
        let format = TexelFormat::from_code(word(1))
            .ok_or_else(|| bad(format!("unknown texel format code {}", word(1))))?;
        let header = Header {
            format,
            width: word(2),
            height: word(3),
            tile: word(4),
            border: word(5),
        };
        let layout = Layout::new(header, u64::MAX).map_err(bad)?;
        let stated = [
            (word(6) as u64, layout.levels.len() as u64, "level count"),
            (long(0), PAGE, "data offset"),
            (long(1), layout.tile_stride, "tile stride"),
            (long(2), layout.total_tiles, "tile count"),
            (long(3), layout.file_len, "file length"),
        ];
        for (got, want, what) in stated {
            if got != want {
                return Err(bad(format!(
                    "header states {what} {got}, its size implies {want}"
                )));
            }
        }
        Ok(layout)
    }
}

/// FNV-1a, 64-bit: enough to catch a damaged header, which is all it is for.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}
