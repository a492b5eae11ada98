//! `lod_delta`: how much a 3D Tiles set's colours jump when a viewer swaps levels of detail.
//! The same views are rendered with the set refined down to each depth that holds content and
//! no further ([`Detail::Level`]), shaded as previews are (textures filtered in linear light),
//! and each pair of adjacent depths is compared by the mean CIELAB distance (ΔE*ab, CIE 1976)
//! over the pixels both renders cover; `lod_delta` is the mean over views and depth pairs.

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

/// Depths of a tileset that hold content, shallowest first; empty for other scenes.
pub fn content_levels(path: &Path) -> Result<Vec<u32>> {
    let Scene::Tileset(set) = Scene::open(path)? else {
        return Ok(Vec::new());
    };
    let mut levels = Vec::new();
    for tile in set.tiles(Filter::All) {
        let tile = tile?;
        if !tile.contents.is_empty() {
            levels.push(tile.level);
        }
    }
    levels.sort_unstable();
    levels.dedup();
    Ok(levels)
}

/// `lod_delta` of one set, with the ΔE of each adjacent pair of depths.
#[derive(Clone, Debug, PartialEq)]
pub struct LodDelta {
    /// Mean over views and depth pairs.
    pub delta_e: f64,
    /// (coarser depth, finer depth, mean ΔE over views).
    pub pairs: Vec<(u32, u32, f64)>,
}

/// One view at one depth: linear colours, `None` where the render shows no surface.
fn render_level(
    ctx: &Arc<Context>,
    path: &Path,
    level: u32,
    origin: [f64; 3],
    cameras: &[Camera],
    size: u32,
) -> Result<Vec<Vec<Option<[f32; 3]>>>> {
    let scene = RenderScene::open_detail(path, Detail::Level(level), Some(origin))?;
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
    Ok(gbuffers
        .iter()
        .map(|g| {
            let rgb = preview::shade(g, &textures, &Backdrop::Colour([0.0; 3]));
            rgb.into_iter()
                .zip(&g.region)
                .map(|(c, &r)| (r != BACKGROUND).then_some(c))
                .collect()
        })
        .collect())
}

/// `lod_delta` of the set at `path` over `cameras` (in the local frame of `origin`, a view
/// plan's), rendered at `size`².
pub fn lod_delta(
    ctx: &Arc<Context>,
    path: &Path,
    origin: [f64; 3],
    cameras: &[Camera],
    size: u32,
) -> Result<LodDelta> {
    let levels = content_levels(path)?;
    if levels.len() < 2 {
        return Err(Error::InvalidInput(format!(
            "{}: lod_delta compares levels of detail, and this scene has {} (it takes a 3D \
             Tiles set whose tiles hold content at two depths or more)",
            path.display(),
            levels.len()
        )));
    }
    if cameras.is_empty() {
        return Err(Error::InvalidInput("lod_delta: no views to render".into()));
    }
    let mut coarser = render_level(ctx, path, levels[0], origin, cameras, size)?;
    let mut pairs = Vec::new();
    for w in levels.windows(2) {
        let finer = render_level(ctx, path, w[1], origin, cameras, size)?;
        let (mut sum, mut views) = (0.0, 0u32);
        for (a, b) in coarser.iter().zip(&finer) {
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
        if views == 0 {
            return Err(Error::InvalidInput(format!(
                "lod_delta: no view shows the set at both depths {} and {}",
                w[0], w[1]
            )));
        }
        pairs.push((w[0], w[1], sum / views as f64));
        coarser = finer;
    }
    let delta_e = pairs.iter().map(|p| p.2).sum::<f64>() / pairs.len() as f64;
    Ok(LodDelta { delta_e, pairs })
}
