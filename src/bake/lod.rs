//! Levels of detail: the coarser REPLACE-refined tiles of a 3D Tiles set baked from the
//! restyled finest surface, so that a viewer swapping levels shows one style.
//!
//! Views train only the finest detail ([`Detail::Finest`]). Each coarser texel is then given the
//! colour the finest surface has at the same place: the coarse charts are rasterised in UV space
//! (the one chart rasteriser, [`charts::rasterise`]) at [`SUPERSAMPLE`]² points per texel, each
//! point's 3D position interpolated from its triangle; the nearest point of the finest surface
//! ([`SurfaceIndex`], a uniform grid over its triangles) gives a finest region and UV, and the
//! finest detail's stylized value there (the field, or a texture through the one bilinear
//! sampler) is averaged into the texel. A coarse tile may sit off the finer surface by up to its
//! geometric error, which is the search radius: texels with no finer surface that near (say,
//! ground the finer tiles do not have) keep their own colour. Gutters are dilated from the
//! charts as [`charts::bake_charts`] dilates them.

use std::path::Path;

use glam::Vec3;

use super::charts::{self, Raster, UvTriangle};
use crate::error::Result;
use crate::scene::{Detail, RenderScene};

/// Sample points per coarse texel side: a coarse texel covers several finer texels, so one
/// point would alias the finer texture's detail.
pub const SUPERSAMPLE: u32 = 2;

/// Search radius for tiles that claim no geometric error, relative to the scene's diagonal.
const MIN_TOLERANCE: f32 = 1e-4;

/// The triangles of a scene in a uniform grid, for nearest-point queries. The grid holds only
/// triangle ids (4 bytes per triangle per cell it overlaps, with cells sized to hold a few
/// triangles each); positions and UVs are read from the scene's chunks.
pub struct SurfaceIndex<'s> {
    scene: &'s RenderScene,
    origin: Vec3,
    cell: f32,
    dims: [u32; 3],
    /// `cell_start[c]..cell_start[c + 1]` index `entries` for cell c.
    cell_start: Vec<u32>,
    /// Scene triangle ids ([`crate::scene::Chunk::triangle_base`] numbering).
    entries: Vec<u32>,
}

/// Where on the indexed surface a query landed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    /// Region (distinct base-colour texture) of the nearest triangle, an index into
    /// [`crate::scene::RenderScene::regions`].
    pub region: u32,
    /// Texture coordinate there (not folded).
    pub uv: [f32; 2],
    /// Distance from the query point to the surface point, in scene units.
    pub distance: f32,
}

/// Most grid cells, so that the index stays a few bytes per triangle however the scene is
/// shaped.
const MAX_CELLS: f64 = (1u64 << 24) as f64;

