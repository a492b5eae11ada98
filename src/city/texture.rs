//! The procedural atlases: a grid of cells per atlas, each cell painted texel by texel together
//! with its semantic label, and the gutters around every cell filled with the cell's own edge so
//! that bilinear lookups and mip levels never mix two cells.

use super::Class;

/// Which atlas a face lives in. The order is the order of the glTF materials and images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Atlas {
    /// Walls of every façade style: shop floors and windowed upper floors.
    Facade,
    /// Roads, crossings, sidewalks, kerbs, grass, water, quays, promenades, roofs and courtyards.
    Ground,
    /// Trees, cars, people, lamps and rooftop plant, at half the side of the other atlases.
    Props,
}

impl Atlas {
    /// Every atlas, in material (and image) order.
    pub const ALL: [Atlas; 3] = [Atlas::Facade, Atlas::Ground, Atlas::Props];

    /// Lower-case name, the stem of the atlas's file names (`facade`, `ground`, `props`).
    pub fn name(self) -> &'static str {
        match self {
            Atlas::Facade => "facade",
            Atlas::Ground => "ground",
            Atlas::Props => "props",
        }
    }

    /// Cells across and down.
    fn grid(self) -> (u32, u32) {
        match self {
            Atlas::Facade => (4, 4),
            Atlas::Ground | Atlas::Props => (4, 3),
        }
    }

    /// Props are small on screen, so their atlas has half the side of the others.
    fn size(self, texture_size: u32) -> u32 {
        match self {
            Atlas::Props => texture_size / 2,
            _ => texture_size,
        }
    }
}

/// Façade styles; each is one row of the façade atlas.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// Red brick in courses, with mortar joints.
    Brick,
    /// Smooth sand-coloured render.
    Plaster,
    /// Grey concrete panels.
    Concrete,
    /// Curtain-wall glass, used for the towers.
    Glass,
}

impl Style {
    /// Every style, in the row order of the façade atlas.
    pub const ALL: [Style; 4] = [Style::Brick, Style::Plaster, Style::Concrete, Style::Glass];
}

/// Floors and bays one upper-façade cell shows; walls repeat it in whole bays.
pub const CELL_FLOORS: u32 = 4;
/// Window bays across one upper-façade cell, and across a shop-floor cell.
pub const CELL_BAYS: u32 = 4;
/// Upper-façade variants per style (they differ in which windows are lit).
pub const FACADE_VARIANTS: u32 = 3;

/// What one cell shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Paint {
    /// `CELL_FLOORS` × `CELL_BAYS` windows of one style.
    Upper(Style, u32),
    /// One shop floor of `CELL_BAYS` bays.
    Shops(Style),
    /// Asphalt 12 m wide (u across) by 12 m long (v along) with lane markings.
    Road,
    /// A 12 m square crossing with zebra stripes at its four sides.
    Crossing,
    /// 8 m of 1 m paving slabs.
    Sidewalk,
    /// Kerb stone faces, 8 m long.
    Kerb,
    /// Lawn of the parks (class plant).
    Grass,
    /// The canal's surface (class water).
    Water,
    /// Embankment stone, 8 m long, the full wall height.
    Quay,
    /// Large stone slabs of the harbour promenade, 8 m.
    Promenade,
    /// Whole roofs (stretched), with a coping band at the edge.
    RoofGravel,
    /// Whole dark tar roof, with a coping band at the edge.
    RoofTar,
    /// Whole pale membrane roof with welded seams, and a coping band at the edge.
    RoofMembrane,
    /// Courtyard paving, 8 m.
    Courtyard,
    /// Tree trunk bark (class plant).
    Bark,
    /// Tree crown foliage; the number picks one of three greens.
    Leaves(u32),
    /// Upper half cabin with windows, lower half painted body with the dark wheel band.
    Car(u32),
    /// Head, shirt, trousers from top to bottom.
    Person(u32),
    /// Lamp head in the top fifth, pole below.
    Lamp,
    /// Rooftop plant boxes: grey metal with grilles.
    Metal,
}

