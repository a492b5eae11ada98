//! Preview renders: the original textures sampled through a G-buffer's UVs (the training loop's
//! content image c), and contact sheets of many views.
//!
//! Colours are linear RGB in [0, 1]: texels are decoded from sRGB, filtered bilinearly and
//! averaged over a pixel's samples in linear light, and encoded back to sRGB only for PNGs.

use std::path::Path;

use image::{Rgb, RgbImage, RgbaImage};

use crate::error::{Error, Result};
use crate::render::gbuffer::{GBuffer, BACKGROUND};
use crate::render::scene::{RenderScene, Wrap};

/// Something that gives a region's colour at a texture coordinate.
pub trait TextureSampler {
    /// Linear RGB of region `region` at `uv` (glTF convention, (0, 0) at the top-left).
    fn sample(&self, region: u32, uv: [f32; 2]) -> [f32; 3];
}

/// The decoded original textures of every region, with their wrap modes.
pub struct RegionTextures {
    images: Vec<RgbaImage>,
    wraps: Vec<[Wrap; 2]>,
    to_linear: [f32; 256],
}

pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

pub fn linear_to_srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.0031308 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

impl RegionTextures {
    pub fn new(images: Vec<RgbaImage>, wraps: Vec<[Wrap; 2]>) -> Result<Self> {
        if images.len() != wraps.len() {
            return Err(Error::InvalidInput(format!(
                "{} textures but {} wrap modes",
                images.len(),
                wraps.len()
            )));
        }
        Ok(RegionTextures {
            images,
            wraps,
            to_linear: std::array::from_fn(|i| srgb_to_linear(i as f32 / 255.0)),
        })
    }

    /// Decodes every region texture of `scene`.
    pub fn load(scene: &RenderScene) -> Result<Self> {
        let images = (0..scene.regions().len())
            .map(|r| scene.decode_region_texture(r))
            .collect::<Result<Vec<_>>>()?;
        RegionTextures::new(images, scene.regions().iter().map(|r| r.wrap).collect())
    }
}

impl TextureSampler for RegionTextures {
    fn sample(&self, region: u32, uv: [f32; 2]) -> [f32; 3] {
        let Some(img) = self.images.get(region as usize) else {
            return [0.0; 3];
        };
        let [wu, wv] = self.wraps[region as usize];
        let (w, h) = img.dimensions();
        // Texel centres sit at half-integers, as in a GPU sampler.
        let x = uv[0] as f64 * w as f64 - 0.5;
        let y = uv[1] as f64 * h as f64 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let mut out = [0.0; 3];
        for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
            for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
                let tx = wu.fold(x0 as i64 + dx, w);
                let ty = wv.fold(y0 as i64 + dy, h);
                let p = img.get_pixel(tx, ty).0;
                for c in 0..3 {
                    out[c] += wx * wy * self.to_linear[p[c] as usize];
                }
            }
        }
        out
    }
}

/// Linear RGB per pixel: each sample's texture colour (or `background` where it hit nothing),
/// averaged over the pixel's samples.
pub fn shade(gbuf: &GBuffer, sampler: &impl TextureSampler, background: [f32; 3]) -> Vec<[f32; 3]> {
    let s = gbuf.samples as usize;
    (0..(gbuf.width * gbuf.height) as usize)
        .map(|px| {
            let mut acc = [0.0f32; 3];
            for i in px * s..(px + 1) * s {
                let c = if gbuf.region[i] == BACKGROUND {
                    background
                } else {
                    sampler.sample(gbuf.region[i], gbuf.uv[i])
                };
                for k in 0..3 {
                    acc[k] += c[k];
                }
            }
            acc.map(|a| a / s as f32)
        })
        .collect()
}

/// Linear RGB pixels → an 8-bit sRGB image.
pub fn to_srgb8(pixels: &[[f32; 3]], width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let p = pixels[(y * width + x) as usize];
        Rgb(p.map(|c| (linear_to_srgb(c) * 255.0).round() as u8))
    })
}

