//! A sky panorama from the style image's sky, without a learned model.
//!
//! The style photo is taken as a level pinhole camera of vertical field of view `style_fov_deg`,
//! so each of its rows looks at one elevation. In log colour (multiplicative, so the texture
//! scales with the brightness under it):
//! 1. **Profile.** The median of the sky pixels in each row, fitted by a quadratic in sin(elevation)
//!    and carried on linearly, with a bounded slope, to the zenith and down to the horizon; below
//!    the horizon it fades half-way into the style's ground colour, a haze.
//! 2. **Texture.** What the profile leaves (clouds, glow, grain) is split into octaves by a masked
//!    Laplacian pyramid; each octave's 3×3 colour covariance is measured. The panorama's texture
//!    is one band of 3D gradient noise per octave, evaluated at each pixel's unit direction (so it
//!    is seamless across the 0°/360° wrap and does not pinch at the poles), at the octave's angular
//!    wavelength, coloured by the Cholesky factor of its covariance.
//!
//! Where the style image has (almost) no sky pixels, as in a night photo the heuristic segmenter
//! cannot call sky, its top rows stand in for the sky ("palette") and the report says so.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{valid_width, Panorama, MAX_WIDTH};
use crate::error::{Error, Result};
use crate::labels::Class;
use crate::render::sampler::{linear_to_lab, srgb_to_linear};

/// Offset of the log colour: keeps black pixels finite and noise in the dark ends modest.
const EPS: f32 = 1e-3;
/// Below this fraction of sky pixels the style's top rows stand in for its sky.
const MIN_SKY_FRACTION: f32 = 0.01;
/// The top rows that stand in for a missing sky.
const PALETTE_ROWS: f32 = 0.15;
/// The steepest darkening carried from the highest observed row to the zenith, in log colour
/// per unit sin(elevation): skies darken and deepen towards the zenith, never brighten.
const MAX_ZENITH_SLOPE: f32 = 1.0;
/// The least share of a row that must be sky for the row to enter the profile: rows with a few
/// sky pixels are mostly mislabelled edges.
const MIN_ROW_SHARE: u32 = 20;
/// Elevations (as sin) over which the texture fades in above the horizon.
const TEXTURE_FADE: (f32, f32) = (-0.1, 0.02);
/// Elevations (as −sin) over which the horizon colour fades into the ground below it.
const GROUND_FADE: f32 = 0.35;
/// How far (in log colour) the sky below the horizon goes from the horizon towards the ground:
/// half-way, a haze. Aerial views see mostly this part behind a city; the full ground colour
/// reads as a void under it.
const GROUND_SHARE: f32 = 0.5;

/// Settings of [`synthesize`].
#[derive(Clone, Debug)]
pub struct SkyConfig {
    /// Panorama width (the height is half).
    pub width: u32,
    /// Seed of the texture noise; the same seed and inputs give the same panorama.
    pub seed: u64,
    /// Vertical field of view the style photo is taken to have.
    pub style_fov_deg: f32,
}

impl Default for SkyConfig {
    fn default() -> Self {
        SkyConfig {
            width: 4096,
            seed: 0,
            style_fov_deg: 60.0,
        }
    }
}

/// Where the sky's colours came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SkySource {
    /// The style image's sky pixels.
    Sky,
    /// Its top rows: it has no sky the labels know of.
    Palette,
}

impl SkySource {
    /// Lower-case name for reports: `sky` or `palette`.
    pub fn as_str(self) -> &'static str {
        match self {
            SkySource::Sky => "sky",
            SkySource::Palette => "palette",
        }
    }
}

/// What [`synthesize`] did, for the summary line.
#[derive(Clone, Debug)]
pub struct SkyReport {
    /// Whether the colours came from the style's sky pixels or its top rows.
    pub source: SkySource,
    /// Fraction of the style image labelled sky.
    pub sky_fraction: f32,
    /// CIELAB distance (ΔE*ab) between the mean colour of the style's sky pixels and the mean of
    /// the panorama seen through the same pixels (the style camera facing u = 0.5).
    pub lab_distance: f32,
    /// Octaves of texture the panorama carries.
    pub octaves: usize,
}

/// The style photo as a level camera: the sin(elevation) each row looks at.
struct StyleCamera {
    focal: f32,
    width: u32,
    height: u32,
}

