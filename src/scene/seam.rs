//! The seam graph: where one surface is cut between two charts, two regions or two tiles.
//!
//! Each region is trained through the views that see it and baked on its own, so wherever a
//! surface continues across a cut (a tile border, an atlas cell border, a box's folded edge)
//! the two sides could drift apart and show a line. The graph finds those cuts and samples
//! point pairs along them: the same 3D point seen through two (region, UV)s. Training ties the
//! pairs together with a seam term ([`crate::loss::seam`]), baking blends them
//! ([`crate::bake::charts::blend_seams`]) and `seam_delta` measures them ([`SeamGraph::delta`]).
//!
//! - **Welding.** Positions closer than `weld` × the scene's bounding-box diagonal (default
//!   1e-5: 2 mm on a 200 m city, far below any texel, far above f32 rounding of coordinates
//!   that are scene-local) are one vertex. Each position joins the first earlier one within the
//!   tolerance, looked up in the 27 grid cells around it.
//! - **Welding where tiles meet.** Tiles whose positions were quantized each in its own box
//!   (Draco, `KHR_mesh_quantization`) meet up to a quantization step apart: about 1.7 / 2^bits
//!   of the tile's size, far more than the weld tolerance on a small scene. So the open
//!   boundaries (edges of one triangle) are welded again, across chunks only: each boundary
//!   vertex joins the nearest boundary vertex of another chunk within `boundary_weld` × the
//!   smaller chunk's bounding-box diagonal (default 2e-3: positions of 10 bits and more; Draco's
//!   encoder defaults to 11, glTF-Transform's to 14), unless some chunk has a vertex on both
//!   sides (joining them would fold one of its own edges to a point). On the obj2tiles duck (Draco at 14 bits,
//!   `tiles/tests/fixtures/obj2tiles/duck`) the first weld alone finds 32 of its 455 seam
//!   edges between tiles.
//! - **Seam edges.** A 3D edge (a pair of welded vertices) used by triangles whose UVs across it
//!   differ: another region, or UVs that are not the same texels (a repeating wrap's whole-tile
//!   shift is the same texels). Edges must be shared whole: a T-junction (one side's edge split
//!   by a vertex the other lacks) is not found.
//! - **Pairs.** Along each seam edge, `samples_per_texel` pairs per texel of the finer side's
//!   UV length (at least one), at segment centres, with UVs folded as the sampler folds them.

use std::collections::HashMap;

use glam::Vec3;

use super::{RenderScene, Wrap};
use crate::error::Result;
use crate::render::sampler::{linear_to_lab, srgb_to_linear, ColourSpace, Texels};

/// How the graph is built.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SeamConfig {
    /// Weld tolerance relative to the scene's bounding-box diagonal.
    pub weld: f32,
    /// Pairs per texel of seam length, on the side with more texels along it.
    pub samples_per_texel: f32,
    /// The most pairs one edge gives (a sliver mapped across a whole texture must not flood
    /// the graph).
    pub max_per_edge: u32,
    /// Weld tolerance of open-boundary vertices of different chunks, relative to the smaller
    /// chunk's bounding-box diagonal (see the module notes).
    pub boundary_weld: f32,
}

impl Default for SeamConfig {
    fn default() -> Self {
        SeamConfig {
            weld: 1e-5,
            samples_per_texel: 1.0,
            max_per_edge: 1024,
            boundary_weld: 2e-3,
        }
    }
}

/// One side of a seam pair: a point of a region's texture.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SeamSide {
    /// Region id ([`RenderScene::regions`]) whose texture this side reads.
    pub region: u32,
    /// Folded into [0, 1]² by the region's wrap modes: what the field and the sampler are
    /// asked about.
    pub uv: [f32; 2],
}

/// The same 3D point through two sides of a seam.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SeamPair {
    /// Scene-local point on the seam edge (a segment centre) where the pair was sampled.
    pub position: [f32; 3],
    /// One side of the cut.
    pub a: SeamSide,
    /// The other side of the cut.
    pub b: SeamSide,
}