/// Writes `img` as a PNG atomically.
pub fn write_png(img: &RgbImage, path: &Path) -> Result<()> {
    crate::io::write_atomic(path, |w| {
        img.write_to(w, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })
}

/// Most pixels a contact-sheet cell is wide; larger views are shrunk to fit.
const CELL: u32 = 256;

/// Writes the views side by side in a near-square grid with 4-pixel white gutters.
pub fn write_contact_sheet(images: &[RgbImage], path: &Path) -> Result<()> {
    write_grid(images, (images.len() as f64).sqrt().ceil() as u32, path)
}

/// Writes the views `cols` to a row (e.g. before/after pairs in rows) with 4-pixel gutters.
pub fn write_grid(images: &[RgbImage], cols: u32, path: &Path) -> Result<()> {
    let cols = cols.max(1);
    let first = images
        .first()
        .ok_or_else(|| Error::InvalidInput("a contact sheet needs at least one view".into()))?;
    let scale = (CELL as f32 / first.width() as f32).min(1.0);
    let cw = ((first.width() as f32 * scale).round() as u32).max(1);
    let ch = ((first.height() as f32 * scale).round() as u32).max(1);
    let rows = (images.len() as u32).div_ceil(cols);
    let gap = 4;
    let mut sheet = RgbImage::from_pixel(
        cols * (cw + gap) + gap,
        rows * (ch + gap) + gap,
        Rgb([255, 255, 255]),
    );
    for (i, img) in images.iter().enumerate() {
        let cell = if img.dimensions() == (cw, ch) {
            img.clone()
        } else {
            image::imageops::resize(img, cw, ch, image::imageops::FilterType::Triangle)
        };
        let (c, r) = (i as u32 % cols, i as u32 / cols);
        image::imageops::replace(
            &mut sheet,
            &cell,
            (gap + c * (cw + gap)) as i64,
            (gap + r * (ch + gap)) as i64,
        );
    }
    write_png(&sheet, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_modes_fold_indices() {
        assert_eq!(Wrap::Repeat.fold(-1, 4), 3);
        assert_eq!(Wrap::Repeat.fold(5, 4), 1);
        assert_eq!(Wrap::ClampToEdge.fold(-1, 4), 0);
        assert_eq!(Wrap::ClampToEdge.fold(9, 4), 3);
        assert_eq!(Wrap::MirroredRepeat.fold(4, 4), 3);
        assert_eq!(Wrap::MirroredRepeat.fold(-1, 4), 0);
    }

    #[test]
    fn bilinear_sampling_hits_texel_centres_and_blends_between() {
        let mut img = RgbaImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgba([0, 0, 0, 255]));
        img.put_pixel(1, 0, image::Rgba([255, 255, 255, 255]));
        let t = RegionTextures::new(vec![img], vec![[Wrap::ClampToEdge; 2]]).expect("textures");
        assert_eq!(t.sample(0, [0.25, 0.5]), [0.0; 3]);
        assert_eq!(t.sample(0, [0.75, 0.5]), [1.0; 3]);
        let mid = t.sample(0, [0.5, 0.5]);
        assert!((mid[0] - 0.5).abs() < 1e-6);
        // V is not flipped: v = 0 is the top row.
        let mut tall = RgbaImage::new(1, 2);
        tall.put_pixel(0, 0, image::Rgba([255, 0, 0, 255]));
        tall.put_pixel(0, 1, image::Rgba([0, 0, 255, 255]));
        let t = RegionTextures::new(vec![tall], vec![[Wrap::ClampToEdge; 2]]).expect("textures");
        assert_eq!(t.sample(0, [0.5, 0.1]), [1.0, 0.0, 0.0]);
    }

    #[test]
    fn shade_averages_samples_with_background() {
        let g = GBuffer {
            width: 1,
            height: 1,
            samples: 4,
            uv: vec![[0.25, 0.5]; 4],
            region: vec![0, 0, BACKGROUND, BACKGROUND],
            triangle: vec![0, 0, BACKGROUND, BACKGROUND],
            semantic: vec![0; 4],
            depth: vec![0.5, 0.5, 1.0, 1.0],
        };
        let mut img = RgbaImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgba([255, 255, 255, 255]));
        let t = RegionTextures::new(vec![img], vec![[Wrap::ClampToEdge; 2]]).expect("textures");
        let px = shade(&g, &t, [0.0, 0.0, 1.0]);
        assert_eq!(px, vec![[0.5, 0.5, 1.0]]);
        assert_eq!(g.coverage(), vec![0.5]);
    }
}
