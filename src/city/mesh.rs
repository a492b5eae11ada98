//! Flat-shaded triangle soup, one part per (object group, atlas), with helpers that map faces
//! into atlas cells. Every face drawn is also kept as a [`Chart`]: its planar outline and the
//! triangles that texture it, which the tiled city re-textures tile by tile.

use std::collections::BTreeMap;
use std::ops::Range;

use super::texture::{Atlas, Cell};

pub type Vec3 = [f32; 3];

/// What a part of the city is, which becomes one glTF node and mesh.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Group {
    Buildings,
    Streets,
    Water,
    Trees,
    Cars,
    People,
    Lamps,
}

impl Group {
    pub fn name(self) -> &'static str {
        match self {
            Group::Buildings => "buildings",
            Group::Streets => "streets",
            Group::Water => "water",
            Group::Trees => "trees",
            Group::Cars => "cars",
            Group::People => "people",
            Group::Lamps => "lamps",
        }
    }

    /// About how tall the things of this group stand above the ground under them: how much a
    /// coarse level of detail errs by leaving them out. `None` for the ground, the water and the
    /// buildings, which every level keeps.
    pub fn height(self) -> Option<f32> {
        match self {
            Group::Buildings | Group::Streets | Group::Water => None,
            Group::Trees => Some(8.0),
            Group::Lamps => Some(6.4),
            Group::People => Some(1.9),
            Group::Cars => Some(1.45),
        }
    }
}

/// Vertices and triangles of one glTF primitive.
#[derive(Default)]
pub struct Part {
    pub positions: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    pub uvs: Vec<[f32; 2]>,
    pub indices: Vec<u32>,
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(a: Vec3) -> Vec3 {
    let l = dot(a, a).sqrt();
    a.map(|x| x / l)
}

/// `o + du·a + dv·b`.
fn at(o: Vec3, du: Vec3, dv: Vec3, a: f32, b: f32) -> Vec3 {
    std::array::from_fn(|i| o[i] + du[i] * a + dv[i] * b)
}

/// A parallelogram face: corner `o`, edges `du` (along cell u) and `dv` (against cell v, i.e.
/// "up" in the texture). Its front side is `du × dv`, counter-clockwise as glTF wants.
#[derive(Clone, Copy)]
pub struct Face {
    pub o: Vec3,
    pub du: Vec3,
    pub dv: Vec3,
}

impl Face {
    pub fn new(o: Vec3, du: Vec3, dv: Vec3) -> Self {
        Face { o, du, dv }
    }
}

/// One planar face as drawn: its outline and the triangles of `part` that texture it.
#[derive(Clone, Debug)]
pub struct Chart {
    pub group: Group,
    pub atlas: Atlas,
    /// Corners, counter-clockwise seen from the front: a parallelogram or a triangle.
    pub outline: Vec<Vec3>,
    /// Triangle numbers in the part `(group, atlas)` (index `3t..3t+3` of its indices).
    pub triangles: Range<u32>,
}

/// The cell-local rectangles a cuboid's walls and top show.
#[derive(Clone, Copy)]
pub struct Rects {
    pub sides: [f32; 4],
    pub top: [f32; 4],
}

#[derive(Default)]
pub struct Builder {
    pub parts: BTreeMap<(Group, Atlas), Part>,
    pub charts: Vec<Chart>,
}

impl Builder {
    fn triangles_in(&self, g: Group, a: Atlas) -> u32 {
        self.parts
            .get(&(g, a))
            .map_or(0, |p| p.indices.len() as u32 / 3)
    }

    /// Records the triangles added to `(g, a)` since it had `first` as one chart.
    fn chart(&mut self, g: Group, a: Atlas, outline: Vec<Vec3>, first: u32) {
        let triangles = first..self.triangles_in(g, a);
        self.charts.push(Chart {
            group: g,
            atlas: a,
            outline,
            triangles,
        });
    }

    /// One flat triangle, `p` counter-clockwise seen from the front.
    pub fn tri(&mut self, g: Group, a: Atlas, p: [Vec3; 3], uv: [[f32; 2]; 3]) {
        let first = self.triangles_in(g, a);
        let part = self.parts.entry((g, a)).or_default();
        let n = normalize(cross(sub(p[1], p[0]), sub(p[2], p[0])));
        let base = part.positions.len() as u32;
        part.positions.extend(p);
        part.normals.extend([n; 3]);
        part.uvs.extend(uv);
        part.indices.extend([base, base + 1, base + 2]);
        self.chart(g, a, p.to_vec(), first);
    }

