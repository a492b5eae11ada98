//! The sky behind the scene (paper §3.4): a 360° equirectangular panorama in linear RGB.
//!
//! The paper synthesises it with Stable Diffusion; no diffusion weights can be had offline, so
//! [`synth`] makes one from the style image's own sky (its colour profile over elevation and the
//! statistics of its texture), and a user's panorama (`--sky PANO`), for example one made by the
//! paper's released sky program, is used as it is.
//!
//! Conventions, in the scene frame (+Z up): column u ∈ [0, 1) is the azimuth clockwise seen from
//! above, starting at +X (so a panorama reads left to right as a viewer turning right), and row
//! v ∈ [0, 1] runs from the zenith (v = 0) to the nadir. The cube faces follow the OpenGL
//! cube-map convention in the same Z-up frame, which is what CesiumJS's `SkyBox` samples.

pub mod synth;

use std::f32::consts::{PI, TAU};
use std::path::{Path, PathBuf};

use glam::Vec3;

use crate::error::{Error, Result};
use crate::render::preview;
use crate::render::sampler::{bilinear, srgb_to_linear, ColourSpace};
use crate::scene::Wrap;

/// The largest panorama read or made: 16384 × 8192 (1.5 GiB of f32 RGB).
pub const MAX_WIDTH: u32 = 16384;

/// Whether a panorama `width` pixels wide can be made: even (the height is half), 16 to
/// [`MAX_WIDTH`]. Each command that takes a width names its own flag when it is not.
pub fn valid_width(width: u32) -> bool {
    (16..=MAX_WIDTH).contains(&width) && width.is_multiple_of(2)
}

/// An equirectangular panorama, 2:1, linear RGB.
#[derive(Clone, Debug, PartialEq)]
pub struct Panorama {
    /// Width in pixels: 360° of azimuth (twice the height).
    pub width: u32,
    /// Height in pixels: 180° of elevation, zenith to nadir.
    pub height: u32,
    /// `width × height` linear RGB pixels, row-major from the zenith row.
    pub rgb: Vec<[f32; 3]>,
}

/// The six cube faces in the order and with the names CesiumJS's `SkyBox` sources use.
pub const FACES: [(&str, CubeFace); 6] = [
    ("px", CubeFace::PosX),
    ("nx", CubeFace::NegX),
    ("py", CubeFace::PosY),
    ("ny", CubeFace::NegY),
    ("pz", CubeFace::PosZ),
    ("nz", CubeFace::NegZ),
];

/// One face of the sky cube, named by the scene-frame axis (+Z up) it looks along.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CubeFace {
    /// Looks along +X (azimuth 0, u = 0).
    PosX,
    /// Looks along −X.
    NegX,
    /// Looks along +Y.
    PosY,
    /// Looks along −Y.
    NegY,
    /// Looks up, at the zenith.
    PosZ,
    /// Looks down, at the nadir.
    NegZ,
}

impl CubeFace {
    /// The direction through face coordinates sc, tc ∈ [-1, 1] (s right, t down the image), the
    /// inverse of the OpenGL table that picks (face, sc, tc) from a direction.
    pub fn direction(self, sc: f32, tc: f32) -> Vec3 {
        match self {
            CubeFace::PosX => Vec3::new(1.0, -tc, -sc),
            CubeFace::NegX => Vec3::new(-1.0, -tc, sc),
            CubeFace::PosY => Vec3::new(sc, 1.0, tc),
            CubeFace::NegY => Vec3::new(sc, -1.0, -tc),
            CubeFace::PosZ => Vec3::new(sc, -tc, 1.0),
            CubeFace::NegZ => Vec3::new(-sc, -tc, -1.0),
        }
        .normalize()
    }
}

/// The files [`Panorama::write`] made.
#[derive(Clone, Debug)]
pub struct SkyFiles {
    /// `sky.exr`: the panorama as linear half-float RGB.
    pub exr: PathBuf,
    /// `sky.png`: the panorama encoded to 8-bit sRGB.
    pub png: PathBuf,
    /// `sky_px.png` … `sky_nz.png`, one per cube face in [`FACES`] order, each `width / 4` pixels
    /// square.
    pub faces: Vec<PathBuf>,
}

