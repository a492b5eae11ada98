//! Stores out to image files, written to `X.tmp` and renamed into place.
//!
//! - PNG streams one row of tiles at a time (8-bit for RGB8/RGBA8, 16-bit RGBA for RGBA16F,
//!   clamped to [0,1]), releasing each band's mapped pages behind it.
//! - EXR (half float RGBA) is written by the `exr` crate, which pulls texels one by one straight
//!   from the map; pages are released a row of tiles at a time.
//! - JPEG needs the whole image for the encoder, so it is bounded by `max_whole_encode_texels`
//!   and JPEG's own 65535 limit; alpha is dropped.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use half::f16;

use crate::atlas::format::TexelFormat;
use crate::atlas::store::Atlas;
use crate::atlas::writer::temp_path;
use crate::error::{Error, Result};

/// The most texels the whole-image JPEG encoder may be given.
pub const MAX_WHOLE_ENCODE_TEXELS: u64 = 1 << 26;

#[derive(Clone, Debug, serde::Serialize)]
pub struct ExportReport {
    pub kind: &'static str,
    pub level: u32,
    pub width: u32,
    pub height: u32,
    pub bytes_out: u64,
}

/// Writes `level` of `atlas` to `dst`, in the format its extension names (png, jpg/jpeg, exr).
pub fn export(atlas: &Atlas, level: u32, dst: &Path) -> Result<ExportReport> {
    let l = *atlas.level(level)?;
    let ext = dst
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    let tmp = temp_path(dst);
    let kind = match ext.as_str() {
        "png" => "png",
        "jpg" | "jpeg" => "jpeg",
        "exr" => "exr",
        _ => {
            return Err(Error::InvalidInput(format!(
                "{}: export writes .png, .jpg/.jpeg or .exr",
                dst.display()
            )))
        }
    };
    let written = match kind {
        "png" => export_png(atlas, level, &tmp),
        "jpeg" => export_jpeg(atlas, level, &tmp),
        _ => export_exr(atlas, level, &tmp),
    };
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, dst).map_err(|e| Error::io(dst, e))?;
    let bytes_out = std::fs::metadata(dst).map_err(|e| Error::io(dst, e))?.len();
    Ok(ExportReport {
        kind,
        level,
        width: l.width,
        height: l.height,
        bytes_out,
    })
}

fn export_png(atlas: &Atlas, level: u32, tmp: &Path) -> Result<()> {
    let l = *atlas.level(level)?;
    let png_err = |e: png::EncodingError| Error::format(tmp, format!("PNG: {e}"));
    // The stream writer gathers whole deflate chunks itself, so the file needs no buffer.
    let file = File::create(tmp).map_err(|e| Error::io(tmp, e))?;
    let mut encoder = png::Encoder::new(file, l.width, l.height);
    let format = atlas.format();
    let (color, depth) = match format {
        TexelFormat::Rgb8 => (png::ColorType::Rgb, png::BitDepth::Eight),
        TexelFormat::Rgba8 => (png::ColorType::Rgba, png::BitDepth::Eight),
        TexelFormat::Rgba16f => (png::ColorType::Rgba, png::BitDepth::Sixteen),
    };
    encoder.set_color(color);
    encoder.set_depth(depth);
    encoder.set_compression(png::Compression::Fast);
    let mut stream = encoder
        .write_header()
        .and_then(|w| w.into_stream_writer())
        .map_err(png_err)?;
    let t = atlas.header().tile;
    let mut band = Vec::new();
    let mut wide = Vec::new();
    for ty in 0..l.tiles_y {
        let rows = t.min(l.height - ty * t);
        atlas.read_region(level, 0, ty * t, l.width, rows, &mut band)?;
        let bytes: &[u8] = if format == TexelFormat::Rgba16f {
            wide.clear();
            for h in band.chunks_exact(2) {
                let v = f32::from(f16::from_le_bytes([h[0], h[1]]));
                let q = (v.clamp(0.0, 1.0) * 65535.0).round() as u16;
                wide.extend(q.to_be_bytes());
            }
            &wide
        } else {
            &band
        };
        stream.write_all(bytes).map_err(|e| Error::io(tmp, e))?;
        atlas.release_tile_row(level, ty)?;
    }
    stream.finish().map_err(png_err)?;
    sync(tmp)
}

fn export_jpeg(atlas: &Atlas, level: u32, tmp: &Path) -> Result<()> {
    let l = *atlas.level(level)?;
    let texels = l.width as u64 * l.height as u64;
    if texels > MAX_WHOLE_ENCODE_TEXELS || l.width > 65535 || l.height > 65535 {
        return Err(Error::InvalidInput(format!(
            "JPEG export encodes whole images; level {level} ({}x{}) exceeds its {} texel bound \
             (export PNG or EXR, or a smaller --level)",
            l.width, l.height, MAX_WHOLE_ENCODE_TEXELS
        )));
    }
    let mut region = Vec::new();
    atlas.read_region(level, 0, 0, l.width, l.height, &mut region)?;
    let format = atlas.format();
    let rgb: Vec<u8> = match format {
        TexelFormat::Rgb8 => region,
        _ => region
            .chunks_exact(format.bytes_per_texel())
            .flat_map(|t| {
                let c = format.decode(t);
                [0, 1, 2].map(|i| (c[i].clamp(0.0, 1.0) * 255.0).round() as u8)
            })
            .collect(),
    };
    let file = File::create(tmp).map_err(|e| Error::io(tmp, e))?;
    let mut out = BufWriter::new(file);
    jpeg_encoder::Encoder::new(&mut out, 95)
        .encode(
            &rgb,
            l.width as u16,
            l.height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .map_err(|e| Error::format(tmp, format!("JPEG: {e}")))?;
    out.flush().map_err(|e| Error::io(tmp, e))?;
    drop(out);
    sync(tmp)
}

fn export_exr(atlas: &Atlas, level: u32, tmp: &Path) -> Result<()> {
    let l = *atlas.level(level)?;
    let format = atlas.format();
    let t = atlas.header().tile;
    let nan = f16::NAN;
    exr::prelude::write_rgba_file(tmp, l.width as usize, l.height as usize, |x, y| {
        let (x, y) = (x as u32, y as u32);
        if x == 0 && y % t == 0 && y > 0 {
            // Best effort: the pages stay in the page cache either way.
            let _ = atlas.release_tile_row(level, y / t - 1);
        }
        // exr asks only for texels inside the image, so the lookup cannot fail; NaN would show
        // it if it did.
        match atlas.texel(level, x, y) {
            Ok(texel) => {
                let c = format.decode(texel).map(f16::from_f32);
                (c[0], c[1], c[2], c[3])
            }
            Err(_) => (nan, nan, nan, nan),
        }
    })
    .map_err(|e| Error::format(tmp, format!("EXR: {e}")))?;
    sync(tmp)
}

/// Makes the finished temporary file durable before the rename publishes it.
fn sync(tmp: &Path) -> Result<()> {
    File::open(tmp)
        .and_then(|f| f.sync_all())
        .map_err(|e| Error::io(tmp, e))
}
