//! Baking a field back to texture images (PNG, EXR) or an out-of-core atlas store at any
//! resolution, in row blocks so that memory stays bounded however large the output is.

pub mod charts;
pub mod lod;
pub mod source;

use std::path::Path;
use std::sync::{Arc, Mutex};

use crate::atlas::{AtlasWriter, TexelFormat, WriterOptions};
use crate::error::{Error, Result};
use crate::field::{Evaluator, Field};
use crate::gpu::Context;

/// Texels evaluated per GPU round trip.
const BLOCK_TEXELS: u32 = 1 << 18;

/// An 8-bit channel value, as the PNG and atlas outputs store it.
fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// The output formats `field bake` writes, chosen by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageFormat {
    /// 8-bit sRGB-encoded values as stored in the source texture.
    Png,
    /// Half-float RGB.
    Exr,
    /// An out-of-core `.atlas` store (RGB8, with its mip pyramid), for outputs of any size.
    Atlas,
}

impl ImageFormat {
    /// The format for `path`'s extension (`.png`, `.exr` or `.atlas`, any case); other extensions
    /// are refused.
    pub fn from_path(path: &Path) -> Result<Self> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("png") => Ok(ImageFormat::Png),
            Some("exr") => Ok(ImageFormat::Exr),
            Some("atlas") => Ok(ImageFormat::Atlas),
            _ => Err(Error::InvalidInput(format!(
                "{}: bake writes .png, .exr or .atlas",
                path.display()
            ))),
        }
    }
}

/// Evaluates rows of a `width`×`height` texel grid (texel centres) of one region.
struct Rows {
    eval: Evaluator,
    width: u32,
    height: u32,
    region: u32,
    first: u32,
    block: Vec<[f32; 3]>,
}

impl Rows {
    fn rows_per_block(&self) -> u32 {
        (BLOCK_TEXELS / self.width).clamp(1, self.height)
    }

    /// Makes row `y` available, evaluating the block of rows it starts.
    fn row(&mut self, y: u32) -> Result<&[[f32; 3]]> {
        let per = self.rows_per_block();
        let have = self.block.len() as u32 / self.width;
        if y < self.first || y >= self.first + have {
            let first = y / per * per;
            let count = per.min(self.height - first);
            let (w, h) = (self.width as f32, self.height as f32);
            let uv: Vec<[f32; 2]> = (first..first + count)
                .flat_map(|row| {
                    (0..self.width).map(move |x| [(x as f32 + 0.5) / w, (row as f32 + 0.5) / h])
                })
                .collect();
            let region = vec![self.region; uv.len()];
            self.block = self.eval.eval(&uv, &region)?;
            self.first = first;
        }
        let at = ((y - self.first) * self.width) as usize;
        Ok(&self.block[at..at + self.width as usize])
    }
}

/// Most texels per side a bake writes.
const MAX_SIDE: u32 = 1 << 20;

/// Refuses a bake of a size or region the field cannot give.
fn check_request(regions: u32, region: u32, width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(Error::InvalidInput(format!(
            "bake size {width}x{height}: each side must be 1..={MAX_SIDE}"
        )));
    }
    crate::field::check_regions(&[region], regions)
}

/// Bakes `region` of `field` to `out` (PNG or EXR by extension), atomically. `progress` is called
/// with the rows done so far.
pub fn bake_image(
    ctx: &Arc<Context>,
    field: &Field,
    region: u32,
    width: u32,
    height: u32,
    out: &Path,
    progress: &(dyn Fn(u32) + Sync),
) -> Result<()> {
    let format = ImageFormat::from_path(out)?;
    check_request(field.config.regions, region, width, height)?;
    let chunk = BLOCK_TEXELS.max(width);
    let mut rows = Rows {
        eval: Evaluator::new(ctx, field, chunk)?,
        width,
        height,
        region,
        first: 0,
        block: Vec::new(),
    };
    match format {
        ImageFormat::Atlas => {
            let mut writer = AtlasWriter::create(
                out,
                TexelFormat::Rgb8,
                width,
                height,
                WriterOptions::default(),
            )?;
            let mut bytes = Vec::with_capacity(width as usize * 3);
            for y in 0..height {
                let row = rows.row(y)?;
                bytes.clear();
                bytes.extend(row.iter().flatten().map(|&v| to_u8(v)));
                writer.push_rows(&bytes)?;
                if y % 256 == 0 {
                    progress(y);
                }
            }
            writer.finish().map(|_| ())
        }
        ImageFormat::Png => crate::io::write_atomic(out, |w| {
            let mut enc = png::Encoder::new(w, width, height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(std::io::Error::other)?;
            let mut stream = writer.stream_writer().map_err(std::io::Error::other)?;
            let mut bytes = vec![0u8; width as usize * 3];
            for y in 0..height {
                let row = rows.row(y).map_err(std::io::Error::other)?;
                for (b, v) in bytes.iter_mut().zip(row.iter().flatten()) {
                    *b = to_u8(*v);
                }
                std::io::Write::write_all(&mut stream, &bytes)?;
                if y % 256 == 0 {
                    progress(y);
                }
            }
            stream.finish().map_err(std::io::Error::other)?;
            writer.finish().map_err(std::io::Error::other)
        }),
        ImageFormat::Exr => {
            use exr::prelude::*;
            let shared = Mutex::new((rows, None::<crate::error::Error>));
            let result = crate::io::write_atomic(out, |w| {
                let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
                    let mut guard = shared.lock().unwrap_or_else(|p| p.into_inner());
                    let (rows, failed) = &mut *guard;
                    if failed.is_some() {
                        return (f16::ZERO, f16::ZERO, f16::ZERO);
                    }
                    if x == 0 && y % 256 == 0 {
                        progress(y as u32);
                    }
                    match rows.row(y as u32) {
                        Ok(row) => {
                            let [r, g, b] = row[x];
                            (f16::from_f32(r), f16::from_f32(g), f16::from_f32(b))
                        }
                        Err(e) => {
                            *failed = Some(e);
                            (f16::ZERO, f16::ZERO, f16::ZERO)
                        }
                    }
                });
                Image::from_channels((width as usize, height as usize), channels)
                    .write()
                    .non_parallel()
                    .to_buffered(w)
                    .map_err(std::io::Error::other)
            });
            let (_, failed) = shared.into_inner().unwrap_or_else(|p| p.into_inner());
            if let Some(e) = failed {
                let _ = std::fs::remove_file(out);
                return Err(e);
            }
            result
        }
    }
}