impl Panorama {
    /// A panorama of linear RGB pixels; refuses one that is not 2:1, wider than [`MAX_WIDTH`], or
    /// whose pixel count does not match.
    pub fn new(width: u32, height: u32, rgb: Vec<[f32; 3]>) -> Result<Panorama> {
        if width != 2 * height || width == 0 {
            return Err(Error::InvalidInput(format!(
                "a sky panorama is equirectangular, twice as wide as high; this one is \
                 {width}×{height}"
            )));
        }
        if width > MAX_WIDTH {
            return Err(Error::InvalidInput(format!(
                "a sky panorama of {width}×{height} is larger than the {MAX_WIDTH}×{} this \
                 reads",
                MAX_WIDTH / 2
            )));
        }
        if rgb.len() != width as usize * height as usize {
            return Err(Error::InvalidInput(format!(
                "{} pixels for a {width}×{height} panorama",
                rgb.len()
            )));
        }
        Ok(Panorama { width, height, rgb })
    }

    /// Reads a panorama: OpenEXR as linear RGB, PNG or JPEG as sRGB.
    pub fn load(path: &Path) -> Result<Panorama> {
        let is_exr = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("exr"));
        let (width, height, rgb) = if is_exr {
            read_exr(path)?
        } else {
            let img = image::ImageReader::open(path)
                .map_err(|e| Error::io(path, e))?
                .with_guessed_format()
                .map_err(|e| Error::io(path, e))?
                .decode()
                .map_err(|e| Error::format(path, format!("cannot read the sky panorama: {e}")))?
                .to_rgb8();
            let rgb = img
                .pixels()
                .map(|p| p.0.map(|c| srgb_to_linear(c as f32 / 255.0)))
                .collect();
            (img.width(), img.height(), rgb)
        };
        Panorama::new(width, height, rgb).map_err(|e| Error::format(path, e.to_string()))
    }

    /// The unit direction through panorama coordinates (u, v).
    pub fn direction(u: f32, v: f32) -> Vec3 {
        let (azimuth, elevation) = (-TAU * u, PI * (0.5 - v));
        Vec3::new(
            elevation.cos() * azimuth.cos(),
            elevation.cos() * azimuth.sin(),
            elevation.sin(),
        )
    }

    /// The panorama coordinates (u, v) of a direction.
    pub fn uv(dir: Vec3) -> [f32; 2] {
        let d = dir.normalize_or_zero();
        let u = (-d.y.atan2(d.x) / TAU).rem_euclid(1.0);
        let v = 0.5 - d.z.clamp(-1.0, 1.0).asin() / PI;
        [u, v]
    }

    /// The colour seen along `dir`, filtered bilinearly; the azimuth wraps, the poles clamp.
    pub fn lookup(&self, dir: Vec3) -> [f32; 3] {
        bilinear(
            |i| self.rgb[i],
            [self.width, self.height],
            Panorama::uv(dir),
            [Wrap::Repeat, Wrap::ClampToEdge],
            ColourSpace::Stored,
        )
    }

    /// One cube face of `size`², sRGB 8-bit, sampled at each texel's centre.
    pub fn cube_face(&self, face: CubeFace, size: u32) -> image::RgbImage {
        let texels: Vec<[f32; 3]> = (0..size * size)
            .map(|i| {
                let sc = 2.0 * ((i % size) as f32 + 0.5) / size as f32 - 1.0;
                let tc = 2.0 * ((i / size) as f32 + 0.5) / size as f32 - 1.0;
                self.lookup(face.direction(sc, tc))
            })
            .collect();
        preview::to_srgb8(&texels, size, size)
    }

    /// The panorama as 8-bit sRGB.
    pub fn to_srgb8(&self) -> image::RgbImage {
        preview::to_srgb8(&self.rgb, self.width, self.height)
    }

    /// The mean colour step across the 0°/360° wrap and, for comparison, the 95th percentile of
    /// the mean steps between the other neighbouring column pairs, both in 8-bit sRGB units (max
    /// over channels): an invisible wrap is a step like any other.
    pub fn wrap_steps(&self) -> (f32, f32) {
        let img = self.to_srgb8();
        let step = |a: u32, b: u32| -> f32 {
            (0..self.height)
                .map(|y| {
                    let (p, q) = (img.get_pixel(a, y).0, img.get_pixel(b, y).0);
                    (0..3)
                        .map(|c| (p[c] as f32 - q[c] as f32).abs())
                        .fold(0.0, f32::max)
                })
                .sum::<f32>()
                / self.height as f32
        };
        let across = step(self.width - 1, 0);
        let mut inside: Vec<f32> = (0..self.width - 1).map(|x| step(x, x + 1)).collect();
        inside.sort_by(f32::total_cmp);
        (across, inside[(inside.len() - 1) * 95 / 100])
    }

    /// Writes `sky.exr` (linear half float), `sky.png` (sRGB) and the six cube faces
    /// `sky_px.png` … `sky_nz.png` (a quarter of the panorama's width each) into `dir`.
    pub fn write(&self, dir: &Path) -> Result<SkyFiles> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let exr = dir.join("sky.exr");
        write_exr(self, &exr)?;
        let png = dir.join("sky.png");
        preview::write_png(&self.to_srgb8(), &png)?;
        let mut faces = Vec::with_capacity(6);
        for (name, face) in FACES {
            let path = dir.join(format!("sky_{name}.png"));
            preview::write_png(&self.cube_face(face, self.width / 4), &path)?;
            faces.push(path);
        }
        Ok(SkyFiles { exr, png, faces })
    }
}