/// The seams of a scene.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SeamGraph {
    /// The weld distance used, in scene units.
    pub weld_distance: f32,
    /// Vertices after welding.
    pub welded_vertices: usize,
    /// Seam edges, and those of them between two regions (the rest cut one region's charts).
    pub edges: usize,
    /// Of the `edges`, those between two different regions.
    pub region_edges: usize,
    /// Point pairs sampled along every seam edge.
    pub pairs: Vec<SeamPair>,
}

/// One triangle's view of an edge, its ends in the order of the welded ids.
#[derive(Clone, Copy)]
struct EdgeSide {
    region: u32,
    uv: [[f32; 2]; 2],
}

/// Every triangle edge of `scene` by its welded ends (`ids`, per vertex of the chunks in order).
fn edge_sides(scene: &RenderScene, ids: &[u32]) -> HashMap<(u32, u32), Vec<EdgeSide>> {
    let mut edges: HashMap<(u32, u32), Vec<EdgeSide>> = HashMap::new();
    let mut base = 0usize;
    for c in &scene.chunks {
        for t in c.indices.chunks_exact(3) {
            for (i, j) in [(0, 1), (1, 2), (2, 0)] {
                let (vi, vj) = (t[i] as usize, t[j] as usize);
                let (wi, wj) = (ids[base + vi], ids[base + vj]);
                if wi == wj {
                    continue;
                }
                let (ui, uj) = (c.vertices[vi].uv, c.vertices[vj].uv);
                let (key, uv) = if wi < wj {
                    ((wi, wj), [ui, uj])
                } else {
                    ((wj, wi), [uj, ui])
                };
                edges.entry(key).or_default().push(EdgeSide {
                    region: c.region,
                    uv,
                });
            }
        }
        base += c.vertices.len();
    }
    edges
}

/// The second weld (module notes): joins each open-boundary vertex to the nearest one of
/// another chunk within `rel` × the smaller of their chunks' box diagonals, rewriting `ids`.
/// Two groups never join if some chunk has a vertex in each: that would fold one of its own
/// edges to a point. Returns how many welded ids it joined to another.
fn weld_boundaries(
    scene: &RenderScene,
    edges: &HashMap<(u32, u32), Vec<EdgeSide>>,
    ids: &mut [u32],
    reps: &[Vec3],
    rel: f32,
) -> usize {
    let tol = |chunk: u32| {
        let b = &scene.chunks[chunk as usize].bounds;
        if b.is_empty() {
            0.0
        } else {
            rel * b.size().length()
        }
    };
    // The boundary vertices, in id order, each with every chunk that uses it (sorted): a vertex
    // the first weld shared between chunks belongs to all of them.
    let mut chunks_of: HashMap<u32, Vec<u32>> = (edges.iter())
        .filter(|(_, s)| s.len() == 1)
        .flat_map(|(&(a, b), _)| [(a, Vec::new()), (b, Vec::new())])
        .collect();
    if chunks_of.is_empty() {
        return 0;
    }
    let mut base = 0usize;
    for (chunk, c) in scene.chunks.iter().enumerate() {
        for v in 0..c.vertices.len() {
            if let Some(list) = chunks_of.get_mut(&ids[base + v]) {
                if list.last() != Some(&(chunk as u32)) {
                    list.push(chunk as u32);
                }
            }
        }
        base += c.vertices.len();
    }
    let mut boundary: Vec<u32> = chunks_of.keys().copied().collect();
    boundary.sort_unstable();
    // A vertex's reach: the smallest tolerance of its chunks.
    let reach: HashMap<u32, f32> = (chunks_of.iter())
        .map(|(&id, chunks)| {
            (
                id,
                chunks.iter().map(|&c| tol(c)).fold(f32::INFINITY, f32::min),
            )
        })
        .collect();
    let cell = reach.values().copied().fold(0.0, f32::max);
    if cell <= 0.0 {
        return 0;
    }
    let key = |p: Vec3| (p / cell).floor().as_ivec3();
    let mut grid: HashMap<glam::IVec3, Vec<u32>> = HashMap::new();
    for &id in &boundary {
        grid.entry(key(reps[id as usize])).or_default().push(id);
    }
    let disjoint = |a: &[u32], b: &[u32]| !a.iter().any(|c| b.binary_search(c).is_ok());
    // Union-find over welded ids; each root keeps the sorted chunks of its group.
    let mut parent: Vec<u32> = (0..reps.len() as u32).collect();
    let mut group: HashMap<u32, Vec<u32>> = chunks_of.clone();
    fn root(parent: &mut [u32], mut i: u32) -> u32 {
        while parent[i as usize] != i {
            parent[i as usize] = parent[parent[i as usize] as usize];
            i = parent[i as usize];
        }
        i
    }
    let mut joined = 0;
    for &id in &boundary {
        let p = reps[id as usize];
        // The first of the nearest, in the cells' and the lists' fixed order.
        let nearest = cells_around(key(p))
            .filter_map(|n| grid.get(&n))
            .flatten()
            .map(|&other| (reps[other as usize].distance(p), other))
            .filter(|&(d, other)| {
                d <= reach[&id].min(reach[&other]) && disjoint(&chunks_of[&id], &chunks_of[&other])
            })
            .reduce(|best, c| if c.0 < best.0 { c } else { best });
        let Some((_, other)) = nearest else {
            continue;
        };
        let (a, b) = (root(&mut parent, id), root(&mut parent, other));
        if a == b || !disjoint(&group[&a], &group[&b]) {
            continue;
        }
        let (keep, gone) = (a.min(b), a.max(b));
        let mut merged = group.remove(&gone).expect("every root has a group");
        merged.extend_from_slice(&group[&keep]);
        merged.sort_unstable();
        group.insert(keep, merged);
        parent[gone as usize] = keep;
        joined += 1;
    }
    for id in ids.iter_mut() {
        *id = root(&mut parent, *id);
    }
    joined
}

