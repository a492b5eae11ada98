//! Before/after previews of a finished run.

use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::labels;
use crate::render::gbuffer::{GBufferRenderer, BACKGROUND};
use crate::render::plan::ViewPlan;
use crate::render::preview::{self, Backdrop, RegionTextures};
use crate::render::sampler::Texels;
use crate::scene::texture::RegionTexture;
use crate::sky::Panorama;

use super::{OutDir, StylizeConfig};

/// Before/after renders of a few planned views of the middle level with their class ids
/// (`labels_NN.png`, 8-bit grey), and a contact sheet with the befores on top and the afters
/// below. They are shaded as `stylecity render` shades a view (filtered in linear light), so
/// that the two show the same view alike.
pub(super) fn previews(
    cfg: &StylizeConfig,
    sky: &Panorama,
    views: &ViewPlan,
    renderer: &mut GBufferRenderer,
    textures: &[RegionTexture],
    baked: &dyn Fn(usize) -> PathBuf,
    dirs: &OutDir,
) -> Result<()> {
    let dir = dirs.previews();
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    // The middle level: zoomed in enough to show texture detail, wide enough to show context.
    let middle = (cfg.levels / 2) as usize;
    let pool: Vec<&crate::render::plan::View> =
        views.views.iter().filter(|v| v.level == middle).collect();
    let n = pool.len();
    let count = (cfg.previews as usize).min(n);
    let chosen: Vec<_> = (0..count).map(|i| pool[i * n / count]).collect();
    let gbuffers = chosen
        .iter()
        .map(|view| renderer.render(&view.camera()))
        .collect::<Result<Vec<_>>>()?;
    // Only the textures the previews see are decoded, whole; the others are never sampled and
    // stand in as one texel, so that a large scene's textures are not all in memory at once.
    let mut seen = vec![false; textures.len()];
    for g in &gbuffers {
        for &r in g.region.iter().filter(|&&r| r != BACKGROUND) {
            seen[r as usize] = true;
        }
    }
    let unseen = || Texels {
        width: 1,
        height: 1,
        rgb: vec![[0.0; 3]],
    };
    let mut before = Vec::with_capacity(textures.len());
    let mut after = Vec::with_capacity(textures.len());
    for (r, t) in textures.iter().enumerate() {
        if seen[r] {
            before.push(t.decode());
            after.push(Texels::from_rgba8(&super::read_baked(&baked(r))?));
        } else {
            before.push(unseen());
            after.push(unseen());
        }
    }
    let wraps: Vec<_> = textures.iter().map(|t| t.wrap).collect();
    let before_textures = RegionTextures::new(before, wraps.clone())?;
    let after_textures = RegionTextures::new(after, wraps)?;
    let mut sheet = Vec::new();
    let mut afters = Vec::new();
    for (i, (g, view)) in gbuffers.iter().zip(&chosen).enumerate() {
        let backdrop = Backdrop::Sky(sky, view.camera());
        let shade = |t: &RegionTextures| {
            preview::to_srgb8(&preview::shade(g, t, &backdrop), g.width, g.height)
        };
        let (before, after) = (shade(&before_textures), shade(&after_textures));
        preview::write_png(&before, &dir.join(format!("before_{i:02}.png")))?;
        preview::write_png(&after, &dir.join(format!("after_{i:02}.png")))?;
        let ids = image::GrayImage::from_raw(g.width, g.height, labels::pixel_labels(g))
            .expect("one class per pixel");
        let path = dir.join(format!("labels_{i:02}.png"));
        ids.save(&path)
            .map_err(|e| Error::format(&path, e.to_string()))?;
        sheet.push(before);
        afters.push(after);
    }
    if sheet.is_empty() {
        return Ok(());
    }
    sheet.extend(afters);
    preview::write_grid(&sheet, count as u32, &dir.join("contact_sheet.png"))
}