impl<'s> SurfaceIndex<'s> {
    /// Indexes every triangle of `scene` in a uniform grid whose cells are about twice a mean
    /// triangle's side, coarsened until the grid has at most 2²⁴ cells and about 8 per triangle.
    pub fn new(scene: &'s RenderScene) -> SurfaceIndex<'s> {
        let tris = scene.triangle_count().max(1);
        let area: f64 = scene.triangle_areas().iter().map(|&a| a as f64).sum();
        let size = scene.bounds.size().max(Vec3::ZERO);
        // Cells about twice a mean triangle's side, so that each holds a few.
        let mut cell = (2.0 * (area / tris as f64).sqrt()).max(1e-6);
        let cells = |c: f64| {
            size.to_array()
                .into_iter()
                .map(move |s| (s as f64 / c).floor() + 1.0)
        };
        while cells(cell).product::<f64>() > MAX_CELLS.min(8.0 * tris as f64 + 64.0) {
            cell *= 1.25;
        }
        let mut dims = [1u32; 3];
        for (d, n) in dims.iter_mut().zip(cells(cell)) {
            *d = n as u32;
        }
        let mut index = SurfaceIndex {
            scene,
            origin: scene.bounds.min,
            cell: cell as f32,
            dims,
            cell_start: Vec::new(),
            entries: Vec::new(),
        };
        // Two passes (count, then fill) so that the entries are one flat array.
        let mut counts = vec![0u32; dims.iter().map(|&d| d as usize).product::<usize>() + 1];
        index.for_each_overlap(&mut |c, _| counts[c + 1] += 1);
        for c in 1..counts.len() {
            counts[c] += counts[c - 1];
        }
        let mut fill = counts.clone();
        let mut entries = vec![0u32; *counts.last().unwrap_or(&0) as usize];
        index.for_each_overlap(&mut |c, t| {
            entries[fill[c] as usize] = t;
            fill[c] += 1;
        });
        index.cell_start = counts;
        index.entries = entries;
        index
    }

    fn cell_of(&self, p: Vec3) -> [i64; 3] {
        let q = (p - self.origin) / self.cell;
        [q.x, q.y, q.z].map(|v| v.floor() as i64)
    }

    fn cell_index(&self, c: [i64; 3]) -> Option<usize> {
        let inside = (0..3).all(|d| c[d] >= 0 && c[d] < self.dims[d] as i64);
        inside.then(|| {
            ((c[2] as usize * self.dims[1] as usize) + c[1] as usize) * self.dims[0] as usize
                + c[0] as usize
        })
    }

    /// Visits (cell, triangle) for every cell a triangle's bounding box meets.
    fn for_each_overlap(&self, visit: &mut dyn FnMut(usize, u32)) {
        for chunk in &self.scene.chunks {
            for (k, t) in chunk.indices.chunks_exact(3).enumerate() {
                let p = [0, 1, 2].map(|j| Vec3::from(chunk.vertices[t[j] as usize].position));
                let lo = self.cell_of(p[0].min(p[1]).min(p[2]));
                let hi = self.cell_of(p[0].max(p[1]).max(p[2]));
                for z in lo[2]..=hi[2] {
                    for y in lo[1]..=hi[1] {
                        for x in lo[0]..=hi[0] {
                            if let Some(c) = self.cell_index([x, y, z]) {
                                visit(c, chunk.triangle_base + k as u32);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The chunk that holds triangle `id`, and the triangle's first index in it.
    fn locate(&self, id: u32) -> (&crate::scene::Chunk, usize) {
        let chunks = &self.scene.chunks;
        let c = &chunks[chunks.partition_point(|c| c.triangle_base <= id) - 1];
        (c, (id - c.triangle_base) as usize * 3)
    }

    /// The triangle's corners: all the search's inner loop reads.
    fn corners(&self, id: u32) -> [Vec3; 3] {
        let (c, k) = self.locate(id);
        [0, 1, 2].map(|j| Vec3::from(c.vertices[c.indices[k + j] as usize].position))
    }

    /// The triangle's UVs and region, for the one triangle a search lands on.
    fn texture_of(&self, id: u32) -> (UvTriangle, u32) {
        let (c, k) = self.locate(id);
        (
            [0, 1, 2].map(|j| c.vertices[c.indices[k + j] as usize].uv),
            c.region,
        )
    }

    /// The nearest point of the surface to `p` no further than `radius`, searched in shells of
    /// cells outward from `p`'s cell until no nearer point can lie further out.
    pub fn nearest(&self, p: Vec3, radius: f32) -> Option<SurfacePoint> {
        let home = self.cell_of(p);
        // How far `p` lies inside its own cell: every point outside the shells 0..=k is more
        // than k cells and this far from it, so most searches end at their own cell.
        let q = (p - self.origin) / self.cell;
        let inside = [q.x, q.y, q.z]
            .map(|v| (v - v.floor()).min(v.ceil() - v))
            .into_iter()
            .fold(f32::INFINITY, f32::min)
            * self.cell;
        let rings = (radius / self.cell).ceil() as i64 + 1;
        let mut best: Option<(f32, u32, [f32; 3])> = None;
        for k in 0..=rings {
            for z in -k..=k {
                for y in -k..=k {
                    for x in -k..=k {
                        if x.abs().max(y.abs()).max(z.abs()) != k {
                            continue;
                        }
                        let Some(c) = self.cell_index([home[0] + x, home[1] + y, home[2] + z])
                        else {
                            continue;
                        };
                        let span = self.cell_start[c] as usize..self.cell_start[c + 1] as usize;
                        for &t in &self.entries[span] {
                            let (q, bary) = closest_on_triangle(p, self.corners(t));
                            let d = (q - p).length();
                            if d <= radius && best.is_none_or(|b| d < b.0) {
                                best = Some((d, t, bary));
                            }
                        }
                    }
                }
            }
            let beyond = k as f32 * self.cell + inside;
            if best.map_or(radius, |b| b.0) <= beyond {
                break;
            }
        }
        best.map(|(distance, t, bary)| {
            let (uv, region) = self.texture_of(t);
            SurfacePoint {
                region,
                uv: [0, 1].map(|d| (0..3).map(|j| bary[j] * uv[j][d]).sum()),
                distance,
            }
        })
    }
}

/// The point of triangle `t` nearest to `p`, with its barycentrics (Ericson, "Real-Time
/// Collision Detection", 5.1.5: the Voronoi region of `p` decides which feature is nearest).
pub fn closest_on_triangle(p: Vec3, t: [Vec3; 3]) -> (Vec3, [f32; 3]) {
    let [a, b, c] = t;
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0]);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0]);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + ab * v, [1.0 - v, v, 0.0]);
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0]);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + ac * w, [1.0 - w, 0.0, w]);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + (c - b) * w, [0.0, 1.0 - w, w]);
    }
    let denom = va + vb + vc;
    if denom.abs() < f32::MIN_POSITIVE {
        // A degenerate triangle: its first corner stands for it.
        return (a, [1.0, 0.0, 0.0]);
    }
    let (v, w) = (vb / denom, vc / denom);
    (a + ab * v + ac * w, [1.0 - v - w, v, w])
}

