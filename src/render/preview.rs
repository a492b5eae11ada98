//! Preview renders: a scene's textures sampled through a G-buffer's UVs, as `stylecity render`
//! and `stylize`'s before/after previews show them, and contact sheets of many views.
//!
//! Colours are linear RGB in [0, 1]: texels are decoded from sRGB, filtered bilinearly and
//! averaged over a pixel's samples in linear light, and encoded back to sRGB only for PNGs.

use std::path::Path;

use glam::{Mat4, Vec3};
use image::{Rgb, RgbImage};

use crate::error::{Error, Result};
use crate::render::camera::Camera;
use crate::render::gbuffer::{GBuffer, BACKGROUND};
pub use crate::render::sampler::{linear_to_srgb, srgb_to_linear};
use crate::render::sampler::{ColourSpace, Texels};
use crate::scene::{RenderScene, Wrap};
use crate::sky::Panorama;

/// Something that gives a region's colour at a texture coordinate.
pub trait TextureSampler {
    /// Linear RGB of region `region` at `uv` (glTF convention, (0, 0) at the top-left).
    fn sample(&self, region: u32, uv: [f32; 2]) -> [f32; 3];
}

/// The decoded textures of every region, with their wrap modes, sampled in linear light.
pub struct RegionTextures {
    texels: Vec<Texels>,
    wraps: Vec<[Wrap; 2]>,
}

impl RegionTextures {
    /// Textures and their (u, v) wrap modes, one of each per region id; the two lengths must
    /// agree.
    pub fn new(texels: Vec<Texels>, wraps: Vec<[Wrap; 2]>) -> Result<Self> {
        if texels.len() != wraps.len() {
            return Err(Error::InvalidInput(format!(
                "{} textures but {} wrap modes",
                texels.len(),
                wraps.len()
            )));
        }
        Ok(RegionTextures { texels, wraps })
    }

    /// Decodes every region texture of `scene`.
    pub fn load(scene: &RenderScene) -> Result<Self> {
        let texels = (0..scene.regions().len())
            .map(|r| Ok(Texels::from_rgba8(&scene.decode_region_texture(r)?)))
            .collect::<Result<Vec<_>>>()?;
        RegionTextures::new(texels, scene.regions().iter().map(|r| r.wrap).collect())
    }
}

impl TextureSampler for RegionTextures {
    fn sample(&self, region: u32, uv: [f32; 2]) -> [f32; 3] {
        let Some(t) = self.texels.get(region as usize) else {
            return [0.0; 3];
        };
        t.sample(uv, self.wraps[region as usize], ColourSpace::LinearFromSrgb)
    }
}

/// What a sample that hits nothing shows.
pub enum Backdrop<'a> {
    /// One linear colour.
    Colour([f32; 3]),
    /// The sky panorama along the pixel's ray through the camera the G-buffer was rendered with.
    Sky(&'a Panorama, Camera),
}

impl Backdrop<'_> {
    /// The backdrop at pixel `px` of a `width`×`height` view.
    fn at(&self, px: usize, width: u32, height: u32, unproject: &Mat4) -> [f32; 3] {
        match self {
            Backdrop::Colour(c) => *c,
            Backdrop::Sky(pano, camera) => {
                let x = ((px as u32 % width) as f32 + 0.5) / width as f32 * 2.0 - 1.0;
                let y = ((px as u32 / width) as f32 + 0.5) / height as f32 * 2.0 - 1.0;
                let far = unproject.project_point3(Vec3::new(x, y, 1.0));
                pano.lookup(far - camera.eye)
            }
        }
    }
}

/// Linear RGB per pixel: each sample's texture colour (or the backdrop where it hit nothing),
/// averaged over the pixel's samples.
pub fn shade(gbuf: &GBuffer, sampler: &impl TextureSampler, backdrop: &Backdrop) -> Vec<[f32; 3]> {
    let s = gbuf.samples as usize;
    let unproject = match backdrop {
        Backdrop::Sky(_, camera) => camera.view_proj().inverse(),
        Backdrop::Colour(_) => Mat4::IDENTITY,
    };
    (0..(gbuf.width * gbuf.height) as usize)
        .map(|px| {
            let mut acc = [0.0f32; 3];
            // The backdrop is one colour per pixel: looked up once, by the first sample that
            // shows it.
            let mut behind = None;
            for i in px * s..(px + 1) * s {
                let c = if gbuf.region[i] == BACKGROUND {
                    *behind
                        .get_or_insert_with(|| backdrop.at(px, gbuf.width, gbuf.height, &unproject))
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
        let mut img = image::RgbaImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgba([255, 255, 255, 255]));
        let texels = vec![Texels::from_rgba8(&img)];
        let t = RegionTextures::new(texels, vec![[Wrap::ClampToEdge; 2]]).expect("textures");
        let px = shade(&g, &t, &Backdrop::Colour([0.0, 0.0, 1.0]));
        assert_eq!(px, vec![[0.5, 0.5, 1.0]]);
        assert_eq!(g.coverage(), vec![0.5]);
    }
}