/// The cell layout of each atlas, row by row.
pub fn cells_of(atlas: Atlas) -> Vec<Paint> {
    match atlas {
        Atlas::Facade => Style::ALL
            .iter()
            .flat_map(|&s| {
                (0..FACADE_VARIANTS)
                    .map(move |v| Paint::Upper(s, v))
                    .chain([Paint::Shops(s)])
            })
            .collect(),
        Atlas::Ground => vec![
            Paint::Road,
            Paint::Crossing,
            Paint::Sidewalk,
            Paint::Kerb,
            Paint::Grass,
            Paint::Water,
            Paint::Quay,
            Paint::Promenade,
            Paint::RoofGravel,
            Paint::RoofTar,
            Paint::RoofMembrane,
            Paint::Courtyard,
        ],
        Atlas::Props => vec![
            Paint::Bark,
            Paint::Leaves(0),
            Paint::Leaves(1),
            Paint::Leaves(2),
            Paint::Car(0),
            Paint::Car(1),
            Paint::Car(2),
            Paint::Car(3),
            Paint::Person(0),
            Paint::Person(1),
            Paint::Lamp,
            Paint::Metal,
        ],
    }
}

/// One cell's usable area in atlas UV space (glTF convention: v = 0 is the top row). The gutter
/// around it holds copies of its edge texels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    /// Top-left corner of the usable area, in atlas UV.
    pub uv_min: [f32; 2],
    /// Bottom-right corner of the usable area, in atlas UV.
    pub uv_max: [f32; 2],
}

impl Cell {
    /// The atlas UV of cell-local coordinates (`[0,1]²`, v down).
    pub fn at(&self, u: f32, v: f32) -> [f32; 2] {
        [
            self.uv_min[0] + u * (self.uv_max[0] - self.uv_min[0]),
            self.uv_min[1] + v * (self.uv_max[1] - self.uv_min[1]),
        ]
    }

    /// Whether an atlas UV lies inside the cell (up to float rounding).
    pub fn contains(&self, uv: [f32; 2]) -> bool {
        const EPS: f32 = 1e-6;
        (0..2).all(|i| uv[i] >= self.uv_min[i] - EPS && uv[i] <= self.uv_max[i] + EPS)
    }
}

/// Where each cell of one atlas lies, and the image files the atlas is written to.
#[derive(Clone, Debug, PartialEq)]
pub struct AtlasLayout {
    /// Atlas this layout is of.
    pub atlas: Atlas,
    /// Side of the square image in texels.
    pub size: u32,
    /// Texels of gutter on each side of every cell.
    pub gutter: u32,
    /// Row-major, in the order of [`cells_of`].
    pub cells: Vec<Cell>,
    /// What each cell shows, in the order of `cells`.
    pub paints: Vec<Paint>,
    /// Base-colour PNG file name (RGB8).
    pub file: String,
    /// Semantic label PNG file name (8-bit grey, one [`Class`] id per texel).
    pub semantic_file: String,
}

impl AtlasLayout {
    /// The layout of `atlas` when the façade and ground atlases are `texture_size` texels square:
    /// its cell grid, gutters (size / 128, at least 2 texels) and file names.
    pub fn new(atlas: Atlas, texture_size: u32) -> Self {
        let size = atlas.size(texture_size);
        // 8 texels at 1024² keeps cells apart down to the 128² mip level.
        let gutter = (size / 128).max(2);
        let (cols, rows) = atlas.grid();
        let paints = cells_of(atlas);
        let cells = (0..paints.len() as u32)
            .map(|i| {
                let (x0, x1, y0, y1) = Self::pixel_rect(size, cols, rows, i);
                let s = size as f32;
                Cell {
                    uv_min: [(x0 + gutter) as f32 / s, (y0 + gutter) as f32 / s],
                    uv_max: [(x1 - gutter) as f32 / s, (y1 - gutter) as f32 / s],
                }
            })
            .collect();
        AtlasLayout {
            atlas,
            size,
            gutter,
            cells,
            paints,
            file: format!("{}.png", atlas.name()),
            semantic_file: format!("{}_semantic.png", atlas.name()),
        }
    }