impl StyleCamera {
    fn new(width: u32, height: u32, fov_deg: f32) -> Self {
        let focal = height as f32 * 0.5 / (fov_deg.to_radians() * 0.5).tan();
        StyleCamera {
            focal,
            width,
            height,
        }
    }

    /// The unit ray through pixel (x, y) of a camera facing `forward` (horizontal).
    fn ray(&self, x: u32, y: u32, forward: Vec3) -> Vec3 {
        let right = forward.cross(Vec3::Z);
        let px = (x as f32 + 0.5 - self.width as f32 * 0.5) / self.focal;
        let py = (self.height as f32 * 0.5 - (y as f32 + 0.5)) / self.focal;
        (forward + right * px + Vec3::Z * py).normalize()
    }

    fn sin_elevation(&self, y: u32) -> f32 {
        self.ray(self.width / 2, y, Vec3::X).z
    }
}

/// Log colour over sin(elevation) t.
#[derive(Debug)]
struct Profile {
    /// c0 + c1·t + c2·t² per channel, valid on [lo, hi].
    coef: [[f32; 3]; 3],
    lo: f32,
    hi: f32,
    /// The log colours the profile may reach: the observed range, widened.
    floor: [f32; 3],
    ceil: [f32; 3],
    ground: [f32; 3],
}

impl Profile {
    /// Weighted least squares of a quadratic (a line, a constant where the rows span too little
    /// elevation) through the rows' (t, weight, mean log colour).
    fn fit(rows: &[(f32, f32, [f32; 3])], ground: [f32; 3]) -> Profile {
        let lo = rows.iter().map(|r| r.0).fold(f32::INFINITY, f32::min);
        let hi = rows.iter().map(|r| r.0).fold(f32::NEG_INFINITY, f32::max);
        let degree = match hi - lo {
            s if s > 0.15 => 2,
            s if s > 0.03 => 1,
            _ => 0,
        };
        let mut coef = [[0.0f32; 3]; 3];
        for ch in 0..3 {
            // Normal equations in f64: t up to 1 squared twice stays well conditioned.
            let n = degree + 1;
            let mut a = [[0.0f64; 3]; 3];
            let mut b = [0.0f64; 3];
            for &(t, w, c) in rows {
                let pow = [1.0, t as f64, (t * t) as f64];
                for i in 0..n {
                    for j in 0..n {
                        a[i][j] += w as f64 * pow[i] * pow[j];
                    }
                    b[i] += w as f64 * pow[i] * c[ch] as f64;
                }
            }
            for (k, v) in solve(a, b, n).iter().enumerate() {
                coef[k][ch] = *v as f32;
            }
        }
        let mut floor = [f32::INFINITY; 3];
        let mut ceil = [f32::NEG_INFINITY; 3];
        for &(_, _, c) in rows {
            for k in 0..3 {
                floor[k] = floor[k].min(c[k]);
                ceil[k] = ceil[k].max(c[k]);
            }
        }
        // Skies darken towards the zenith: allow room below the observed range, little above.
        Profile {
            coef,
            lo,
            hi,
            floor: floor.map(|v| v - 1.0),
            ceil: ceil.map(|v| v + 0.1),
            ground,
        }
    }

    fn quadratic(&self, t: f32) -> [f32; 3] {
        std::array::from_fn(|k| self.coef[0][k] + t * (self.coef[1][k] + t * self.coef[2][k]))
    }

    /// Log colour at sin(elevation) `t` ∈ [-1, 1]: the fit on the observed rows, the lowest
    /// row's colour down to the horizon, and above the highest row its colour carried on with
    /// the fit's slope there, if that darkens, bounded.
    fn at(&self, t: f32) -> [f32; 3] {
        let sky = |t: f32| -> [f32; 3] {
            let c = if t > self.hi {
                let base = self.quadratic(self.hi);
                std::array::from_fn(|k| {
                    let slope = self.coef[1][k] + 2.0 * self.hi * self.coef[2][k];
                    base[k] + slope.clamp(-MAX_ZENITH_SLOPE, 0.0) * (t - self.hi)
                })
            } else {
                self.quadratic(t.max(self.lo))
            };
            std::array::from_fn(|k| c[k].clamp(self.floor[k], self.ceil[k]))
        };
        if t >= 0.0 {
            return sky(t);
        }
        let horizon = sky(0.0);
        let w = GROUND_SHARE * smoothstep(0.0, GROUND_FADE, -t);
        std::array::from_fn(|k| horizon[k] + (self.ground[k] - horizon[k]) * w)
    }
}

