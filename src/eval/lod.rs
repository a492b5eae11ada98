//! `lod_delta`: how much a 3D Tiles set's colours jump when a viewer swaps levels of detail.
//! The same views are rendered with the set refined down to each depth that holds content and
//! no further ([`Detail::Level`]), shaded as previews are (textures filtered in linear light),
//! and each pair of adjacent depths is compared by the mean CIELAB distance (ΔE*ab, CIE 1976)
//! over the pixels both renders cover; `lod_delta` is the mean over views and depth pairs.
//! Only depths whose own tiles are textured count (there are no colours to compare in an
//! untextured one), so where a middle depth is untextured the pair spans it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::Arc;

use stylecity_tiles::{Filter, Scene};

use crate::error::{Error, Result};
use crate::gpu::Context;
use crate::render::camera::Camera;
use crate::render::gbuffer::{GBufferRenderer, BACKGROUND};
use crate::render::preview::{self, Backdrop, RegionTextures};
use crate::render::sampler::{linear_to_lab, Texels};
use crate::scene::{Detail, RenderScene};

/// Depths of a tileset that hold content, shallowest first, each with its tiles' content
/// files; empty for other scenes.
pub fn content_levels(path: &Path) -> Result<Vec<(u32, BTreeSet<String>)>> {
    let Scene::Tileset(set) = Scene::open(path)? else {
        return Ok(Vec::new());
    };
    let mut levels: BTreeMap<u32, BTreeSet<String>> = BTreeMap::new();
    for tile in set.tiles(Filter::All) {
        let tile = tile?;
        if !tile.contents.is_empty() {
            levels.entry(tile.level).or_default().extend(tile.contents);
        }
    }
    Ok(levels.into_iter().collect())
}

/// `lod_delta` of one set, with the ΔE of each adjacent pair of depths.
#[derive(Clone, Debug, PartialEq)]
pub struct LodDelta {
    /// Mean over views and depth pairs.
    pub delta_e: f64,
    /// (coarser depth, finer depth, mean ΔE over views): adjacent depths with textured tiles.
    pub pairs: Vec<(u32, u32, f64)>,
}

/// Each view's linear colours, `None` where its render shows no surface.
type Renders = Vec<Vec<Option<[f32; 3]>>>;

/// Each view at one depth: linear colours, `None` where the render shows no surface. `None`
/// for a depth whose own tiles (`files`, its content) have no textured triangle (a
/// photogrammetry set's coarse levels may be untextured): the shallower content the depth
/// also shows would be compared with itself.
fn render_level(
    ctx: &Arc<Context>,
    path: &Path,
    (level, files): (u32, &BTreeSet<String>),
    origin: [f64; 3],
    cameras: &[Camera],
    size: u32,
) -> Result<Option<Renders>> {
    let Some(scene) = RenderScene::open_textured(path, Detail::Level(level), Some(origin))? else {
        return Ok(None);
    };
    // A composite's k-th model is `content#k`.
    let own = |r: &crate::scene::RegionInfo| files.contains(r.file.split('#').next().unwrap_or(""));
    if !scene.regions().iter().any(own) {
        return Ok(None);
    }
    let mut renderer = GBufferRenderer::new(ctx, &scene, size, size, 1)?;
    let gbuffers = cameras
        .iter()
        .map(|c| renderer.render(c))
        .collect::<Result<Vec<_>>>()?;
    // Only the textures the views see are decoded, as the previews do.
    let mut seen = vec![false; scene.regions().len()];
    for g in &gbuffers {
        for &r in g.region.iter().filter(|&&r| r != BACKGROUND) {
            seen[r as usize] = true;
        }
    }
    let texels = (0..scene.regions().len())
        .map(|r| match seen[r] {
            true => Ok(Texels::from_rgba8(&scene.decode_region_texture(r)?)),
            false => Ok(Texels {
                width: 1,
                height: 1,
                rgb: vec![[0.0; 3]],
            }),
        })
        .collect::<Result<Vec<_>>>()?;
    let textures = RegionTextures::new(texels, scene.regions().iter().map(|r| r.wrap).collect())?;
    Ok(Some(
        gbuffers
            .iter()
            .map(|g| {
                let rgb = preview::shade(g, &textures, &Backdrop::Colour([0.0; 3]));
                rgb.into_iter()
                    .zip(&g.region)
                    .map(|(c, &r)| (r != BACKGROUND).then_some(c))
                    .collect()
            })
            .collect(),
    ))
}

/// `lod_delta` of the set at `path` over `cameras` (in the local frame of `origin`, a view
/// plan's), rendered at `size`². `None` where fewer than two depths have textured tiles of
/// their own (any scene but a tileset, a set of one level, a set whose coarse levels are
/// untextured): there is no jump to measure.
pub fn lod_delta(
    ctx: &Arc<Context>,
    path: &Path,
    origin: [f64; 3],
    cameras: &[Camera],
    size: u32,
) -> Result<Option<LodDelta>> {
    let levels = content_levels(path)?;
    if levels.len() < 2 {
        return Ok(None);
    }
    if cameras.is_empty() {
        return Err(Error::InvalidInput("lod_delta: no views to render".into()));
    }
    // Adjacent depths with textured content are compared; untextured ones are passed over.
    let mut coarser: Option<(u32, Renders)> = None;
    let mut pairs = Vec::new();
    for (level, files) in &levels {
        let level = *level;
        let Some(finer) = render_level(ctx, path, (level, files), origin, cameras, size)? else {
            continue;
        };
        if let Some((depth, renders)) = &coarser {
            let delta = mean_delta(renders, &finer).ok_or_else(|| {
                Error::InvalidInput(format!(
                    "lod_delta: no view shows the set at both depths {depth} and {level}"
                ))
            })?;
            pairs.push((*depth, level, delta));
        }
        coarser = Some((level, finer));
    }
    if pairs.is_empty() {
        return Ok(None);
    }
    let delta_e = pairs.iter().map(|p| p.2).sum::<f64>() / pairs.len() as f64;
    Ok(Some(LodDelta { delta_e, pairs }))
}

/// Mean over views of the mean ΔE*ab over the pixels both renders of a view cover; `None`
/// when no view shows a surface in both.
fn mean_delta(coarser: &Renders, finer: &Renders) -> Option<f64> {
    let (mut sum, mut views) = (0.0, 0u32);
    for (a, b) in coarser.iter().zip(finer) {
        let (mut d, mut n) = (0.0f64, 0u64);
        for (a, b) in a.iter().zip(b) {
            if let (Some(a), Some(b)) = (a, b) {
                let (a, b) = (linear_to_lab(*a), linear_to_lab(*b));
                d += (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>().sqrt() as f64;
                n += 1;
            }
        }
        // A view that shows no surface at both depths says nothing about the jump.
        if n > 0 {
            sum += d / n as f64;
            views += 1;
        }
    }
    (views > 0).then(|| sum / views as f64)
}
