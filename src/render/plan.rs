//! View planning (paper §3.1 pivot-based view planning, §3.3 multi-scale progressive levels).
//!
//! 1. Pivot positions: `pivots` points spread uniformly (by area, stratified) over the top and
//!    the four side faces of the scene's bounding box, grown outward and upward (not downward:
//!    the side faces start at the scene's lowest point) by `offset` × its diagonal. The box is
//!    taken in an up-aligned frame (the scene's up axis and two horizontal axes).
//! 2. Sub-regions: k-means (k = `regions`) over area-weighted triangle centroids; the cluster
//!    centroids are the look-at targets. Pivot views = every position × every target.
//! 3. Levels: `levels` levels with the FoV going uniformly from `fov_start` to `fov_end`. Level
//!    0 holds the pivot views themselves, then every level is filled with novel views up to its
//!    count (`views_per_level`, by default P·r·(l + 1): more views as they zoom in).
//! 4. A novel view picks a pivot view, then a pivot view (of a random target) at each of the two
//!    pivot positions nearest its own, as the control points of a quadratic Bezier curve for the
//!    eye and for the target; it takes a random point on it, then shifts the camera along its
//!    own right and up axes by amounts uniform in [−α, α] · dist_cam (dist_cam: eye to scene
//!    centre).
//!
//! Everything is drawn from one ChaCha8 stream seeded by `seed`, so a plan is reproducible.
//!
//! `views.json` (version 1) holds `origin` (world position of the local frame, f64), `up`,
//! `width`/`height`, the `config`, and `views`, each with `index`, `level`, `kind`
//! (`pivot`/`novel`), `parents` (indices into `views` of the pivot views it came from; a pivot
//! names itself), `camera` (local-frame `eye`, `target`, `up`, `fov_y` radians, `aspect`,
//! `near`, `far`), `intrinsics` (`fx`, `fy`, `cx`, `cy` in pixels) and `world_to_camera`
//! (column-major 4×4, local frame, OpenGL/Vulkan right-handed camera looking down −Z).

use std::path::Path;

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::render::camera::Camera;
use crate::scene::RenderScene;

/// Version of `views.json` this build writes and reads (see the module doc).
pub const PLAN_VERSION: u32 = 1;

/// The planner's knobs (paper §3.1, §3.3); stored in `views.json` with the plan it made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanConfig {
    /// P: pivot camera positions.
    pub pivots: usize,
    /// r: sub-regions (look-at targets).
    pub regions: usize,
    /// N: progressive levels, the FoV going uniformly from `fov_start` to `fov_end` over them
    /// (default 5).
    pub levels: usize,
    /// Degrees.
    pub fov_start: f32,
    /// FoV of the last level in degrees (default 20; level 0 uses `fov_start`, default 90).
    pub fov_end: f32,
    /// Views per level (pivots included in level 0); empty for the default P·r·(l + 1).
    pub views_per_level: Vec<usize>,
    /// α: novel views are shifted along their right and up axes by up to α · dist_cam (default
    /// 0.25).
    pub alpha: f32,
    /// Square render resolution in pixels.
    pub resolution: u32,
    /// How far the pivot box is grown outward, as a fraction of the scene's diagonal.
    pub offset: f32,
    /// Seed of the ChaCha8 stream every random choice is drawn from.
    pub seed: u64,
}

impl Default for PlanConfig {
    fn default() -> Self {
        PlanConfig {
            pivots: 12,
            regions: 4,
            levels: 5,
            fov_start: 90.0,
            fov_end: 20.0,
            views_per_level: Vec::new(),
            alpha: 0.25,
            resolution: 256,
            offset: 0.25,
            seed: 0,
        }
    }
}

impl PlanConfig {
    fn level_counts(&self) -> Vec<usize> {
        if self.views_per_level.is_empty() {
            (0..self.levels)
                .map(|l| self.pivots * self.regions * (l + 1))
                .collect()
        } else {
            self.views_per_level.clone()
        }
    }

