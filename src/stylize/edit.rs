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

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::field::Trainer;
use crate::gpu::Context;
use crate::labels;
use crate::render::gbuffer::GBufferRenderer;
use crate::render::plan::ViewPlan;
use crate::render::preview::{self, Backdrop, RegionTextures};
use crate::scene::texture::RegionTexture;
use crate::scene::RenderScene;

use super::deferred::view_samples;
use super::style::Rgb;

/// λ_e by default: of 10 and 1000, measured on the test scene (README, "Editing one view"),
/// the one whose edit moved the rest of the scene least against the edited façade (the shared
/// MLP carries a heavier edit term into every surface).
pub const DEFAULT_EDIT_WEIGHT: f32 = 10.0;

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
    } = request;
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
        };
        for ((&p, &uv), &r) in s.pixel.iter().zip(&s.uv).zip(&s.region) {
            let m = edit.mask[p as usize];
            if m > 0.0 {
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
    fn edit_gradient_matches_finite_differences() {
        let term = EditTerm {
            uv: vec![[0.0; 2]; 3],
            region: vec![0; 3],
            target: vec![[0.2, 0.9, 0.1], [0.5, 0.5, 0.5], [0.0, 0.0, 1.0]],
            share: vec![0.25, 0.75, 0.0],
            weight: 7.0,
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
