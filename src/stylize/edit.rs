//! 2D-to-3D edit propagation (paper §4, Applications): the user paints over one rendered view
//! of the plan, and the edit is carried into the scene's textures through the one field.
//!
//! The run is the main job's with two changes: the style is the edited view (with its own
//! labels, the view's G-buffer classes), and every style step adds the edit term
//! `L_edited = λ_e · Σ_s m_s ‖z_s − e_s‖² / Σ_s m_s` at the edited view (z_s the field's
//! colour at the view's sample s, e_s the edited pixel, m_s 1 where the user changed the
//! pixel), a mean over the changed pixels of the squared RGB distance. Its gradient joins the
//! step's own batch, so each Adam step follows the sum of the terms. A façade whose texels the
//! edit touched shows the edit from every view, because every view reads the same field.
//!
//! The field's MLP is shared and the content term holds structure, not colour, so an edit term
//! alone leaks into every surface (README, "Editing one view"). The keep term holds the rest:
//! `L_kept = λ_k · mean_s ‖z_s − k_s‖²` over the samples of each step's view that lie outside
//! the edit's footprint (the texels under the edited pixels), k_s the colour that bakes back to
//! the original texture there (`KeepTarget`).

use std::collections::HashMap;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::field::{Evaluator, Trainer};
use crate::gpu::Context;
use crate::labels;
use crate::render::gbuffer::{GBuffer, GBufferRenderer};
use crate::render::plan::ViewPlan;
use crate::render::preview::{self, Backdrop, RegionTextures};
use crate::scene::texture::RegionTexture;
use crate::scene::RenderScene;

use super::deferred::{content_colours, view_samples, ViewSamples};
use super::style::Rgb;

/// λ_e by default. On the demo city (README, "Editing one view") 10 did not reach the edited
/// façade in 18 steps; 1000 does, and the keep term ([`DEFAULT_KEEP_WEIGHT`]) holds the rest.
pub const DEFAULT_EDIT_WEIGHT: f32 = 1000.0;

/// λ_k by default: as heavy as the edit term. On the demo city it cut what the edit moved
/// outside its footprint to a fifth (README, "Editing one view"); 0 is the paper's edit.
pub const DEFAULT_KEEP_WEIGHT: f32 = 1000.0;

/// λ_gs, λ_ls and λ_col of an edit by default: off. With the edited view as the style image,
/// these terms spread its colours into every class it lacks (README, "Editing one view"); a
/// whole-view restyle, the paper's use, turns them on.
pub const DEFAULT_EDIT_STYLE_WEIGHT: f32 = 0.0;

/// The longest UV step (in texels) to the next pixel that counts as one pixel's span: a pixel
/// that sees a surface edge-on, or a step across a chart or wrap seam, spans more, which an
/// edit of it does not mean.
const MAX_FOOTPRINT: f32 = 32.0;

/// A pixel counts as edited when a channel differs from the original render by more than this
/// (0-255): above the rounding of a lossless round trip, below any deliberate recolouring.
pub const DEFAULT_THRESHOLD: u8 = 12;

/// What the edit run needs beside the stylize settings.
pub struct Edit {
    /// The plan the edited view is one of; the run trains over its views.
    pub plan: ViewPlan,
    /// The edited view's position in `plan.views`.
    pub view: usize,
    /// The edited view (RGB 0-1 as stored in the PNG, sRGB-encoded like the field's colours).
    pub target: Rgb,
    /// Per pixel: 1 where the edit counts.
    pub mask: Vec<f32>,
    /// λ_e.
    pub weight: f32,
    /// λ_k, the keep term's weight (0: no keep term).
    pub keep_weight: f32,
}

/// What [`prepare`] found: the edit, the view as `stylecity render` draws it (what the user
/// painted over), and the view's classes (the style labels of the edited view).
pub struct Prepared {
    /// The edit, ready for [`super::propagate_edit`].
    pub edit: Edit,
    /// The requested view rendered from the original textures, 8-bit sRGB: what the edited image
    /// is compared against.
    pub original: image::RgbImage,
    /// The view's class id per pixel (8-bit grey, the scene's labels as the G-buffer gives them):
    /// the edited view's style labels.
    pub labels: image::GrayImage,
}

