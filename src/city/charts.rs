//! Tile textures for the tiled city, made the way photogrammetry pipelines bake a tile: the faces
//! a tile holds are clipped to its footprint, packed as charts into one texture of its own at one
//! texel density, and every texel is filled from the city's atlases through the face's own
//! triangles, at the atlas mip level that matches the tile's density.

use super::mesh::{cross, dot, sub, Builder, Chart, Vec3};
use super::texture::AtlasLayout;
use crate::error::{Error, Result};

/// Texels around every packed chart, filled with its surface continued (or its nearest edge),
/// so that bilinear lookups and the first mip level of the tile texture stay inside the chart.
pub const PAD: u32 = 2;

/// Faces thinner than this along an axis lie in one of its planes (metres).
const FLAT: f32 = 1e-4;

/// A painted atlas and its box-filtered mip chain.
pub struct SourceAtlas {
    size: u32,
    /// RGB8, level 0 first.
    levels: Vec<Vec<u8>>,
    label: Vec<u8>,
}

impl SourceAtlas {
    pub fn paint(layout: &AtlasLayout, seed: u64) -> Self {
        let (rgb, label) = layout.paint(seed);
        // A level's texels may straddle two cells once they are as wide as half the gutter.
        let deepest = layout.gutter.ilog2().saturating_sub(1);
        let mut levels = vec![rgb];
        for k in 1..=deepest {
            let n = (layout.size >> k) as usize;
            let prev = &levels[k as usize - 1];
            let mut next = vec![0u8; n * n * 3];
            for y in 0..n {
                for x in 0..n {
                    for c in 0..3 {
                        let at = |dx: usize, dy: usize| {
                            prev[((2 * y + dy) * 2 * n + 2 * x + dx) * 3 + c] as u32
                        };
                        let sum = at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1);
                        next[(y * n + x) * 3 + c] = ((sum + 2) / 4) as u8;
                    }
                }
            }
            levels.push(next);
        }
        SourceAtlas {
            size: layout.size,
            levels,
            label,
        }
    }

    /// Bilinear, clamped to the edge, in linear 0..255 units of the stored sRGB values.
    fn rgb(&self, level: usize, uv: [f32; 2]) -> [f32; 3] {
        let level = level.min(self.levels.len() - 1);
        let n = (self.size >> level) as usize;
        let img = &self.levels[level];
        let fx = (uv[0] * n as f32 - 0.5).clamp(0.0, (n - 1) as f32);
        let fy = (uv[1] * n as f32 - 0.5).clamp(0.0, (n - 1) as f32);
        let (x0, y0) = (fx as usize, fy as usize);
        let (x1, y1) = ((x0 + 1).min(n - 1), (y0 + 1).min(n - 1));
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        std::array::from_fn(|c| {
            let at = |x: usize, y: usize| img[(y * n + x) * 3 + c] as f32;
            let top = at(x0, y0) + (at(x1, y0) - at(x0, y0)) * tx;
            let bottom = at(x0, y1) + (at(x1, y1) - at(x0, y1)) * tx;
            top + (bottom - top) * ty
        })
    }

    /// The class id of the texel under `uv` (class ids are never blended).
    fn label(&self, uv: [f32; 2]) -> u8 {
        let n = self.size as usize;
        let x = ((uv[0] * n as f32) as usize).min(n - 1);
        let y = ((uv[1] * n as f32) as usize).min(n - 1);
        self.label[y * n + x]
    }
}

/// A tile's footprint on the ground: city x in `lo[0]..hi[0]`, z in `lo[1]..hi[1]`. A face lying
/// in a boundary plane belongs to the tile on its far side, or to the last tile at the city edge.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    pub lo: [f32; 2],
    pub hi: [f32; 2],
    /// Whether `hi` is the city's edge along x and along z.
    pub last: [bool; 2],
}