    /// Errors on a plan that cannot be made, naming the flags (`plan`'s and `stylize`'s).
    pub(crate) fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidInput(m));
        if self.pivots == 0 || self.regions == 0 || self.levels == 0 {
            return bad("--pivots, --regions and --levels must be at least 1".into());
        }
        if !self.views_per_level.is_empty() && self.views_per_level.len() != self.levels {
            return bad(format!(
                "{} views-per-level counts for {} levels",
                self.views_per_level.len(),
                self.levels
            ));
        }
        if let Some(&n) = self.views_per_level.first() {
            if n < self.pivots * self.regions {
                return bad(format!(
                    "level 0 holds the {} pivot views; views-per-level[0] = {n} is fewer",
                    self.pivots * self.regions
                ));
            }
        }
        for f in [self.fov_start, self.fov_end] {
            if !(f > 0.0 && f < 180.0) {
                return bad(format!("field of view {f}° is outside (0, 180)"));
            }
        }
        if self.alpha.is_nan()
            || self.alpha < 0.0
            || self.offset.is_nan()
            || self.offset < 0.0
            || self.resolution == 0
        {
            return bad("alpha and offset must be ≥ 0 and resolution ≥ 1".into());
        }
        Ok(())
    }
}

/// How a view was made (`pivot`/`novel` in `views.json`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViewKind {
    /// One of the P × r pivot views: a pivot position looking at a sub-region centroid (level 0).
    Pivot,
    /// A view on a quadratic Bezier curve with three pivot views as control points, then shifted
    /// by up to α · dist_cam.
    Novel,
}

/// Pinhole intrinsics of a view in pixels, at the plan's resolution.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x, in pixels.
    pub fx: f32,
    /// Focal length along y, in pixels.
    pub fy: f32,
    /// Principal point x, in pixels from the left edge (the image centre).
    pub cx: f32,
    /// Principal point y, in pixels from the top edge (the image centre).
    pub cy: f32,
}

/// One planned training view: its camera and where it came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct View {
    /// Position of this view in [`ViewPlan::views`].
    pub index: usize,
    /// Progressive level, 0 (the pivots' level, at `fov_start`) to N − 1 (at `fov_end`).
    pub level: usize,
    /// Pivot or novel.
    pub kind: ViewKind,
    /// Indices into [`ViewPlan::views`] of the pivot views it was made from, sorted and
    /// deduplicated; a pivot view names itself.
    pub parents: Vec<usize>,
    camera: Camera,
    /// Focal lengths and principal point in pixels, derived from the camera.
    pub intrinsics: Intrinsics,
    /// Scene-local → camera matrix, column-major 4×4 (right-handed, looking down −Z); the same
    /// as `camera().view()`, stored for other tools.
    pub world_to_camera: [f32; 16],
}

impl View {
    pub(crate) fn new(
        index: usize,
        level: usize,
        kind: ViewKind,
        parents: Vec<usize>,
        camera: Camera,
        res: u32,
    ) -> View {
        let [fx, fy, cx, cy] = camera.intrinsics(res, res);
        View {
            index,
            level,
            kind,
            parents,
            camera,
            intrinsics: Intrinsics { fx, fy, cx, cy },
            world_to_camera: camera.view().to_cols_array(),
        }
    }

    /// The view's camera, in scene-local coordinates.
    pub fn camera(&self) -> Camera {
        self.camera
    }
}

/// A view plan, as `stylecity plan` writes it to `views.json`: every view of every level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewPlan {
    /// File-format version, [`PLAN_VERSION`].
    pub version: u32,
    /// World position of the scene-local frame's origin (the scene's `origin`), in f64.
    pub origin: [f64; 3],
    /// Scene up axis as a unit vector in the local frame.
    pub up: [f32; 3],
    /// Render width in pixels (the config's `resolution`).
    pub width: u32,
    /// Render height in pixels (equal to the width: views are square).
    pub height: u32,
    /// Configuration the plan was made with.
    pub config: PlanConfig,
    /// All views, level by level; the pivot views come first, indices `0..P·r`.
    pub views: Vec<View>,
}