    /// Texel columns `x0..x1` and rows `y0..y1` of cell `i` including its gutter.
    fn pixel_rect(size: u32, cols: u32, rows: u32, i: u32) -> (u32, u32, u32, u32) {
        let (c, r) = (i % cols, i / cols);
        (
            c * size / cols,
            (c + 1) * size / cols,
            r * size / rows,
            (r + 1) * size / rows,
        )
    }

    /// The cell that shows `paint`.
    pub fn cell(&self, paint: Paint) -> Cell {
        let i = self
            .paints
            .iter()
            .position(|&p| p == paint)
            .unwrap_or_else(|| panic!("{paint:?} is not in the {} atlas", self.atlas.name()));
        self.cells[i]
    }

    /// Paints the base colour (RGB8, row-major) and the semantic labels of the whole atlas.
    /// Texels outside every cell and gutter (there are none with the current grids) stay sky/0.
    pub fn paint(&self, seed: u64) -> (Vec<u8>, Vec<u8>) {
        let n = self.size as usize;
        let mut rgb = vec![0u8; n * n * 3];
        let mut label = vec![Class::Sky as u8; n * n];
        let (cols, rows) = self.atlas.grid();
        let salt = (seed ^ (seed >> 32)) as u32;
        for (i, paint) in self.paints.iter().enumerate() {
            let (x0, x1, y0, y1) = Self::pixel_rect(self.size, cols, rows, i as u32);
            let (ix0, iy0) = (x0 + self.gutter, y0 + self.gutter);
            let w = (x1 - x0 - 2 * self.gutter) as f32;
            let h = (y1 - y0 - 2 * self.gutter) as f32;
            let cell_salt = salt.wrapping_add((i as u32).wrapping_mul(0x9e37_79b9));
            for y in y0..y1 {
                // Clamping to the edge texels' centres is what fills the gutter with copies of them.
                let v = ((y as f32 + 0.5 - iy0 as f32) / h).clamp(0.5 / h, 1.0 - 0.5 / h);
                for x in x0..x1 {
                    let u = ((x as f32 + 0.5 - ix0 as f32) / w).clamp(0.5 / w, 1.0 - 0.5 / w);
                    let t = Texel {
                        u,
                        v,
                        w,
                        h,
                        salt: cell_salt,
                    };
                    let (c, class) = paint_texel(*paint, &t);
                    let k = y as usize * n + x as usize;
                    for (ch, value) in c.iter().enumerate() {
                        rgb[k * 3 + ch] = (value.clamp(0.0, 1.0) * 255.0).round() as u8;
                    }
                    label[k] = class as u8;
                }
            }
        }
        (rgb, label)
    }
}

/// One texel's position in its cell: local `u`, `v` in `[0,1]`, the cell's size in texels and a
/// per-cell hash salt.
struct Texel {
    u: f32,
    v: f32,
    w: f32,
    h: f32,
    salt: u32,
}

impl Texel {
    /// Value noise at `freq` cycles across the cell.
    fn noise(&self, freq: f32, k: u32) -> f32 {
        value_noise(self.u * freq, self.v * freq, self.salt ^ k)
    }

    /// Per-texel grain, the same size whatever the atlas resolution.
    fn grain(&self, k: u32) -> f32 {
        hash01(
            (self.u * self.w) as i32,
            (self.v * self.h) as i32,
            self.salt ^ k,
        )
    }
}

fn hash(x: i32, y: i32, s: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ s.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^ (h >> 15)
}

fn hash01(x: i32, y: i32, s: u32) -> f32 {
    (hash(x, y, s) >> 8) as f32 / (1u32 << 24) as f32
}