/// Solves the n×n system (n ≤ 3) by Gaussian elimination with partial pivoting; a singular
/// system (rows at one elevation) falls back to fewer terms.
fn solve(mut a: [[f64; 3]; 3], mut b: [f64; 3], n: usize) -> [f64; 3] {
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
            .expect("non-empty");
        if a[pivot][col].abs() < 1e-9 {
            return if n > 1 { solve(a, b, n - 1) } else { [0.0; 3] };
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..n {
            let f = a[row][col] / a[col][col];
            let pivot_row = a[col];
            for (v, p) in a[row][col..n].iter_mut().zip(&pivot_row[col..n]) {
                *v -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0f64; 3];
    for row in (0..n).rev() {
        let s: f64 = (row + 1..n).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x
}

fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// One level of the masked pyramid: values and the fraction of each value's support that was
/// sky.
struct Level {
    width: usize,
    height: usize,
    value: Vec<[f32; 3]>,
    weight: Vec<f32>,
}

impl Level {
    /// Halves the level with the binomial taps 1 3 3 1, averaging over sky support only.
    fn down(&self) -> Level {
        let (w, h) = (self.width / 2, self.height / 2);
        let taps = [1.0f32, 3.0, 3.0, 1.0];
        let mut value = vec![[0.0f32; 3]; w * h];
        let mut weight = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (mut acc, mut wsum, mut all) = ([0.0f32; 3], 0.0f32, 0.0f32);
                for (j, ty) in taps.iter().enumerate() {
                    let sy = (2 * y + j).saturating_sub(1).min(self.height - 1);
                    for (i, tx) in taps.iter().enumerate() {
                        let sx = (2 * x + i).saturating_sub(1).min(self.width - 1);
                        let k = tx * ty;
                        let s = sy * self.width + sx;
                        let m = self.weight[s] * k;
                        for (a, v) in acc.iter_mut().zip(self.value[s]) {
                            *a += m * v;
                        }
                        wsum += m;
                        all += k;
                    }
                }
                let o = y * w + x;
                if wsum > 0.0 {
                    value[o] = acc.map(|a| a / wsum);
                }
                weight[o] = wsum / all;
            }
        }
        Level {
            width: w,
            height: h,
            value,
            weight,
        }
    }

    /// Bilinear value and weight at fine pixel (x, y) of the level twice this one's size.
    fn up_at(&self, x: usize, y: usize) -> ([f32; 3], f32) {
        let fx = ((x as f32 + 0.5) * 0.5 - 0.5).clamp(0.0, (self.width - 1) as f32);
        let fy = ((y as f32 + 0.5) * 0.5 - 0.5).clamp(0.0, (self.height - 1) as f32);
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
        let mut v = [0.0f32; 3];
        let mut wt = 1.0f32;
        for (xx, yy, k) in [
            (x0, y0, (1.0 - ax) * (1.0 - ay)),
            (x1, y0, ax * (1.0 - ay)),
            (x0, y1, (1.0 - ax) * ay),
            (x1, y1, ax * ay),
        ] {
            let s = yy * self.width + xx;
            for (a, c) in v.iter_mut().zip(self.value[s]) {
                *a += k * c;
            }
            wt = wt.min(if k > 0.0 { self.weight[s] } else { 1.0 });
        }
        (v, wt)
    }
}

/// One octave of the texture: its angular wavelength and the Cholesky factor of its colour
/// covariance.
#[derive(Clone, Debug)]
struct Octave {
    wavelength: f32,
    chol: [[f32; 3]; 3],
}

/// The covariance of the samples, as its lower Cholesky factor.
fn cholesky_of_covariance(samples: &[[f32; 3]]) -> [[f32; 3]; 3] {
    let n = samples.len() as f64;
    let mut mean = [0.0f64; 3];
    for s in samples {
        for c in 0..3 {
            mean[c] += s[c] as f64 / n;
        }
    }
    let mut cov = [[0.0f64; 3]; 3];
    for s in samples {
        for i in 0..3 {
            for j in 0..3 {
                cov[i][j] += (s[i] as f64 - mean[i]) * (s[j] as f64 - mean[j]) / n;
            }
        }
    }
    let mut l = [[0.0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i][k] * l[j][k]).sum();
            if i == j {
                // A tiny ridge keeps a rank-deficient covariance (grey skies) factorable.
                l[i][j] = (cov[i][i] + 1e-9 - s).max(0.0).sqrt();
            } else {
                l[i][j] = if l[j][j] > 0.0 {
                    (cov[i][j] - s) / l[j][j]
                } else {
                    0.0
                };
            }
        }
    }
    l.map(|r| r.map(|v| v as f32))
}

