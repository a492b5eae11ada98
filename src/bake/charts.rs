//! Baking into a scene's own texture: only the texels its UV charts use are evaluated, and the
//! gutters between charts are filled outward from the chart borders, so that bilinear lookups
//! and mip levels near a border never mix in texels that no surface trained.

use std::collections::HashMap;

use super::source::BakeSource;
use crate::error::{Error, Result};
use crate::render::sampler::footprint;
use crate::scene::Wrap;

/// A triangle in UV space (glTF convention: v grows downwards in the image).
pub type UvTriangle = [[f32; 2]; 3];

/// Marks the texels of a `width`×`height` texture whose centres lie in some triangle, with UVs
/// wrapped as a repeating sampler wraps them. Triangles too thin to hold a texel centre still
/// mark the texels under their corners, so that no surface is left without a colour.
pub fn chart_mask(triangles: &[UvTriangle], width: u32, height: u32) -> Vec<bool> {
    let mut mask = vec![false; width as usize * height as usize];
    if rasterise(triangles, width, height, &mut |i, _, _| mask[i] = true) == Raster::TilesAll {
        mask.iter_mut().for_each(|m| *m = true);
    }
    mask
}

/// How [`rasterise`] ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Raster {
    /// Every texel centre inside a triangle was visited.
    Done,
    /// A triangle tiles the texture several times over, so that every texel is on it (at many
    /// places): rasterising stopped there.
    TilesAll,
}

/// The chart rasteriser: visits `(texel, triangle, barycentrics)` for every texel centre of a
/// `width`×`height` texture inside a triangle (UVs wrapped as a repeating sampler wraps them),
/// and the texels under each triangle's corners (with that corner's barycentrics), so that
/// slivers too thin to hold a texel centre still reach their texels. Barycentrics weigh the
/// triangle's corners in order.
pub fn rasterise(
    triangles: &[UvTriangle],
    width: u32,
    height: u32,
    visit: &mut dyn FnMut(usize, usize, [f64; 3]),
) -> Raster {
    let (w, h) = (width as usize, height as usize);
    let wrap = |v: i64, n: usize| v.rem_euclid(n as i64) as usize;
    for (k, t) in triangles.iter().enumerate() {
        if t.iter().flatten().any(|v| !v.is_finite()) {
            continue;
        }
        let p: Vec<[f64; 2]> = t
            .iter()
            .map(|q| [q[0] as f64 * w as f64, q[1] as f64 * h as f64])
            .collect();
        for (c, q) in p.iter().enumerate() {
            let mut bary = [0.0; 3];
            bary[c] = 1.0;
            visit(
                wrap(q[1].floor() as i64, h) * w + wrap(q[0].floor() as i64, w),
                k,
                bary,
            );
        }
        let x0 = p.iter().map(|q| q[0]).fold(f64::INFINITY, f64::min);
        let x1 = p.iter().map(|q| q[0]).fold(f64::NEG_INFINITY, f64::max);
        let y0 = p.iter().map(|q| q[1]).fold(f64::INFINITY, f64::min);
        let y1 = p.iter().map(|q| q[1]).fold(f64::NEG_INFINITY, f64::max);
        if (x1 - x0) * (y1 - y0) > 4.0 * (w * h) as f64 {
            return Raster::TilesAll;
        }
        let edge = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
            (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        };
        let area = edge(p[0], p[1], p[2]);
        if area == 0.0 {
            continue;
        }
        for y in (y0 - 0.5).ceil() as i64..=(y1 - 0.5).floor() as i64 {
            for x in (x0 - 0.5).ceil() as i64..=(x1 - 0.5).floor() as i64 {
                let c = [x as f64 + 0.5, y as f64 + 0.5];
                // Each corner's weight is the signed area of the triangle the other two make
                // with the centre.
                let bary = [
                    edge(p[1], p[2], c) / area,
                    edge(p[2], p[0], c) / area,
                    edge(p[0], p[1], c) / area,
                ];
                if bary.iter().all(|&b| b >= 0.0) {
                    visit(wrap(y, h) * w + wrap(x, w), k, bary);
                }
            }
        }
    }
    Raster::Done
}