/// Smoothly interpolated lattice noise in `[0,1)`.
fn value_noise(x: f32, y: f32, s: u32) -> f32 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (xi, yi) = (xi as i32, yi as i32);
    let a = hash01(xi, yi, s);
    let b = hash01(xi + 1, yi, s);
    let c = hash01(xi, yi + 1, s);
    let d = hash01(xi + 1, yi + 1, s);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

type Rgb = [f32; 3];

fn rgb(r: u8, g: u8, b: u8) -> Rgb {
    [r as f32 / 255.0, g as f32 / 255.0, b as f32 / 255.0]
}

fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    std::array::from_fn(|i| a[i] + (b[i] - a[i]) * t)
}

fn scale(c: Rgb, k: f32) -> Rgb {
    c.map(|x| x * k)
}

fn inside(x: f32, lo: f32, hi: f32) -> bool {
    x >= lo && x < hi
}

fn paint_texel(paint: Paint, t: &Texel) -> (Rgb, Class) {
    match paint {
        Paint::Upper(style, variant) => upper_facade(style, variant, t),
        Paint::Shops(style) => shops(style, t),
        Paint::Road => road(t),
        Paint::Crossing => crossing(t),
        Paint::Sidewalk => (slabs(t, 8.0, 8.0, rgb(168, 166, 160), 0.08), Class::Road),
        Paint::Kerb => {
            let joint = (t.u * 8.0).fract() < 0.015;
            let c = scale(rgb(190, 188, 182), 0.9 + 0.1 * t.grain(1));
            (if joint { scale(c, 0.6) } else { c }, Class::Road)
        }
        Paint::Grass => {
            let n = 0.6 * t.noise(6.0, 2) + 0.4 * t.grain(3);
            (mix(rgb(58, 102, 40), rgb(104, 142, 60), n), Class::Plant)
        }
        Paint::Water => water(t),
        Paint::Quay => quay(t),
        Paint::Promenade => (slabs(t, 4.0, 6.0, rgb(176, 160, 138), 0.12), Class::Road),
        Paint::RoofGravel => roof(t, rgb(132, 128, 122), 0.35),
        Paint::RoofTar => roof(t, rgb(62, 62, 66), 0.15),
        Paint::RoofMembrane => {
            let seam = (t.u * 6.0).fract() < 0.02;
            let (c, class) = roof(t, rgb(196, 198, 200), 0.06);
            (if seam { scale(c, 0.85) } else { c }, class)
        }
        Paint::Courtyard => (slabs(t, 16.0, 16.0, rgb(150, 138, 126), 0.1), Class::Road),
        Paint::Bark => {
            let streak = value_noise(t.u * 24.0, t.v * 3.0, t.salt);
            (
                mix(
                    rgb(60, 42, 30),
                    rgb(104, 80, 60),
                    0.6 * streak + 0.4 * t.grain(4),
                ),
                Class::Plant,
            )
        }
        Paint::Leaves(k) => {
            let base = [rgb(46, 96, 38), rgb(70, 112, 36), rgb(36, 82, 52)][k as usize % 3];
            let n = 0.5 * t.noise(10.0, 5) + 0.3 * t.noise(30.0, 6) + 0.2 * t.grain(7);
            (scale(base, 0.65 + 0.7 * n), Class::Plant)
        }
        Paint::Car(k) => car(k, t),
        Paint::Person(k) => person(k, t),
        Paint::Lamp => {
            if t.v < 0.2 {
                (
                    mix(rgb(255, 236, 180), rgb(255, 250, 230), t.grain(8)),
                    Class::Lights,
                )
            } else {
                (
                    scale(rgb(58, 62, 66), 0.9 + 0.2 * t.grain(9)),
                    Class::Lights,
                )
            }
        }
        Paint::Metal => {
            let grille = (t.v * 20.0).fract() < 0.25 && inside(t.u, 0.1, 0.9);
            let c = scale(rgb(170, 174, 176), 0.9 + 0.15 * t.noise(4.0, 10));
            (if grille { scale(c, 0.55) } else { c }, Class::Building)
        }
    }
}

