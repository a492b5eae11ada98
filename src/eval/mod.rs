//! Figures that say how a restyle did, from before/after renders of the same views (paper §4):
//! - **eSSIM**: SSIM (Wang et al. 2004: 11×11 Gaussian window, σ = 1.5, C1 = 0.01², C2 = 0.03²)
//!   of the two images' edge maps. The paper takes HED edges; here the edge map is the Sobel
//!   gradient magnitude of the luma, scaled so that a unit step is 1. 1 means the structure is
//!   kept exactly.
//! - **perceptual**: the mean squared difference of VGG-19 relu4_2 features (the content term at
//!   weight 1), 0 for identical images.
//! - **style distance**: the mean/std style term at weight 1 (relu2_1, relu3_1, relu4_1) of the
//!   before and of the after image against the style image, so that the two can be compared.
//! - **edge energy**: the mean squared Sobel magnitude; the ratio after/before says whether the
//!   restyle kept the befores' sharpness (1) or blurred them (< 1). It also falls with contrast:
//!   a view darkened evenly to half keeps a quarter of it, every edge as sharp as before.
//! - **relative edge energy**: the same of the log luma's Sobel map, whose edges are each
//!   step's ratio (Weber contrast) rather than its difference, so that an even darkening of mid
//!   and bright content leaves its ratio after/before near 1, while a blur lowers it, and so
//!   does a contrast squeezed towards the mean (a grey veil over the view).
//! - **per-class colour** ([`ClassColours`], with the views' and the style's labels): for each
//!   class that the views and the style image both have (sky aside: the renders' sky is a
//!   backdrop, not texture), the CIELAB distance (ΔE*ab, CIE 1976) of the befores' and of the
//!   afters' mean colour to the style's mean colour of that class, over all pairs' pixels of it.
//!   `moved` = 1 − after/before is the share of the before-distance the restyle closed.
//!
//! The images are compared whole: a render's sky counts like the scene.
//! - **lod_delta** ([`lod`]): the colour jump between adjacent levels of detail of a 3D Tiles set.

pub mod lod;

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::Context;
use crate::labels::Class;
use crate::loss::{ContentTargets, LossConfig, PerceptualLoss, StyleTargets};
use crate::render::sampler::{linear_to_lab, srgb_to_linear};
use crate::stylize::style::Rgb;
use crate::vgg::weights::VggWeights;

/// The figures of one before/after pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairFigures {
    /// SSIM of the two Sobel edge maps: 1 when the structure is kept exactly.
    pub essim: f64,
    /// Mean squared relu4_2 feature difference of after against before (content term at weight
    /// 1); 0 for identical images.
    pub perceptual: f64,
    /// Mean/std style distance of the before image to the style image (style term at weight 1).
    pub style_before: f64,
    /// Mean/std style distance of the after image to the style image; below `style_before` when
    /// the restyle moved towards the style.
    pub style_after: f64,
    /// Mean squared Sobel magnitude of the before image.
    pub edge_energy_before: f64,
    /// Mean squared Sobel magnitude of the after image.
    pub edge_energy_after: f64,
    /// Mean squared Sobel magnitude of the before image's log luma ([`log_luma`]).
    pub relative_edge_energy_before: f64,
    /// Mean squared Sobel magnitude of the after image's log luma.
    pub relative_edge_energy_after: f64,
}

/// The figures of a set of pairs: means over the pairs, and the ratio of the summed edge energies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    /// Before/after pairs summarised (at least one).
    pub pairs: usize,
    /// Mean eSSIM over the pairs.
    pub essim: f64,
    /// Lowest eSSIM of any pair: the view whose structure suffered most.
    pub essim_min: f64,
    /// Mean perceptual distance over the pairs.
    pub perceptual: f64,
    /// Mean style distance of the befores.
    pub style_before: f64,
    /// Mean style distance of the afters.
    pub style_after: f64,
    /// Summed after edge energy over summed before edge energy: 1 keeps the sharpness, below 1
    /// blurs or lowers the contrast (1 when both are flat).
    pub edge_energy_ratio: f64,
    /// The same ratio of the relative edge energies: near 1 under an even darkening of mid and
    /// bright content, below 1 under a blur or a veil that squeezes the contrast.
    pub relative_edge_energy_ratio: f64,
}