/// The 27 grid cells around `c`, `c` among them: where a point within one cell's size of a
/// point in `c` lies.
fn cells_around(c: glam::IVec3) -> impl Iterator<Item = glam::IVec3> {
    (-1..=1).flat_map(move |dz| {
        (-1..=1).flat_map(move |dy| (-1..=1).map(move |dx| c + glam::IVec3::new(dx, dy, dz)))
    })
}

/// Welds positions within `tol`: returns each position's welded id and each id's position.
fn weld(positions: &[Vec3], tol: f32) -> (Vec<u32>, Vec<Vec3>) {
    let cell = |p: Vec3| (p / tol).floor().as_ivec3();
    let mut grid: HashMap<glam::IVec3, Vec<u32>> = HashMap::new();
    let mut reps: Vec<Vec3> = Vec::new();
    let mut ids = Vec::with_capacity(positions.len());
    for &p in positions {
        let c = cell(p);
        let found = cells_around(c)
            .filter_map(|n| grid.get(&n))
            .flatten()
            .copied()
            .find(|&id| reps[id as usize].distance(p) <= tol);
        let id = found.unwrap_or_else(|| {
            let id = reps.len() as u32;
            reps.push(p);
            grid.entry(c).or_default().push(id);
            id
        });
        ids.push(id);
    }
    (ids, reps)
}

/// Whether texture coordinates `a` and `b` name the same texels under `wrap`, to a thousandth
/// of a texel of a `size`-texel side.
fn same_texels(a: f32, b: f32, wrap: Wrap, size: u32) -> bool {
    let d = (a - b) as f64;
    let d = match wrap {
        Wrap::Repeat => d - d.round(),
        Wrap::MirroredRepeat => d - (d / 2.0).round() * 2.0,
        Wrap::ClampToEdge => d,
    };
    d.abs() * size as f64 <= 1e-3
}