fn wall_colour(style: Style, t: &Texel) -> Rgb {
    match style {
        Style::Brick => {
            // 16 courses per floor, half-brick offset on every other course.
            let rows = CELL_FLOORS as f32 * 16.0;
            let course = t.v * rows;
            let row = course.floor() as i32;
            let along = t.u * CELL_BAYS as f32 * 5.0 + if row % 2 == 0 { 0.0 } else { 0.5 };
            let mortar = course.fract() < 0.18 || along.fract() < 0.06;
            if mortar {
                rgb(180, 172, 160)
            } else {
                let b = hash01(along.floor() as i32, row, t.salt);
                mix(rgb(132, 58, 42), rgb(170, 86, 60), b)
            }
        }
        Style::Plaster => mix(rgb(214, 192, 150), rgb(230, 214, 178), t.noise(8.0, 11)),
        Style::Concrete => {
            let seam = (t.u * CELL_BAYS as f32 / 2.0).fract() < 0.01;
            let c = mix(rgb(150, 150, 146), rgb(178, 176, 170), t.noise(12.0, 12));
            if seam {
                scale(c, 0.8)
            } else {
                c
            }
        }
        Style::Glass => rgb(92, 100, 108),
    }
}

/// Window glass: a sky reflection darkening downwards, or warm light for a lit room.
fn glass(lit: bool, ty: f32, t: &Texel) -> Rgb {
    if lit {
        mix(
            rgb(255, 214, 140),
            rgb(240, 170, 90),
            ty + 0.1 * t.grain(13),
        )
    } else {
        mix(
            rgb(120, 146, 170),
            rgb(40, 52, 66),
            ty * 0.8 + 0.2 * t.grain(14),
        )
    }
}

fn upper_facade(style: Style, variant: u32, t: &Texel) -> (Rgb, Class) {
    let fy = t.v * CELL_FLOORS as f32;
    let fx = t.u * CELL_BAYS as f32;
    let (floor, bay) = (fy.floor() as i32, fx.floor() as i32);
    let (tx, ty) = (fx.fract(), fy.fract());
    let (wx, wy) = match style {
        Style::Glass => ((0.03, 0.97), (0.12, 0.9)),
        Style::Concrete => ((0.12, 0.88), (0.25, 0.75)),
        _ => ((0.24, 0.76), (0.22, 0.74)),
    };
    let frame = match style {
        Style::Brick => rgb(236, 232, 222),
        Style::Plaster => rgb(96, 70, 52),
        Style::Concrete | Style::Glass => rgb(54, 58, 62),
    };
    if inside(tx, wx.0, wx.1) && inside(ty, wy.0, wy.1) {
        let (lx, ly) = ((tx - wx.0) / (wx.1 - wx.0), (ty - wy.0) / (wy.1 - wy.0));
        let border = 0.07;
        let mullion = (lx - 0.5).abs() < border * 0.4;
        if lx < border || lx > 1.0 - border || ly < border || ly > 1.0 - border || mullion {
            return (frame, Class::Window);
        }
        // About a quarter of the rooms are lit, a different set in each variant.
        let lit = hash01(bay, floor, variant.wrapping_mul(7919) ^ t.salt) < 0.25;
        return (glass(lit, ly, t), Class::Window);
    }
    let mut c = wall_colour(style, t);
    // A stone sill under each window and a string course at each floor line.
    if style != Style::Glass
        && inside(tx, wx.0 - 0.03, wx.1 + 0.03)
        && inside(ty, wy.1, wy.1 + 0.05)
    {
        c = rgb(200, 196, 188);
    }
    if ty < 0.025 {
        c = scale(c, 0.8);
    }
    (c, Class::Building)
}

