//! Before/after previews of a finished run.

use std::path::PathBuf;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::Context;
use crate::labels;
use crate::render::gbuffer::{GBufferRenderer, BACKGROUND};
use crate::render::plan::{View, ViewPlan};
use crate::render::preview::{self, Backdrop, TextureSampler};
use crate::render::sampler::ColourSpace;
use crate::scene::texture::RegionTexture;
use crate::scene::RenderScene;
use crate::sky::Panorama;

use super::{OutDir, StylizeConfig};

/// Views of a level scored for coverage: an even sample of them, so that scoring stays a few
/// cheap G-buffer renders per level however many views the plan has.
const CANDIDATES: usize = 12;

/// What the previews show.
pub(super) struct Inputs<'a> {
    pub cfg: &'a StylizeConfig,
    pub sky: &'a Panorama,
    pub views: &'a ViewPlan,
    pub textures: &'a [RegionTexture],
    /// Where region r's baked texture is.
    pub baked: &'a dyn Fn(usize) -> PathBuf,
}

/// Before/after renders (`cfg.preview_size`²) of `cfg.previews` planned views with their class
/// ids (`labels_NN.png`, 8-bit grey), and a contact sheet with the befores on top and the
/// afters below, each labelled. The views are spread from the widest level to the closest, at
/// each level the ones that show the most scene and the least sky (scored on `scorer`, the
/// training-size renderer). They are shaded as `stylecity render` shades a view (filtered in
/// linear light), so that the two show the same view alike.
pub(super) fn previews(
    ctx: &Arc<Context>,
    scene: &RenderScene,
    inputs: &Inputs<'_>,
    scorer: &mut GBufferRenderer,
    dirs: &OutDir,
) -> Result<()> {
    let cfg = inputs.cfg;
    let dir = dirs.previews();
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let chosen = choose(
        inputs.views,
        cfg.levels as usize,
        cfg.previews as usize,
        scorer,
    )?;
    if chosen.is_empty() {
        return Ok(());
    }
    let size = cfg.preview_size;
    let mut renderer = GBufferRenderer::new(ctx, scene, size, size, 1)?;
    renderer.set_memory_budget(cfg.gpu_budget);
    let gbuffers = chosen
        .iter()
        .map(|view| renderer.render(&view.camera()))
        .collect::<Result<Vec<_>>>()?;
    // The originals are sampled from their memory-mapped caches, and the baked textures the
    // previews see are cached the same way, one at a time; each view's pages are released
    // after it, so that a large scene's textures are never all in memory.
    let mut seen = vec![false; inputs.textures.len()];
    for g in &gbuffers {
        for &r in g.region.iter().filter(|&&r| r != BACKGROUND) {
            seen[r as usize] = true;
        }
    }
    let cache = dirs.textures();
    let mut baked = Vec::with_capacity(inputs.textures.len());
    for (r, t) in inputs.textures.iter().enumerate() {
        baked.push(if seen[r] {
            let img = super::read_baked(&(inputs.baked)(r))?;
            let path = cache.join(format!("baked_{r}.tex"));
            Some(RegionTexture::new(&img, t.wrap, &[], &path)?)
        } else {
            None
        });
    }
    let before_textures = Mapped(inputs.textures.iter().map(Some).collect());
    let after_textures = Mapped(baked.iter().map(Option::as_ref).collect());
    let mut sheet = Vec::new();
    let mut afters = Vec::new();
    for (i, (g, view)) in gbuffers.iter().zip(&chosen).enumerate() {
        let backdrop = Backdrop::Sky(inputs.sky, view.camera());
        let shade = |t: &Mapped| {
            let img = preview::to_srgb8(&preview::shade(g, t, &backdrop), g.width, g.height);
            t.release();
            img
        };
        let (mut before, mut after) = (shade(&before_textures), shade(&after_textures));
        preview::write_png(&before, &dir.join(format!("before_{i:02}.png")))?;
        preview::write_png(&after, &dir.join(format!("after_{i:02}.png")))?;
        let ids = image::GrayImage::from_raw(g.width, g.height, labels::pixel_labels(g))
            .expect("one class per pixel");
        let path = dir.join(format!("labels_{i:02}.png"));
        ids.save(&path)
            .map_err(|e| Error::format(&path, e.to_string()))?;
        stamp(&mut before, &format!("BEFORE L{}", view.level));
        stamp(&mut after, &format!("AFTER L{}", view.level));
        sheet.push(before);
        afters.push(after);
    }
    let count = sheet.len() as u32;
    sheet.extend(afters);
    preview::write_grid(&sheet, count, &dir.join("contact_sheet.png"))
}

/// Region textures read from their memory-mapped caches, filtered in linear light as
/// [`preview::RegionTextures`] filters decoded ones; `None` for a region no preview sees.
struct Mapped<'a>(Vec<Option<&'a RegionTexture>>);

impl Mapped<'_> {
    /// Drops the pages a view read ([`RegionTexture::release`]).
    fn release(&self) {
        self.0.iter().flatten().for_each(|t| t.release());
    }
}

impl TextureSampler for Mapped<'_> {
    fn sample(&self, region: u32, uv: [f32; 2]) -> [f32; 3] {
        match self.0.get(region as usize) {
            Some(Some(t)) => t.sample_in(uv, ColourSpace::LinearFromSrgb),
            _ => [0.0; 3],
        }
    }
}