impl ViewPlan {
    /// The P × r pivot views, in order.
    pub fn pivot_views(&self) -> impl Iterator<Item = &View> {
        self.views.iter().filter(|v| v.kind == ViewKind::Pivot)
    }

    /// Writes the plan as pretty-printed JSON, atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_vec_pretty(self)
            .map_err(|e| Error::InvalidInput(format!("cannot encode the plan: {e}")))?;
        crate::io::write_atomic(path, |w| std::io::Write::write_all(w, &text))
    }

    /// Reads a `views.json`; another version than [`PLAN_VERSION`] is a format error.
    pub fn load(path: &Path) -> Result<ViewPlan> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let plan: ViewPlan =
            serde_json::from_slice(&bytes).map_err(|e| Error::format(path, e.to_string()))?;
        if plan.version != PLAN_VERSION {
            return Err(Error::format(
                path,
                format!(
                    "view plan version {} (this build reads {PLAN_VERSION})",
                    plan.version
                ),
            ));
        }
        Ok(plan)
    }
}

/// An orthonormal frame with `up` as its third axis.
fn frame(up: Vec3) -> [Vec3; 3] {
    // Prefer the X axis as the first horizontal one so that boxes stay aligned with the data.
    let x = if up.x.abs() < 0.9 { Vec3::X } else { Vec3::Y };
    let e1 = (x - up * up.dot(x)).normalize();
    [e1, up.cross(e1), up]
}

/// The `i`-th element of the base-`b` van der Corput sequence.
fn radical_inverse(mut i: u64, b: u64) -> f32 {
    let (mut f, mut r) = (1.0f64, 0.0f64);
    while i > 0 {
        f /= b as f64;
        r += f * (i % b) as f64;
        i /= b;
    }
    r as f32
}