fn shops(style: Style, t: &Texel) -> (Rgb, Class) {
    let fx = t.u * CELL_BAYS as f32;
    let bay = fx.floor() as i32;
    let tx = fx.fract();
    let plinth = rgb(70, 70, 72);
    if t.v > 0.94 {
        return (plinth, Class::Building);
    }
    if inside(t.v, 0.05, 0.2) && inside(tx, 0.04, 0.96) {
        // Illuminated shop signs in some bays.
        if hash01(bay, 0, t.salt) < 0.5 {
            let sign = [rgb(230, 60, 50), rgb(250, 200, 60), rgb(80, 180, 230)]
                [hash(bay, 1, t.salt) as usize % 3];
            let letters = (tx * 24.0).fract() < 0.5 && inside(t.v, 0.09, 0.16);
            return (
                if letters { rgb(250, 248, 240) } else { sign },
                Class::Lights,
            );
        }
        return (scale(wall_colour(style, t), 0.85), Class::Building);
    }
    if inside(t.v, 0.28, 0.92) && inside(tx, 0.08, 0.92) {
        let ly = (t.v - 0.28) / 0.64;
        let door = hash01(bay, 2, t.salt) < 0.35 && inside(tx, 0.62, 0.86);
        if door {
            return (rgb(74, 52, 38), Class::Building);
        }
        let frame = !(0.04..=0.97).contains(&ly) || !(0.11..=0.89).contains(&tx);
        if frame {
            return (rgb(40, 40, 44), Class::Window);
        }
        return (glass(hash01(bay, 3, t.salt) < 0.5, ly, t), Class::Window);
    }
    (wall_colour(style, t), Class::Building)
}

fn asphalt(t: &Texel) -> Rgb {
    let n = 0.5 * t.grain(20) + 0.3 * t.noise(8.0, 21) + 0.2 * t.noise(40.0, 22);
    mix(rgb(52, 52, 54), rgb(84, 84, 86), n)
}

fn road(t: &Texel) -> (Rgb, Class) {
    let mut c = asphalt(t);
    // Wheel tracks darken the middle of each lane.
    let lane = (t.u * 2.0).fract();
    if (lane - 0.5).abs() < 0.18 {
        c = scale(c, 0.92);
    }
    let edge = inside(t.u, 0.07, 0.085) || inside(t.u, 0.915, 0.93);
    let centre = (t.u - 0.5).abs() < 0.008 && (t.v * 2.0).fract() < 0.5;
    if edge || centre {
        c = mix(rgb(226, 224, 214), c, 0.15 * t.grain(23));
    }
    (c, Class::Road)
}

fn crossing(t: &Texel) -> (Rgb, Class) {
    let c = asphalt(t);
    let band = 0.16;
    let stripe = |along: f32| (along * 10.0).fract() < 0.5 && inside(along, 0.1, 0.9);
    let zebra = ((t.v < band || t.v > 1.0 - band) && stripe(t.u))
        || ((t.u < band || t.u > 1.0 - band) && stripe(t.v));
    let corner = (t.u < band || t.u > 1.0 - band) && (t.v < band || t.v > 1.0 - band);
    if zebra && !corner {
        (rgb(222, 220, 212), Class::Road)
    } else {
        (c, Class::Road)
    }
}

/// Rectangular slabs, `nx` × `ny` per cell, each with its own shade.
fn slabs(t: &Texel, nx: f32, ny: f32, base: Rgb, spread: f32) -> Rgb {
    let (sx, sy) = (t.u * nx, t.v * ny);
    if sx.fract() < 0.04 || sy.fract() < 0.04 {
        return scale(base, 0.7);
    }
    let k = hash01(sx.floor() as i32, sy.floor() as i32, t.salt);
    scale(base, 1.0 - spread + 2.0 * spread * k + 0.05 * t.grain(24))
}

fn water(t: &Texel) -> (Rgb, Class) {
    let ripple = value_noise(t.u * 6.0, t.v * 30.0, t.salt) * 0.6 + 0.4 * t.noise(3.0, 25);
    let sparkle = t.grain(26) > 0.996;
    let c = mix(rgb(28, 64, 78), rgb(60, 108, 120), ripple);
    (
        if sparkle {
            mix(c, rgb(190, 210, 214), 0.5)
        } else {
            c
        },
        Class::Water,
    )
}