impl SeamGraph {
    /// Finds the seams of `scene` (see the module notes).
    pub fn build(scene: &RenderScene, cfg: &SeamConfig) -> SeamGraph {
        let diagonal = if scene.bounds.is_empty() {
            0.0
        } else {
            scene.bounds.size().length()
        };
        // A degenerate scene (one point) still welds exact duplicates.
        let tol = (cfg.weld * diagonal).max(f32::MIN_POSITIVE);
        let positions: Vec<Vec3> = (scene.chunks.iter())
            .flat_map(|c| c.vertices.iter().map(|v| Vec3::from(v.position)))
            .collect();
        let (mut ids, reps) = weld(&positions, tol);
        let regions = scene.regions();
        let first = edge_sides(scene, &ids);
        let joined = weld_boundaries(scene, &first, &mut ids, &reps, cfg.boundary_weld);
        // The first map goes before the second is made: it is the graph's largest allocation.
        let edges = if joined > 0 {
            drop(first);
            edge_sides(scene, &ids)
        } else {
            first
        };
        let mut graph = SeamGraph {
            weld_distance: tol,
            welded_vertices: reps.len() - joined,
            ..SeamGraph::default()
        };
        // Sorted, so that the pairs come in the same order on every run.
        let mut keys: Vec<(u32, u32)> = edges
            .iter()
            .filter(|(_, s)| s.len() > 1)
            .map(|(&k, _)| k)
            .collect();
        keys.sort_unstable();
        for key in keys {
            let sides = &edges[&key];
            let (p0, p1) = (reps[key.0 as usize], reps[key.1 as usize]);
            let mut seam = false;
            for (k, a) in sides.iter().enumerate() {
                for b in &sides[k + 1..] {
                    let ra = &regions[a.region as usize];
                    let same = a.region == b.region
                        && (0..2).all(|e| {
                            same_texels(a.uv[e][0], b.uv[e][0], ra.wrap[0], ra.width)
                                && same_texels(a.uv[e][1], b.uv[e][1], ra.wrap[1], ra.height)
                        });
                    if same {
                        continue;
                    }
                    if !seam {
                        graph.edges += 1;
                        graph.region_edges += (a.region != b.region) as usize;
                        seam = true;
                    }
                    let texels = |s: &EdgeSide| {
                        let r = &regions[s.region as usize];
                        let du = (s.uv[1][0] - s.uv[0][0]) * r.width as f32;
                        let dv = (s.uv[1][1] - s.uv[0][1]) * r.height as f32;
                        (du * du + dv * dv).sqrt()
                    };
                    let along = texels(a).max(texels(b)) * cfg.samples_per_texel;
                    let n = (along.ceil() as u32).clamp(1, cfg.max_per_edge.max(1));
                    for s in 0..n {
                        let t = (s as f32 + 0.5) / n as f32;
                        let side = |e: &EdgeSide| {
                            let r = &regions[e.region as usize];
                            let uv: [f32; 2] =
                                std::array::from_fn(|d| e.uv[0][d] + (e.uv[1][d] - e.uv[0][d]) * t);
                            SeamSide {
                                region: e.region,
                                uv: [r.wrap[0].fold_uv(uv[0]), r.wrap[1].fold_uv(uv[1])],
                            }
                        };
                        graph.pairs.push(SeamPair {
                            position: p0.lerp(p1, t).to_array(),
                            a: side(a),
                            b: side(b),
                        });
                    }
                }
            }
        }
        graph
    }

    /// `seam_delta` of textures given one region at a time (`texture(r)`: its texels as
    /// stored, and its wrap modes), each asked for once, only for regions some pair touches.
    pub fn delta_by_region(
        &self,
        regions: usize,
        texture: impl FnMut(usize) -> Result<(Texels, [Wrap; 2])>,
    ) -> Result<f64> {
        Ok(seam_delta(self.colours_by_region(regions, texture)?))
    }

