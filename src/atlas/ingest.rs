//! Image files into stores, in bounded memory.
//!
//! - PNG streams row by row (non-interlaced files; Adam7 needs the whole image and is refused).
//!   16-bit samples are reduced to 8 bits, palettes and low bit depths expanded, grey replicated.
//! - TIFF and BigTIFF stream one row of strips or tiles at a time (8-bit grey, grey+alpha, RGB or
//!   RGBA, interleaved; uncompressed, LZW or Deflate). A strip row wider than
//!   [`MAX_TIFF_BAND_BYTES`] (a whole-image strip of a large file) is refused.
//! - EXR (scanline or tiled, level 0 of the first layer, R/G/B and optional A of any sample type)
//!   streams block by block: one row of blocks is held at a time, so blocks must come in
//!   increasing y (the usual line order); other files are refused with a clear error.
//! - The JPEG decoder here decodes whole images, so JPEG input is bounded by
//!   [`IngestOptions::max_whole_decode_texels`] (8192² by default: 192 MiB of RGB).
//!
//! Every declared size is checked against the limits before any pixel buffer is allocated.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;

use half::f16;

use crate::atlas::format::{Layout, TexelFormat};
use crate::atlas::writer::{AtlasWriter, WriterOptions};
use crate::error::{Error, Result};

/// The most bytes one row of TIFF strips or tiles may decode to.
pub const MAX_TIFF_BAND_BYTES: u64 = 256 << 20;

/// Choices for [`ingest()`]: the store's format, its tiling, and the whole-image decode limit.
#[derive(Clone, Copy, Debug)]
pub struct IngestOptions {
    /// The store's texel format; by default RGB8 or RGBA8 (by the source's alpha) for 8-bit
    /// sources and RGBA16F for EXR.
    pub format: Option<TexelFormat>,
    /// Tile size, border and level-0 texel limit of the new store.
    pub writer: WriterOptions,
    /// The most texels the whole-image decoder (JPEG) may be asked for.
    pub max_whole_decode_texels: u64,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            format: None,
            writer: WriterOptions::default(),
            max_whole_decode_texels: 1 << 26,
        }
    }
}

/// What an ingest did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct IngestReport {
    /// Source file type, recognised by its first bytes: `"png"`, `"tiff"`, `"exr"` or `"jpeg"`.
    pub source: &'static str,
    /// Width of level 0 in texels.
    pub width: u32,
    /// Height of level 0 in texels.
    pub height: u32,
    /// Texel format the store was written in.
    pub format: TexelFormat,
    /// Mip levels written, down to 1×1.
    pub levels: usize,
    /// Tiles over all levels.
    pub tiles: u64,
    /// Size of the source file in bytes.
    pub bytes_in: u64,
    /// Size of the new store in bytes (its file length; tiles are page-aligned, so it may be
    /// sparse on disk).
    pub bytes_out: u64,
}

/// The 8-bit layouts decoders hand over.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Src8 {
    Gray,
    GrayAlpha,
    Rgb,
    Rgba,
}

impl Src8 {
    fn channels(self) -> usize {
        match self {
            Src8::Gray => 1,
            Src8::GrayAlpha => 2,
            Src8::Rgb => 3,
            Src8::Rgba => 4,
        }
    }

    fn default_format(self) -> TexelFormat {
        match self {
            Src8::Gray | Src8::Rgb => TexelFormat::Rgb8,
            Src8::GrayAlpha | Src8::Rgba => TexelFormat::Rgba8,
        }
    }
}

/// Converts one 8-bit source row to the store's format.
fn convert_row8(src: Src8, row: &[u8], dst: TexelFormat, out: &mut Vec<u8>) {
    out.clear();
    match (src, dst) {
        (Src8::Rgb, TexelFormat::Rgb8) | (Src8::Rgba, TexelFormat::Rgba8) => {
            out.extend_from_slice(row)
        }
        _ => {
            for p in row.chunks_exact(src.channels()) {
                let rgba = match src {
                    Src8::Gray => [p[0], p[0], p[0], 255],
                    Src8::GrayAlpha => [p[0], p[0], p[0], p[1]],
                    Src8::Rgb => [p[0], p[1], p[2], 255],
                    Src8::Rgba => [p[0], p[1], p[2], p[3]],
                };
                match dst {
                    TexelFormat::Rgb8 => out.extend_from_slice(&rgba[..3]),
                    TexelFormat::Rgba8 => out.extend_from_slice(&rgba),
                    TexelFormat::Rgba16f => {
                        for v in rgba {
                            out.extend(f16::from_f32(v as f32 / 255.0).to_le_bytes());
                        }
                    }
                }
            }
        }
    }
}