/// The coarser levels of a tileset: its REPLACE-refined tiles with content, in the finest
/// detail's local frame. `None` for other scenes and for sets without such tiles or with
/// none textured.
pub fn coarse_levels(path: &Path, finest: &RenderScene) -> Result<Option<RenderScene>> {
    RenderScene::open_textured(path, Detail::Replaced, Some(finest.origin))
}

/// How one coarse texture's texels were given their colours.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Transfer {
    /// Chart texels baked from the finer surface.
    pub texels_baked: u64,
    /// Chart texels with no finer surface within the tile's geometric error: left as they were.
    pub texels_kept: u64,
}

impl std::ops::AddAssign for Transfer {
    fn add_assign(&mut self, o: Transfer) {
        self.texels_baked += o.texels_baked;
        self.texels_kept += o.texels_kept;
    }
}

/// Colours of the finer surface: for each (finer region, UV folded by that region's wrap modes),
/// stored RGB in [0, 1] (a field's evaluator, or textures through the bilinear sampler).
pub type FinerColours<'a> = dyn FnMut(&[[f32; 2]], &[u32]) -> Result<Vec<[f32; 3]>> + 'a;

/// Bakes region `region` of `coarse` (see [`coarse_levels`]) from the finer surface `finer`
/// indexed over `finest`, whose colours `colours` gives: `original` is the region's own texture
/// (the colour of texels no finer surface is near, and the alpha kept). Returns the new texture
/// at the original's size.
pub fn bake_coarse(
    coarse: &RenderScene,
    region: u32,
    original: &image::RgbaImage,
    finer: &SurfaceIndex<'_>,
    colours: &mut FinerColours<'_>,
    gutter: u32,
) -> Result<(image::RgbaImage, Transfer)> {
    let (w, h) = original.dimensions();
    let mut corners: Vec<[Vec3; 3]> = Vec::new();
    let mut uvs: Vec<UvTriangle> = Vec::new();
    for c in coarse.chunks.iter().filter(|c| c.region == region) {
        for t in c.indices.chunks_exact(3) {
            let v = |j: usize| c.vertices[t[j] as usize];
            corners.push([0, 1, 2].map(|j| Vec3::from(v(j).position)));
            uvs.push([0, 1, 2].map(|j| v(j).uv));
        }
    }
    let info = &coarse.regions()[region as usize];
    let tolerance =
        (info.geometric_error as f32).max(MIN_TOLERANCE * coarse.bounds.size().length());
    // The 3D point of each sample, rasterised at SUPERSAMPLE× the texture's size.
    let (sw, sh) = (w * SUPERSAMPLE, h * SUPERSAMPLE);
    let mut points = vec![None; sw as usize * sh as usize];
    let raster = charts::rasterise(&uvs, sw, sh, &mut |i, k, bary| {
        let p = corners[k];
        let at = p[0] * bary[0] as f32 + p[1] * bary[1] as f32 + p[2] * bary[2] as f32;
        // A corner stands for a sample only where no triangle holds the sample's centre.
        if bary.iter().all(|&b| b < 1.0) {
            points[i] = Some(at);
        } else {
            points[i].get_or_insert(at);
        }
    });
    let charts_mask = charts::chart_mask(&uvs, w, h);
    let mut rgb: Vec<[f32; 3]> = original
        .pixels()
        .map(|p| [0, 1, 2].map(|c| p.0[c] as f32 / 255.0))
        .collect();
    let mut transfer = Transfer::default();
    if raster == Raster::TilesAll {
        // A texture tiled over its triangles has no one 3D point per texel to take a colour from.
        transfer.texels_kept = charts_mask.iter().filter(|&&m| m).count() as u64;
        return Ok((original.clone(), transfer));
    }
    let wraps: Vec<_> = finer.scene.regions().iter().map(|r| r.wrap).collect();
    // The searches are independent, and most of the stage's time: one run of samples per core.
    let mut hits = vec![None; points.len()];
    crate::par::fill(&mut hits, |i| {
        points[i].and_then(|p| finer.nearest(p, tolerance))
    });
    let (mut at, mut query_uv, mut query_region) = (Vec::new(), Vec::new(), Vec::new());
    for (i, hit) in hits.into_iter().enumerate() {
        let Some(hit) = hit else {
            continue;
        };
        let wrap = wraps[hit.region as usize];
        at.push(i);
        query_uv.push([wrap[0].fold_uv(hit.uv[0]), wrap[1].fold_uv(hit.uv[1])]);
        query_region.push(hit.region);
    }
    let found = colours(&query_uv, &query_region)?;
    let mut sum = vec![([0.0f32; 3], 0u32); w as usize * h as usize];
    for (&i, c) in at.iter().zip(&found) {
        let (x, y) = (i as u32 % sw / SUPERSAMPLE, i as u32 / sw / SUPERSAMPLE);
        let s = &mut sum[(y * w + x) as usize];
        (0..3).for_each(|k| s.0[k] += c[k]);
        s.1 += 1;
    }
    for (i, _) in charts_mask.iter().enumerate().filter(|(_, &m)| m) {
        let (c, n) = sum[i];
        if n > 0 {
            rgb[i] = c.map(|v| v / n as f32);
            transfer.texels_baked += 1;
        } else {
            transfer.texels_kept += 1;
        }
    }
    charts::dilate(&mut rgb, &charts_mask, w, h, gutter);
    let out = image::RgbaImage::from_fn(w, h, |x, y| {
        let i = (y * w + x) as usize;
        let c = rgb[i].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
        image::Rgba([c[0], c[1], c[2], original.get_pixel(x, y).0[3]])
    });
    Ok((out, transfer))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Chunk, RasterVertex};

    fn quad(corners: [[f32; 3]; 4], uvs: [[f32; 2]; 4], region: u32) -> Chunk {
        Chunk {
            vertices: (0..4)
                .map(|i| RasterVertex {
                    position: corners[i],
                    uv: uvs[i],
                    semantic: 0,
                })
                .collect(),
            indices: vec![0, 1, 2, 0, 2, 3],
            region,
            triangle_base: 0,
            bounds: crate::scene::Aabb::EMPTY,
        }
    }

    fn flat(w: u32, h: u32, c: [u8; 4]) -> image::RgbaImage {
        image::RgbaImage::from_pixel(w, h, image::Rgba(c))
    }

    #[test]
    fn coarse_texels_take_the_finer_colour_at_the_same_point() {
        // The finer level: two unit squares side by side at z = 0, each its own region with
        // its own UV layout.
        let fine = RenderScene::from_chunks(
            vec![
                quad(
                    [
                        [0.0, 0.0, 0.0],
                        [1.0, 0.0, 0.0],
                        [1.0, 1.0, 0.0],
                        [0.0, 1.0, 0.0],
                    ],
                    [[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]],
                    0,
                ),
                quad(
                    [
                        [1.0, 0.0, 0.0],
                        [2.0, 0.0, 0.0],
                        [2.0, 1.0, 0.0],
                        [1.0, 1.0, 0.0],
                    ],
                    [[0.25, 0.0], [0.75, 0.0], [0.75, 0.5], [0.25, 0.5]],
                    1,
                ),
            ],
            vec![flat(8, 8, [0; 4]), flat(8, 8, [0; 4])],
        )
        .unwrap();
        // The coarser level: one rectangle over both, a hair above them (within the search
        // radius), and a triangle far above that no finer surface is near.
        let coarse = RenderScene::from_chunks(
            vec![
                quad(
                    [
                        [0.0, 0.0, 1e-4],
                        [2.0, 0.0, 1e-4],
                        [2.0, 1.0, 1e-4],
                        [0.0, 1.0, 1e-4],
                    ],
                    [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
                    0,
                ),
                Chunk {
                    indices: vec![0, 1, 2],
                    ..quad(
                        [
                            [0.0, 0.0, 3.0],
                            [1.0, 0.0, 3.0],
                            [1.0, 1.0, 3.0],
                            [0.0, 0.0, 3.0],
                        ],
                        [[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.0, 0.0]],
                        1,
                    )
                },
            ],
            vec![
                flat(8, 4, [128, 128, 128, 200]),
                flat(4, 4, [10, 20, 30, 255]),
            ],
        )
        .unwrap();
        let index = SurfaceIndex::new(&fine);
        // The finer colours as a function of (region, uv), so that the expected value can be
        // worked out independently of any texture.
        let f = |uv: [f32; 2], r: u32| [uv[0], uv[1], 0.25 + 0.5 * r as f32];
        let mut colours = |uv: &[[f32; 2]], region: &[u32]| {
            Ok(uv.iter().zip(region).map(|(&uv, &r)| f(uv, r)).collect())
        };
        let (img, t) = bake_coarse(
            &coarse,
            0,
            &flat(8, 4, [128, 128, 128, 200]),
            &index,
            &mut colours,
            2,
        )
        .unwrap();
        assert_eq!(
            t,
            Transfer {
                texels_baked: 32,
                texels_kept: 0
            }
        );
        let s = SUPERSAMPLE as f32;
        for (x, y, p) in img.enumerate_pixels() {
            let mut want = [0.0f32; 3];
            for sy in 0..SUPERSAMPLE {
                for sx in 0..SUPERSAMPLE {
                    // Coarse uv → the point on the rectangle → the finer square's uv there.
                    let u = (x as f32 * s + sx as f32 + 0.5) / (8.0 * s);
                    let v = (y as f32 * s + sy as f32 + 0.5) / (4.0 * s);
                    let (px, py) = (2.0 * u, v);
                    let c = if px < 1.0 {
                        f([px, 1.0 - py], 0)
                    } else {
                        f([0.25 + 0.5 * (px - 1.0), 0.5 * py], 1)
                    };
                    (0..3).for_each(|k| want[k] += c[k] / (s * s));
                }
            }
            for k in 0..3 {
                let got = p.0[k] as f32 / 255.0;
                assert!(
                    (got - want[k]).abs() <= 0.6 / 255.0,
                    "texel {x},{y}: {p:?} for {want:?}"
                );
            }
            assert_eq!(p.0[3], 200, "alpha is kept");
        }
        // Nothing finer within the radius: the texture is left as it was.
        let far = flat(4, 4, [10, 20, 30, 255]);
        let (img, t) = bake_coarse(&coarse, 1, &far, &index, &mut colours, 2).unwrap();
        assert_eq!(t.texels_baked, 0);
        assert!(t.texels_kept > 0);
        assert_eq!(img, far);
    }

    /// `nearest` (the grid's shells and their early stop) finds what trying every triangle
    /// finds: a soup of small random triangles of varied size in three chunks, queried on the
    /// surface, near it, far from it and outside the grid, at a small and a large radius.
    #[test]
    fn nearest_is_the_nearest_of_all_triangles() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut v3 = |s: f32| Vec3::new(rng.gen(), rng.gen(), rng.gen()) * s;
        let mut chunks = Vec::new();
        for region in 0..3 {
            let mut vertices = Vec::new();
            for _ in 0..200 {
                let (a, size) = (v3(10.0), 0.05 + 2.0 * v3(1.0).x);
                for corner in [a, a + v3(size), a + v3(size)] {
                    let uv = [corner.x / 10.0, corner.y / 10.0];
                    vertices.push(RasterVertex {
                        position: corner.into(),
                        uv,
                        semantic: 0,
                    });
                }
            }
            chunks.push(Chunk {
                indices: (0..vertices.len() as u32).collect(),
                vertices,
                region,
                triangle_base: 0,
                bounds: crate::scene::Aabb::EMPTY,
            });
        }
        let scene = RenderScene::from_chunks(chunks, vec![flat(1, 1, [0; 4]); 3]).unwrap();
        let index = SurfaceIndex::new(&scene);
        let all: Vec<u32> = (0..scene.triangle_count() as u32).collect();
        let mut queries: Vec<Vec3> = (0..300).map(|_| v3(12.0) - Vec3::splat(1.0)).collect();
        // On the surface: triangle centroids.
        queries.extend(all.iter().step_by(7).map(|&t| {
            let c = index.corners(t);
            (c[0] + c[1] + c[2]) / 3.0
        }));
        for p in queries {
            for radius in [0.3, 4.0] {
                let brute = (all.iter())
                    .map(|&t| (closest_on_triangle(p, index.corners(t)).0 - p).length())
                    .filter(|&d| d <= radius)
                    .fold(None, |b: Option<f32>, d| Some(b.map_or(d, |b| b.min(d))));
                let got = index.nearest(p, radius).map(|s| s.distance);
                assert_eq!(got, brute, "{p} within {radius}");
            }
        }
    }

    #[test]
    fn closest_on_triangle_is_no_further_than_any_point_of_it() {
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f32 / (1u64 << 31) as f32) * 4.0 - 2.0
        };
        for _ in 0..300 {
            let t = [0, 1, 2].map(|_| Vec3::new(rnd(), rnd(), rnd() * 0.3));
            let p = Vec3::new(rnd(), rnd(), rnd());
            let (q, b) = closest_on_triangle(p, t);
            assert!(b.iter().all(|&w| w >= -1e-5) && (b.iter().sum::<f32>() - 1.0).abs() < 1e-4);
            assert!((t[0] * b[0] + t[1] * b[1] + t[2] * b[2] - q).length() < 1e-4);
            let n = 60;
            for i in 0..=n {
                for j in 0..=n - i {
                    let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
                    let s = t[0] * (1.0 - u - v) + t[1] * u + t[2] * v;
                    assert!((q - p).length() <= (s - p).length() + 1e-4);
                }
            }
        }
    }
}