/// How the original view is drawn: as `stylecity render` draws it, so that the pixels the user
/// did not touch compare equal.
#[derive(Clone, Copy, Debug)]
pub struct RenderStyle {
    /// Linear RGB behind the scene.
    pub background: [f32; 3],
    /// Samples per pixel (a square number).
    pub samples: u32,
}

/// 1 where a channel of `edited` differs from `original` by more than `threshold`, else 0.
pub fn changed_mask(
    original: &image::RgbImage,
    edited: &image::RgbImage,
    threshold: u8,
) -> Vec<f32> {
    original
        .pixels()
        .zip(edited.pixels())
        .map(|(a, b)| {
            let d = (0..3).map(|c| a.0[c].abs_diff(b.0[c])).max().unwrap_or(0);
            if d > threshold {
                1.0
            } else {
                0.0
            }
        })
        .collect()
}

/// What the user gives: the plan, the view's index (`view_NNNN.png`), the edited image and how
/// its changes are found.
pub struct Request<'a> {
    /// The view plan the view comes from (the `views.json` that `stylecity render` drew).
    pub plan: ViewPlan,
    /// The view's `index` in the plan, the NNNN of its `view_NNNN.png`.
    pub view: usize,
    /// The user's edited image: the view repainted, at the plan's view size.
    pub edited: &'a image::RgbImage,
    /// A user mask (non-zero first channel counts); without one, the pixels that differ from
    /// the original render by more than `threshold`.
    pub mask: Option<&'a image::GrayImage>,
    /// Without a user mask, how much a channel (0-255) must differ from the original render to
    /// count as edited (see [`DEFAULT_THRESHOLD`]).
    pub threshold: u8,
    /// How the original render is drawn, to match the image the user painted over.
    pub look: RenderStyle,
    /// λ_e.
    pub weight: f32,
    /// λ_k, the keep term's weight (0: none).
    pub keep_weight: f32,
}

/// Renders the requested view of the plan from the original textures of `scene` (with its
/// labels applied, [`crate::labels::scene::SceneLabels::apply`]), checks the edited image
/// against it, and makes the mask.
pub fn prepare(ctx: &Arc<Context>, scene: &RenderScene, request: Request<'_>) -> Result<Prepared> {
    let Request {
        plan,
        view,
        edited,
        mask: user_mask,
        threshold,
        look,
        weight,
        keep_weight,
    } = request;
    for (w, flag) in [(weight, "--edit-weight"), (keep_weight, "--keep-weight")] {
        if !(w.is_finite() && w >= 0.0) {
            return Err(Error::InvalidInput(format!(
                "{flag} must be a finite non-negative number"
            )));
        }
    }
    let Some(v) = plan.views.iter().position(|v| v.index == view) else {
        return Err(Error::InvalidInput(format!(
            "--view {view}: the plan has views 0..{}",
            plan.views.len()
        )));
    };
    let (w, h) = (plan.width, plan.height);
    if edited.dimensions() != (w, h) {
        return Err(Error::InvalidInput(format!(
            "--edited is {}x{}, but the plan's views are {w}x{h}: edit the view_{view:04}.png \
             that `stylecity render` wrote for this plan, keeping its size",
            edited.width(),
            edited.height()
        )));
    }
    let textures = RegionTextures::load(scene)?;
    let mut renderer = GBufferRenderer::new(ctx, scene, w, h, look.samples)?;
    let camera = plan.views[v].camera();
    let g = renderer.render(&camera)?;
    let shaded = preview::shade(&g, &textures, &Backdrop::Colour(look.background));
    let original = preview::to_srgb8(&shaded, w, h);
    let labels =
        image::GrayImage::from_raw(w, h, labels::pixel_labels(&g)).expect("one class per pixel");
    let mask = match user_mask {
        Some(m) if m.dimensions() != (w, h) => {
            return Err(Error::InvalidInput(format!(
                "--mask is {}x{}; it must be the edited view's size, {w}x{h}",
                m.width(),
                m.height()
            )))
        }
        Some(m) => m.pixels().map(|p| (p.0[0] > 0) as u8 as f32).collect(),
        None => changed_mask(&original, edited, threshold),
    };
    let coverage = g.coverage();
    let counted = mask.iter().zip(&coverage).filter(|(&m, &c)| m * c > 0.0);
    if counted.count() == 0 {
        return Err(Error::InvalidInput(format!(
            "--edited differs from the original view {view} on no pixel of the scene (more than \
             {threshold} of 255 in a channel, on geometry): nothing to propagate; lower \
             --threshold or give --mask"
        )));
    }
    Ok(Prepared {
        edit: Edit {
            plan,
            view: v,
            target: Rgb::from_image(edited),
            mask,
            weight,
            keep_weight,
        },
        original,
        labels,
    })
}