fn read_exr(path: &Path) -> Result<(u32, u32, Vec<[f32; 3]>)> {
    use exr::prelude::*;
    let bad = |msg: String| crate::error::Error::format(path, msg);
    // The header first: a declared size is checked before anything is allocated for it.
    let meta = MetaData::read_from_file(path, false).map_err(|e| bad(format!("EXR: {e}")))?;
    let header = meta
        .headers
        .first()
        .ok_or_else(|| bad("EXR without an image".into()))?;
    let size = header.layer_size;
    if size.0 > MAX_WIDTH as usize || size.1 > MAX_WIDTH as usize / 2 {
        return Err(bad(format!(
            "the EXR declares {}×{}; a sky panorama is at most {MAX_WIDTH}×{}",
            size.0,
            size.1,
            MAX_WIDTH / 2
        )));
    }
    let image = read_first_rgba_layer_from_file(
        path,
        |resolution, _| {
            (
                resolution.width(),
                vec![[0.0f32; 3]; resolution.width() * resolution.height()],
            )
        },
        |(width, pixels), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
            pixels[pos.y() * *width + pos.x()] = [r, g, b];
        },
    )
    .map_err(|e| bad(format!("EXR: {e}")))?;
    let layer = image.layer_data;
    let (w, h) = (layer.size.width() as u32, layer.size.height() as u32);
    let (_, rgb) = layer.channel_data.pixels;
    if let Some(i) = rgb.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(bad(format!(
            "the panorama has a NaN or infinite value at pixel ({}, {})",
            i as u32 % w,
            i as u32 / w
        )));
    }
    Ok((w, h, rgb))
}