    /// One quad mapping the cell-local rectangle `[u0,u1]×[v0,v1]` onto `f` (v0 at the top),
    /// without a chart of its own: the callers record the face it is part of.
    fn quad(&mut self, g: Group, a: Atlas, cell: &Cell, f: Face, rect: [f32; 4]) {
        let [u0, v0, u1, v1] = rect;
        let part = self.parts.entry((g, a)).or_default();
        let n = normalize(cross(f.du, f.dv));
        let base = part.positions.len() as u32;
        part.positions.extend([
            at(f.o, f.du, f.dv, 0.0, 0.0),
            at(f.o, f.du, f.dv, 1.0, 0.0),
            at(f.o, f.du, f.dv, 1.0, 1.0),
            at(f.o, f.du, f.dv, 0.0, 1.0),
        ]);
        part.normals.extend([n; 4]);
        part.uvs.extend([
            cell.at(u0, v1),
            cell.at(u1, v1),
            cell.at(u1, v0),
            cell.at(u0, v0),
        ]);
        part.indices
            .extend([base, base + 1, base + 2, base, base + 2, base + 3]);
    }

    /// `quad` as a chart of its own.
    fn face(&mut self, g: Group, a: Atlas, cell: &Cell, f: Face, rect: [f32; 4]) {
        let first = self.triangles_in(g, a);
        self.quad(g, a, cell, f, rect);
        self.chart(g, a, outline(f), first);
    }

    /// The whole cell stretched over `f`.
    pub fn stretched(&mut self, g: Group, a: Atlas, cell: &Cell, f: Face) {
        self.face(g, a, cell, f, [0.0, 0.0, 1.0, 1.0]);
    }

    /// Covers `f` with the cell repeated `reps_u` × `reps_v` times (fractions allowed): one quad
    /// per repeat, the last one in each direction showing only part of the cell, so that no UV
    /// ever leaves the cell.
    pub fn tiled(&mut self, g: Group, a: Atlas, cell: &Cell, f: Face, reps_u: f32, reps_v: f32) {
        let first = self.triangles_in(g, a);
        let (nu, nv) = (reps_u.ceil().max(1.0) as u32, reps_v.ceil().max(1.0) as u32);
        for j in 0..nv {
            let b0 = j as f32;
            let b1 = (b0 + 1.0).min(reps_v);
            for i in 0..nu {
                let a0 = i as f32;
                let a1 = (a0 + 1.0).min(reps_u);
                let chunk = Face::new(
                    at(f.o, f.du, f.dv, a0 / reps_u, b0 / reps_v),
                    f.du.map(|x| x * (a1 - a0) / reps_u),
                    f.dv.map(|x| x * (b1 - b0) / reps_v),
                );
                // A partial repeat shows the cell's left and bottom part.
                self.quad(g, a, cell, chunk, [0.0, 1.0 - (b1 - b0), a1 - a0, 1.0]);
            }
        }
        self.chart(g, a, outline(f), first);
    }

    /// The five visible faces of an axis-aligned box (no bottom), each showing `rect` of `cell`.
    pub fn cuboid(&mut self, g: Group, a: Atlas, cell: &Cell, bounds: [Vec3; 2], rects: Rects) {
        let [min, max] = bounds;
        for f in box_sides(min, max) {
            self.face(g, a, cell, f, rects.sides);
        }
        self.face(g, a, cell, box_top(min, max), rects.top);
    }