/// Pivot positions spread over the top and side faces of the box `lo`..`hi` (frame
/// coordinates: two horizontal axes, then up).
fn pivot_positions(
    lo: Vec3,
    hi: Vec3,
    axes: &[Vec3; 3],
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec3> {
    let to_local = |q: Vec3| axes[0] * q.x + axes[1] * q.y + axes[2] * q.z;
    let mid = (lo + hi) * 0.5;
    let h = (hi - lo) * 0.5;
    // Faces as (centre, two spanning half-vectors) in frame coordinates: top, ±e1, ±e2.
    let faces = [
        (Vec3::new(mid.x, mid.y, hi.z), Vec3::X * h.x, Vec3::Y * h.y),
        (Vec3::new(hi.x, mid.y, mid.z), Vec3::Y * h.y, Vec3::Z * h.z),
        (Vec3::new(lo.x, mid.y, mid.z), Vec3::Y * h.y, Vec3::Z * h.z),
        (Vec3::new(mid.x, hi.y, mid.z), Vec3::X * h.x, Vec3::Z * h.z),
        (Vec3::new(mid.x, lo.y, mid.z), Vec3::X * h.x, Vec3::Z * h.z),
    ];
    let areas: Vec<f32> = faces.iter().map(|f| f.1.length() * f.2.length()).collect();
    let total: f32 = areas.iter().sum();
    // A random rotation of a stratified sequence: uniform by area, reproducible, and spread.
    let shift: [f32; 3] = [rng.gen(), rng.gen(), rng.gen()];
    (0..n)
        .map(|i| {
            let a = ((i as f32 + 0.5) / n as f32 + shift[0]).fract() * total;
            let mut face = 0;
            let mut acc = 0.0;
            while face + 1 < faces.len() && acc + areas[face] < a {
                acc += areas[face];
                face += 1;
            }
            let s = (radical_inverse(i as u64 + 1, 2) + shift[1]).fract() * 2.0 - 1.0;
            let t = (radical_inverse(i as u64 + 1, 3) + shift[2]).fract() * 2.0 - 1.0;
            let (c, u, v) = faces[face];
            to_local(c + u * s + v * t)
        })
        .collect()
}

/// At most this many triangle centroids feed the k-means.
const KMEANS_SAMPLES: usize = 20_000;

/// k-means over area-weighted triangle centroids: the look-at targets.
fn region_targets(scene: &RenderScene, k: usize, rng: &mut ChaCha8Rng) -> Vec<Vec3> {
    let total = scene.triangle_count();
    let stride = total.div_ceil(KMEANS_SAMPLES).max(1);
    let mut pts = Vec::new();
    let mut i = 0usize;
    for c in &scene.chunks {
        for t in c.indices.chunks_exact(3) {
            if i.is_multiple_of(stride) {
                let p = |j: u32| Vec3::from(c.vertices[j as usize].position);
                let (a, b, d) = (p(t[0]), p(t[1]), p(t[2]));
                let area = (b - a).cross(d - a).length() * 0.5;
                if area > 0.0 {
                    pts.push(((a + b + d) / 3.0, area));
                }
            }
            i += 1;
        }
    }
    if pts.is_empty() {
        return vec![scene.bounds.center(); k];
    }
    // k-means++ seeding, then Lloyd iterations.
    let mut centres = vec![pts[rng.gen_range(0..pts.len())].0];
    while centres.len() < k {
        let d2: Vec<f32> = pts
            .iter()
            .map(|(p, w)| {
                w * centres
                    .iter()
                    .map(|c| c.distance_squared(*p))
                    .fold(f32::MAX, f32::min)
            })
            .collect();
        let sum: f32 = d2.iter().sum();
        if sum <= 0.0 {
            centres.push(centres[0]);
            continue;
        }
        let mut pick = rng.gen::<f32>() * sum;
        let mut j = 0;
        while j + 1 < d2.len() && pick > d2[j] {
            pick -= d2[j];
            j += 1;
        }
        centres.push(pts[j].0);
    }
    for _ in 0..16 {
        let mut sums = vec![(Vec3::ZERO, 0.0f32); k];
        for (p, w) in &pts {
            let j = (0..k)
                .min_by(|&a, &b| {
                    centres[a]
                        .distance_squared(*p)
                        .total_cmp(&centres[b].distance_squared(*p))
                })
                .unwrap_or(0);
            sums[j].0 += *p * *w;
            sums[j].1 += w;
        }
        for (c, (s, w)) in centres.iter_mut().zip(sums) {
            if w > 0.0 {
                *c = s / w;
            }
        }
    }
    centres
}

fn bezier(p: [Vec3; 3], t: f32) -> Vec3 {
    let u = 1.0 - t;
    p[0] * (u * u) + p[1] * (2.0 * u * t) + p[2] * (t * t)
}

/// Plans the views of `scene` (CPU only; see the module notes).
pub fn plan(scene: &RenderScene, cfg: &PlanConfig) -> Result<ViewPlan> {
    cfg.check()?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let axes = frame(scene.up.normalize());
    // The scene box in the up-aligned frame, from the chunk boxes' corners.
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = Vec3::splat(f32::NEG_INFINITY);
    for c in &scene.chunks {
        let b = c.bounds;
        for i in 0..8 {
            let p = Vec3::new(
                if i & 1 == 0 { b.min.x } else { b.max.x },
                if i & 2 == 0 { b.min.y } else { b.max.y },
                if i & 4 == 0 { b.min.z } else { b.max.z },
            );
            let q = Vec3::new(axes[0].dot(p), axes[1].dot(p), axes[2].dot(p));
            lo = lo.min(q);
            hi = hi.max(q);
        }
    }
    let diag = (hi - lo).length().max(1e-6);
    let mid = (hi + lo) * 0.5;
    let centre = axes[0] * mid.x + axes[1] * mid.y + axes[2] * mid.z;
    // Grown outward and upward but not downward: cameras below the ground see nothing useful.
    let grow = Vec3::splat(cfg.offset * diag);
    let positions = pivot_positions(
        lo - grow * Vec3::new(1.0, 1.0, 0.0),
        hi + grow,
        &axes,
        cfg.pivots,
        &mut rng,
    );
    let targets = region_targets(scene, cfg.regions, &mut rng);
    let fov_at = |l: usize| {
        let t = if cfg.levels > 1 {
            l as f32 / (cfg.levels - 1) as f32
        } else {
            0.0
        };
        (cfg.fov_start + (cfg.fov_end - cfg.fov_start) * t).to_radians()
    };
    let up = axes[2];
    let bounds = scene.bounds;
    let camera =
        |eye: Vec3, target: Vec3, fov: f32| Camera::look_at(eye, target, up, fov, 1.0, &bounds);
    let mut views = Vec::new();
    for &eye in &positions {
        for &target in &targets {
            let i = views.len();
            views.push(View::new(
                i,
                0,
                ViewKind::Pivot,
                vec![i],
                camera(eye, target, fov_at(0)),
                cfg.resolution,
            ));
        }
    }
    let pivots: Vec<(Vec3, Vec3)> = views
        .iter()
        .map(|v| (v.camera.eye, v.camera.target))
        .collect();
    let r = targets.len();
    for (level, &count) in cfg.level_counts().iter().enumerate() {
        let fov = fov_at(level);
        let have = if level == 0 { pivots.len() } else { 0 };
        for _ in have..count {
            let a = rng.gen_range(0..pivots.len());
            // The other control points stand at the nearest *other* positions: the r views of
            // one position share its eye, so nearest views would pin the curve to that eye.
            let pos = a / r;
            let mut near: Vec<usize> = (0..positions.len()).filter(|&j| j != pos).collect();
            near.sort_by(|&x, &y| {
                positions[x]
                    .distance_squared(positions[pos])
                    .total_cmp(&positions[y].distance_squared(positions[pos]))
            });
            let mut parents = vec![a];
            for &j in near.iter().take(2) {
                parents.push(j * r + rng.gen_range(0..r));
            }
            while parents.len() < 3 {
                parents.push(parents[parents.len() - 1]);
            }
            let t = rng.gen::<f32>();
            let ctrl = |f: fn(&(Vec3, Vec3)) -> Vec3| [0, 1, 2].map(|k| f(&pivots[parents[k]]));
            let eye = bezier(ctrl(|p| p.0), t);
            let target = bezier(ctrl(|p| p.1), t);
            let dist = eye.distance(centre);
            let base = camera(eye, target, fov);
            let fwd = (target - eye).normalize_or_zero();
            let right = fwd.cross(up).normalize_or(axes[0]);
            let cam_up = right.cross(fwd);
            let shift = right * (rng.gen_range(-1.0..=1.0) * cfg.alpha * dist)
                + cam_up * (rng.gen_range(-1.0..=1.0) * cfg.alpha * dist);
            let moved = camera(base.eye + shift, base.target + shift, fov);
            parents.sort_unstable();
            parents.dedup();
            let i = views.len();
            views.push(View::new(
                i,
                level,
                ViewKind::Novel,
                parents,
                moved,
                cfg.resolution,
            ));
        }
    }
    Ok(ViewPlan {
        version: PLAN_VERSION,
        origin: scene.origin,
        up: up.to_array(),
        width: cfg.resolution,
        height: cfg.resolution,
        config: cfg.clone(),
        views,
    })
}

/// How much of the scene a set of views sees.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Coverage {
    /// Seen triangle area over all triangle area.
    pub area: f64,
    /// Seen texture area, in texels of each triangle's region, over all of it.
    pub texels: f64,
}

