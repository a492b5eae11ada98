//! Stores out to image files, written atomically (`io::write_atomic`: a temporary file, synced,
//! then renamed into place).
//!
//! - PNG streams one row of tiles at a time (8-bit for RGB8/RGBA8, 16-bit RGBA for RGBA16F,
//!   clamped to \[0,1\]), releasing each band's mapped pages behind it.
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
use crate::error::{Error, Result};

/// The most texels the whole-image JPEG encoder may be given.
pub const MAX_WHOLE_ENCODE_TEXELS: u64 = 1 << 26;

/// What an [`export()`] wrote; the `atlas export` command prints it as its summary.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ExportReport {
    /// Encoder chosen by the extension: `"png"`, `"jpeg"` or `"exr"`.
    pub kind: &'static str,
    /// Pyramid level exported (0 is full resolution).
    pub level: u32,
    /// Width of that level in texels.
    pub width: u32,
    /// Height of that level in texels.
    pub height: u32,
    /// Size of the written file in bytes.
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
    // The encoders' own errors (a level too large for JPEG, a texel read failing) pass through
    // the writer's io::Result; they are kept here to be returned as they were.
    let mut failure = None;
    let written = crate::io::write_atomic(dst, |w| {
        let encoded = match kind {
            "png" => export_png(atlas, level, dst, w),
            "jpeg" => export_jpeg(atlas, level, dst, w),
            _ => export_exr(atlas, level, dst, w),
        };
        encoded.map_err(|e| {
            let io = std::io::Error::other(e.to_string());
            failure = Some(e);
            io
        })
    });
    if let Err(e) = written {
        return Err(failure.unwrap_or(e));
    }
    let bytes_out = std::fs::metadata(dst).map_err(|e| Error::io(dst, e))?.len();
    Ok(ExportReport {
        kind,
        level,
        width: l.width,
        height: l.height,
        bytes_out,
    })
}

/// The encoders write to `w`; `dst` names the file in errors.
fn export_png(atlas: &Atlas, level: u32, dst: &Path, w: &mut BufWriter<File>) -> Result<()> {
    let l = *atlas.level(level)?;
    let png_err = |e: png::EncodingError| Error::format(dst, format!("PNG: {e}"));
    let mut encoder = png::Encoder::new(w, l.width, l.height);
    let format = atlas.format();
    let (color, depth) = match format {
        TexelFormat::Rgb8 => (png::ColorType::Rgb, png::BitDepth::Eight),
        TexelFormat::Rgba8 => (png::ColorType::Rgba, png::BitDepth::Eight),
        TexelFormat::Rgba16f => (png::ColorType::Rgba, png::BitDepth::Sixteen),
    };
    encoder.set_color(color);
    encoder.set_depth(depth);
    encoder.set_compression(png::Compression::Fast);
    let mut header = encoder.write_header().map_err(png_err)?;
    let mut stream = header.stream_writer().map_err(png_err)?;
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
        stream.write_all(bytes).map_err(|e| Error::io(dst, e))?;
        atlas.release_tile_row(level, ty)?;
    }
    stream.finish().map_err(png_err)
}

fn export_jpeg(atlas: &Atlas, level: u32, dst: &Path, w: &mut BufWriter<File>) -> Result<()> {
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
    jpeg_encoder::Encoder::new(w, 95)
        .encode(
            &rgb,
            l.width as u16,
            l.height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .map_err(|e| Error::format(dst, format!("JPEG: {e}")))
}

fn export_exr(atlas: &Atlas, level: u32, dst: &Path, w: &mut BufWriter<File>) -> Result<()> {
    use exr::prelude::{Image, SpecificChannels, Vec2, WritableImage};
    let l = *atlas.level(level)?;
    let format = atlas.format();
    let t = atlas.header().tile;
    let nan = f16::NAN;
    let texels = SpecificChannels::rgba(|Vec2(x, y): Vec2<usize>| {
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
    });
    Image::from_channels((l.width as usize, l.height as usize), texels)
        .write()
        .to_buffered(w)
        .map_err(|e| Error::format(dst, format!("EXR: {e}")))
}