/// The octaves of the sky's residual log colour (`None` off the sky), from a masked Laplacian
/// pyramid; `pixel_angle` is the style image's radians per pixel.
fn octaves(
    residual: &[Option<[f32; 3]>],
    width: u32,
    height: u32,
    pixel_angle: f32,
) -> Vec<Octave> {
    let mut level = Level {
        width: width as usize,
        height: height as usize,
        value: residual.iter().map(|r| r.unwrap_or([0.0; 3])).collect(),
        weight: residual
            .iter()
            .map(|r| if r.is_some() { 1.0 } else { 0.0 })
            .collect(),
    };
    let mut out = Vec::new();
    let mut scale = 1.0f32;
    while level.width >= 8 && level.height >= 8 {
        let coarse = level.down();
        let mut samples = Vec::new();
        for y in 0..level.height {
            for x in 0..level.width {
                let i = y * level.width + x;
                let (up, w) = coarse.up_at(x, y);
                if level.weight[i] > 0.999 && w > 0.999 {
                    samples.push(std::array::from_fn(|c| level.value[i][c] - up[c]));
                }
            }
        }
        if samples.len() < 16 {
            break;
        }
        out.push(Octave {
            wavelength: pixel_angle * scale * 2.0,
            chol: cholesky_of_covariance(&samples),
        });
        level = coarse;
        scale *= 2.0;
    }
    out
}

/// Perlin's improved gradient noise in 3D (2002): zero at lattice points, about ±1.
struct Noise {
    perm: [u8; 512],
}

impl Noise {
    fn new(rng: &mut ChaCha8Rng) -> Noise {
        let mut p: Vec<u8> = (0..=255).collect();
        for i in (1..256).rev() {
            p.swap(i, rng.gen_range(0..=i));
        }
        let mut perm = [0u8; 512];
        for i in 0..512 {
            perm[i] = p[i & 255];
        }
        Noise { perm }
    }

    fn at(&self, p: Vec3) -> f32 {
        let fl = p.floor();
        let (xi, yi, zi) = (
            (fl.x as i64 & 255) as usize,
            (fl.y as i64 & 255) as usize,
            (fl.z as i64 & 255) as usize,
        );
        let f = p - fl;
        let fade = |t: f32| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
        let (u, v, w) = (fade(f.x), fade(f.y), fade(f.z));
        let h = |x: usize, y: usize, z: usize| {
            self.perm[self.perm[self.perm[x] as usize + y] as usize + z]
        };
        // The dot product with one of the 12 cube-edge gradients, chosen by the hash.
        let grad = |hash: u8, x: f32, y: f32, z: f32| -> f32 {
            let hv = hash & 15;
            let a = if hv < 8 { x } else { y };
            let b = if hv < 4 {
                y
            } else if hv == 12 || hv == 14 {
                x
            } else {
                z
            };
            (if hv & 1 == 0 { a } else { -a }) + (if hv & 2 == 0 { b } else { -b })
        };
        let lerp = |t: f32, a: f32, b: f32| a + t * (b - a);
        let (x, y, z) = (f.x, f.y, f.z);
        lerp(
            w,
            lerp(
                v,
                lerp(
                    u,
                    grad(h(xi, yi, zi), x, y, z),
                    grad(h(xi + 1, yi, zi), x - 1.0, y, z),
                ),
                lerp(
                    u,
                    grad(h(xi, yi + 1, zi), x, y - 1.0, z),
                    grad(h(xi + 1, yi + 1, zi), x - 1.0, y - 1.0, z),
                ),
            ),
            lerp(
                v,
                lerp(
                    u,
                    grad(h(xi, yi, zi + 1), x, y, z - 1.0),
                    grad(h(xi + 1, yi, zi + 1), x - 1.0, y, z - 1.0),
                ),
                lerp(
                    u,
                    grad(h(xi, yi + 1, zi + 1), x, y - 1.0, z - 1.0),
                    grad(h(xi + 1, yi + 1, zi + 1), x - 1.0, y - 1.0, z - 1.0),
                ),
            ),
        )
    }
}