impl Summary {
    /// Summarises `pairs`; an empty set is an input error.
    pub fn of(pairs: &[PairFigures]) -> Result<Summary> {
        if pairs.is_empty() {
            return Err(Error::InvalidInput(
                "no before/after pairs to evaluate".into(),
            ));
        }
        let mean =
            |f: fn(&PairFigures) -> f64| pairs.iter().map(f).sum::<f64>() / pairs.len() as f64;
        let energy = |f: fn(&PairFigures) -> f64| pairs.iter().map(f).sum::<f64>();
        Ok(Summary {
            pairs: pairs.len(),
            essim: mean(|p| p.essim),
            essim_min: pairs.iter().map(|p| p.essim).fold(f64::INFINITY, f64::min),
            perceptual: mean(|p| p.perceptual),
            style_before: mean(|p| p.style_before),
            style_after: mean(|p| p.style_after),
            edge_energy_ratio: energy_ratio(
                energy(|p| p.edge_energy_before),
                energy(|p| p.edge_energy_after),
            ),
            relative_edge_energy_ratio: energy_ratio(
                energy(|p| p.relative_edge_energy_before),
                energy(|p| p.relative_edge_energy_after),
            ),
        })
    }
}

/// The VGG-19 figures need one loss network per image size; the style image's statistics are
/// taken once.
pub struct Evaluator<'w> {
    ctx: Arc<Context>,
    weights: &'w VggWeights,
    style: Rgb,
    /// Per image size: its loss and the style targets.
    losses: Vec<((u32, u32), PerceptualLoss, StyleTargets)>,
}

impl<'w> Evaluator<'w> {
    /// An evaluator against `style` (sRGB-encoded 0-1, interleaved RGB); networks are made
    /// lazily, one per image size met.
    pub fn new(ctx: &Arc<Context>, weights: &'w VggWeights, style: Rgb) -> Evaluator<'w> {
        Evaluator {
            ctx: ctx.clone(),
            weights,
            style,
            losses: Vec::new(),
        }
    }

    /// The figures of one view rendered before and after the restyle (the two must be the same
    /// size; sRGB-encoded 0-1 values).
    pub fn pair(&mut self, before: &Rgb, after: &Rgb) -> Result<PairFigures> {
        let size = (before.width, before.height);
        if size != (after.width, after.height) {
            return Err(Error::InvalidInput(format!(
                "a before image of {}x{} and an after image of {}x{}: a pair must be one view",
                size.0, size.1, after.width, after.height
            )));
        }
        // Each image's luma once, for both edge maps.
        let (w, h) = (size.0 as usize, size.1 as usize);
        let (luma_before, luma_after) = (luma(before), luma(after));
        let (edges_before, edges_after) =
            (sobel_of(&luma_before, w, h), sobel_of(&luma_after, w, h));
        let relative = |y: &[f32]| edge_energy(&sobel_of(&log_luma(y), w, h));
        let at = match self.losses.iter().position(|(s, ..)| *s == size) {
            Some(at) => at,
            None => {
                // The style distance is the VGG style term alone: the colours have their own
                // figures (per class ΔE*ab).
                let cfg = LossConfig {
                    content_weight: 1.0,
                    style_weight: 1.0,
                    colour_weight: 0.0,
                    ..LossConfig::default()
                };
                let mut loss = PerceptualLoss::new(&self.ctx, self.weights, size.0, size.1, cfg)?;
                let s = &self.style;
                let targets = loss.style_targets(&s.data, s.width, s.height, None)?;
                self.losses.push((size, loss, targets));
                self.losses.len() - 1
            }
        };
        let (_, loss, style) = &mut self.losses[at];
        let content: ContentTargets = loss.content_targets(&before.data)?;
        // The loss's gradient is computed and not used: one loss path serves training and this.
        let of_after = loss.eval(&after.data, None, None, &content, style)?;
        let of_before = loss.eval(&before.data, None, None, &content, style)?;
        Ok(PairFigures {
            essim: ssim(
                &edges_before,
                &edges_after,
                size.0 as usize,
                size.1 as usize,
            ),
            perceptual: of_after.content as f64,
            style_before: of_before.style as f64,
            style_after: of_after.style as f64,
            edge_energy_before: edge_energy(&edges_before),
            edge_energy_after: edge_energy(&edges_after),
            relative_edge_energy_before: relative(&luma_before),
            relative_edge_energy_after: relative(&luma_after),
        })
    }
}

/// After over before of two edge energies. Flat befores have no edges to keep and no ratio: 1
/// when the afters are flat too, else 0.
pub fn energy_ratio(before: f64, after: f64) -> f64 {
    match before {
        0.0 => (after == 0.0) as u8 as f64,
        b => after / b,
    }
}

/// The least pixels of a class, in the views and in the style image, for its colour to count.
pub const MIN_CLASS_PIXELS: u64 = 64;

/// Summed CIELAB colours of each class over a set of labelled images.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ClassColours {
    /// Pixels seen of each class, indexed by class id.
    pub count: [u64; 9],
    /// Sum of those pixels' CIELAB (L*, a*, b*) colours, indexed by class id.
    pub sum: [[f64; 3]; 9],
}

