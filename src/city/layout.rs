//! The street layout and everything standing on it, drawn from one seeded generator.
//!
//! A grid of city blocks (near-square, surplus grid places become parks) is separated by 12 m
//! two-lane roads with crossings at the junctions. Each block has a raised 4 m sidewalk with kerbs,
//! street trees, corner lamps and pedestrians, and its inside is split into lots that hold a
//! building or a small park. A canal with stone quays runs along the +z side of the city.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::mesh::{box_sides, box_top, cross, dot, sub, Builder, Face, Group, Rects, Vec3};
use super::texture::{
    Atlas, AtlasLayout, Cell, Paint, Style, CELL_BAYS, CELL_FLOORS, FACADE_VARIANTS,
};

/// Road width (two lanes and their edge lines, as the road cell is painted).
const ROAD: f32 = 12.0;
const WALK: f32 = 4.0;
const KERB: f32 = 0.15;
const GROUND_FLOOR: f32 = 4.4;
const FLOOR: f32 = 3.2;
/// Target bay width; each wall rounds it so that a whole number of bays fits.
const BAY: f32 = 3.0;
/// Metres one paving, kerb or quay cell covers.
const SLAB: f32 = 8.0;
const WATER_CELL: f32 = 16.0;
const WATER_Y: f32 = -2.0;
const PROMENADE: f32 = 8.0;
const CANAL: f32 = 24.0;
const FAR_BANK: f32 = 12.0;
/// Lots longer than this are split again.
const MAX_LOT: f32 = 34.0;

/// How many of each thing the layout placed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    pub buildings: u32,
    pub trees: u32,
    pub cars: u32,
    pub people: u32,
    pub lamps: u32,
}

/// An axis-aligned rectangle on the ground: `x0..x1` × `z0..z1`.
#[derive(Clone, Copy, Debug)]
struct Rect {
    x0: f32,
    z0: f32,
    x1: f32,
    z1: f32,
}

impl Rect {
    fn w(&self) -> f32 {
        self.x1 - self.x0
    }
    fn d(&self) -> f32 {
        self.z1 - self.z0
    }
    fn shrink(&self, m: f32) -> Rect {
        Rect {
            x0: self.x0 + m,
            z0: self.z0 + m,
            x1: self.x1 - m,
            z1: self.z1 - m,
        }
    }
    /// The upward-facing face over the rectangle at height `y`.
    fn face(&self, y: f32) -> Face {
        Face::new(
            [self.x0, y, self.z1],
            [self.w(), 0.0, 0.0],
            [0.0, 0.0, -self.d()],
        )
    }
}

fn len(v: Vec3) -> f32 {
    dot(v, v).sqrt()
}

struct City<'a> {
    b: Builder,
    rng: ChaCha8Rng,
    layouts: &'a [AtlasLayout],
    counts: Counts,
}

/// Builds the whole city, centred on the origin, Y up, in metres.
pub fn build(seed: u64, blocks: u32, layouts: &[AtlasLayout]) -> (Builder, Counts) {
    let mut city = City {
        b: Builder::default(),
        rng: ChaCha8Rng::seed_from_u64(seed),
        layouts,
        counts: Counts::default(),
    };
    city.run(blocks);
    (city.b, city.counts)
}