/// Makes a `cfg.width` × `cfg.width / 2` sky from a style image and its class labels.
pub fn synthesize(
    style: &image::RgbImage,
    labels: &image::GrayImage,
    cfg: &SkyConfig,
) -> Result<(Panorama, SkyReport)> {
    let (w, h) = style.dimensions();
    if labels.dimensions() != (w, h) {
        return Err(Error::InvalidInput(format!(
            "the style labels are {}×{}, the style image {w}×{h}",
            labels.width(),
            labels.height()
        )));
    }
    if !valid_width(cfg.width) {
        return Err(Error::InvalidInput(format!(
            "a sky {} pixels wide: give an even width from 16 to {MAX_WIDTH}",
            cfg.width
        )));
    }
    if !(1.0..=170.0).contains(&cfg.style_fov_deg) {
        return Err(Error::InvalidInput(format!(
            "a style field of view of {}°: give 1° to 170°",
            cfg.style_fov_deg
        )));
    }
    let log: Vec<[f32; 3]> = style
        .pixels()
        .map(|p| p.0.map(|c| (srgb_to_linear(c as f32 / 255.0) + EPS).ln()))
        .collect();
    let sky = Class::Sky as u8;
    let sky_count = labels.pixels().filter(|p| p.0[0] == sky).count();
    let sky_fraction = sky_count as f32 / (w * h) as f32;
    let (source, mask): (SkySource, Vec<bool>) = if sky_fraction >= MIN_SKY_FRACTION {
        (
            SkySource::Sky,
            labels.pixels().map(|p| p.0[0] == sky).collect(),
        )
    } else {
        let rows = ((h as f32 * PALETTE_ROWS).ceil() as u32).max(1);
        (
            SkySource::Palette,
            (0..w * h).map(|i| i / w < rows).collect(),
        )
    };
    let camera = StyleCamera::new(w, h, cfg.style_fov_deg);
    // The sin(elevation) each row looks at.
    let row_t: Vec<f32> = (0..h).map(|y| camera.sin_elevation(y)).collect();
    // Sky below the style's horizon is a reflection (water, glass): it says nothing of the sky
    // above, unless there is nothing else.
    let above: Vec<bool> = (0..w * h)
        .map(|i| mask[i as usize] && row_t[(i / w) as usize] >= 0.0)
        .collect();
    let mask = if above.iter().any(|&m| m) {
        above
    } else {
        mask
    };

    // 1. The profile, from rows holding enough sky to average.
    let min_row = (w / MIN_ROW_SHARE).max(2) as usize;
    let mut rows = Vec::new();
    for y in 0..h {
        let px: Vec<&[f32; 3]> = (0..w)
            .filter(|&x| mask[(y * w + x) as usize])
            .map(|x| &log[(y * w + x) as usize])
            .collect();
        if px.len() >= min_row {
            // The median: robust to the mislabelled pixels at the sky's edges.
            let median = std::array::from_fn(|c| {
                let mut v: Vec<f32> = px.iter().map(|p| p[c]).collect();
                v.sort_by(f32::total_cmp);
                v[v.len() / 2]
            });
            rows.push((row_t[y as usize], px.len() as f32, median));
        }
    }
    if rows.is_empty() {
        // Sky scattered too thinly for any row: one mean at the mean elevation.
        let idx: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
        let n = idx.len() as f32;
        let mean = std::array::from_fn(|c| idx.iter().map(|&i| log[i][c]).sum::<f32>() / n);
        let t = idx.iter().map(|&i| row_t[i / w as usize]).sum::<f32>() / n;
        rows.push((t, n, mean));
    }
    let ground = ground_colour(&log, &mask, w, h);
    let profile = Profile::fit(&rows, ground);

    // 2. The texture's octaves.
    let residual: Vec<Option<[f32; 3]>> = (0..(w * h) as usize)
        .map(|i| {
            mask[i].then(|| {
                let p = profile.at(row_t[i / w as usize]);
                std::array::from_fn(|c| log[i][c] - p[c])
            })
        })
        .collect();
    let pixel_angle = cfg.style_fov_deg.to_radians() / h as f32;
    let octaves = octaves(&residual, w, h, pixel_angle);

    let pano = render(&profile, &octaves, cfg)?;
    let lab_distance = seen_distance(&pano, style, &mask, &camera);
    let report = SkyReport {
        source,
        sky_fraction,
        lab_distance,
        octaves: octaves.len(),
    };
    Ok((pano, report))
}