fn write_exr(pano: &Panorama, path: &Path) -> Result<()> {
    use exr::prelude::*;
    let (w, h) = (pano.width as usize, pano.height as usize);
    crate::io::write_atomic(path, |out| {
        let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
            let c = pano.rgb[y * w + x].map(f16::from_f32);
            (c[0], c[1], c[2])
        });
        Image::from_channels((w, h), channels)
            .write()
            .non_parallel()
            .to_buffered(out)
            .map_err(std::io::Error::other)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The OpenGL cube-map selection table (OpenGL 4.6, table 8.19): the face a direction hits and
    /// its (sc, tc) in [-1, 1].
    fn gl_select(d: Vec3) -> (CubeFace, f32, f32) {
        let a = d.abs();
        if a.x >= a.y && a.x >= a.z {
            if d.x > 0.0 {
                (CubeFace::PosX, -d.z / a.x, -d.y / a.x)
            } else {
                (CubeFace::NegX, d.z / a.x, -d.y / a.x)
            }
        } else if a.y >= a.z {
            if d.y > 0.0 {
                (CubeFace::PosY, d.x / a.y, d.z / a.y)
            } else {
                (CubeFace::NegY, d.x / a.y, -d.z / a.y)
            }
        } else if d.z > 0.0 {
            (CubeFace::PosZ, d.x / a.z, -d.y / a.z)
        } else {
            (CubeFace::NegZ, -d.x / a.z, -d.y / a.z)
        }
    }

    #[test]
    fn cube_faces_follow_the_opengl_table() {
        for (_, face) in FACES {
            for (sc, tc) in [(-0.9, -0.7), (0.3, 0.8), (0.0, 0.0), (0.95, -0.2)] {
                let (got, s, t) = gl_select(face.direction(sc, tc));
                assert_eq!(got, face);
                assert!(
                    (s - sc).abs() < 1e-5 && (t - tc).abs() < 1e-5,
                    "{face:?} {sc} {tc}"
                );
            }
        }
    }

    #[test]
    fn directions_and_coordinates_round_trip() {
        for (u, v) in [(0.0, 0.5), (0.25, 0.3), (0.6, 0.9), (0.99, 0.01)] {
            let [u2, v2] = Panorama::uv(Panorama::direction(u, v));
            assert!((u - u2).abs() < 1e-5 && (v - v2).abs() < 1e-5, "{u} {v}");
        }
        // Clockwise from +X seen from above: a quarter turn right faces −Y.
        assert!(Panorama::direction(0.25, 0.5).abs_diff_eq(Vec3::NEG_Y, 1e-6));
        assert!(Panorama::direction(0.1, 0.0).abs_diff_eq(Vec3::Z, 1e-6));
    }

    #[test]
    fn lookup_wraps_the_azimuth() {
        // A ramp in u: the last and the first column meet, so the lookup across the wrap is
        // their mean, not a jump.
        let (w, h) = (8u32, 4u32);
        let rgb = (0..w * h).map(|i| [(i % w) as f32, 0.0, 0.0]).collect();
        let pano = Panorama::new(w, h, rgb).unwrap();
        let at_wrap = pano.lookup(Panorama::direction(0.0, 0.5))[0];
        assert!((at_wrap - 3.5).abs() < 1e-4, "{at_wrap}");
        let inside = pano.lookup(Panorama::direction(2.5 / 8.0, 0.5))[0];
        assert!((inside - 2.0).abs() < 1e-4, "{inside}");
    }

    #[test]
    fn bad_panoramas_are_refused() {
        assert!(Panorama::new(6, 4, vec![[0.0; 3]; 24]).is_err());
        assert!(Panorama::new(8, 4, vec![[0.0; 3]; 3]).is_err());
        assert!(Panorama::new(2 * MAX_WIDTH, MAX_WIDTH, Vec::new()).is_err());
        let dir = tempfile::tempdir().unwrap();
        // NaN in an otherwise valid EXR.
        let mut pano = Panorama::new(8, 4, vec![[0.5; 3]; 32]).unwrap();
        pano.rgb[13] = [f32::NAN, 0.0, 0.0];
        let path = dir.path().join("nan.exr");
        write_exr(&pano, &path).unwrap();
        let err = Panorama::load(&path).unwrap_err().to_string();
        assert!(err.contains("NaN") && err.contains("(5, 1)"), "{err}");
        // Not an image at all.
        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"not a png").unwrap();
        assert!(Panorama::load(&junk).is_err());
    }

    #[test]
    fn written_panoramas_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let rgb = (0..32u32).map(|i| [i as f32 / 32.0, 0.25, 2.0]).collect();
        let pano = Panorama::new(8, 4, rgb).unwrap();
        let files = pano.write(dir.path()).unwrap();
        let back = Panorama::load(&files.exr).unwrap();
        for (a, b) in pano.rgb.iter().zip(&back.rgb) {
            for k in 0..3 {
                // Half floats keep about three decimal digits.
                assert!(
                    (a[k] - b[k]).abs() <= 2e-3 * a[k].abs().max(1.0),
                    "{a:?} {b:?}"
                );
            }
        }
        assert_eq!(files.faces.len(), 6);
        let face = image::open(&files.faces[0]).unwrap();
        assert_eq!(face.width(), 2);
    }
}