impl City<'_> {
    fn cell(&self, atlas: Atlas, paint: Paint) -> Cell {
        self.layouts
            .iter()
            .find(|l| l.atlas == atlas)
            .expect("every atlas has a layout")
            .cell(paint)
    }

    fn ground(&mut self, g: Group, paint: Paint, r: Rect, y: f32, metres: f32) {
        let cell = self.cell(Atlas::Ground, paint);
        self.b.tiled(
            g,
            Atlas::Ground,
            &cell,
            r.face(y),
            r.w() / metres,
            r.d() / metres,
        );
    }

    fn run(&mut self, blocks: u32) {
        let cols = (blocks as f32).sqrt().ceil() as u32;
        let rows = blocks.div_ceil(cols);
        let widths: Vec<f32> = (0..cols).map(|_| self.rng.gen_range(58.0..86.0)).collect();
        let depths: Vec<f32> = (0..rows).map(|_| self.rng.gen_range(54.0..80.0)).collect();
        let total_w = widths.iter().sum::<f32>() + (cols + 1) as f32 * ROAD;
        let total_d = depths.iter().sum::<f32>() + (rows + 1) as f32 * ROAD;
        let full_d = total_d + PROMENADE + CANAL + FAR_BANK;
        let (x0, z0) = (-total_w / 2.0, -full_d / 2.0);
        // Road bands across x (roads running along z) and across z (roads running along x).
        let bands = |start: f32, sizes: &[f32]| {
            let mut out = vec![(start, start + ROAD)];
            for s in sizes {
                let at = out.last().expect("one band").1 + s;
                out.push((at, at + ROAD));
            }
            out
        };
        let xb = bands(x0, &widths);
        let zb = bands(z0, &depths);
        self.roads(&xb, &zb);
        for r in 0..rows {
            for c in 0..cols {
                let block = Rect {
                    x0: xb[c as usize].1,
                    z0: zb[r as usize].1,
                    x1: xb[c as usize + 1].0,
                    z1: zb[r as usize + 1].0,
                };
                self.block(block, r * cols + c >= blocks);
            }
        }
        let x1 = x0 + total_w;
        self.canal(x0, x1, z0 + total_d);
    }

    fn roads(&mut self, xb: &[(f32, f32)], zb: &[(f32, f32)]) {
        let crossing = self.cell(Atlas::Ground, Paint::Crossing);
        let road = self.cell(Atlas::Ground, Paint::Road);
        let g = Group::Streets;
        for &(xa, xe) in xb {
            for &(za, ze) in zb {
                let f = Rect {
                    x0: xa,
                    z0: za,
                    x1: xe,
                    z1: ze,
                }
                .face(0.0);
                self.b.stretched(g, Atlas::Ground, &crossing, f);
            }
        }
        // Roads along x: the cell's u runs across the road (+z), its v along it (+x).
        for &(za, _) in zb {
            for w in xb.windows(2) {
                let (start, end) = (w[0].1, w[1].0);
                let f = Face::new([start, 0.0, za], [0.0, 0.0, ROAD], [end - start, 0.0, 0.0]);
                self.b
                    .tiled(g, Atlas::Ground, &road, f, 1.0, (end - start) / ROAD);
                self.cars(
                    end - start,
                    |along, across| [start + along, za + across],
                    true,
                );
            }
        }
        // Roads along z: u across (+x), v along (−z).
        for &(xa, _) in xb {
            for w in zb.windows(2) {
                let (start, end) = (w[0].1, w[1].0);
                let f = Face::new([xa, 0.0, end], [ROAD, 0.0, 0.0], [0.0, 0.0, start - end]);
                self.b
                    .tiled(g, Atlas::Ground, &road, f, 1.0, (end - start) / ROAD);
                self.cars(
                    end - start,
                    |along, across| [xa + across, start + along],
                    false,
                );
            }
        }
    }

    /// Parks cars in both lanes of a road segment; `at(along, across)` gives ground x, z.
    fn cars(&mut self, length: f32, at: impl Fn(f32, f32) -> [f32; 2], along_x: bool) {
        const SLOT: f32 = 9.0;
        let slots = ((length - 4.0) / SLOT).floor().max(0.0) as u32;
        for lane in [0.29, 0.71] {
            for s in 0..slots {
                if !self.rng.gen_bool(0.3) {
                    continue;
                }
                let along = 2.0 + SLOT * (s as f32 + 0.5) + self.rng.gen_range(-1.5..1.5);
                let [x, z] = at(along, lane * ROAD);
                let paint = Paint::Car(self.rng.gen_range(0..4));
                self.car(x, z, along_x, paint);
            }
        }
    }

    fn car(&mut self, x: f32, z: f32, along_x: bool, paint: Paint) {
        let cell = self.cell(Atlas::Props, paint);
        // Half length and half width of the body, and the cabin's inset from its ends and sides.
        let (hl, hw) = (2.15, 0.9);
        let (lx, lz) = if along_x { (hl, hw) } else { (hw, hl) };
        let body = ([x - lx, 0.0, z - lz], [x + lx, 0.95, z + lz]);
        let (ix, iz) = if along_x { (0.7, 0.12) } else { (0.12, 0.7) };
        let cabin = (
            [x - lx + ix, 0.95, z - lz + iz],
            [x + lx - ix, 1.45, z + lz - iz],
        );
        let (g, a) = (Group::Cars, Atlas::Props);
        self.b.cuboid(
            g,
            a,
            &cell,
            [body.0, body.1],
            Rects {
                sides: [0.0, 0.5, 1.0, 1.0],
                top: [0.1, 0.55, 0.9, 0.6],
            },
        );
        self.b.cuboid(
            g,
            a,
            &cell,
            [cabin.0, cabin.1],
            Rects {
                sides: [0.0, 0.0, 1.0, 0.5],
                top: [0.1, 0.01, 0.9, 0.05],
            },
        );
        self.counts.cars += 1;
    }

    fn block(&mut self, r: Rect, park: bool) {
        let g = Group::Streets;
        let kerb = self.cell(Atlas::Ground, Paint::Kerb);
        for f in box_sides([r.x0, 0.0, r.z0], [r.x1, KERB, r.z1]) {
            self.b
                .tiled(g, Atlas::Ground, &kerb, f, len(f.du) / SLAB, 1.0);
        }
        let strips = [
            Rect {
                z0: r.z1 - WALK,
                ..r
            },
            Rect {
                z1: r.z0 + WALK,
                ..r
            },
            Rect {
                x1: r.x0 + WALK,
                z0: r.z0 + WALK,
                z1: r.z1 - WALK,
                ..r
            },
            Rect {
                x0: r.x1 - WALK,
                z0: r.z0 + WALK,
                z1: r.z1 - WALK,
                ..r
            },
        ];
        for s in strips {
            self.ground(g, Paint::Sidewalk, s, KERB, SLAB);
        }
        self.street_furniture(r);
        let mut lots = Vec::new();
        self.split(r.shrink(WALK), &mut lots);
        for lot in lots {
            if park || self.rng.gen_bool(0.12) {
                self.park(lot);
            } else {
                self.ground(Group::Streets, Paint::Courtyard, lot, KERB, SLAB);
                self.building(lot);
            }
        }
    }

    /// Street trees along every side, lamps at the corners, a few pedestrians.
    fn street_furniture(&mut self, r: Rect) {
        // Each side: its start corner, direction and inward normal on the ground.
        let sides = [
            ([r.x0, r.z0], [1.0, 0.0], [0.0, 1.0], r.w()),
            ([r.x1, r.z1], [-1.0, 0.0], [0.0, -1.0], r.w()),
            ([r.x0, r.z1], [0.0, -1.0], [1.0, 0.0], r.d()),
            ([r.x1, r.z0], [0.0, 1.0], [-1.0, 0.0], r.d()),
        ];
        for (o, dir, inward, length) in sides {
            let mut s = 7.0 + self.rng.gen_range(0.0..3.0);
            while s < length - 7.0 {
                if self.rng.gen_bool(0.8) {
                    let p = [
                        o[0] + dir[0] * s + inward[0] * 1.1,
                        o[1] + dir[1] * s + inward[1] * 1.1,
                    ];
                    let size = self.rng.gen_range(0.8..1.1);
                    self.tree(p, KERB, size);
                }
                s += self.rng.gen_range(10.0..14.0);
            }
            self.lamp([
                o[0] + dir[0] * 0.7 + inward[0] * 0.7,
                o[1] + dir[1] * 0.7 + inward[1] * 0.7,
            ]);
            for _ in 0..self.rng.gen_range(0..3) {
                let s = self.rng.gen_range(5.0..length - 5.0);
                let off = self.rng.gen_range(2.2..3.4);
                let p = [
                    o[0] + dir[0] * s + inward[0] * off,
                    o[1] + dir[1] * s + inward[1] * off,
                ];
                self.person(p);
            }
        }
    }

    /// Binary space partition of a block's inside into lots no longer than `MAX_LOT`.
    fn split(&mut self, r: Rect, out: &mut Vec<Rect>) {
        if r.w().max(r.d()) <= MAX_LOT {
            out.push(r);
            return;
        }
        let t = self.rng.gen_range(0.35..0.65);
        if r.w() >= r.d() {
            let x = r.x0 + r.w() * t;
            self.split(Rect { x1: x, ..r }, out);
            self.split(Rect { x0: x, ..r }, out);
        } else {
            let z = r.z0 + r.d() * t;
            self.split(Rect { z1: z, ..r }, out);
            self.split(Rect { z0: z, ..r }, out);
        }
    }

    fn park(&mut self, lot: Rect) {
        self.ground(Group::Streets, Paint::Grass, lot, KERB, SLAB);
        let inner = lot.shrink(2.5);
        if inner.w() <= 0.0 || inner.d() <= 0.0 {
            return;
        }
        let n = ((lot.w() * lot.d()) / 90.0).ceil() as u32;
        for _ in 0..n {
            let p = [
                self.rng.gen_range(inner.x0..=inner.x1),
                self.rng.gen_range(inner.z0..=inner.z1),
            ];
            let size = self.rng.gen_range(0.9..1.4);
            self.tree(p, KERB, size);
        }
    }

    fn building(&mut self, lot: Rect) {
        let mut set = || self.rng.gen_range(0.0..1.2);
        let fp = Rect {
            x0: lot.x0 + set(),
            z0: lot.z0 + set(),
            x1: lot.x1 - set(),
            z1: lot.z1 - set(),
        };
        if fp.w() < 6.0 || fp.d() < 6.0 {
            return;
        }
        let tower = fp.w().min(fp.d()) >= 14.0 && self.rng.gen_bool(0.15);
        let (floors, style) = if tower {
            (self.rng.gen_range(12..=22), Style::Glass)
        } else {
            let style = Style::ALL[self.rng.gen_range(0..Style::ALL.len())];
            (self.rng.gen_range(2..=8), style)
        };
        let upper = floors - 1;
        let top = KERB + GROUND_FLOOR + upper as f32 * FLOOR;
        let (g, a) = (Group::Buildings, Atlas::Facade);
        let shops = self.cell(a, Paint::Shops(style));
        let base = ([fp.x0, KERB, fp.z0], [fp.x1, KERB + GROUND_FLOOR, fp.z1]);
        let rest = ([fp.x0, KERB + GROUND_FLOOR, fp.z0], [fp.x1, top, fp.z1]);
        for (low, high) in box_sides(base.0, base.1)
            .into_iter()
            .zip(box_sides(rest.0, rest.1))
        {
            // Whole bays on each wall, the same for the shop floor and the floors above it.
            let bays = (len(low.du) / BAY).round().max(1.0);
            let reps_u = bays / CELL_BAYS as f32;
            self.b.tiled(g, a, &shops, low, reps_u, 1.0);
            let variant = self.rng.gen_range(0..FACADE_VARIANTS);
            let cell = self.cell(a, Paint::Upper(style, variant));
            self.b
                .tiled(g, a, &cell, high, reps_u, upper as f32 / CELL_FLOORS as f32);
        }
        let roofs = [Paint::RoofGravel, Paint::RoofTar, Paint::RoofMembrane];
        let roof = roofs[self.rng.gen_range(0..roofs.len())];
        let roof = self.cell(Atlas::Ground, roof);
        self.b
            .stretched(g, Atlas::Ground, &roof, box_top(rest.0, rest.1));
        // A parapet in the roof's coping colour (the cell's edge band) around the roof.
        let (t, h) = (0.3, 0.9);
        let parapets = [
            ([fp.x0, fp.z0], [fp.x1, fp.z0 + t]),
            ([fp.x0, fp.z1 - t], [fp.x1, fp.z1]),
            ([fp.x0, fp.z0 + t], [fp.x0 + t, fp.z1 - t]),
            ([fp.x1 - t, fp.z0 + t], [fp.x1, fp.z1 - t]),
        ];
        let coping = [0.0, 0.0, 0.02, 1.0];
        for (lo, hi) in parapets {
            self.b.cuboid(
                g,
                Atlas::Ground,
                &roof,
                [[lo[0], top, lo[1]], [hi[0], top + h, hi[1]]],
                Rects {
                    sides: coping,
                    top: coping,
                },
            );
        }
        // Rooftop plant: lift housings and air handlers.
        if fp.w() >= 10.0 && fp.d() >= 10.0 {
            let metal = self.cell(Atlas::Props, Paint::Metal);
            for _ in 0..self.rng.gen_range(1..=3) {
                let (sx, sz) = (self.rng.gen_range(2.0..4.0), self.rng.gen_range(2.0..4.0));
                let h = self.rng.gen_range(1.2..2.8);
                let x = self.rng.gen_range(fp.x0 + 1.5..fp.x1 - 1.5 - sx);
                let z = self.rng.gen_range(fp.z0 + 1.5..fp.z1 - 1.5 - sz);
                self.b.cuboid(
                    g,
                    Atlas::Props,
                    &metal,
                    [[x, top, z], [x + sx, top + h, z + sz]],
                    Rects {
                        sides: [0.0, 0.0, 1.0, 1.0],
                        top: [0.0, 0.0, 1.0, 1.0],
                    },
                );
            }
        }
        self.counts.buildings += 1;
    }

    /// A hexagonal trunk under an icosahedral crown.
    fn tree(&mut self, p: [f32; 2], y: f32, size: f32) {
        let (g, a) = (Group::Trees, Atlas::Props);
        let bark = self.cell(a, Paint::Bark);
        let kind = self.rng.gen_range(0..3);
        let leaves = self.cell(a, Paint::Leaves(kind));
        let trunk_h = self.rng.gen_range(2.6..3.6) * size;
        let r = 0.2 * size;
        let ring: Vec<[f32; 2]> = (0..6)
            .map(|k| {
                let t = k as f32 * std::f32::consts::TAU / 6.0;
                [p[0] + r * t.cos(), p[1] + r * t.sin()]
            })
            .collect();
        for k in 0..6 {
            // Going clockwise seen from above makes `du × up` point outwards.
            let (from, to) = (ring[(k + 1) % 6], ring[k]);
            let f = Face::new(
                [from[0], y, from[1]],
                [to[0] - from[0], 0.0, to[1] - from[1]],
                [0.0, trunk_h, 0.0],
            );
            self.b.stretched(g, a, &bark, f);
        }
        let radius = self.rng.gen_range(1.6..2.6) * size;
        let centre = [p[0], y + trunk_h + radius * 0.6, p[1]];
        let yaw: f32 = self.rng.gen_range(0.0..std::f32::consts::TAU);
        let (s, c) = yaw.sin_cos();
        let verts: Vec<Vec3> = ICOSAHEDRON_VERTS
            .iter()
            .map(|v| {
                let k = radius / ICOSAHEDRON_RADIUS;
                let (x, z) = (v[0] * c - v[2] * s, v[0] * s + v[2] * c);
                [
                    centre[0] + x * k,
                    centre[1] + v[1] * k * 1.15,
                    centre[2] + z * k,
                ]
            })
            .collect();
        let uv = [
            leaves.at(0.1, 0.95),
            leaves.at(0.9, 0.95),
            leaves.at(0.5, 0.05),
        ];
        for f in ICOSAHEDRON_FACES {
            let mut t = f.map(|i| verts[i]);
            // Make every face counter-clockwise seen from outside.
            let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
            if dot(n, sub(t[0], centre)) < 0.0 {
                t.swap(1, 2);
            }
            self.b.tri(g, a, t, uv);
        }
        self.counts.trees += 1;
    }

    fn lamp(&mut self, p: [f32; 2]) {
        let (g, a) = (Group::Lamps, Atlas::Props);
        let cell = self.cell(a, Paint::Lamp);
        let top = KERB + 6.0;
        self.b.cuboid(
            g,
            a,
            &cell,
            [
                [p[0] - 0.08, KERB, p[1] - 0.08],
                [p[0] + 0.08, top, p[1] + 0.08],
            ],
            Rects {
                sides: [0.0, 0.25, 1.0, 1.0],
                top: [0.0, 0.25, 1.0, 0.3],
            },
        );
        self.b.cuboid(
            g,
            a,
            &cell,
            [
                [p[0] - 0.3, top, p[1] - 0.3],
                [p[0] + 0.3, top + 0.25, p[1] + 0.3],
            ],
            Rects {
                sides: [0.0, 0.0, 1.0, 0.18],
                top: [0.0, 0.0, 1.0, 0.18],
            },
        );
        self.counts.lamps += 1;
    }

    fn person(&mut self, p: [f32; 2]) {
        let kind = self.rng.gen_range(0..2);
        let cell = self.cell(Atlas::Props, Paint::Person(kind));
        let h = self.rng.gen_range(1.6..1.9);
        self.b.cuboid(
            Group::People,
            Atlas::Props,
            &cell,
            [
                [p[0] - 0.25, KERB, p[1] - 0.15],
                [p[0] + 0.25, KERB + h, p[1] + 0.15],
            ],
            Rects {
                sides: [0.0, 0.0, 1.0, 1.0],
                top: [0.2, 0.0, 0.8, 0.1],
            },
        );
        self.counts.people += 1;
    }

    /// The promenade beyond the last road, the canal between two quay walls, and the far bank.
    fn canal(&mut self, x0: f32, x1: f32, z: f32) {
        let w = x1 - x0;
        let kerb = self.cell(Atlas::Ground, Paint::Kerb);
        let quay = self.cell(Atlas::Ground, Paint::Quay);
        let water = self.cell(Atlas::Ground, Paint::Water);
        let (g, a) = (Group::Water, Atlas::Ground);
        let promenade = Rect {
            x0,
            z0: z,
            x1,
            z1: z + PROMENADE,
        };
        self.b.tiled(
            Group::Streets,
            a,
            &kerb,
            Face::new([x1, 0.0, z], [-w, 0.0, 0.0], [0.0, KERB, 0.0]),
            w / SLAB,
            1.0,
        );
        self.ground(Group::Streets, Paint::Promenade, promenade, KERB, SLAB);
        let (q0, q1) = (promenade.z1, promenade.z1 + CANAL);
        let wall_h = KERB - WATER_Y;
        self.b.tiled(
            g,
            a,
            &quay,
            Face::new([x0, WATER_Y, q0], [w, 0.0, 0.0], [0.0, wall_h, 0.0]),
            w / SLAB,
            1.0,
        );
        self.b.tiled(
            g,
            a,
            &quay,
            Face::new([x1, WATER_Y, q1], [-w, 0.0, 0.0], [0.0, wall_h, 0.0]),
            w / SLAB,
            1.0,
        );
        let surface = Rect {
            x0,
            z0: q0,
            x1,
            z1: q1,
        };
        self.b.tiled(
            g,
            a,
            &water,
            surface.face(WATER_Y),
            w / WATER_CELL,
            CANAL / WATER_CELL,
        );
        let bank = Rect {
            x0,
            z0: q1,
            x1,
            z1: q1 + FAR_BANK,
        };
        self.ground(Group::Streets, Paint::Promenade, bank, KERB, SLAB);
        let mut s = 5.0;
        while s < w - 5.0 {
            self.tree([x0 + s, z + PROMENADE - 2.0], KERB, 1.0);
            self.tree([x0 + s + 4.0, q1 + 4.0], KERB, 1.1);
            s += 12.0;
        }
        let mut s = 11.0;
        while s < w - 5.0 {
            self.lamp([x0 + s, q0 - 0.8]);
            s += 24.0;
        }
    }
}