/// `count` views spread over the levels, both ends included; at each level the ones with the
/// most covered pixels among [`CANDIDATES`] of its views, in plan order on a tie.
fn choose<'v>(
    plan: &'v ViewPlan,
    levels: usize,
    count: usize,
    scorer: &mut GBufferRenderer,
) -> Result<Vec<&'v View>> {
    let mut wanted = vec![0usize; levels.max(1)];
    for j in 0..count {
        let level = if count == 1 || levels <= 1 {
            (levels.max(1) - 1) / 2
        } else {
            (j as f64 * (levels - 1) as f64 / (count - 1) as f64).round() as usize
        };
        wanted[level] += 1;
    }
    let mut chosen = Vec::with_capacity(count);
    for (level, &k) in wanted.iter().enumerate() {
        if k == 0 {
            continue;
        }
        let pool: Vec<&View> = plan.views.iter().filter(|v| v.level == level).collect();
        let n = pool.len().min(CANDIDATES);
        let mut scored = Vec::with_capacity(n);
        for i in 0..n {
            let view = pool[i * pool.len() / n];
            let g = scorer.render(&view.camera())?;
            let cov = g.coverage();
            let covered = cov.iter().sum::<f32>() / cov.len().max(1) as f32;
            scored.push((covered, view));
        }
        // Stable, so that equal coverage keeps the plan's order.
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        chosen.extend(scored.into_iter().take(k).map(|(_, v)| v));
    }
    Ok(chosen)
}

/// 5×7 glyphs of the letters the labels use, a row per byte, the high bit of five on the left.
const GLYPHS: &[(char, [u8; 7])] = &[
    ('A', [0x0e, 0x11, 0x11, 0x1f, 0x11, 0x11, 0x11]),
    ('B', [0x1e, 0x11, 0x11, 0x1e, 0x11, 0x11, 0x1e]),
    ('E', [0x1f, 0x10, 0x10, 0x1e, 0x10, 0x10, 0x1f]),
    ('F', [0x1f, 0x10, 0x10, 0x1e, 0x10, 0x10, 0x10]),
    ('L', [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1f]),
    ('O', [0x0e, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0e]),
    ('R', [0x1e, 0x11, 0x11, 0x1e, 0x14, 0x12, 0x11]),
    ('T', [0x1f, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04]),
    ('0', [0x0e, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0e]),
    ('1', [0x04, 0x0c, 0x04, 0x04, 0x04, 0x04, 0x0e]),
    ('2', [0x0e, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1f]),
    ('3', [0x1e, 0x01, 0x01, 0x0e, 0x01, 0x01, 0x1e]),
    ('4', [0x02, 0x06, 0x0a, 0x12, 0x1f, 0x02, 0x02]),
    ('5', [0x1f, 0x10, 0x1e, 0x01, 0x01, 0x11, 0x0e]),
    ('6', [0x06, 0x08, 0x10, 0x1e, 0x11, 0x11, 0x0e]),
    ('7', [0x1f, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08]),
    ('8', [0x0e, 0x11, 0x11, 0x0e, 0x11, 0x11, 0x0e]),
    ('9', [0x0e, 0x11, 0x11, 0x0f, 0x01, 0x02, 0x0c]),
];

/// Writes `text` (the letters of [`GLYPHS`] and spaces) in white on a dark band at the top left,
/// its glyphs scaled so that they stay legible once the contact sheet shrinks the view.
fn stamp(img: &mut image::RgbImage, text: &str) {
    let scale = (img.width() / 128).max(1);
    let (gw, gh) = (6 * scale, 9 * scale);
    let band_w = (text.chars().count() as u32 * gw + 2 * scale).min(img.width());
    for y in 0..gh.min(img.height()) {
        for x in 0..band_w {
            let p = img.get_pixel_mut(x, y);
            p.0 = p.0.map(|c| c / 3);
        }
    }
    for (i, ch) in text.chars().enumerate() {
        let Some((_, rows)) = GLYPHS.iter().find(|(c, _)| *c == ch) else {
            continue;
        };
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let x = scale + i as u32 * gw + col * scale + dx;
                        let y = scale + r as u32 * scale + dy;
                        if x < img.width() && y < img.height() {
                            img.put_pixel(x, y, image::Rgb([255, 255, 255]));
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamp_writes_white_glyphs_on_a_dark_band() {
        let mut img = image::RgbImage::from_pixel(256, 64, image::Rgb([90, 90, 90]));
        stamp(&mut img, "AFTER L3");
        let scale = 2;
        // 'A' has its top bar at columns 1..4 of row 0.
        assert_eq!(img.get_pixel(scale + 2 * scale, scale).0, [255; 3]);
        // Its top-left corner is off, on the darkened band.
        assert_eq!(img.get_pixel(scale, scale).0, [30; 3]);
        // Past the band the view is untouched.
        assert_eq!(img.get_pixel(200, 40).0, [90; 3]);
        let white = img.pixels().filter(|p| p.0 == [255; 3]).count();
        assert!(white > 50 * scale as usize * scale as usize, "{white}");
    }
}