/// Grows `mask` by `texels` in the 8-neighbourhood.
pub fn grow(mask: &[bool], width: u32, height: u32, texels: u32) -> Vec<bool> {
    let (w, h) = (width as usize, height as usize);
    let mut cur = mask.to_vec();
    for _ in 0..texels {
        let prev = cur.clone();
        for y in 0..h {
            for x in 0..w {
                if prev[y * w + x] {
                    continue;
                }
                cur[y * w + x] = neighbours(x, y, w, h).any(|(nx, ny)| prev[ny * w + nx]);
            }
        }
    }
    cur
}

fn neighbours(x: usize, y: usize, w: usize, h: usize) -> impl Iterator<Item = (usize, usize)> {
    (-1i64..=1)
        .flat_map(|dy| (-1i64..=1).map(move |dx| (dx, dy)))
        .filter(|&d| d != (0, 0))
        .map(move |(dx, dy)| (x as i64 + dx, y as i64 + dy))
        .filter(move |&(nx, ny)| nx >= 0 && ny >= 0 && nx < w as i64 && ny < h as i64)
        .map(|(nx, ny)| (nx as usize, ny as usize))
}

/// Fills the texels outside `mask`: ring by ring for `gutter` rings, each texel the mean of its
/// already-filled neighbours; whatever lies further from every chart gets the charts' mean colour.
pub fn dilate(rgb: &mut [[f32; 3]], mask: &[bool], width: u32, height: u32, gutter: u32) {
    let (w, h) = (width as usize, height as usize);
    let mut filled = mask.to_vec();
    let mut frontier: Vec<usize> = (0..w * h)
        .filter(|&i| !filled[i] && neighbours(i % w, i / w, w, h).any(|(x, y)| filled[y * w + x]))
        .collect();
    for _ in 0..gutter {
        if frontier.is_empty() {
            break;
        }
        let ring: Vec<(usize, [f32; 3])> = frontier
            .iter()
            .map(|&i| {
                let (mut sum, mut n) = ([0.0f32; 3], 0.0f32);
                for (x, y) in neighbours(i % w, i / w, w, h) {
                    if filled[y * w + x] {
                        let c = rgb[y * w + x];
                        (0..3).for_each(|k| sum[k] += c[k]);
                        n += 1.0;
                    }
                }
                (i, sum.map(|s| s / n))
            })
            .collect();
        for &(i, c) in &ring {
            rgb[i] = c;
            filled[i] = true;
        }
        let mut next: Vec<usize> = ring
            .iter()
            .flat_map(|&(i, _)| neighbours(i % w, i / w, w, h))
            .map(|(x, y)| y * w + x)
            .filter(|&j| !filled[j])
            .collect();
        next.sort_unstable();
        next.dedup();
        frontier = next;
    }
    let (mut sum, mut n) = ([0.0f64; 3], 0u64);
    for (c, _) in rgb.iter().zip(mask).filter(|(_, &m)| m) {
        (0..3).for_each(|k| sum[k] += c[k] as f64);
        n += 1;
    }
    let mean = sum.map(|s| (s / n.max(1) as f64) as f32);
    for (c, _) in rgb.iter_mut().zip(&filled).filter(|(_, &f)| !f) {
        *c = mean;
    }
}

/// A seam point on one region: its UV and the stored RGB the bake must give it.
pub type SeamPoint = ([f32; 2], [f32; 3]);

/// Colours a baked texture must show at points of it: at each seam pair's side on this region,
/// the mean of the field's two sides ([`crate::scene::seam`]), so that both textures agree
/// along the cut.
pub struct SeamTargets<'a> {
    /// The region's wrap modes, which fold the bilinear footprint of a point.
    pub wrap: [Wrap; 2],
    /// (uv, stored RGB) per point.
    pub points: &'a [SeamPoint],
}