/// Accumulates which triangles some view hit: a triangle counts as seen when any G-buffer
/// sample of any view lands on it (so coverage is measured at the render resolution), and is
/// weighted by its area (or by its texel footprint). Hidden surfaces count as unseen. Being this
/// generous errs upward in one case: a face hidden behind a face it shares an edge with (a
/// box's bottom seen from just above the ground) can win a pixel on the shared edge, where the
/// two depths tie.
pub struct CoverageTracker {
    seen: Vec<bool>,
    area: Vec<f32>,
    texels: Vec<f32>,
}

impl CoverageTracker {
    /// A tracker that has seen nothing yet, with each triangle's area and texel footprint taken
    /// from `scene`.
    pub fn new(scene: &RenderScene) -> Self {
        let mut texels = Vec::with_capacity(scene.triangle_count());
        for c in &scene.chunks {
            let r = &scene.regions()[c.region as usize];
            let texel_area = r.width as f32 * r.height as f32;
            for t in c.indices.chunks_exact(3) {
                let uv = |i: u32| glam::Vec2::from(c.vertices[i as usize].uv);
                let (a, b, d) = (uv(t[0]), uv(t[1]), uv(t[2]));
                texels.push((b - a).perp_dot(d - a).abs() * 0.5 * texel_area);
            }
        }
        CoverageTracker {
            seen: vec![false; scene.triangle_count()],
            area: scene.triangle_areas(),
            texels,
        }
    }