impl ClassColours {
    /// Adds an sRGB-encoded image (values 0-1) with one class id per pixel; ids that are no
    /// class are skipped.
    pub fn add(&mut self, img: &Rgb, labels: &[u8]) -> Result<()> {
        let pixels = img.width as usize * img.height as usize;
        if labels.len() != pixels {
            return Err(Error::InvalidInput(format!(
                "{} labels for an image of {}x{}: give one class id per pixel",
                labels.len(),
                img.width,
                img.height
            )));
        }
        for (rgb, &id) in img.data.chunks_exact(3).zip(labels) {
            if let Some(class) = Class::from_id(id) {
                let lab = lab_of_stored([rgb[0], rgb[1], rgb[2]]);
                let k = class as usize;
                self.count[k] += 1;
                (0..3).for_each(|c| self.sum[k][c] += lab[c]);
            }
        }
        Ok(())
    }

    /// The class's mean CIELAB colour, if it has at least [`MIN_CLASS_PIXELS`] pixels.
    pub fn mean(&self, class: Class) -> Option<[f64; 3]> {
        let (n, sum) = (self.count[class as usize], self.sum[class as usize]);
        (n >= MIN_CLASS_PIXELS).then(|| sum.map(|v| v / n as f64))
    }
}

/// One class's CIELAB distances to the style's colour of that class.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClassDistance {
    /// The class measured.
    pub class: Class,
    /// ΔE*ab from the befores' mean colour of the class to the style's.
    pub before: f64,
    /// ΔE*ab from the afters' mean colour of the class to the style's.
    pub after: f64,
}

impl ClassDistance {
    /// The share of the before-distance that the after closed (1: reached the style's colour).
    pub fn moved(&self) -> f64 {
        1.0 - self.after / self.before.max(1e-9)
    }
}

/// The classes (sky aside) that the befores, the afters and the style all have, with their
/// distances to the style's colours.
pub fn class_distances(
    before: &ClassColours,
    after: &ClassColours,
    style: &ClassColours,
) -> Vec<ClassDistance> {
    let delta =
        |a: [f64; 3], b: [f64; 3]| (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>().sqrt();
    Class::ALL
        .into_iter()
        .filter(|&c| c != Class::Sky)
        .filter_map(|class| {
            let (b, a, s) = (before.mean(class)?, after.mean(class)?, style.mean(class)?);
            Some(ClassDistance {
                class,
                before: delta(b, s),
                after: delta(a, s),
            })
        })
        .collect()
}

/// CIELAB of a stored (sRGB-encoded, 0-1) colour.
fn lab_of_stored(rgb: [f32; 3]) -> [f64; 3] {
    linear_to_lab(rgb.map(|v| srgb_to_linear(v.clamp(0.0, 1.0)))).map(f64::from)
}

/// The luma of each pixel: Rec. 601 weights on the stored (sRGB-encoded) values.
pub fn luma(img: &Rgb) -> Vec<f32> {
    (img.data.chunks_exact(3))
        .map(|c| 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2])
        .collect()
}

/// What [`log_luma`] adds before the logarithm: 5 of the 8-bit steps, so that a step's ratio
/// counts where the luma is well above the quantisation (one step up from black reads
/// ln(1 + 0.0039/0.02) ≈ 0.18, not infinity) and darkening by half keeps about 0.9 of the
/// relative edge energy at mid-grey.
pub const LOG_LUMA_EPS: f32 = 0.02;

/// ln(luma + [`LOG_LUMA_EPS`]) of each pixel's [`luma`]: its Sobel map holds the ratios across
/// edges.
pub fn log_luma(luma: &[f32]) -> Vec<f32> {
    luma.iter().map(|y| (y + LOG_LUMA_EPS).ln()).collect()
}

