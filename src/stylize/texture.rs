//! A region's original texture in memory, sampled the way a repeating bilinear sampler does, and
//! the texels its UV charts use (what distillation samples and its PSNR is measured on).

use crate::bake::charts::{chart_mask, UvTriangle};
use crate::render::scene::Wrap;

pub struct RegionTexture {
    pub width: u32,
    pub height: u32,
    /// RGB in [0,1], row-major, as stored (sRGB-encoded values; nothing is linearised, so the
    /// field, the losses and the baked texture all see the same numbers).
    pub rgb: Vec<[f32; 3]>,
    /// Alpha as stored, carried over to the baked texture unchanged.
    pub alpha: Vec<u8>,
    /// Texels whose centres lie in some UV triangle of this region.
    pub charts: Vec<u32>,
    /// The sampler's wrap modes in u and v.
    pub wrap: [Wrap; 2],
}

impl RegionTexture {
    pub fn new(img: &image::RgbaImage, wrap: [Wrap; 2], triangles: &[UvTriangle]) -> RegionTexture {
        let (width, height) = img.dimensions();
        let rgb = img
            .pixels()
            .map(|p| [0, 1, 2].map(|c| p.0[c] as f32 / 255.0))
            .collect();
        let alpha = img.pixels().map(|p| p.0[3]).collect();
        let mask = chart_mask(triangles, width, height);
        let charts = (0..mask.len() as u32)
            .filter(|&i| mask[i as usize])
            .collect();
        RegionTexture {
            width,
            height,
            rgb,
            alpha,
            charts,
            wrap,
        }
    }

    /// The UV folded into [0,1]² as the sampler folds it: the point the field is asked about.
    pub fn fold(&self, uv: [f32; 2]) -> [f32; 2] {
        [self.wrap[0].fold_uv(uv[0]), self.wrap[1].fold_uv(uv[1])]
    }

    /// Bilinear lookup under the wrap modes, texel centres at half-integers.
    pub fn sample(&self, uv: [f32; 2]) -> [f32; 3] {
        let x = uv[0] as f64 * self.width as f64 - 0.5;
        let y = uv[1] as f64 * self.height as f64 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let at = |xi: i64, yi: i64| {
            let tx = self.wrap[0].fold(xi, self.width);
            let ty = self.wrap[1].fold(yi, self.height);
            self.rgb[(ty * self.width + tx) as usize]
        };
        let (x0, y0) = (x0 as i64, y0 as i64);
        let (a, b, c, d) = (
            at(x0, y0),
            at(x0 + 1, y0),
            at(x0, y0 + 1),
            at(x0 + 1, y0 + 1),
        );
        std::array::from_fn(|k| {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bottom = c[k] + (d[k] - c[k]) * fx;
            top + (bottom - top) * fy
        })
    }

    /// The UV of texel `i`'s centre.
    pub fn texel_uv(&self, i: u32) -> [f32; 2] {
        let (x, y) = (i % self.width, i / self.width);
        [
            (x as f32 + 0.5) / self.width as f32,
            (y as f32 + 0.5) / self.height as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker() -> RegionTexture {
        let img = image::RgbaImage::from_fn(2, 2, |x, y| {
            let v = if (x + y) % 2 == 0 { 255 } else { 0 };
            image::Rgba([v, v, v, 7])
        });
        RegionTexture::new(
            &img,
            [Wrap::Repeat; 2],
            &[[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]],
        )
    }

    #[test]
    fn samples_texel_centres_exactly_and_wraps() {
        let t = checker();
        assert_eq!(t.sample([0.25, 0.25]), [1.0; 3]);
        assert_eq!(t.sample([0.75, 0.25]), [0.0; 3]);
        // One tile over: the same texel.
        assert_eq!(t.sample([1.25, -0.75]), [1.0; 3]);
        // Halfway between texel centres (across the wrap seam too): the mean.
        assert_eq!(t.sample([0.5, 0.25]), [0.5; 3]);
        assert_eq!(t.sample([0.0, 0.25]), [0.5; 3]);
        assert_eq!(t.alpha, vec![7; 4]);
        assert_eq!(t.texel_uv(3), [0.75, 0.75]);
    }

    #[test]
    fn clamped_textures_do_not_wrap() {
        let mut t = checker();
        t.wrap = [Wrap::ClampToEdge; 2];
        // At the left edge a clamped sampler reads only the edge texel.
        assert_eq!(t.sample([0.0, 0.25]), [1.0; 3]);
        assert_eq!(t.fold([1.5, -0.5]), [1.0, 0.0]);
        t.wrap = [Wrap::MirroredRepeat; 2];
        assert_eq!(t.fold([1.25, -0.25]), [0.75, 0.25]);
        t.wrap = [Wrap::Repeat; 2];
        assert_eq!(t.fold([1.25, -0.25]), [0.25, 0.75]);
        assert!(t.fold([-1e-9, 0.0])[0] < 1.0);
    }
}