/// The part of the convex polygon `poly` over `f` (empty if none).
pub fn clip(poly: &[Vec3], f: &Footprint) -> Vec<Vec3> {
    let mut p = poly.to_vec();
    for (k, axis) in [(0, 0), (1, 2)] {
        let (min, max) = p
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
                (a.min(v[axis]), b.max(v[axis]))
            });
        if max - min < FLAT {
            let c = min;
            if c < f.lo[k] || c > f.hi[k] || (c == f.hi[k] && !f.last[k]) {
                return Vec::new();
            }
            continue;
        }
        p = clip_half(&p, axis, f.lo[k], 1.0);
        p = clip_half(&p, axis, f.hi[k], -1.0);
        if p.len() < 3 {
            return Vec::new();
        }
    }
    if area(&p) < 1e-6 {
        return Vec::new();
    }
    p
}

/// Sutherland–Hodgman against one plane: keeps `side · (v[axis] − at) ≥ 0`.
fn clip_half(p: &[Vec3], axis: usize, at: f32, side: f32) -> Vec<Vec3> {
    let mut out = Vec::with_capacity(p.len() + 1);
    for i in 0..p.len() {
        let (a, b) = (p[i], p[(i + 1) % p.len()]);
        let (da, db) = (side * (a[axis] - at), side * (b[axis] - at));
        if da >= 0.0 {
            out.push(a);
        }
        if (da >= 0.0) != (db >= 0.0) {
            let t = da / (da - db);
            out.push(std::array::from_fn(|i| a[i] + (b[i] - a[i]) * t));
        }
    }
    out
}

fn area(p: &[Vec3]) -> f32 {
    let mut n = [0.0f32; 3];
    for i in 1..p.len().saturating_sub(1) {
        let c = cross(sub(p[i], p[0]), sub(p[i + 1], p[0]));
        n = std::array::from_fn(|k| n[k] + c[k]);
    }
    0.5 * dot(n, n).sqrt()
}

fn normalize(a: Vec3) -> Vec3 {
    let l = dot(a, a).sqrt();
    a.map(|x| x / l)
}

/// A tile's geometry: one triangle list in city coordinates (Y up, metres), UVs into its texture.
#[derive(Default)]
pub struct TileMesh {
    pub positions: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    pub uvs: Vec<[f32; 2]>,
    pub indices: Vec<u32>,
}

/// A tile's texture: RGB8 base colour and the class id of every texel, `size`² each.
pub struct TileTexture {
    pub size: u32,
    pub rgb: Vec<u8>,
    pub label: Vec<u8>,
}

/// One clipped chart in its plane: `e1` along the face's first edge, `e2` up the face.
struct Flat {
    chart: usize,
    polygon: Vec<Vec3>,
    origin: Vec3,
    e1: Vec3,
    e2: Vec3,
    normal: Vec3,
    /// Extent in the plane, metres: `a` along `e1`, `b` along `e2`.
    a: [f32; 2],
    b: [f32; 2],
}

impl Flat {
    fn new(chart: usize, c: &Chart, polygon: Vec<Vec3>) -> Flat {
        let o = c.outline[0];
        let first = sub(c.outline[1], o);
        let normal = normalize(cross(first, sub(c.outline[c.outline.len() - 1], o)));
        let e1 = normalize(first);
        let e2 = cross(normal, e1);
        let mut f = Flat {
            chart,
            polygon,
            origin: o,
            e1,
            e2,
            normal,
            a: [f32::INFINITY, f32::NEG_INFINITY],
            b: [f32::INFINITY, f32::NEG_INFINITY],
        };
        for i in 0..f.polygon.len() {
            let [a, b] = f.plane(f.polygon[i]);
            f.a = [f.a[0].min(a), f.a[1].max(a)];
            f.b = [f.b[0].min(b), f.b[1].max(b)];
        }
        f
    }

    fn plane(&self, p: Vec3) -> [f32; 2] {
        let d = sub(p, self.origin);
        [dot(d, self.e1), dot(d, self.e2)]
    }

    /// Its packed size in texels at `density` texels per metre, padding included.
    fn texels(&self, density: f32) -> [u32; 2] {
        let side = |e: [f32; 2]| ((e[1] - e[0]) * density).ceil().max(1.0) as u32 + 2 * PAD;
        [side(self.a), side(self.b)]
    }
}