/// The Sobel gradient magnitude of a `w`×`h` single-channel image (row-major), borders clamped,
/// scaled so that a unit step edge gives 1.
pub fn sobel_of(luma: &[f32], w: usize, h: usize) -> Vec<f32> {
    let at = |x: isize, y: isize| {
        let x = x.clamp(0, w as isize - 1) as usize;
        let y = y.clamp(0, h as isize - 1) as usize;
        luma[y * w + x]
    };
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h as isize {
        for x in 0..w as isize {
            let gx = (at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x - 1, y) + at(x - 1, y + 1));
            let gy = (at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x, y - 1) + at(x + 1, y - 1));
            // A unit step gives |g| = 4 across it.
            out.push((gx * gx + gy * gy).sqrt() / 4.0);
        }
    }
    out
}

/// Mean squared value of an edge map.
pub fn edge_energy(edges: &[f32]) -> f64 {
    edges.iter().map(|&e| (e as f64).powi(2)).sum::<f64>() / edges.len().max(1) as f64
}

/// Mean SSIM of two single-channel images of `w`×`h` with a dynamic range of 1: local
/// statistics under an 11×11 Gaussian window (σ = 1.5, renormalised where it leaves the image).
pub fn ssim(a: &[f32], b: &[f32], w: usize, h: usize) -> f64 {
    const RADIUS: isize = 5;
    const SIGMA: f64 = 1.5;
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let kernel: Vec<f64> = (-RADIUS..=RADIUS)
        .map(|i| (-(i * i) as f64 / (2.0 * SIGMA * SIGMA)).exp())
        .collect();
    // One axis of the separable window: along x with (step 1, length w), along y with (w, h).
    let pass = |src: &[f64], step: usize, len: usize| -> Vec<f64> {
        (0..w * h)
            .map(|i| {
                let at = (i / step) % len;
                let (mut sum, mut norm) = (0.0, 0.0);
                for (k, &g) in kernel.iter().enumerate() {
                    let t = at as isize + k as isize - RADIUS;
                    if (0..len as isize).contains(&t) {
                        sum += g * src[i - at * step + t as usize * step];
                        norm += g;
                    }
                }
                sum / norm
            })
            .collect()
    };
    let blur = |f: &dyn Fn(usize) -> f64| -> Vec<f64> {
        let values: Vec<f64> = (0..w * h).map(f).collect();
        pass(&pass(&values, 1, w), w, h)
    };
    let (fa, fb) = (|i: usize| a[i] as f64, |i: usize| b[i] as f64);
    let (ma, mb) = (blur(&fa), blur(&fb));
    let aa = blur(&|i| fa(i) * fa(i));
    let bb = blur(&|i| fb(i) * fb(i));
    let ab = blur(&|i| fa(i) * fb(i));
    let sum: f64 = (0..w * h)
        .map(|i| {
            let (va, vb) = (aa[i] - ma[i] * ma[i], bb[i] - mb[i] * mb[i]);
            let cov = ab[i] - ma[i] * mb[i];
            ((2.0 * ma[i] * mb[i] + c1) * (2.0 * cov + c2))
                / ((ma[i] * ma[i] + mb[i] * mb[i] + c1) * (va + vb + c2))
        })
        .sum();
    sum / (w * h).max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grey(w: u32, h: u32, f: impl Fn(u32, u32) -> f32) -> Rgb {
        let data = (0..w * h).flat_map(|i| [f(i % w, i / w); 3]).collect();
        Rgb {
            width: w,
            height: h,
            data,
        }
    }

    /// The Sobel map of an image's luma, as [`Evaluator::pair`] takes it.
    fn sobel(img: &Rgb) -> Vec<f32> {
        sobel_of(&luma(img), img.width as usize, img.height as usize)
    }

    #[test]
    fn sobel_of_a_unit_step_is_one_across_it() {
        let step = grey(9, 5, |x, _| (x >= 4) as u8 as f32);
        let edges = sobel(&step);
        for y in 0..5 {
            let row = &edges[y * 9..][..9];
            let want = [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
            for (x, (&e, &w)) in row.iter().zip(&want).enumerate() {
                assert!((e - w).abs() < 1e-6, "edge at ({x}, {y}) is {e}, want {w}");
            }
        }
    }

    #[test]
    fn ssim_is_one_for_identical_images_and_falls_with_noise() {
        let a = sobel(&grey(23, 17, |x, y| ((x * 7 + y * 3) % 5) as f32 / 4.0));
        assert_eq!(ssim(&a, &a, 23, 17), 1.0);
        let b: Vec<f32> = a
            .iter()
            .enumerate()
            .map(|(i, v)| v + (i % 3) as f32 * 0.2)
            .collect();
        let s = ssim(&a, &b, 23, 17);
        assert!(s > 0.0 && s < 0.95, "ssim of a perturbed edge map is {s}");
    }

    #[test]
    fn class_distances_say_how_far_each_class_moved() {
        let img = |rgb: [f32; 3]| Rgb {
            width: 10,
            height: 10,
            data: (0..100).flat_map(|_| rgb).collect(),
        };
        // Left half building (1), right half road (3); a 10x10 image has 50 of each.
        let labels: Vec<u8> = (0..100).map(|i| if i % 10 < 5 { 1 } else { 3 }).collect();
        let twice = |rgb| {
            let mut c = ClassColours::default();
            c.add(&img(rgb), &labels).unwrap();
            c.add(&img(rgb), &labels).unwrap();
            c
        };
        let (before, after, style) = (twice([0.2; 3]), twice([0.5; 3]), twice([0.6; 3]));
        let d = class_distances(&before, &after, &style);
        let classes: Vec<Class> = d.iter().map(|d| d.class).collect();
        assert_eq!(classes, [Class::Building, Class::Road]);
        let l = |v: f32| lab_of_stored([v; 3])[0];
        // Greys differ in L* alone (to the rounding of the sRGB matrix).
        assert!((d[0].before - (l(0.6) - l(0.2))).abs() < 0.05, "{:?}", d[0]);
        assert!(d[0].moved() > 0.5 && d[0].moved() < 1.0, "{:?}", d[0]);
        // One image's 50 pixels are too few for a class to count.
        let mut once = ClassColours::default();
        once.add(&img([0.2; 3]), &labels).unwrap();
        assert!(class_distances(&once, &after, &style).is_empty());
        assert!(once.add(&img([0.2; 3]), &labels[1..]).is_err());
    }

    #[test]
    fn summary_ratio_is_of_summed_energies() {
        let pair = |before, after| PairFigures {
            essim: 0.5,
            perceptual: 1.0,
            style_before: 2.0,
            style_after: 1.0,
            edge_energy_before: before,
            edge_energy_after: after,
            relative_edge_energy_before: 2.0 * after,
            relative_edge_energy_after: before,
        };
        let s = Summary::of(&[pair(1.0, 0.5), pair(3.0, 3.0)]).unwrap();
        assert_eq!((s.pairs, s.edge_energy_ratio, s.essim_min), (2, 0.875, 0.5));
        assert_eq!(s.relative_edge_energy_ratio, 4.0 / 7.0);
        // Flat before and after: nothing was lost.
        let flat = Summary::of(&[pair(0.0, 0.0)]).unwrap();
        assert_eq!(
            (flat.edge_energy_ratio, flat.relative_edge_energy_ratio),
            (1.0, 1.0)
        );
        assert!(Summary::of(&[]).is_err());
    }

    /// Halving a view's luma quarters its edge energy and leaves nearly all of the relative
    /// one; a blur lowers both.
    #[test]
    fn darkening_lowers_the_edge_energy_but_not_the_relative_one() {
        let (w, h) = (32u32, 24u32);
        let pattern = |x: u32, y: u32| 0.3 + 0.3 * ((x / 3 + y / 2) % 3) as f32;
        let view = grey(w, h, pattern);
        let darker = grey(w, h, |x, y| 0.5 * pattern(x, y));
        let blurred = grey(w, h, |x, y| {
            let near = |d: u32, n: u32| d.saturating_sub(1)..(d + 2).min(n);
            let cells: Vec<f32> = (near(y, h))
                .flat_map(|y| near(x, w).map(move |x| pattern(x, y)))
                .collect();
            cells.iter().sum::<f32>() / cells.len() as f32
        });
        let energy = |img: &Rgb| edge_energy(&sobel(img));
        let relative =
            |img: &Rgb| edge_energy(&sobel_of(&log_luma(&luma(img)), w as usize, h as usize));
        let darkened = energy(&darker) / energy(&view);
        assert!((darkened - 0.25).abs() < 1e-4, "{darkened}");
        let kept = relative(&darker) / relative(&view);
        assert!((0.85..1.0).contains(&kept), "{kept}");
        for (what, ratio) in [
            ("edge", energy(&blurred) / energy(&view)),
            ("relative edge", relative(&blurred) / relative(&view)),
        ] {
            assert!(ratio < 0.8, "a blur keeps {ratio} of the {what} energy");
        }
    }
}