/// The edit term at the edited view's samples, made once per run.
pub(super) struct EditTerm {
    pub uv: Vec<[f32; 2]>,
    pub region: Vec<u32>,
    target: Vec<[f32; 3]>,
    /// m_s / Σm: each counted sample's share of the mean.
    share: Vec<f32>,
    weight: f32,
    footprint: Footprint,
    keep_weight: f32,
}

/// The texels under the edited pixels, per region the edit touches: around each edited
/// sample's texel, the square its pixel spans in the texture (the UV step to the next pixel
/// along x and y), so that the texels between two samples count too.
#[derive(Default)]
struct Footprint {
    regions: HashMap<u32, ([u32; 2], Vec<bool>)>,
}

impl Footprint {
    fn texel([w, h]: [u32; 2], uv: [f32; 2]) -> [i64; 2] {
        [
            (uv[0] * w as f32).floor() as i64,
            (uv[1] * h as f32).floor() as i64,
        ]
    }

    /// Marks the texels within `radius` (texels, each way) of folded `uv` in `region` (a `size`
    /// texture).
    fn mark(&mut self, region: u32, size: [u32; 2], uv: [f32; 2], radius: f32) {
        let (_, texels) = (self.regions.entry(region))
            .or_insert_with(|| (size, vec![false; size[0] as usize * size[1] as usize]));
        let [x, y] = Self::texel(size, uv);
        let r = radius.ceil() as i64;
        for ty in (y - r).max(0)..=(y + r).min(size[1] as i64 - 1) {
            for tx in (x - r).max(0)..=(x + r).min(size[0] as i64 - 1) {
                texels[(ty * size[0] as i64 + tx) as usize] = true;
            }
        }
    }

    /// Whether folded `uv` of `region` lies on an edited texel.
    fn covers(&self, region: u32, uv: [f32; 2]) -> bool {
        self.regions.get(&region).is_some_and(|(size, texels)| {
            let [x, y] = Self::texel(*size, uv);
            let inside = (0..size[0] as i64).contains(&x) && (0..size[1] as i64).contains(&y);
            inside && texels[(y * size[0] as i64 + x) as usize]
        })
    }
}

/// The UV step (in texels of `t`, at least 1) from pixel `p`'s sample at folded `uv` of region
/// `r` to the next pixel's along x and y, over those of them on the same region: how many
/// texels the pixel spans.
fn pixel_step(g: &GBuffer, p: usize, r: u32, uv: [f32; 2], t: &RegionTexture) -> f32 {
    let (k, width) = (g.samples as usize, g.width as usize);
    let right = !(p + 1).is_multiple_of(width);
    let next = [(right, p + 1), (true, p + width)];
    (next.into_iter())
        .filter(|&(on, n)| on && n < width * g.height as usize)
        // Each pixel's first sample.
        .filter(|&(_, n)| g.region[n * k] == r)
        .map(|(_, n)| {
            let un = t.fold(g.uv[n * k]);
            f32::max(
                (un[0] - uv[0]).abs() * t.width as f32,
                (un[1] - uv[1]).abs() * t.height as f32,
            )
        })
        // A longer step crosses a chart or a wrap seam: not this pixel's span.
        .filter(|&d| d <= MAX_FOOTPRINT)
        .fold(1.0f32, f32::max)
}