const PHI: f32 = 1.618_034;
/// `sqrt(1 + φ²)`, the circumradius of the icosahedron below.
const ICOSAHEDRON_RADIUS: f32 = 1.902_113;
const ICOSAHEDRON_VERTS: [Vec3; 12] = [
    [-1.0, PHI, 0.0],
    [1.0, PHI, 0.0],
    [-1.0, -PHI, 0.0],
    [1.0, -PHI, 0.0],
    [0.0, -1.0, PHI],
    [0.0, 1.0, PHI],
    [0.0, -1.0, -PHI],
    [0.0, 1.0, -PHI],
    [PHI, 0.0, -1.0],
    [PHI, 0.0, 1.0],
    [-PHI, 0.0, -1.0],
    [-PHI, 0.0, 1.0],
];
const ICOSAHEDRON_FACES: [[usize; 3]; 20] = [
    [0, 11, 5],
    [0, 5, 1],
    [0, 1, 7],
    [0, 7, 10],
    [0, 10, 11],
    [1, 5, 9],
    [5, 11, 4],
    [11, 10, 2],
    [10, 7, 6],
    [7, 1, 8],
    [3, 9, 4],
    [3, 4, 2],
    [3, 2, 6],
    [3, 6, 8],
    [3, 8, 9],
    [4, 9, 5],
    [2, 4, 11],
    [6, 2, 10],
    [8, 6, 7],
    [9, 8, 1],
];