    /// Marks scene triangle ids as seen, e.g. a G-buffer's `triangle` samples;
    /// [`BACKGROUND`](crate::render::BACKGROUND) and other out-of-range ids are ignored.
    pub fn add(&mut self, triangles: &[u32]) {
        for &t in triangles {
            if let Some(s) = self.seen.get_mut(t as usize) {
                *s = true;
            }
        }
    }

    /// Seen area over the area seen by `self` or by `reference` (the visible surface, when
    /// `reference` has seen through these views and others from all around).
    pub fn coverage_of_visible(&self, reference: &CoverageTracker) -> f64 {
        let (mut seen, mut visible) = (0.0f64, 0.0f64);
        for ((&a, &s), &r) in self.area.iter().zip(&self.seen).zip(&reference.seen) {
            if s || r {
                visible += a as f64;
            }
            if s {
                seen += a as f64;
            }
        }
        if visible > 0.0 {
            seen / visible
        } else {
            0.0
        }
    }

    /// Seen fractions of all triangle area and all texel area (0 for an empty scene).
    pub fn coverage(&self) -> Coverage {
        let frac = |w: &[f32]| {
            let total: f64 = w.iter().map(|&x| x as f64).sum();
            let seen: f64 = w
                .iter()
                .zip(&self.seen)
                .filter(|(_, &s)| s)
                .map(|(&x, _)| x as f64)
                .sum();
            if total > 0.0 {
                seen / total
            } else {
                0.0
            }
        };
        Coverage {
            area: frac(&self.area),
            texels: frac(&self.texels),
        }
    }
}