impl EditTerm {
    /// The samples of the edited view the mask counts (at the training renderer's one sample
    /// per pixel), each with its edited colour.
    pub fn new(
        edit: &Edit,
        renderer: &mut GBufferRenderer,
        textures: &[RegionTexture],
    ) -> Result<EditTerm> {
        let g = renderer.render(&edit.plan.views[edit.view].camera())?;
        let s = view_samples(&g, textures);
        let mut term = EditTerm {
            uv: Vec::new(),
            region: Vec::new(),
            target: Vec::new(),
            share: Vec::new(),
            weight: edit.weight,
            footprint: Footprint::default(),
            keep_weight: edit.keep_weight,
        };
        for ((&p, &uv), &r) in s.pixel.iter().zip(&s.uv).zip(&s.region) {
            let m = edit.mask[p as usize];
            if m > 0.0 {
                let t = &textures[r as usize];
                // The pixel spans half a step each way.
                let radius = pixel_step(&g, p as usize, r, uv, t) / 2.0;
                term.footprint.mark(r, [t.width, t.height], uv, radius);
                let p = p as usize * 3;
                term.uv.push(uv);
                term.region.push(r);
                term.target.push([0, 1, 2].map(|c| edit.target.data[p + c]));
                term.share.push(m);
            }
        }
        let total: f32 = term.share.iter().sum();
        if total == 0.0 {
            return Err(Error::InvalidInput(
                "the edit's mask covers none of the edited view's geometry".into(),
            ));
        }
        term.share.iter_mut().for_each(|m| *m /= total);
        // The batch arrays go in fours (the train kernel's vec4 loads); padding carries no
        // gradient.
        let n = term.uv.len().div_ceil(4) * 4;
        term.uv.resize(n, [0.0; 2]);
        term.region.resize(n, term.region[0]);
        term.target.resize(n, [0.0; 3]);
        term.share.resize(n, 0.0);
        Ok(term)
    }

    pub fn len(&self) -> usize {
        self.uv.len()
    }

    /// L_edited and dL/dz at each sample, with z the field's colours at the samples.
    pub fn eval(&self, z: &[[f32; 3]]) -> (f32, Vec<[f32; 3]>) {
        let mut loss = 0.0;
        let grad = z
            .iter()
            .zip(&self.target)
            .zip(&self.share)
            .map(|((z, t), &m)| {
                let d: [f32; 3] = std::array::from_fn(|c| z[c] - t[c]);
                loss += m * d.iter().map(|v| v * v).sum::<f32>();
                d.map(|v| 2.0 * self.weight * m * v)
            })
            .collect();
        (self.weight * loss, grad)
    }

    /// The term under the trainer's current field.
    pub fn at(&self, trainer: &mut Trainer) -> Result<(f32, Vec<[f32; 3]>)> {
        Ok(self.eval(&trainer.forward(&self.uv, &self.region)?))
    }

