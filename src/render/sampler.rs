//! The one bilinear texture sampler. Distillation targets, the training loop's content view,
//! `field fit` and the preview renders all filter texels through [`bilinear`], so that they agree
//! on texel centres, wrap modes and colour space.

use crate::scene::Wrap;

/// Which numbers a lookup filters and returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColourSpace {
    /// The stored values as they are: an sRGB-encoded texture stays encoded. The field learns
    /// these numbers and the losses compare them, so the baked texture comes out encoded alike.
    Stored,
    /// Texels decoded from sRGB to linear light before they are filtered, as a GPU sampler of an
    /// `_SRGB` image does: what a renderer averages and shows.
    LinearFromSrgb,
}

/// RGB texels in [0, 1] as stored, row-major, v = 0 at the top row (glTF convention).
#[derive(Clone, Debug, PartialEq)]
pub struct Texels {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// `width × height` colours, row-major from the top row.
    pub rgb: Vec<[f32; 3]>,
}

impl Texels {
    /// The colour channels of an 8-bit image (alpha is dropped).
    pub fn from_rgba8(img: &image::RgbaImage) -> Texels {
        Texels {
            width: img.width(),
            height: img.height(),
            rgb: img
                .pixels()
                .map(|p| [0, 1, 2].map(|c| p.0[c] as f32 / 255.0))
                .collect(),
        }
    }

    /// Float RGB texels taken as they are (no clamping or colour conversion), as `field fit`
    /// reads a texture.
    pub fn from_rgb32f(img: &image::Rgb32FImage) -> Texels {
        Texels {
            width: img.width(),
            height: img.height(),
            rgb: img.pixels().map(|p| p.0).collect(),
        }
    }

    /// The bilinear colour at `uv` (see [`bilinear`]).
    pub fn sample(&self, uv: [f32; 2], wrap: [Wrap; 2], space: ColourSpace) -> [f32; 3] {
        bilinear(|i| self.rgb[i], [self.width, self.height], uv, wrap, space)
    }
}

/// The four texels a bilinear lookup at `uv` reads (top-left, top-right, bottom-left,
/// bottom-right, row-major indices into `size[0]`×`size[1]` texels) and its fractions in x and y:
/// texel centres at half-integers as in a GPU sampler, neighbours beyond an edge folded by the
/// wrap modes in u and v.
pub fn footprint(size: [u32; 2], uv: [f32; 2], wrap: [Wrap; 2]) -> ([usize; 4], [f32; 2]) {
    let [w, h] = size;
    // f64: a large texture's texel index must not lose its fraction.
    let x = uv[0] as f64 * w as f64 - 0.5;
    let y = uv[1] as f64 * h as f64 - 0.5;
    let (x0, y0) = (x.floor(), y.floor());
    // A UV far outside the texture (a file's ±1e30, an infinity, NaN) has no fraction left to
    // filter; bounded, its neighbour's index cannot overflow, and every wrap mode folds it.
    let frac = |t: f64| if t.is_finite() { t as f32 } else { 0.0 };
    let (fx, fy) = (frac(x - x0), frac(y - y0));
    let bound = |t: f64| t.clamp(-(2f64.powi(40)), 2f64.powi(40)) as i64;
    let (x0, y0) = (bound(x0), bound(y0));
    let at = |xi: i64, yi: i64| (wrap[1].fold(yi, h) * w + wrap[0].fold(xi, w)) as usize;
    (
        [
            at(x0, y0),
            at(x0 + 1, y0),
            at(x0, y0 + 1),
            at(x0 + 1, y0 + 1),
        ],
        [fx, fy],
    )
}

/// The bilinear colour of the `size[0]`×`size[1]` texels `rgb` (texel `i` of them, row-major) at
/// `uv`: the four texels of its [`footprint`], filtered in `space`.
pub fn bilinear(
    rgb: impl Fn(usize) -> [f32; 3],
    size: [u32; 2],
    uv: [f32; 2],
    wrap: [Wrap; 2],
    space: ColourSpace,
) -> [f32; 3] {
    let (taps, [fx, fy]) = footprint(size, uv, wrap);
    let at = |i: usize| {
        let texel = rgb(taps[i]);
        match space {
            ColourSpace::Stored => texel,
            ColourSpace::LinearFromSrgb => texel.map(srgb_to_linear),
        }
    };
    let (a, b, c, d) = (at(0), at(1), at(2), at(3));
    std::array::from_fn(|k| {
        let top = a[k] + (b[k] - a[k]) * fx;
        let bottom = c[k] + (d[k] - c[k]) * fx;
        top + (bottom - top) * fy
    })
}