/// The mean log colour of the ground: non-sky pixels of the bottom third, else the darkest sky
/// row darkened.
fn ground_colour(log: &[[f32; 3]], mask: &[bool], w: u32, h: u32) -> [f32; 3] {
    let from = (h * 2 / 3) * w;
    let idx: Vec<usize> = (from as usize..log.len()).filter(|&i| !mask[i]).collect();
    if idx.is_empty() {
        let dark = log
            .iter()
            .zip(mask)
            .filter(|(_, m)| **m)
            .map(|(c, _)| *c)
            .min_by(|a, b| a.iter().sum::<f32>().total_cmp(&b.iter().sum::<f32>()))
            .unwrap_or([EPS.ln(); 3]);
        return dark.map(|c| c - 1.0);
    }
    let n = idx.len() as f32;
    std::array::from_fn(|c| idx.iter().map(|&i| log[i][c]).sum::<f32>() / n)
}

/// Evaluates the panorama, rows split over the machine's threads.
fn render(profile: &Profile, octaves: &[Octave], cfg: &SkyConfig) -> Result<Panorama> {
    let (pw, ph) = (cfg.width, cfg.width / 2);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5c1e_5c1e);
    let noise = Noise::new(&mut rng);
    // A distinct lattice offset per octave and channel makes their noises independent.
    let offsets: Vec<[Vec3; 3]> = octaves
        .iter()
        .map(|_| std::array::from_fn(|_| Vec3::new(rng.gen(), rng.gen(), rng.gen()) * 256.0))
        .collect();
    // Perlin noise is not unit-variance: measure its spread once, on directions at random.
    let probe: Vec<Vec3> = (0..4096)
        .map(|_| Vec3::new(rng.gen(), rng.gen(), rng.gen()) * 64.0)
        .collect();
    let spread = (probe.iter().map(|&p| noise.at(p).powi(2)).sum::<f32>() / probe.len() as f32)
        .sqrt()
        .max(1e-6);
    let mut rgb = vec![[0.0f32; 3]; (pw * ph) as usize];
    crate::par::fill(&mut rgb, |i| {
        let (x, y) = (i as u32 % pw, i as u32 / pw);
        let u = (x as f32 + 0.5) / pw as f32;
        let v = (y as f32 + 0.5) / ph as f32;
        let dir = Panorama::direction(u, v);
        let mut c = profile.at(dir.z);
        let fade = smoothstep(TEXTURE_FADE.0, TEXTURE_FADE.1, dir.z);
        if fade > 0.0 {
            for (o, off) in octaves.iter().zip(&offsets) {
                let p = dir / o.wavelength;
                let n = off.map(|d| noise.at(p + d) / spread);
                for (r, row) in o.chol.iter().enumerate() {
                    c[r] += fade * (row[0] * n[0] + row[1] * n[1] + row[2] * n[2]);
                }
            }
        }
        c.map(|l| (l.exp() - EPS).max(0.0))
    });
    Panorama::new(pw, ph, rgb)
}