    /// The stored colour of both sides of every pair, from each region's texture (`texture(r)`,
    /// called once for each region that has a pair side).
    pub fn colours_by_region(
        &self,
        regions: usize,
        mut texture: impl FnMut(usize) -> Result<(Texels, [Wrap; 2])>,
    ) -> Result<Vec<[[f32; 3]; 2]>> {
        // The pair sides on each region, gathered once, so that each texture's samples visit
        // only its own sides rather than every pair.
        let mut sides: Vec<Vec<(usize, usize)>> = vec![Vec::new(); regions];
        for (i, p) in self.pairs.iter().enumerate() {
            for (k, side) in [p.a, p.b].iter().enumerate() {
                sides[side.region as usize].push((i, k));
            }
        }
        let mut colours = vec![[[0.0f32; 3]; 2]; self.pairs.len()];
        for (r, on) in sides.iter().enumerate().filter(|(_, on)| !on.is_empty()) {
            let (img, wrap) = texture(r)?;
            for &(i, k) in on {
                let side = if k == 0 {
                    self.pairs[i].a
                } else {
                    self.pairs[i].b
                };
                colours[i][k] = img.sample(side.uv, wrap, ColourSpace::Stored);
            }
        }
        Ok(colours)
    }

    /// `seam_delta` with `colour(side)` giving each side's stored colour ([`seam_delta`]).
    pub fn delta(&self, mut colour: impl FnMut(SeamSide) -> [f32; 3]) -> f64 {
        seam_delta(self.pairs.iter().map(|p| [colour(p.a), colour(p.b)]))
    }
}