/// Decodes one sRGB-encoded channel value in \[0, 1\] to linear light (the IEC 61966-2-1 curve).
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Encodes one linear channel value to sRGB, clamping it to \[0, 1\] first.
pub fn linear_to_srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.0031308 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// Linear sRGB (D65) → CIELAB (L* 0-100), the space colour distances are reported in.
pub fn linear_to_lab(rgb: [f32; 3]) -> [f32; 3] {
    let [r, g, b] = rgb.map(|c| c.max(0.0));
    // sRGB primaries to XYZ, normalised by the D65 white.
    let x = (0.4124 * r + 0.3576 * g + 0.1805 * b) / 0.95047;
    let y = 0.2126 * r + 0.7152 * g + 0.0722 * b;
    let z = (0.0193 * r + 0.1192 * g + 0.9505 * b) / 1.08883;
    let f = |t: f32| {
        if t > 216.0 / 24389.0 {
            t.cbrt()
        } else {
            (24389.0 / 27.0 * t + 16.0) / 116.0
        }
    };
    let (fx, fy, fz) = (f(x), f(y), f(z));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2×2 checker: white at (0, 0) and (1, 1).
    fn checker() -> Texels {
        let img = image::RgbaImage::from_fn(2, 2, |x, y| {
            let v = if (x + y) % 2 == 0 { 255 } else { 0 };
            image::Rgba([v, v, v, 7])
        });
        Texels::from_rgba8(&img)
    }

    /// UVs a file may hold that no texture reaches (±1e30, infinities, NaN) sample a texel of
    /// it under every wrap mode instead of overflowing.
    #[test]
    fn uvs_far_outside_sample_an_edge_or_a_folded_texel() {
        let t = checker();
        for wrap in [Wrap::Repeat, Wrap::ClampToEdge, Wrap::MirroredRepeat] {
            for u in [1e30, -1e30, f32::INFINITY, f32::NEG_INFINITY, f32::NAN] {
                let c = t.sample([u, 0.25], [wrap; 2], ColourSpace::Stored);
                assert!(
                    c.iter().all(|v| (0.0..=1.0).contains(v)),
                    "{wrap:?} {u}: {c:?}"
                );
            }
        }
        // Clamped, a far UV is the edge's texel.
        let edge = t.sample([1e30, 0.25], [Wrap::ClampToEdge; 2], ColourSpace::Stored);
        assert_eq!(
            edge,
            t.sample([1.0, 0.25], [Wrap::ClampToEdge; 2], ColourSpace::Stored)
        );
    }

    #[test]
    fn texel_centres_are_exact_and_repeat_wraps() {
        let t = checker();
        let s = |uv| t.sample(uv, [Wrap::Repeat; 2], ColourSpace::Stored);
        assert_eq!(s([0.25, 0.25]), [1.0; 3]);
        assert_eq!(s([0.75, 0.25]), [0.0; 3]);
        // One tile over: the same texel.
        assert_eq!(s([1.25, -0.75]), [1.0; 3]);
        // Halfway between texel centres (across the wrap seam too): the mean.
        assert_eq!(s([0.5, 0.25]), [0.5; 3]);
        assert_eq!(s([0.0, 0.25]), [0.5; 3]);
    }

    #[test]
    fn clamp_and_mirror_read_the_edge_texel() {
        let t = checker();
        // At the left edge a clamped sampler reads only the edge texel.
        let clamped = t.sample([0.0, 0.25], [Wrap::ClampToEdge; 2], ColourSpace::Stored);
        assert_eq!(clamped, [1.0; 3]);
        // Mirrored, the texel beyond the edge is the edge texel itself.
        let mirrored = t.sample([0.0, 0.25], [Wrap::MirroredRepeat; 2], ColourSpace::Stored);
        assert_eq!(mirrored, [1.0; 3]);
        // Each axis has its own mode: u repeats while v clamps.
        let mixed = [Wrap::Repeat, Wrap::ClampToEdge];
        assert_eq!(t.sample([0.0, 0.0], mixed, ColourSpace::Stored), [0.5; 3]);
    }

    #[test]
    fn linear_light_filters_decoded_texels() {
        let img = image::RgbaImage::from_fn(2, 1, |x, _| {
            image::Rgba(if x == 0 { [0; 4] } else { [255, 128, 255, 255] })
        });
        let t = Texels::from_rgba8(&img);
        let wrap = [Wrap::ClampToEdge; 2];
        let stored = t.sample([0.5, 0.5], wrap, ColourSpace::Stored);
        let linear = t.sample([0.5, 0.5], wrap, ColourSpace::LinearFromSrgb);
        assert_eq!(stored[0], 0.5);
        assert!((linear[0] - 0.5).abs() < 1e-6);
        // Mid-grey code 128 is about 0.216 in linear light: half of it between the two texels.
        let want = srgb_to_linear(128.0 / 255.0) / 2.0;
        assert!((linear[1] - want).abs() < 1e-6, "{linear:?}");
        assert!((stored[1] - 64.0 / 255.0).abs() < 1e-6, "{stored:?}");
        for c in [0.0, 0.002, 0.2, 0.5, 1.0] {
            assert!((linear_to_srgb(srgb_to_linear(c)) - c).abs() < 1e-5, "{c}");
        }
    }

    #[test]
    fn rows_run_top_down() {
        let mut tall = image::RgbaImage::new(1, 2);
        tall.put_pixel(0, 0, image::Rgba([255, 0, 0, 255]));
        tall.put_pixel(0, 1, image::Rgba([0, 0, 255, 255]));
        let t = Texels::from_rgba8(&tall);
        let top = t.sample([0.5, 0.1], [Wrap::ClampToEdge; 2], ColourSpace::Stored);
        assert_eq!(top, [1.0, 0.0, 0.0]);
    }

    #[test]
    fn lab_of_white_grey_and_primaries() {
        let white = linear_to_lab([1.0; 3]);
        assert!((white[0] - 100.0).abs() < 0.05 && white[1].abs() < 0.05 && white[2].abs() < 0.05);
        // Mid grey (sRGB 119/255 ≈ L* 50): neutral, and L* from the CIE formula.
        let grey = linear_to_lab([srgb_to_linear(119.0 / 255.0); 3]);
        assert!((grey[0] - 50.0).abs() < 0.3, "{grey:?}");
        // Published L*a*b* of the sRGB red primary: (53.24, 80.09, 67.20).
        let red = linear_to_lab([1.0, 0.0, 0.0]);
        for (got, want) in red.iter().zip([53.24, 80.09, 67.20]) {
            assert!((got - want).abs() < 0.1, "{red:?}");
        }
    }
}