    /// L_kept at a step's view: `z` the field's colours at its samples `s`, `k` what gives the
    /// kept samples' targets (of the samples it is given, in their order; asked only when the
    /// term is on); adds dL_kept/dz to `grad` (the view's per-sample gradient, in the same
    /// order).
    pub fn keep(
        &self,
        s: &ViewSamples,
        z: &[[f32; 3]],
        k: impl FnOnce(&[usize]) -> Result<Vec<[f32; 3]>>,
        grad: &mut [[f32; 3]],
    ) -> Result<f32> {
        if self.keep_weight == 0.0 {
            return Ok(0.0);
        }
        let kept: Vec<usize> = (0..s.uv.len())
            .filter(|&i| !self.footprint.covers(s.region[i], s.uv[i]))
            .collect();
        if kept.is_empty() {
            return Ok(0.0);
        }
        let k = k(&kept)?;
        assert_eq!(k.len(), kept.len(), "one target a kept sample");
        let n = kept.len() as f32;
        let mut loss = 0.0;
        for (&i, k) in kept.iter().zip(&k) {
            let d: [f32; 3] = std::array::from_fn(|ch| z[i][ch] - k[ch]);
            loss += d.iter().map(|v| v * v).sum::<f32>();
            (0..3).for_each(|ch| grad[i][ch] += 2.0 * self.keep_weight * d[ch] / n);
        }
        Ok(self.keep_weight * loss / n)
    }
}

/// What the keep term holds a sample outside the edit to: the field colour that bakes back to
/// the original texture. A bake adds `d`·(original − distilled field) to the stylized field
/// (`--bake-detail` d, [`crate::bake::source`]), so for the baked texel to be the original the
/// field must stay at `(1 − d)·original + d·distilled` there: the distilled field itself at the
/// default d = 1. (The bake clamps to \[0, 1\] and adds the detail inside charts, so near a
/// chart's edge or a clipped colour it gives the original back only nearly.) Held to the
/// original instead, the field would go on learning the detail that distillation left out, and
/// the bake would add that detail a second time, a change outside the edit (README, "Editing
/// one view").
pub(super) struct KeepTarget {
    /// The distilled field, when the bake adds the original's detail.
    distilled: Option<Evaluator>,
    /// d, the share of the detail the bake adds.
    detail: f32,
}

impl KeepTarget {
    /// The target of a run whose bake adds `detail` of the original's detail measured against
    /// `distilled` (`None`: a bake of the field alone, whose target is the original).
    pub fn new(distilled: Option<Evaluator>, detail: f32) -> KeepTarget {
        KeepTarget { distilled, detail }
    }