fn quay(t: &Texel) -> (Rgb, Class) {
    // Ashlar courses, 0.6 m high on a 2.6 m wall, darker and greener near the water line.
    let course = t.v * 4.0;
    let row = course.floor() as i32;
    let along = t.u * 6.0 + if row % 2 == 0 { 0.0 } else { 0.5 };
    let joint = course.fract() < 0.05 || along.fract() < 0.03;
    let k = hash01(along.floor() as i32, row, t.salt);
    let mut c = mix(rgb(138, 130, 116), rgb(170, 160, 140), k);
    if joint {
        c = scale(c, 0.65);
    }
    if t.v > 0.8 {
        c = mix(c, rgb(52, 66, 50), (t.v - 0.8) * 4.0);
    }
    (c, Class::Road)
}

fn roof(t: &Texel, base: Rgb, speckle: f32) -> (Rgb, Class) {
    let edge = t.u.min(t.v).min(1.0 - t.u).min(1.0 - t.v);
    if edge < 0.03 {
        return (rgb(186, 182, 174), Class::Building);
    }
    let n = 1.0 - speckle + 2.0 * speckle * t.grain(27) + 0.1 * (t.noise(5.0, 28) - 0.5);
    (scale(base, n), Class::Building)
}

fn car(k: u32, t: &Texel) -> (Rgb, Class) {
    let paint = [
        rgb(170, 30, 34),
        rgb(32, 70, 150),
        rgb(226, 226, 222),
        rgb(40, 42, 46),
    ][k as usize % 4];
    let shine = 0.9 + 0.15 * t.noise(3.0, 29);
    if t.v < 0.5 {
        // Cabin: side windows between pillars.
        let ly = t.v / 0.5;
        let pillar = t.u < 0.06 || t.u > 0.94 || (t.u - 0.5).abs() < 0.03;
        if !pillar && inside(ly, 0.12, 0.9) {
            return (mix(rgb(90, 110, 128), rgb(30, 36, 44), ly), Class::Car);
        }
        return (scale(paint, shine), Class::Car);
    }
    let ly = (t.v - 0.5) / 0.5;
    if ly > 0.72 {
        return (rgb(24, 24, 26), Class::Car);
    }
    let lamp = ly < 0.3 && (t.u < 0.06 || t.u > 0.94);
    if lamp {
        return (rgb(250, 240, 210), Class::Car);
    }
    (scale(paint, shine), Class::Car)
}

fn person(k: u32, t: &Texel) -> (Rgb, Class) {
    let shirt = [rgb(200, 60, 60), rgb(60, 120, 190)][k as usize % 2];
    let trousers = [rgb(40, 44, 70), rgb(90, 84, 70)][k as usize % 2];
    let c = if t.v < 0.13 {
        rgb(214, 170, 136)
    } else if t.v < 0.52 {
        shirt
    } else if t.v < 0.95 {
        trousers
    } else {
        rgb(30, 28, 26)
    };
    (scale(c, 0.9 + 0.1 * t.grain(30)), Class::Person)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gutters_repeat_the_cell_edge() {
        let layout = AtlasLayout::new(Atlas::Ground, 256);
        let (rgb, label) = layout.paint(3);
        let n = layout.size as usize;
        let g = layout.gutter as usize;
        // The first cell's top-left inner texel and the whole gutter corner beside it agree.
        let inner = g * n + g;
        for y in 0..=g {
            for x in 0..=g {
                let k = y * n + x;
                assert_eq!(rgb[k * 3..k * 3 + 3], rgb[inner * 3..inner * 3 + 3]);
                assert_eq!(label[k], label[inner]);
            }
        }
        // Cells are separated by two gutters.
        let a = layout.cells[0];
        let b = layout.cells[1];
        let gap = (b.uv_min[0] - a.uv_max[0]) * n as f32;
        assert!((gap - 2.0 * g as f32).abs() < 1e-3, "gap {gap}");
    }
}