/// Rounds of [`blend_seams`]: each moves every texel by the mean miss of the points that read
/// it. Texels read by several points with different targets settle slowly: points every half
/// texel along a ramp miss by 0.029 after 6 rounds, 0.006 after 24 (the unit test's case);
/// a round costs four texel updates a point.
const BLEND_ROUNDS: usize = 24;

/// Moves the texels in `mask` under each seam point's bilinear footprint so that the bilinear
/// colour there comes to the point's target (one point alone, all four texels in the mask: in
/// one round). Texels outside the mask are left for the gutter's dilation.
pub fn blend_seams(rgb: &mut [[f32; 3]], size: [u32; 2], mask: &[bool], seams: &SeamTargets<'_>) {
    for _ in 0..BLEND_ROUNDS {
        let mut moves: HashMap<usize, ([f32; 3], f32)> = HashMap::new();
        for &(uv, target) in seams.points {
            let (taps, [fx, fy]) = footprint(size, uv, seams.wrap);
            let w = [
                (1.0 - fx) * (1.0 - fy),
                fx * (1.0 - fy),
                (1.0 - fx) * fy,
                fx * fy,
            ];
            let now: [f32; 3] =
                std::array::from_fn(|k| (0..4).map(|i| w[i] * rgb[taps[i]][k]).sum::<f32>());
            let miss: [f32; 3] = std::array::from_fn(|k| target[k] - now[k]);
            for (&t, &wi) in taps.iter().zip(&w) {
                if mask[t] && wi > 0.0 {
                    let m = moves.entry(t).or_insert(([0.0; 3], 0.0));
                    (0..3).for_each(|k| m.0[k] += wi * miss[k]);
                    m.1 += wi;
                }
            }
        }
        for (t, (sum, wsum)) in moves {
            (0..3).for_each(|k| rgb[t][k] += sum[k] / wsum);
        }
    }
}