/// Shelf packing, tallest first: each chart's top-left texel, or `None` if they do not fit.
fn pack(flats: &[Flat], order: &[usize], density: f32, size: u32) -> Option<Vec<[u32; 2]>> {
    let mut at = vec![[0u32; 2]; flats.len()];
    let (mut x, mut y, mut row) = (0u32, 0u32, 0u32);
    for &i in order {
        let [w, h] = flats[i].texels(density);
        if w > size {
            return None;
        }
        if x + w > size {
            (x, y, row) = (0, y + row, 0);
        }
        if y + h > size {
            return None;
        }
        at[i] = [x, y];
        x += w;
        row = row.max(h);
    }
    Some(at)
}

/// Barycentric coordinates of `p` in the 2D triangle `t` (`None` if it is degenerate).
fn barycentric(t: &[[f32; 2]; 3], p: [f32; 2]) -> Option<[f32; 3]> {
    let (v0, v1) = (
        [t[1][0] - t[0][0], t[1][1] - t[0][1]],
        [t[2][0] - t[0][0], t[2][1] - t[0][1]],
    );
    let v2 = [p[0] - t[0][0], p[1] - t[0][1]];
    let den = v0[0] * v1[1] - v1[0] * v0[1];
    if den.abs() < 1e-12 {
        return None;
    }
    let b1 = (v2[0] * v1[1] - v1[0] * v2[1]) / den;
    let b2 = (v0[0] * v2[1] - v2[0] * v0[1]) / den;
    Some([1.0 - b1 - b2, b1, b2])
}