/// Refuses a declared size before anything is allocated for it.
fn check_declared(path: &Path, w: u64, h: u64, limit: u64, what: &str) -> Result<()> {
    if w == 0 || h == 0 || w.saturating_mul(h) > limit {
        return Err(Error::format(
            path,
            format!(
                "declares {w}x{h} texels; refused before decoding ({what} limit is {limit} texels)"
            ),
        ));
    }
    Ok(())
}

/// Reads `src` (PNG, TIFF, EXR or JPEG, recognised by content) into a new store at `dst`.
pub fn ingest(src: &Path, dst: &Path, options: &IngestOptions) -> Result<IngestReport> {
    let mut magic = [0u8; 8];
    let mut file = File::open(src).map_err(|e| Error::io(src, e))?;
    let bytes_in = file.metadata().map_err(|e| Error::io(src, e))?.len();
    let n = file.read(&mut magic).map_err(|e| Error::io(src, e))?;
    let magic = &magic[..n];
    let (source, layout) = if magic.starts_with(b"\x89PNG\r\n\x1a\n") {
        ("png", ingest_png(src, dst, options)?)
    } else if magic.starts_with(b"II*\0")
        || magic.starts_with(b"MM\0*")
        || magic.starts_with(b"II+\0")
        || magic.starts_with(b"MM\0+")
    {
        ("tiff", ingest_tiff(src, dst, options)?)
    } else if magic.starts_with(&[0x76, 0x2f, 0x31, 0x01]) {
        ("exr", ingest_exr(src, dst, options)?)
    } else if magic.starts_with(&[0xff, 0xd8, 0xff]) {
        ("jpeg", ingest_jpeg(src, dst, options)?)
    } else {
        return Err(Error::format(
            src,
            "not a PNG, TIFF, EXR or JPEG file (recognised by their first bytes)",
        ));
    };
    Ok(IngestReport {
        source,
        width: layout.header.width,
        height: layout.header.height,
        format: layout.header.format,
        levels: layout.levels.len(),
        tiles: layout.total_tiles,
        bytes_in,
        bytes_out: layout.file_len,
    })
}

fn ingest_png(src: &Path, dst: &Path, options: &IngestOptions) -> Result<Layout> {
    let png_err = |e: png::DecodingError| Error::format(src, format!("PNG: {e}"));
    let file = File::open(src).map_err(|e| Error::io(src, e))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let info = decoder.read_header_info().map_err(png_err)?;
    let (w, h) = (info.width, info.height);
    check_declared(src, w as u64, h as u64, options.writer.max_texels, "store")?;
    if info.interlaced {
        return Err(Error::format(
            src,
            "interlaced (Adam7) PNG cannot be streamed row by row; save it non-interlaced",
        ));
    }
    let mut reader = decoder.read_info().map_err(png_err)?;
    let kind = match reader.output_color_type().0 {
        png::ColorType::Grayscale => Src8::Gray,
        png::ColorType::GrayscaleAlpha => Src8::GrayAlpha,
        png::ColorType::Rgb => Src8::Rgb,
        png::ColorType::Rgba => Src8::Rgba,
        png::ColorType::Indexed => {
            return Err(Error::format(src, "PNG palette was not expanded"));
        }
    };
    let format = options.format.unwrap_or(kind.default_format());
    let mut writer = AtlasWriter::create(dst, format, w, h, options.writer)?;
    let mut converted = Vec::new();
    while let Some(row) = reader.next_row().map_err(png_err)? {
        convert_row8(kind, row.data(), format, &mut converted);
        writer.push_rows(&converted)?;
    }
    writer.finish()
}