/// Bakes `region` at `width`×`height` for its UV charts (`charts`, a [`chart_mask`] at that
/// size): the field is evaluated at the chart texels and one texel around them (what bilinear
/// filtering at a chart border reads), seam points are blended to their targets
/// ([`blend_seams`]), and `gutter` further rings are dilated from the result. Returns RGB in
/// `[0, 1]`, row-major. One source serves every region of a bake, paging regions in as asked.
pub fn bake_charts(
    source: &mut BakeSource<'_>,
    region: u32,
    [width, height]: [u32; 2],
    charts: &[bool],
    gutter: u32,
    seams: Option<&SeamTargets<'_>>,
) -> Result<Vec<[f32; 3]>> {
    super::check_request(source.regions(), region, width, height)?;
    if charts.len() != width as usize * height as usize {
        return Err(Error::InvalidInput(format!(
            "a chart mask of {} texels for a {width}×{height} bake",
            charts.len()
        )));
    }
    let mask = grow(charts, width, height, 1);
    let texels: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
    let (w, h) = (width as f32, height as f32);
    let uv: Vec<[f32; 2]> = texels
        .iter()
        .map(|&i| {
            let (x, y) = (i % width as usize, i / width as usize);
            [(x as f32 + 0.5) / w, (y as f32 + 0.5) / h]
        })
        .collect();
    let on_chart: Vec<bool> = texels.iter().map(|&i| charts[i]).collect();
    let colours = source.colours(&uv, &vec![region; uv.len()], Some(&on_chart))?;
    let mut rgb = vec![[0.0f32; 3]; mask.len()];
    for (&i, c) in texels.iter().zip(colours) {
        rgb[i] = c;
    }
    if let Some(seams) = seams {
        blend_seams(&mut rgb, [width, height], &mask, seams);
    }
    dilate(&mut rgb, &mask, width, height, gutter);
    Ok(rgb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blended_seam_points_show_their_targets() {
        use crate::render::sampler::{bilinear, ColourSpace};
        // A 16×16 texture of seeded noise; points every half texel down the column u = 0.25
        // (between texel centres, so neighbouring points share taps), targets a ramp.
        let (w, h) = (16u32, 16u32);
        let mut rgb: Vec<[f32; 3]> = (0..w * h)
            .map(|i| [0, 1, 2].map(|k| ((i * 7 + k * 13) % 17) as f32 / 16.0))
            .collect();
        let points: Vec<([f32; 2], [f32; 3])> = (0..28)
            .map(|k| {
                let v = (k as f32 + 2.5) / 32.0;
                ([0.25, v], [v, 0.5, 1.0 - v])
            })
            .collect();
        let mask = vec![true; (w * h) as usize];
        let seams = SeamTargets {
            wrap: [Wrap::Repeat; 2],
            points: &points,
        };
        let miss = |rgb: &[[f32; 3]]| {
            let at = |uv| bilinear(|i| rgb[i], [w, h], uv, seams.wrap, ColourSpace::Stored);
            (points.iter())
                .map(|&(uv, t)| (0..3).map(|k| (at(uv)[k] - t[k]).abs()).fold(0.0, f32::max))
                .fold(0.0f32, f32::max)
        };
        let before = miss(&rgb);
        let far = rgb[15 * 16 + 15];
        blend_seams(&mut rgb, [w, h], &mask, &seams);
        let after = miss(&rgb);
        assert!(before > 0.3 && after < 0.01, "{before} -> {after}");
        // Texels no point reads are left alone.
        assert_eq!(rgb[15 * 16 + 15], far);
    }

    #[test]
    fn mask_holds_exactly_the_texel_centres_inside() {
        // The lower-left half of a 4×4 texture, diagonal through texel corners: centres on
        // neither side of it are ambiguous, so the count is exact.
        let t = [[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]];
        let m = chart_mask(&[t], 4, 4);
        let want: Vec<bool> = (0..16).map(|i| i % 4 <= i / 4).collect();
        assert_eq!(m, want);
    }

    #[test]
    fn mask_wraps_repeating_uvs_and_keeps_slivers() {
        // A triangle in the repeat tile [1,2)² lands on the same texels as in [0,1)².
        let a = chart_mask(&[[[0.1, 0.1], [0.1, 0.9], [0.9, 0.9]]], 8, 8);
        let b = chart_mask(&[[[1.1, 1.1], [1.1, 1.9], [1.9, 1.9]]], 8, 8);
        assert_eq!(a, b);
        // A zero-area sliver still marks the texels under its corners.
        let s = chart_mask(&[[[0.35, 0.35], [0.35, 0.35], [0.75, 0.75]]], 10, 10);
        assert!(s[3 * 10 + 3] && s[7 * 10 + 7]);
        assert_eq!(s.iter().filter(|&&m| m).count(), 2);
        // NaN corners are ignored rather than marking texel 0.
        assert!(!chart_mask(&[[[f32::NAN, 0.0], [0.0, 1.0], [1.0, 1.0]]], 4, 4)[0]);
    }

    #[test]
    fn dilation_fills_gutters_from_the_nearest_chart() {
        // Two charts of different colours at either end of a 9×1 strip.
        let (w, h) = (9, 1);
        let mut rgb = vec![[0.0f32; 3]; 9];
        let mut mask = vec![false; 9];
        rgb[0] = [1.0, 0.0, 0.0];
        mask[0] = true;
        rgb[8] = [0.0, 0.0, 1.0];
        mask[8] = true;
        dilate(&mut rgb, &mask, w, h, 2);
        assert_eq!(&rgb[1..3], &[[1.0, 0.0, 0.0]; 2]);
        assert_eq!(&rgb[6..8], &[[0.0, 0.0, 1.0]; 2]);
        // Beyond the gutter: the charts' mean.
        assert_eq!(rgb[4], [0.5, 0.0, 0.5]);
        // Chart texels are never touched.
        assert_eq!(rgb[0], [1.0, 0.0, 0.0]);
    }

    #[test]
    fn grow_adds_one_ring_per_texel() {
        let mut m = vec![false; 25];
        m[12] = true;
        let g = grow(&m, 5, 5, 1);
        assert_eq!(g.iter().filter(|&&v| v).count(), 9);
        let g2 = grow(&m, 5, 5, 2);
        assert!(g2.iter().all(|&v| v));
    }
}