    /// The targets of samples `kept` of `s`, in that order.
    pub fn colours(
        &mut self,
        s: &ViewSamples,
        kept: &[usize],
        textures: &[RegionTexture],
    ) -> Result<Vec<[f32; 3]>> {
        let uv: Vec<[f32; 2]> = kept.iter().map(|&i| s.uv[i]).collect();
        let region: Vec<u32> = kept.iter().map(|&i| s.region[i]).collect();
        let original = content_colours(&uv, &region, textures);
        let Some(distilled) = &mut self.distilled else {
            return Ok(original);
        };
        let d = self.detail;
        let field = distilled.eval(&uv, &region)?;
        Ok((original.iter().zip(&field))
            .map(|(o, f)| std::array::from_fn(|c| (1.0 - d) * o[c] + d * f[c]))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn changed_mask_counts_pixels_over_the_threshold() {
        let a = image::RgbImage::from_raw(3, 1, vec![10, 10, 10, 10, 10, 10, 10, 10, 10]).unwrap();
        let b = image::RgbImage::from_raw(3, 1, vec![10, 10, 22, 10, 23, 10, 200, 0, 10]).unwrap();
        assert_eq!(changed_mask(&a, &b, 12), vec![0.0, 1.0, 1.0]);
    }

    #[test]
    fn keep_term_holds_what_the_edit_does_not_cover() {
        // An 8×4 texture of region 0 whose texel (2, 1) was edited with a one-texel footprint,
        // and region 1 untouched.
        let mut footprint = Footprint::default();
        footprint.mark(0, [8, 4], [2.5 / 8.0, 1.5 / 4.0], 1.0);
        let at = |x: f32, y: f32| [x / 8.0, y / 4.0];
        assert!(footprint.covers(0, at(1.5, 0.5)) && footprint.covers(0, at(3.9, 2.9)));
        assert!(!footprint.covers(0, at(4.5, 1.5)) && !footprint.covers(0, at(2.5, 3.5)));
        assert!(!footprint.covers(1, at(2.5, 1.5)));
        let term = EditTerm {
            uv: Vec::new(),
            region: Vec::new(),
            target: Vec::new(),
            share: Vec::new(),
            weight: 1.0,
            footprint,
            keep_weight: 3.0,
        };
        let s = ViewSamples {
            pixel: vec![0, 1, 2, 3],
            uv: vec![at(2.5, 1.5), at(6.5, 0.5), at(2.5, 1.5), at(0.5, 3.5)],
            region: vec![0, 0, 1, 0],
        };
        let c = [
            [0.1, 0.2, 0.3],
            [0.5, 0.5, 0.5],
            [0.9, 0.0, 0.4],
            [0.3, 0.3, 0.8],
        ];
        let z = vec![
            [0.7, 0.7, 0.7],
            [0.4, 0.6, 0.5],
            [0.8, 0.1, 0.4],
            [0.3, 0.5, 0.8],
        ];
        let k = |kept: &[usize]| Ok(kept.iter().map(|&i| c[i]).collect());
        let loss = |z: &[[f32; 3]]| term.keep(&s, z, k, &mut [[0.0; 3]; 4]).unwrap();
        let mut grad = [[0.0; 3]; 4];
        let value = term.keep(&s, &z, k, &mut grad).unwrap();
        // Samples 1, 2 and 3 are kept: sample 2 sits on the same texel as 0, but of region 1.
        let want = 3.0 * ((0.01 + 0.01) + (0.01 + 0.01) + 0.04) / 3.0;
        assert!((value - want).abs() < 1e-5, "{value} against {want}");
        assert_eq!(grad[0], [0.0; 3], "the edited texel is left to the edit");
        for i in 1..4 {
            for ch in 0..3 {
                let h = 1e-3;
                let (mut up, mut down) = (z.clone(), z.clone());
                up[i][ch] += h;
                down[i][ch] -= h;
                let fd = (loss(&up) - loss(&down)) / (2.0 * h);
                assert!(
                    (fd - grad[i][ch]).abs() < 1e-3,
                    "{i} {ch}: {fd} {}",
                    grad[i][ch]
                );
            }
        }
        let off = EditTerm {
            keep_weight: 0.0,
            ..term
        };
        let sampled = |_: &[usize]| -> Result<Vec<[f32; 3]>> {
            panic!("the targets sampled with the term off")
        };
        assert_eq!(off.keep(&s, &z, sampled, &mut grad).unwrap(), 0.0);
    }

    #[test]
    fn edit_gradient_matches_finite_differences() {
        let term = EditTerm {
            uv: vec![[0.0; 2]; 3],
            region: vec![0; 3],
            target: vec![[0.2, 0.9, 0.1], [0.5, 0.5, 0.5], [0.0, 0.0, 1.0]],
            share: vec![0.25, 0.75, 0.0],
            weight: 7.0,
            footprint: Footprint::default(),
            keep_weight: 0.0,
        };
        let z = vec![[0.3, 0.1, 0.4], [0.8, 0.45, 0.2], [0.6, 0.6, 0.6]];
        let (loss, grad) = term.eval(&z);
        let want = 7.0 * (0.25 * (0.01 + 0.64 + 0.09) + 0.75 * (0.09 + 0.0025 + 0.09));
        assert!((loss - want).abs() < 1e-5, "{loss} against {want}");
        for s in 0..3 {
            for c in 0..3 {
                let h = 1e-3;
                let (mut up, mut down) = (z.clone(), z.clone());
                up[s][c] += h;
                down[s][c] -= h;
                let fd = (term.eval(&up).0 - term.eval(&down).0) / (2.0 * h);
                assert!(
                    (fd - grad[s][c]).abs() < 1e-3,
                    "{s} {c}: {fd} {}",
                    grad[s][c]
                );
            }
        }
        // The unmasked sample has no say.
        assert_eq!(grad[2], [0.0; 3]);
    }
}