/// `n` cameras spread evenly (a Fibonacci spiral) over the upper hemisphere around the scene,
/// from 5° to 85° of elevation, each at 1.2 scene diagonals from the centre with a 50° FoV,
/// looking at the centre: a dense outside reference for what surface can be seen at all.
pub fn reference_cameras(scene: &RenderScene, n: usize) -> Vec<Camera> {
    let axes = frame(scene.up.normalize());
    let centre = scene.bounds.center();
    let dist = scene.bounds.size().length().max(1e-6) * 1.2;
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..n)
        .map(|i| {
            let t = (i as f32 + 0.5) / n as f32;
            let elev = (5.0 + 80.0 * t).to_radians();
            let az = golden * i as f32;
            let dir = (axes[0] * az.cos() + axes[1] * az.sin()) * elev.cos() + axes[2] * elev.sin();
            Camera::look_at(
                centre + dir * dist,
                centre,
                axes[2],
                50f32.to_radians(),
                1.0,
                &scene.bounds,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Chunk, RasterVertex};

    /// A flat 10 × 10 ground of 2 triangles with a 2 × 2 × 4 block on it (Y up).
    fn block_scene() -> RenderScene {
        let mut chunks = Vec::new();
        let quad = |p: [[f32; 3]; 4]| Chunk {
            vertices: p
                .iter()
                .zip([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
                .map(|(p, uv)| RasterVertex {
                    position: *p,
                    uv,
                    semantic: 0,
                })
                .collect(),
            indices: vec![0, 1, 2, 0, 2, 3],
            region: 0,
            triangle_base: 0,
            bounds: crate::scene::Aabb::EMPTY,
        };
        chunks.push(quad([
            [-5.0, 0.0, -5.0],
            [5.0, 0.0, -5.0],
            [5.0, 0.0, 5.0],
            [-5.0, 0.0, 5.0],
        ]));
        chunks.push(quad([
            [-1.0, 4.0, -1.0],
            [1.0, 4.0, -1.0],
            [1.0, 4.0, 1.0],
            [-1.0, 4.0, 1.0],
        ]));
        chunks.push(quad([
            [-1.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [1.0, 4.0, 1.0],
            [-1.0, 4.0, 1.0],
        ]));
        RenderScene::from_chunks(chunks, vec![image::RgbaImage::new(4, 4)]).expect("scene")
    }

    #[test]
    fn plan_is_deterministic_and_shaped_by_the_config() {
        let scene = block_scene();
        let cfg = PlanConfig {
            pivots: 5,
            regions: 2,
            levels: 3,
            ..PlanConfig::default()
        };
        let a = plan(&scene, &cfg).expect("plan");
        let b = plan(&scene, &cfg).expect("plan");
        assert_eq!(a, b);
        let c = plan(
            &scene,
            &PlanConfig {
                seed: 7,
                ..cfg.clone()
            },
        )
        .expect("plan");
        assert_ne!(a.views, c.views);
        assert_eq!(a.pivot_views().count(), 10);
        let per_level: Vec<usize> = (0..3)
            .map(|l| a.views.iter().filter(|v| v.level == l).count())
            .collect();
        assert_eq!(per_level, vec![10, 20, 30]);
        let fovs: Vec<f32> = (0..3)
            .map(|l| {
                a.views
                    .iter()
                    .find(|v| v.level == l)
                    .expect("view")
                    .camera()
                    .fov_y
                    .to_degrees()
            })
            .collect();
        assert!(
            (fovs[0] - 90.0).abs() < 1e-3
                && (fovs[1] - 55.0).abs() < 1e-3
                && (fovs[2] - 20.0).abs() < 1e-3
        );
        // Pivot eyes sit on the grown box: outside the scene bounds, none below the ground.
        for v in a.pivot_views() {
            let e = v.camera().eye;
            let inside = e.cmpge(scene.bounds.min).all() && e.cmple(scene.bounds.max).all();
            assert!(!inside && e.y >= 0.0, "{e}");
            assert!(v.parents == vec![v.index]);
        }
        for v in a.views.iter().filter(|v| v.kind == ViewKind::Novel) {
            assert!(
                !v.parents.is_empty()
                    && v.parents
                        .iter()
                        .all(|&p| a.views[p].kind == ViewKind::Pivot)
            );
        }
    }

    #[test]
    fn novel_views_leave_the_pivot_positions() {
        let scene = block_scene();
        // No α shift: whatever moves a novel eye off a pivot position is the Bezier curve.
        let cfg = PlanConfig {
            pivots: 12,
            regions: 4,
            levels: 3,
            alpha: 0.0,
            ..PlanConfig::default()
        };
        let p = plan(&scene, &cfg).expect("plan");
        let eyes = |kind: ViewKind| -> Vec<Vec3> {
            p.views
                .iter()
                .filter(|v| v.kind == kind)
                .map(|v| v.camera().eye)
                .collect()
        };
        let (pivots, novel) = (eyes(ViewKind::Pivot), eyes(ViewKind::Novel));
        let nearest = |e: Vec3, set: &[Vec3]| {
            set.iter()
                .map(|q| q.distance(e))
                .filter(|&d| d > 0.0)
                .fold(f32::INFINITY, f32::min)
        };
        // Pivot spacing: each position's distance to the nearest other position.
        let spacing =
            pivots.iter().map(|&e| nearest(e, &pivots)).sum::<f32>() / pivots.len() as f32;
        let off: Vec<f32> = novel
            .iter()
            .map(|&e| {
                pivots
                    .iter()
                    .map(|q| q.distance(e))
                    .fold(f32::INFINITY, f32::min)
            })
            .collect();
        let away = off.iter().filter(|&&d| d > 0.05 * spacing).count();
        assert!(
            away * 10 >= novel.len() * 8,
            "{away} of {} novel eyes leave the pivot positions",
            novel.len()
        );
        let mean_off = off.iter().sum::<f32>() / off.len() as f32;
        assert!(
            mean_off > 0.2 * spacing,
            "{mean_off} against spacing {spacing}"
        );
        // Spread: the novel eyes span most of the pivots' extent along every axis.
        let extent = |set: &[Vec3]| {
            let lo = set
                .iter()
                .fold(Vec3::splat(f32::INFINITY), |a, &b| a.min(b));
            let hi = set
                .iter()
                .fold(Vec3::splat(f32::NEG_INFINITY), |a, &b| a.max(b));
            hi - lo
        };
        let (pe, ne) = (extent(&pivots), extent(&novel));
        assert!(
            ne.cmpge(pe * 0.6).all(),
            "novel extent {ne} of pivot extent {pe}"
        );
    }

    #[test]
    fn bezier_ends_at_its_control_points() {
        let p = [Vec3::X, Vec3::Y * 3.0, Vec3::Z * 2.0];
        assert_eq!(bezier(p, 0.0), p[0]);
        assert_eq!(bezier(p, 1.0), p[2]);
        assert!((bezier(p, 0.5) - (p[0] * 0.25 + p[1] * 0.5 + p[2] * 0.25)).length() < 1e-6);
    }

    #[test]
    fn plan_round_trips_through_json() {
        let scene = block_scene();
        let cfg = PlanConfig {
            pivots: 2,
            regions: 1,
            levels: 2,
            ..PlanConfig::default()
        };
        let p = plan(&scene, &cfg).expect("plan");
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("views.json");
        p.save(&path).expect("save");
        assert_eq!(ViewPlan::load(&path).expect("load"), p);
        std::fs::write(&path, b"{").expect("write");
        assert!(ViewPlan::load(&path).is_err());
    }

    #[test]
    fn coverage_weighs_seen_triangles_by_area() {
        let scene = block_scene();
        let mut t = CoverageTracker::new(&scene);
        assert_eq!(t.coverage().area, 0.0);
        // Triangles 0 and 1 are the 100 m² ground of a 100 + 4 + 8 m² scene.
        t.add(&[0, 1, crate::render::BACKGROUND]);
        assert!((t.coverage().area - 100.0 / 112.0).abs() < 1e-6);
        assert!((t.coverage().texels - 1.0 / 3.0).abs() < 1e-6);
        // Against a reference that saw the roof (triangles 2, 3) too: 100 of 104 m².
        let mut reference = CoverageTracker::new(&scene);
        reference.add(&[2, 3]);
        assert!((t.coverage_of_visible(&reference) - 100.0 / 104.0).abs() < 1e-6);
        let cams = reference_cameras(&scene, 16);
        assert_eq!(cams.len(), 16);
        for c in &cams {
            assert!(c.eye.y > scene.bounds.center().y && c.sees(&scene.bounds));
        }
    }
}