/// ΔE*ab between the mean linear colour of the style's sky pixels and of the panorama along the
/// same rays.
fn seen_distance(
    pano: &Panorama,
    style: &image::RgbImage,
    mask: &[bool],
    camera: &StyleCamera,
) -> f32 {
    let forward = Panorama::direction(0.5, 0.5);
    let (mut a, mut b, mut n) = ([0.0f64; 3], [0.0f64; 3], 0.0f64);
    for (i, p) in style.pixels().enumerate() {
        if !mask[i] {
            continue;
        }
        let (x, y) = (i as u32 % style.width(), i as u32 / style.width());
        let seen = pano.lookup(camera.ray(x, y, forward));
        for c in 0..3 {
            a[c] += srgb_to_linear(p.0[c] as f32 / 255.0) as f64;
            b[c] += seen[c] as f64;
        }
        n += 1.0;
    }
    let (la, lb) = (
        linear_to_lab(a.map(|v| (v / n) as f32)),
        linear_to_lab(b.map(|v| (v / n) as f32)),
    );
    (0..3).map(|c| (la[c] - lb[c]).powi(2)).sum::<f32>().sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_profile_fits_a_quadratic_exactly_and_stays_bounded_outside() {
        let f = |t: f32| [0.2 - 1.0 * t + 0.5 * t * t, -1.0, -2.0 + 0.3 * t];
        let rows: Vec<_> = (0..20)
            .map(|i| {
                let t = 0.05 + 0.02 * i as f32;
                (t, 1.0, f(t))
            })
            .collect();
        let p = Profile::fit(&rows, [-3.0; 3]);
        for t in [0.06, 0.2, 0.4] {
            for (a, b) in p.at(t).iter().zip(f(t)) {
                assert!((a - b).abs() < 1e-4, "{t}: {a} {b}");
            }
        }
        // Past the rows: within the widened observed range at every elevation.
        for i in 0..=20 {
            let c = p.at(i as f32 / 20.0);
            for ((v, lo), hi) in c.iter().zip(p.floor).zip(p.ceil) {
                assert!(*v >= lo - 1e-6 && *v <= hi + 1e-6);
            }
        }
        // Far below the horizon: half-way (in log colour) from the horizon to the ground.
        let (horizon, nadir) = (p.at(0.0), p.at(-1.0));
        for k in 0..3 {
            let want = horizon[k] + GROUND_SHARE * (-3.0 - horizon[k]);
            assert!((nadir[k] - want).abs() < 1e-5, "{nadir:?} {horizon:?}");
        }
    }

    #[test]
    fn octaves_measure_the_texture_they_are_given() {
        // Vertical stripes of period 4 px, ±0.1 in log red only: one fine octave carries it, and
        // its covariance is red-only.
        let (w, h) = (64u32, 32u32);
        let residual: Vec<Option<[f32; 3]>> = (0..w * h)
            .map(|i| Some([if (i % w) % 4 < 2 { 0.1 } else { -0.1 }, 0.0, 0.0]))
            .collect();
        let o = octaves(&residual, w, h, 0.01);
        assert!(o.len() >= 2);
        let red = o[0].chol[0][0];
        assert!(red > 0.05 && red < 0.12, "{red}");
        assert!(o[0].chol[1][1] < 1e-3 && o[0].chol[2][2] < 1e-3);
        // Coarser octaves see almost none of it.
        assert!(o.last().unwrap().chol[0][0] < red * 0.2, "{:?}", o);
        // Off the sky nothing is measured.
        let none: Vec<Option<[f32; 3]>> = vec![None; (w * h) as usize];
        assert!(octaves(&none, w, h, 0.01).is_empty());
    }

    #[test]
    fn noise_is_deterministic_bounded_and_zero_on_the_lattice() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let n = Noise::new(&mut rng);
        let mut rng2 = ChaCha8Rng::seed_from_u64(1);
        let m = Noise::new(&mut rng2);
        for i in 0..200 {
            let p = Vec3::new(i as f32 * 0.37, i as f32 * -0.11, i as f32 * 0.05);
            let v = n.at(p);
            assert_eq!(v, m.at(p));
            assert!(v.abs() <= 1.1, "{v}");
        }
        assert_eq!(n.at(Vec3::new(3.0, -7.0, 12.0)), 0.0);
    }

    #[test]
    fn bad_requests_are_refused() {
        let img = image::RgbImage::new(8, 8);
        let labels = image::GrayImage::from_pixel(8, 8, image::Luma([Class::Building as u8]));
        let cfg = |width| SkyConfig {
            width,
            ..SkyConfig::default()
        };
        assert!(synthesize(&img, &labels, &cfg(15)).is_err());
        assert!(synthesize(&img, &image::GrayImage::new(4, 8), &cfg(64)).is_err());
        // A black image labelled building throughout has no sky: its top rows stand in.
        let wide = SkyConfig {
            style_fov_deg: 180.0,
            ..cfg(64)
        };
        assert!(synthesize(&img, &labels, &wide).is_err());
        let (pano, report) = synthesize(&img, &labels, &cfg(64)).unwrap();
        assert_eq!(report.source, SkySource::Palette);
        assert!(pano
            .rgb
            .iter()
            .flatten()
            .all(|c| c.is_finite() && *c >= 0.0));
    }
}