    pub fn triangles(&self) -> u64 {
        self.parts
            .values()
            .map(|p| p.indices.len() as u64 / 3)
            .sum()
    }
}

/// The corners of `f`, counter-clockwise seen from its front.
fn outline(f: Face) -> Vec<Vec3> {
    vec![
        f.o,
        at(f.o, f.du, f.dv, 1.0, 0.0),
        at(f.o, f.du, f.dv, 1.0, 1.0),
        at(f.o, f.du, f.dv, 0.0, 1.0),
    ]
}

/// The four walls of the box `min`..`max`, each with `du` running left to right seen from
/// outside and `dv` pointing up.
pub fn box_sides(min: Vec3, max: Vec3) -> [Face; 4] {
    let (w, h, d) = (max[0] - min[0], max[1] - min[1], max[2] - min[2]);
    let up = [0.0, h, 0.0];
    [
        Face::new([min[0], min[1], max[2]], [w, 0.0, 0.0], up),
        Face::new([max[0], min[1], max[2]], [0.0, 0.0, -d], up),
        Face::new([max[0], min[1], min[2]], [-w, 0.0, 0.0], up),
        Face::new([min[0], min[1], min[2]], [0.0, 0.0, d], up),
    ]
}

/// The top of the box, `du` along +x and `dv` along −z so that it faces +y.
pub fn box_top(min: Vec3, max: Vec3) -> Face {
    Face::new(
        [min[0], max[1], max[2]],
        [max[0] - min[0], 0.0, 0.0],
        [0.0, 0.0, min[2] - max[2]],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiled_faces_stay_inside_the_cell_and_cover_the_face() {
        let cell = Cell {
            uv_min: [0.25, 0.5],
            uv_max: [0.5, 0.75],
        };
        let mut b = Builder::default();
        let f = Face::new([0.0; 3], [10.0, 0.0, 0.0], [0.0, 7.0, 0.0]);
        b.tiled(Group::Buildings, Atlas::Facade, &cell, f, 2.5, 1.75);
        let part = &b.parts[&(Group::Buildings, Atlas::Facade)];
        assert_eq!(part.indices.len() / 6, 3 * 2);
        assert!(part.uvs.iter().all(|&uv| cell.contains(uv)));
        let area: f32 = part
            .indices
            .chunks(3)
            .map(|t| {
                let p = [0, 1, 2].map(|k| part.positions[t[k] as usize]);
                let c = cross(sub(p[1], p[0]), sub(p[2], p[0]));
                0.5 * (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()
            })
            .sum();
        assert!((area - 70.0).abs() < 1e-3, "area {area}");
        assert!(part.normals.iter().all(|n| *n == [0.0, 0.0, 1.0]));
        // The texture keeps its scale: texture-space length per metre is the same in every quad.
        for q in part.indices.chunks(6) {
            let (p0, p1) = (part.positions[q[0] as usize], part.positions[q[1] as usize]);
            let (t0, t1) = (part.uvs[q[0] as usize], part.uvs[q[1] as usize]);
            let per_metre = (t1[0] - t0[0]) / (p1[0] - p0[0]);
            assert!((per_metre - 0.25 / 4.0).abs() < 1e-6);
        }
    }

    #[test]
    fn charts_hold_every_triangle_once_inside_their_outline_plane() {
        let cell = Cell {
            uv_min: [0.0, 0.0],
            uv_max: [0.5, 0.5],
        };
        let mut b = Builder::default();
        let (g, a) = (Group::Buildings, Atlas::Facade);
        b.tiled(
            g,
            a,
            &cell,
            Face::new([0.0; 3], [7.0, 0.0, 0.0], [0.0, 5.0, 0.0]),
            2.5,
            1.5,
        );
        let rects = Rects {
            sides: [0.0, 0.0, 1.0, 1.0],
            top: [0.0, 0.0, 1.0, 1.0],
        };
        b.cuboid(g, a, &cell, [[1.0, 0.0, 1.0], [2.0, 3.0, 4.0]], rects);
        b.tri(
            g,
            a,
            [[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            [[0.1; 2]; 3],
        );
        assert_eq!(b.charts.len(), 1 + 5 + 1);
        let part = &b.parts[&(g, a)];
        let mut next = 0;
        for c in &b.charts {
            assert_eq!(
                c.triangles.start, next,
                "charts are contiguous and in order"
            );
            next = c.triangles.end;
            let n = cross(
                sub(c.outline[1], c.outline[0]),
                sub(c.outline[2], c.outline[0]),
            );
            for t in c.triangles.clone() {
                for k in 0..3 {
                    let p = part.positions[part.indices[3 * t as usize + k] as usize];
                    assert!(dot(n, sub(p, c.outline[0])).abs() < 1e-4);
                }
            }
        }
        assert_eq!(next as usize, part.indices.len() / 3);
    }

    #[test]
    fn box_faces_point_outwards() {
        let (min, max) = ([0.0, 0.0, 0.0], [2.0, 3.0, 4.0]);
        let centre = [1.0, 1.5, 2.0];
        for f in box_sides(min, max).into_iter().chain([box_top(min, max)]) {
            let n = cross(f.du, f.dv);
            let mid = at(f.o, f.du, f.dv, 0.5, 0.5);
            let out = sub(mid, centre);
            assert!(n[0] * out[0] + n[1] * out[1] + n[2] * out[2] > 0.0);
        }
    }
}