fn ingest_tiff(src: &Path, dst: &Path, options: &IngestOptions) -> Result<Layout> {
    let tiff_err = |e: tiff::TiffError| Error::format(src, format!("TIFF: {e}"));
    let file = File::open(src).map_err(|e| Error::io(src, e))?;
    let mut decoder = tiff::decoder::Decoder::new(BufReader::new(file)).map_err(tiff_err)?;
    let (w, h) = decoder.dimensions().map_err(tiff_err)?;
    check_declared(src, w as u64, h as u64, options.writer.max_texels, "store")?;
    let kind = match decoder.colortype().map_err(tiff_err)? {
        tiff::ColorType::Gray(8) => Src8::Gray,
        tiff::ColorType::GrayA(8) => Src8::GrayAlpha,
        tiff::ColorType::RGB(8) => Src8::Rgb,
        tiff::ColorType::RGBA(8) => Src8::Rgba,
        other => {
            return Err(Error::format(
                src,
                format!("TIFF colour type {other:?}: only 8-bit grey, grey+alpha, RGB or RGBA"),
            ))
        }
    };
    let planar: Option<u16> = decoder
        .find_tag_unsigned(tiff::tags::Tag::PlanarConfiguration)
        .map_err(tiff_err)?;
    if planar == Some(2) {
        return Err(Error::format(
            src,
            "TIFF with separate colour planes; save it with interleaved (chunky) samples",
        ));
    }
    let n = kind.channels();
    let (cw, ch) = decoder.chunk_dimensions();
    let band_bytes = w as u64 * ch as u64 * n as u64;
    if band_bytes > MAX_TIFF_BAND_BYTES {
        return Err(Error::format(
            src,
            format!(
                "TIFF strips or tiles of {ch} rows make {band_bytes}-byte bands, over the \
                 {MAX_TIFF_BAND_BYTES}-byte streaming bound; re-save with smaller strips or tiles"
            ),
        ));
    }
    let format = options.format.unwrap_or(kind.default_format());
    let mut writer = AtlasWriter::create(dst, format, w, h, options.writer)?;
    let across = w.div_ceil(cw);
    let row_bytes = w as usize * n;
    let mut band = vec![0u8; band_bytes as usize];
    let mut converted = Vec::new();
    for chunk_row in 0..h.div_ceil(ch) {
        let mut rows = 0;
        for c in 0..across {
            let index = chunk_row * across + c;
            let (dw, dh) = decoder.chunk_data_dimensions(index);
            let data = match decoder.read_chunk(index).map_err(tiff_err)? {
                tiff::decoder::DecodingResult::U8(v) => v,
                _ => return Err(Error::format(src, "TIFF: chunk is not 8-bit")),
            };
            let stride = dw as usize * n;
            if data.len() < stride * dh as usize {
                return Err(Error::format(src, format!("TIFF: chunk {index} is short")));
            }
            let x0 = (c * cw) as usize * n;
            for (r, src_row) in data.chunks_exact(stride).take(dh as usize).enumerate() {
                band[r * row_bytes + x0..r * row_bytes + x0 + stride].copy_from_slice(src_row);
            }
            rows = dh as usize;
        }
        for row in band[..rows * row_bytes].chunks_exact(row_bytes) {
            convert_row8(kind, row, format, &mut converted);
            writer.push_rows(&converted)?;
        }
    }
    writer.finish()
}

fn ingest_jpeg(src: &Path, dst: &Path, options: &IngestOptions) -> Result<Layout> {
    let jpeg_err = |e: jpeg_decoder::Error| Error::format(src, format!("JPEG: {e}"));
    let file = File::open(src).map_err(|e| Error::io(src, e))?;
    let mut decoder = jpeg_decoder::Decoder::new(BufReader::new(file));
    decoder.read_info().map_err(jpeg_err)?;
    let info = decoder
        .info()
        .ok_or_else(|| Error::format(src, "JPEG: no frame header"))?;
    let (w, h) = (info.width as u32, info.height as u32);
    let limit = options
        .max_whole_decode_texels
        .min(options.writer.max_texels);
    check_declared(src, w as u64, h as u64, limit, "whole-image JPEG decode")?;
    let kind = match info.pixel_format {
        jpeg_decoder::PixelFormat::L8 => Src8::Gray,
        jpeg_decoder::PixelFormat::RGB24 => Src8::Rgb,
        other => {
            return Err(Error::format(
                src,
                format!("JPEG pixel format {other:?} is not supported (use 8-bit grey or RGB)"),
            ))
        }
    };
    decoder.set_max_decoding_buffer_size(w as usize * h as usize * kind.channels());
    let pixels = decoder.decode().map_err(jpeg_err)?;
    let format = options.format.unwrap_or(kind.default_format());
    let mut writer = AtlasWriter::create(dst, format, w, h, options.writer)?;
    let mut converted = Vec::new();
    for row in pixels.chunks_exact(w as usize * kind.channels()) {
        convert_row8(kind, row, format, &mut converted);
        writer.push_rows(&converted)?;
    }
    writer.finish()
}

/// The band of EXR rows being assembled from blocks: RGBA halves, `w` per row.
struct ExrBand {
    y0: usize,
    rows: usize,
    texels: usize,
    data: Vec<[f16; 4]>,
}