/// The point of the 2D triangle `t` nearest to `p`, as barycentric coordinates.
fn nearest(t: &[[f32; 2]; 3], p: [f32; 2]) -> [f32; 3] {
    if let Some(b) = barycentric(t, p) {
        if b.iter().all(|&x| x >= 0.0) {
            return b;
        }
    }
    let mut best = (f32::INFINITY, [1.0, 0.0, 0.0]);
    for (i, j) in [(0, 1), (1, 2), (2, 0)] {
        let d = [t[j][0] - t[i][0], t[j][1] - t[i][1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        let s = if len2 > 0.0 {
            (((p[0] - t[i][0]) * d[0] + (p[1] - t[i][1]) * d[1]) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q = [t[i][0] + d[0] * s, t[i][1] + d[1] * s];
        let dist = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
        if dist < best.0 {
            let mut b = [0.0; 3];
            b[i] = 1.0 - s;
            b[j] = s;
            best = (dist, b);
        }
    }
    best.1
}

/// One source triangle of a chart in tile-texel space, with its atlas UVs and mip level.
struct Source {
    texel: [[f32; 2]; 3],
    uv: [[f32; 2]; 3],
    level: usize,
}

impl Source {
    fn uv(&self, b: [f32; 3]) -> [f32; 2] {
        std::array::from_fn(|k| b[0] * self.uv[0][k] + b[1] * self.uv[1][k] + b[2] * self.uv[2][k])
    }
}

/// A tile texture being filled, and which of its texels are.
struct Canvas {
    tex: TileTexture,
    covered: Vec<bool>,
}

impl Canvas {
    fn covered(&self, px: usize, py: usize) -> bool {
        self.covered[py * self.tex.size as usize + px]
    }

    /// Texel `(px, py)` shows the point `b` of `src`.
    fn put(&mut self, atlas: &SourceAtlas, px: usize, py: usize, src: &Source, b: [f32; 3]) {
        let uv = src.uv(b);
        let c = atlas.rgb(src.level, uv);
        let k = py * self.tex.size as usize + px;
        for (ch, v) in c.iter().enumerate() {
            self.tex.rgb[k * 3 + ch] = v.round().clamp(0.0, 255.0) as u8;
        }
        self.tex.label[k] = atlas.label(uv);
        self.covered[k] = true;
    }
}

fn area2(t: &[[f32; 2]; 3]) -> f32 {
    ((t[1][0] - t[0][0]) * (t[2][1] - t[0][1]) - (t[2][0] - t[0][0]) * (t[1][1] - t[0][1])).abs()
}

/// Clips the charts `ids` of `builder` that `keep` accepts to `footprint`, packs them into one
/// `size`² texture and fills it from `sources` (one per atlas, in `Atlas::ALL` order). `None`
/// when no kept chart reaches into the footprint.
pub fn bake_tile(
    builder: &Builder,
    ids: &[u32],
    footprint: &Footprint,
    keep: impl Fn(&Chart) -> bool,
    sources: &[SourceAtlas],
    size: u32,
) -> Result<Option<(TileMesh, TileTexture)>> {
    let flats: Vec<Flat> = ids
        .iter()
        .map(|&i| (i as usize, &builder.charts[i as usize]))
        .filter(|(_, c)| keep(c))
        .filter_map(|(i, c)| {
            let p = clip(&c.outline, footprint);
            (!p.is_empty()).then(|| Flat::new(i, c, p))
        })
        .collect();
    if flats.is_empty() {
        return Ok(None);
    }
    // Tallest first; ties by chart number so that the packing is reproducible.
    let mut order: Vec<usize> = (0..flats.len()).collect();
    let height = |f: &Flat| f.b[1] - f.b[0];
    order.sort_by(|&i, &j| {
        height(&flats[j])
            .total_cmp(&height(&flats[i]))
            .then(flats[i].chart.cmp(&flats[j].chart))
    });
    // The densest packing that fits, found by bisection below the density that would fill the
    // texture without any padding.
    let metres: f32 = flats
        .iter()
        .map(|f| (f.a[1] - f.a[0]) * (f.b[1] - f.b[0]))
        .sum();
    let (mut lo, mut hi) = (0.0f32, size as f32 / metres.max(1e-6).sqrt());
    let mut placed = pack(&flats, &order, lo, size).ok_or_else(|| {
        Error::InvalidInput(format!(
            "a {size}² tile texture cannot hold the tile's {} faces even at one texel each: \
             use a larger --tile-texture-size or more --tiles-per-side",
            flats.len()
        ))
    })?;
    for _ in 0..24 {
        let mid = 0.5 * (lo + hi);
        match pack(&flats, &order, mid, size) {
            Some(p) => (lo, placed) = (mid, p),
            None => hi = mid,
        }
    }
    let density = lo;
    let n = size as usize;
    let mut canvas = Canvas {
        tex: TileTexture {
            size,
            rgb: vec![0; n * n * 3],
            label: vec![0; n * n],
        },
        covered: vec![false; n * n],
    };
    let mut mesh = TileMesh::default();
    for (f, &[x, y]) in flats.iter().zip(&placed) {
        let chart = &builder.charts[f.chart];
        let to_texel = |p: Vec3| {
            let [a, b] = f.plane(p);
            [
                x as f32 + PAD as f32 + (a - f.a[0]) * density,
                y as f32 + PAD as f32 + (f.b[1] - b) * density,
            ]
        };
        let base = mesh.positions.len() as u32;
        for &p in &f.polygon {
            let t = to_texel(p);
            mesh.positions.push(p);
            mesh.normals.push(f.normal);
            mesh.uvs.push([t[0] / size as f32, t[1] / size as f32]);
        }
        for i in 1..f.polygon.len() as u32 - 1 {
            mesh.indices.extend([base, base + i, base + i + 1]);
        }
        let part = &builder.parts[&(chart.group, chart.atlas)];
        let atlas = &sources[chart.atlas as usize];
        let triangles: Vec<Source> = chart
            .triangles
            .clone()
            .map(|t| {
                let k = 3 * t as usize;
                let v = [0, 1, 2].map(|j| part.indices[k + j] as usize);
                let texel = v.map(|i| to_texel(part.positions[i]));
                let uv = v.map(|i| part.uvs[i]);
                // Atlas texels per tile texel, as a mip level of the atlas.
                let s = atlas.size as f32;
                let ratio = (area2(&uv) * s * s / area2(&texel).max(1e-12)).sqrt();
                let level = ratio.max(1.0).log2().floor() as usize;
                Source { texel, uv, level }
            })
            .collect();
        let [w, h] = f.texels(density);
        let (x1, y1) = ((x + w) as usize, (y + h) as usize);
        // Texels whose centre lies on a triangle show it.
        for src in &triangles {
            let t = &src.texel;
            let min = |k: usize| t.iter().map(|p| p[k]).fold(f32::INFINITY, f32::min);
            let max = |k: usize| t.iter().map(|p| p[k]).fold(f32::NEG_INFINITY, f32::max);
            let bx0 = (min(0).floor() as usize).clamp(x as usize, x1);
            let by0 = (min(1).floor() as usize).clamp(y as usize, y1);
            let bx1 = (max(0).ceil() as usize).clamp(x as usize, x1);
            let by1 = (max(1).ceil() as usize).clamp(y as usize, y1);
            for py in by0..by1 {
                for px in bx0..bx1 {
                    if canvas.covered(px, py) {
                        continue;
                    }
                    let centre = [px as f32 + 0.5, py as f32 + 0.5];
                    if let Some(b) = barycentric(t, centre) {
                        if b.iter().all(|&v| v >= -1e-5) {
                            canvas.put(atlas, px, py, src, b);
                        }
                    }
                }
            }
        }
        // The rest of the chart's rectangle (padding, and faces thinner than a texel) shows the
        // nearest point of the face.
        for py in y as usize..y1 {
            for px in x as usize..x1 {
                if canvas.covered(px, py) {
                    continue;
                }
                let centre = [px as f32 + 0.5, py as f32 + 0.5];
                let mut best = (f32::INFINITY, 0, [1.0, 0.0, 0.0]);
                for (i, src) in triangles.iter().enumerate() {
                    let b = nearest(&src.texel, centre);
                    let q = std::array::from_fn::<f32, 2, _>(|k| {
                        b[0] * src.texel[0][k] + b[1] * src.texel[1][k] + b[2] * src.texel[2][k]
                    });
                    let d = (q[0] - centre[0]).powi(2) + (q[1] - centre[1]).powi(2);
                    if d < best.0 {
                        best = (d, i, b);
                    }
                }
                canvas.put(atlas, px, py, &triangles[best.1], best.2);
            }
        }
    }
    Ok(Some((mesh, canvas.tex)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x0: f32, z0: f32, x1: f32, z1: f32) -> Footprint {
        Footprint {
            lo: [x0, z0],
            hi: [x1, z1],
            last: [false; 2],
        }
    }

    #[test]
    fn clipping_keeps_the_part_over_the_footprint() {
        // A 10 m square of ground over a footprint that holds a quarter of it.
        let ground = vec![
            [0.0, 0.0, 10.0],
            [10.0, 0.0, 10.0],
            [10.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ];
        let p = clip(&ground, &square(5.0, 5.0, 20.0, 20.0));
        assert!((area(&p) - 25.0).abs() < 1e-4, "{p:?}");
        assert!(clip(&ground, &square(10.0, 0.0, 20.0, 10.0)).is_empty());
        // A wall in the plane x = 5 belongs to the tile starting there, not the one ending there.
        let wall = vec![
            [5.0, 0.0, 1.0],
            [5.0, 0.0, 3.0],
            [5.0, 4.0, 3.0],
            [5.0, 4.0, 1.0],
        ];
        assert!(clip(&wall, &square(0.0, 0.0, 5.0, 10.0)).is_empty());
        assert_eq!(clip(&wall, &square(5.0, 0.0, 9.0, 10.0)).len(), 4);
        let edge = Footprint {
            last: [true, false],
            ..square(0.0, 0.0, 5.0, 10.0)
        };
        assert_eq!(clip(&wall, &edge).len(), 4);
    }

    #[test]
    fn nearest_points_lie_on_the_triangle() {
        let t = [[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]];
        let b = nearest(&t, [1.0, 1.0]);
        assert!((b[1] - 0.25).abs() < 1e-6 && (b[2] - 0.25).abs() < 1e-6);
        let b = nearest(&t, [6.0, -1.0]);
        assert!((b[1] - 1.0).abs() < 1e-6, "{b:?}");
        let b = nearest(&t, [3.0, 3.0]);
        assert!(
            (b[1] - 0.5).abs() < 1e-6 && (b[2] - 0.5).abs() < 1e-6,
            "{b:?}"
        );
        assert!(b.iter().all(|&x| x >= 0.0));
    }
}