/// `seam_delta`: the mean CIELAB ΔE*ab (CIE 1976) between the two sides of every pair, given
/// as stored (sRGB-encoded) colours and decoded to linear light before the conversion. 0 when
/// there are no pairs.
pub fn seam_delta(pairs: impl IntoIterator<Item = [[f32; 3]; 2]>) -> f64 {
    let lab = |c: [f32; 3]| linear_to_lab(c.map(srgb_to_linear));
    let (mut sum, mut n) = (0.0f64, 0usize);
    for [a, b] in pairs {
        let (a, b) = (lab(a), lab(b));
        sum += (0..3)
            .map(|k| ((a[k] - b[k]) as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        n += 1;
    }
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Chunk, RasterVertex};

    fn vertex(p: [f32; 3], uv: [f32; 2]) -> RasterVertex {
        RasterVertex {
            position: p,
            uv,
            semantic: 0,
        }
    }

    /// Two unit squares side by side along x, sharing the edge x = 1, each with its own
    /// texture (region 0 on the left, 1 on the right), plus a fold: the right square's far
    /// edge is shared with a third square standing up, in the same texture but another chart.
    fn two_tiles(offset: f32) -> RenderScene {
        let quad = |o: [f32; 3], du: [f32; 3], dv: [f32; 3], uv0: [f32; 2], s: f32| {
            let p = |a: f32, b: f32| std::array::from_fn(|k| o[k] + du[k] * a + dv[k] * b);
            vec![
                vertex(p(0.0, 0.0), uv0),
                vertex(p(1.0, 0.0), [uv0[0] + s, uv0[1]]),
                vertex(p(1.0, 1.0), [uv0[0] + s, uv0[1] + s]),
                vertex(p(0.0, 1.0), [uv0[0], uv0[1] + s]),
            ]
        };
        let chunk = |vertices: Vec<RasterVertex>, region: u32| Chunk {
            indices: vec![0, 1, 2, 0, 2, 3],
            vertices,
            region,
            triangle_base: 0,
            bounds: crate::scene::Aabb::EMPTY,
        };
        let (x, z) = ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        let left = quad([0.0; 3], x, z, [0.0, 0.0], 1.0);
        // The right tile starts where the left ends, up to `offset` away (weld tolerance).
        let right = quad([1.0 + offset, 0.0, 0.0], x, z, [0.0, 0.0], 0.5);
        let up = quad(
            [2.0 + offset, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            z,
            [0.5, 0.5],
            0.5,
        );
        let tex = |w| image::RgbaImage::new(w, w);
        RenderScene::from_chunks(
            vec![chunk(left, 0), chunk(right, 1), chunk(up, 1)],
            vec![tex(8), tex(16)],
        )
        .unwrap()
    }

    #[test]
    fn finds_the_tile_border_and_the_chart_fold() {
        let scene = two_tiles(0.0);
        let g = SeamGraph::build(&scene, &SeamConfig::default());
        // 12 corners: 4 + 4 + 4, the border's two and the fold's two shared.
        assert_eq!(g.welded_vertices, 8);
        assert_eq!((g.edges, g.region_edges), (2, 1));
        // The border is 8 texels long on the left's side, 8 on the right's (0.5 of 16):
        // 8 pairs; the fold is 8 texels on both charts of region 1.
        assert_eq!(g.pairs.len(), 16);
        let border: Vec<_> = g
            .pairs
            .iter()
            .filter(|p| p.a.region != p.b.region)
            .collect();
        assert_eq!(border.len(), 8);
        for p in &border {
            assert!((p.position[0] - 1.0).abs() < 1e-6 && p.position[1] == 0.0);
            let z = p.position[2];
            let (l, r) = if p.a.region == 0 {
                (p.a, p.b)
            } else {
                (p.b, p.a)
            };
            // Left square: u = x, v = z; the right one: u = 0.5 (x - 1), v = 0.5 z.
            assert!((l.uv[0] - 1.0).abs() < 1e-6 || l.uv[0] == 0.0, "{l:?}");
            assert!((l.uv[1] - z).abs() < 1e-6 && (r.uv[1] - 0.5 * z).abs() < 1e-6);
            assert!(r.uv[0].abs() < 1e-6);
        }
        let fold: Vec<_> = g
            .pairs
            .iter()
            .filter(|p| p.a.region == p.b.region)
            .collect();
        for p in &fold {
            assert!((p.position[0] - 2.0).abs() < 1e-6);
            let us = [p.a.uv[0], p.b.uv[0]];
            assert!(us.contains(&0.5), "{us:?}");
        }
    }

    #[test]
    fn welds_within_the_tolerance_only() {
        // 1e-6 against a diagonal of about 2.4: inside 1e-5 × diagonal, welded.
        let near = SeamGraph::build(&two_tiles(1e-6), &SeamConfig::default());
        assert_eq!(near.region_edges, 1);
        // 1e-3: forty times that tolerance, but a quantization step of a unit tile (inside
        // 2e-3 × its diagonal of √2), at the tiles' open boundaries: the second weld joins it.
        let step = SeamGraph::build(&two_tiles(1e-3), &SeamConfig::default());
        assert_eq!((step.region_edges, step.welded_vertices), (1, 8));
        assert_eq!(step.pairs.len(), 16);
        // Without the second weld, two separate borders and no seam between the tiles.
        let first_only = SeamConfig {
            boundary_weld: 0.0,
            ..SeamConfig::default()
        };
        let apart = SeamGraph::build(&two_tiles(1e-3), &first_only);
        assert_eq!((apart.region_edges, apart.welded_vertices), (0, 10));
        assert_eq!(apart.edges, 1);
        // 1e-2 is beyond both.
        let far = SeamGraph::build(&two_tiles(1e-2), &SeamConfig::default());
        assert_eq!((far.region_edges, far.welded_vertices), (0, 10));
    }

    /// The second weld never folds a chunk's own edge: chunk A's right side has two vertices
    /// 1.4e-3 apart (half the tolerance), chunk B's left side one vertex between them. Joining
    /// B's to both would make A's short edge a point, so B's joins one of them only.
    #[test]
    fn the_boundary_weld_never_joins_two_vertices_of_one_chunk() {
        let v = |x: f32, z: f32| vertex([x, 0.0, z], [x, z]);
        let d = 1.4e-3;
        let a = Chunk {
            // A fan from (0, 0) over (1, 0), (1, 0.5), (1, 0.5 + d), (1, 1), (0, 1).
            vertices: vec![
                v(0.0, 0.0),
                v(1.0, 0.0),
                v(1.0, 0.5),
                v(1.0, 0.5 + d),
                v(1.0, 1.0),
                v(0.0, 1.0),
            ],
            indices: vec![0, 1, 2, 0, 2, 3, 0, 3, 4, 0, 4, 5],
            region: 0,
            triangle_base: 0,
            bounds: crate::scene::Aabb::EMPTY,
        };
        let b = Chunk {
            // A fan from (2, 0) over (2, 1), (1, 1), (1, 0.5 + d / 2), (1, 0).
            vertices: vec![
                v(2.0, 0.0),
                v(2.0, 1.0),
                v(1.0, 1.0),
                v(1.0, 0.5 + d / 2.0),
                v(1.0, 0.0),
            ],
            indices: vec![0, 1, 2, 0, 2, 3, 0, 3, 4],
            region: 1,
            triangle_base: 0,
            bounds: crate::scene::Aabb::EMPTY,
        };
        let tex = |w| image::RgbaImage::new(w, w);
        let scene = RenderScene::from_chunks(vec![a, b], vec![tex(8), tex(8)]).unwrap();
        let g = SeamGraph::build(&scene, &SeamConfig::default());
        // 11 vertices; the first weld shares the two corners, the second B's middle one.
        assert_eq!(g.welded_vertices, 8);
    }

    /// The second weld joins chunks only: a slit inside one chunk, its sides a quantization
    /// step apart, stays open.
    #[test]
    fn the_boundary_weld_leaves_one_chunks_own_boundaries_alone() {
        let v = |x: f32, z: f32| vertex([x, 0.0, z], [x / 3.0, z]);
        // Two unit squares 1e-3 apart along x, in one chunk and one texture.
        let vertices = vec![
            v(0.0, 0.0),
            v(1.0, 0.0),
            v(1.0, 1.0),
            v(0.0, 1.0),
            v(1.001, 0.0),
            v(2.001, 0.0),
            v(2.001, 1.0),
            v(1.001, 1.0),
        ];
        let chunk = Chunk {
            indices: vec![0, 1, 2, 0, 2, 3, 4, 5, 6, 4, 6, 7],
            vertices,
            region: 0,
            triangle_base: 0,
            bounds: crate::scene::Aabb::EMPTY,
        };
        let scene = RenderScene::from_chunks(vec![chunk], vec![image::RgbaImage::new(8, 8)]);
        let g = SeamGraph::build(&scene.unwrap(), &SeamConfig::default());
        assert_eq!((g.edges, g.welded_vertices, g.pairs.len()), (0, 8, 0));
    }

    #[test]
    fn density_follows_texels_and_repeats_are_not_seams() {
        let scene = two_tiles(0.0);
        let cfg = SeamConfig {
            samples_per_texel: 2.0,
            ..SeamConfig::default()
        };
        assert_eq!(SeamGraph::build(&scene, &cfg).pairs.len(), 32);
        // One chart drawn twice over a shared edge, the second copy a whole tile over: the
        // same texels under a repeating wrap, so no seam.
        let v = vertex;
        let chunk = Chunk {
            vertices: vec![
                v([0.0, 0.0, 0.0], [0.2, 0.2]),
                v([1.0, 0.0, 0.0], [0.6, 0.2]),
                v([0.0, 1.0, 0.0], [0.2, 0.6]),
                v([0.0, 0.0, 0.0], [1.2, 1.2]),
                v([1.0, 0.0, 0.0], [1.6, 1.2]),
                v([0.0, -1.0, 0.0], [1.2, 0.8]),
            ],
            indices: vec![0, 1, 2, 3, 5, 4],
            region: 0,
            triangle_base: 0,
            bounds: crate::scene::Aabb::EMPTY,
        };
        let s = RenderScene::from_chunks(vec![chunk], vec![image::RgbaImage::new(4, 4)]).unwrap();
        let g = SeamGraph::build(&s, &SeamConfig::default());
        assert_eq!((g.welded_vertices, g.edges, g.pairs.len()), (4, 0, 0));
    }

    #[test]
    fn delta_is_the_mean_lab_distance_of_the_sides() {
        let g = SeamGraph::build(&two_tiles(0.0), &SeamConfig::default());
        // The same colour everywhere: no difference.
        assert_eq!(g.delta(|_| [0.3, 0.5, 0.7]), 0.0);
        // Region 0 black, region 1 white: ΔE*ab 100 across the border, 0 on the fold.
        let d = g.delta(|s| [s.region as f32; 3]);
        assert!((d - 50.0).abs() < 0.1, "{d}");
    }
}
