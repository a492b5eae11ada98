//! What a bake writes at a surface point. A field holds a texture only as finely as its grid
//! does, so a bake of the field alone is softer than the original however well the style
//! went (README, "Sharpness"). A run that distilled therefore bakes the stylized field plus
//! `weight`·(original − distilled field): the style's change, carried on the original's own
//! fine detail. Where the style changed nothing, that is the original texture itself.

use crate::error::Result;
use crate::field::Evaluator;
use crate::scene::texture::{release, RegionTexture};

/// The original's detail a bake adds back: the texture minus the field distilled from it.
pub struct Detail<'a> {
    /// The field as distillation left it, before any style step.
    pub distilled: Evaluator,
    /// Each region's original texture.
    pub textures: &'a [RegionTexture],
    /// How much of the detail to add: 0 bakes the stylized field alone, 1 all of it.
    pub weight: f32,
}

/// The colours a bake writes: the stylized field's, with the original's detail when a
/// [`Detail`] is given.
pub struct BakeSource<'a> {
    styled: Evaluator,
    detail: Option<Detail<'a>>,
}

impl<'a> BakeSource<'a> {
    /// Bakes `styled`, plus `detail` when there is one.
    pub fn new(styled: Evaluator, detail: Option<Detail<'a>>) -> Self {
        BakeSource { styled, detail }
    }

    /// Regions of the field.
    pub fn regions(&self) -> u32 {
        self.styled.regions()
    }

    /// Stored RGB in `[0, 1]` at each (UV folded by its region's wrap modes, region), with the
    /// detail added where `detail_at` holds (everywhere without it). Distillation learned the
    /// charts only, so off them the texture minus the field is whatever the atlas holds there
    /// (often black): a bake adds no detail on the ring it evaluates around its charts.
    pub fn colours(
        &mut self,
        uv: &[[f32; 2]],
        region: &[u32],
        detail_at: Option<&[bool]>,
    ) -> Result<Vec<[f32; 3]>> {
        let mut rgb = self.styled.eval(uv, region)?;
        let Some(d) = &mut self.detail else {
            return Ok(rgb);
        };
        let base = d.distilled.eval(uv, region)?;
        let points = rgb.iter_mut().zip(base).zip(uv.iter().zip(region));
        for (i, ((c, b), (&p, &r))) in points.enumerate() {
            if detail_at.is_some_and(|at| !at[i]) {
                continue;
            }
            let o = d.textures[r as usize].sample(p);
            for k in 0..3 {
                c[k] = (c[k] + d.weight * (o[k] - b[k])).clamp(0.0, 1.0);
            }
        }
        // One call reads the textures of one bake (or of every seam): their pages go again so
        // that a pass over a large scene keeps only what it is reading.
        release(d.textures, region.iter().map(|&r| r as usize));
        Ok(rgb)
    }
}