fn ingest_exr(src: &Path, dst: &Path, options: &IngestOptions) -> Result<Layout> {
    use exr::block::chunk::TileCoordinates;
    use exr::block::reader::ChunksReader;
    use exr::meta::attribute::SampleType;
    use exr::prelude::Vec2;

    let exr_err = |e: exr::error::Error| Error::format(src, format!("EXR: {e}"));
    let file = File::open(src).map_err(|e| Error::io(src, e))?;
    let reader = exr::block::read(BufReader::new(file), false).map_err(exr_err)?;
    let header = reader
        .headers()
        .first()
        .ok_or_else(|| Error::format(src, "EXR: no layers"))?
        .clone();
    let (w, h) = (header.layer_size.width(), header.layer_size.height());
    check_declared(src, w as u64, h as u64, options.writer.max_texels, "store")?;
    let channels = &header.channels.list;
    if channels.iter().any(|c| c.sampling != Vec2(1, 1)) {
        return Err(Error::format(
            src,
            "EXR: subsampled channels are not supported",
        ));
    }
    let find = |name: &str| channels.iter().position(|c| c.name.eq(name));
    let (r, g, b) = match (find("R"), find("G"), find("B")) {
        (Some(r), Some(g), Some(b)) => (r, g, b),
        _ => {
            return Err(Error::format(
                src,
                "EXR: the first layer has no R, G and B channels",
            ))
        }
    };
    let slots = [Some(r), Some(g), Some(b), find("A")];

    let format = options.format.unwrap_or(TexelFormat::Rgba16f);
    let mut writer = AtlasWriter::create(dst, format, w as u32, h as u32, options.writer)?;
    let chunks = reader
        .filter_chunks(false, |_, _: TileCoordinates, block| {
            block.layer == 0 && block.level == Vec2(0, 0)
        })
        .map_err(exr_err)?;
    let mut band: Option<ExrBand> = None;
    let mut row_bytes = Vec::new();
    let mut colors = Vec::with_capacity(w);
    let mut flush = |band: &ExrBand, writer: &mut AtlasWriter| -> Result<()> {
        if band.texels != band.rows * w || band.y0 != writer.rows_written() as usize {
            return Err(Error::format(
                src,
                "EXR: blocks are not in increasing-y order, so the file cannot be streamed",
            ));
        }
        for row in band.data.chunks_exact(w).take(band.rows) {
            row_bytes.clear();
            if format == TexelFormat::Rgba16f {
                for t in row {
                    for v in t {
                        row_bytes.extend(v.to_le_bytes());
                    }
                }
            } else {
                colors.clear();
                colors.extend(row.iter().map(|t| t.map(f32::from)));
                format.encode(&colors, &mut row_bytes);
            }
            writer.push_rows(&row_bytes)?;
        }
        Ok(())
    };
    for block in chunks.sequential_decompressor(false) {
        let block = block.map_err(exr_err)?;
        let (bx, by) = (
            block.index.pixel_position.x(),
            block.index.pixel_position.y(),
        );
        let (bw, bh) = (block.index.pixel_size.x(), block.index.pixel_size.y());
        if bx + bw > w || by + bh > h {
            return Err(Error::format(src, "EXR: a block lies outside the image"));
        }
        if band.as_ref().is_none_or(|band| band.y0 != by) {
            if let Some(done) = band.take() {
                flush(&done, &mut writer)?;
            }
            band = Some(ExrBand {
                y0: by,
                rows: bh,
                texels: 0,
                data: vec![[f16::ZERO, f16::ZERO, f16::ZERO, f16::ONE]; w * bh],
            });
        }
        let current = band.as_mut().expect("set above");
        if bh != current.rows {
            return Err(Error::format(
                src,
                "EXR: blocks of one row differ in height",
            ));
        }
        // Per line: each channel's `bw` samples in turn, native-endian.
        let mut offsets = Vec::with_capacity(channels.len());
        let mut line_bytes = 0;
        for c in channels.iter() {
            offsets.push(line_bytes);
            line_bytes += bw * c.sample_type.bytes_per_sample();
        }
        if block.data.len() != line_bytes * bh {
            return Err(Error::format(src, "EXR: a block has the wrong size"));
        }
        for (ly, line) in block.data.chunks_exact(line_bytes).enumerate() {
            let out = &mut current.data[ly * w + bx..ly * w + bx + bw];
            for (k, slot) in slots.iter().enumerate() {
                let Some(ci) = *slot else { continue };
                let at = offsets[ci];
                for (x, texel) in out.iter_mut().enumerate() {
                    texel[k] = match channels[ci].sample_type {
                        SampleType::F16 => {
                            let o = at + 2 * x;
                            f16::from_ne_bytes([line[o], line[o + 1]])
                        }
                        SampleType::F32 => {
                            let o = at + 4 * x;
                            f16::from_f32(f32::from_ne_bytes(line[o..o + 4].try_into().unwrap()))
                        }
                        SampleType::U32 => {
                            let o = at + 4 * x;
                            f16::from_f32(
                                u32::from_ne_bytes(line[o..o + 4].try_into().unwrap()) as f32
                            )
                        }
                    };
                }
            }
        }
        current.texels += bw * bh;
    }
    if let Some(done) = band.take() {
        flush(&done, &mut writer)?;
    }
    writer.finish()
}
