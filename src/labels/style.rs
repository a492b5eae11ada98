//! The style image's labels in the nine classes: a user's label map (`--style-labels PNG`, any
//! external segmenter's output, such as the paper's fine-tuned Mask2Former, whose weights cannot
//! be had offline), else [`segment`], a heuristic.
//!
//! The heuristic knows four classes, in this order:
//! - sky: the bright, smooth region connected to the top edge (grown from the top row through
//!   neighbours of nearly the same colour);
//! - plant: vegetation hues (yellow-green to cyan-green, saturated enough);
//! - road (ground): the low-saturation region connected to the bottom edge, grown likewise;
//! - building: everything else.
//!
//! It cannot tell windows, lights, people, cars or water: those classes of the 3D labels are then
//! re-matched up the hierarchy (lights → window → building; person, car → road) or to the whole
//! image. A dark night sky is not "bright" and stays building; give a label map for such styles.

use std::collections::VecDeque;
use std::path::Path;

use super::{hue_sat, Class};
use crate::error::{Error, Result};

/// The least luminance (0-1) of a sky pixel.
const SKY_MIN_LUMA: f32 = 0.35;
/// The largest luminance step to a 4-neighbour inside a smooth region.
const SMOOTH_STEP: f32 = 0.035;
/// The window (radius, px) in which a sky pixel may have at most [`SMOOTH_MAX_ROUGH`] rough
/// pixels.
const SMOOTH_RADIUS: usize = 3;
const SMOOTH_MAX_ROUGH: u32 = 2;
/// The largest colour step (max over RGB) that a region grows across.
const GROW_STEP: f32 = 0.06;
/// The largest saturation (HSV) of ground.
const GROUND_MAX_SAT: f32 = 0.3;
/// The least saturation of vegetation, and its hue range in degrees.
const PLANT_MIN_SAT: f32 = 0.2;
const PLANT_HUES: std::ops::RangeInclusive<f32> = 65.0..=170.0;

/// The label map that travels with a style image: `NAME.labels.png` beside `NAME.EXT`, if there
/// is one (the bundled `venice_sunset.png` has a hand-checked one: the heuristic takes its dark
/// pine for building).
pub fn sidecar(style: &Path) -> Option<std::path::PathBuf> {
    let stem = style.file_stem()?.to_str()?;
    let path = style.with_file_name(format!("{stem}.labels.png"));
    path.is_file().then_some(path)
}

/// The labels of the style image at `style` (decoded as `img`): the `given` map, else its
/// [`sidecar`], else the heuristic [`segment`]; and which ("file", "sidecar" or "heuristic").
pub fn resolve(
    given: Option<&Path>,
    style: &Path,
    img: &image::RgbImage,
) -> Result<(image::GrayImage, &'static str)> {
    let (w, h) = img.dimensions();
    Ok(match (given, sidecar(style)) {
        (Some(p), _) => (load(p, w, h)?, "file"),
        (None, Some(p)) => (load(&p, w, h)?, "sidecar"),
        (None, None) => (segment(img), "heuristic"),
    })
}

/// Reads a label map for a style image of `width`×`height`: a PNG whose first channel is the
/// class id (0-8) of each pixel.
pub fn load(path: &Path, width: u32, height: u32) -> Result<image::GrayImage> {
    let img = image::open(path)
        .map_err(|e| Error::format(path, format!("cannot read the style labels ({e})")))?
        .to_rgba8();
    if img.dimensions() != (width, height) {
        return Err(Error::format(
            path,
            format!(
                "the style labels are {}x{}; the style image is {width}x{height}: give one class id per style pixel",
                img.width(),
                img.height()
            ),
        ));
    }
    let labels = image::GrayImage::from_fn(width, height, |x, y| {
        image::Luma([img.get_pixel(x, y).0[0]])
    });
    if let Some(bad) = labels.pixels().find(|p| Class::from_id(p.0[0]).is_none()) {
        return Err(Error::format(
            path,
            format!(
                "class id {} in the style labels; the classes are 0-8 (sky, building, window, road, person, plant, car, water, lights)",
                bad.0[0]
            ),
        ));
    }
    Ok(labels)
}

/// The heuristic labels of a style image (see the module documentation).
pub fn segment(img: &image::RgbImage) -> image::GrayImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let rgb: Vec<[f32; 3]> = img
        .pixels()
        .map(|p| p.0.map(|v| v as f32 / 255.0))
        .collect();
    let luma: Vec<f32> = rgb
        .iter()
        .map(|c| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2])
        .collect();
    let hsv: Vec<(f32, f32)> = rgb.iter().map(|c| hue_sat(*c)).collect();
    // Rough: some 4-neighbour differs by more than SMOOTH_STEP in luminance.
    let rough: Vec<bool> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            neighbours(x, y, w, h).any(|j| (luma[i] - luma[j]).abs() > SMOOTH_STEP)
        })
        .collect();
    // Smooth: (almost) no rough pixel in the window around. A pale façade is smooth between
    // its windows pixel by pixel, but not over a window's width, where sky is.
    let smooth = window_counts(&rough, w, h, SMOOTH_RADIUS)
        .into_iter()
        .map(|n| n <= SMOOTH_MAX_ROUGH)
        .collect::<Vec<bool>>();
    let sky = grow(w, h, &rgb, 0..w, |i| luma[i] >= SKY_MIN_LUMA && smooth[i]);
    let plant = |i: usize| PLANT_HUES.contains(&hsv[i].0) && hsv[i].1 >= PLANT_MIN_SAT;
    let ground = grow(w, h, &rgb, (0..w).map(|x| (h - 1) * w + x), |i| {
        !sky[i] && !plant(i) && hsv[i].1 <= GROUND_MAX_SAT
    });
    let label = (0..w * h)
        .map(|i| {
            (if sky[i] {
                Class::Sky
            } else if plant(i) {
                Class::Plant
            } else if ground[i] {
                Class::Road
            } else {
                Class::Building
            }) as u8
        })
        .collect();
    image::GrayImage::from_raw(w as u32, h as u32, label).expect("sized by construction")
}

/// For every pixel, how many `flags` are set in the (2r+1)² window around it (clipped at the
/// borders), by a summed-area table.
fn window_counts(flags: &[bool], w: usize, h: usize, r: usize) -> Vec<u32> {
    let mut sat = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        for x in 0..w {
            sat[(y + 1) * (w + 1) + x + 1] =
                flags[y * w + x] as u32 + sat[y * (w + 1) + x + 1] + sat[(y + 1) * (w + 1) + x]
                    - sat[y * (w + 1) + x];
        }
    }
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let (x0, y0) = (x.saturating_sub(r), y.saturating_sub(r));
            let (x1, y1) = ((x + r + 1).min(w), (y + r + 1).min(h));
            sat[y1 * (w + 1) + x1] + sat[y0 * (w + 1) + x0]
                - sat[y0 * (w + 1) + x1]
                - sat[y1 * (w + 1) + x0]
        })
        .collect()
}

fn neighbours(x: usize, y: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (x, y) = (x as i64, y as i64);
    [(x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)]
        .into_iter()
        .filter(move |&(a, b)| a >= 0 && b >= 0 && a < w as i64 && b < h as i64)
        .map(move |(a, b)| b as usize * w + a as usize)
}

/// The pixels reachable from the `seeds` that pass `accept`, through 4-neighbours whose colour
/// differs by at most [`GROW_STEP`] in every channel.
fn grow(
    w: usize,
    h: usize,
    rgb: &[[f32; 3]],
    seeds: impl Iterator<Item = usize>,
    accept: impl Fn(usize) -> bool,
) -> Vec<bool> {
    let mut inside = vec![false; w * h];
    let mut queue: VecDeque<usize> = seeds.filter(|&i| accept(i)).collect();
    queue.iter().for_each(|&i| inside[i] = true);
    while let Some(i) = queue.pop_front() {
        for j in neighbours(i % w, i / w, w, h) {
            let close = (0..3).all(|c| (rgb[i][c] - rgb[j][c]).abs() <= GROW_STEP);
            if !inside[j] && close && accept(j) {
                inside[j] = true;
                queue.push_back(j);
            }
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pale sky over a brick wall with a green tree, on grey cobbles.
    fn postcard() -> image::RgbImage {
        image::RgbImage::from_fn(40, 30, |x, y| {
            image::Rgb(if y < 8 {
                [200, 220, 240]
            } else if y >= 24 {
                [120 + (x % 2) as u8 * 4, 118, 115]
            } else if (4..12).contains(&x) {
                [50, 130, 40]
            } else {
                [170, 90, 60]
            })
        })
    }

    #[test]
    fn heuristic_finds_sky_plant_ground_and_building() {
        let labels = segment(&postcard());
        let at = |x, y| labels.get_pixel(x, y).0[0];
        assert_eq!(at(20, 2), Class::Sky as u8);
        assert_eq!(at(6, 15), Class::Plant as u8);
        assert_eq!(at(20, 28), Class::Road as u8);
        assert_eq!(at(30, 15), Class::Building as u8);
    }

    #[test]
    fn a_pale_facade_with_windows_is_not_sky() {
        // Left: sky. Right: a white façade up to the top edge, a window every 8 px each way
        // (the last column of windows at the image's edge), its wall pixels as pale and
        // smooth as the sky's.
        let img = image::RgbImage::from_fn(59, 48, |x, y| {
            image::Rgb(if x < 24 {
                [205, 210, 215]
            } else if x % 8 < 3 && y % 8 < 4 {
                [60, 70, 80]
            } else {
                [210, 212, 214]
            })
        });
        let labels = segment(&img);
        assert_eq!(labels.get_pixel(8, 10).0[0], Class::Sky as u8);
        let facade_sky = (0..48)
            .flat_map(|y| (30..59).map(move |x| (x, y)))
            .filter(|&(x, y)| labels.get_pixel(x, y).0[0] == Class::Sky as u8)
            .count();
        assert_eq!(facade_sky, 0);
    }

    #[test]
    fn window_counts_match_a_direct_count() {
        let (w, h) = (7usize, 5usize);
        let flags: Vec<bool> = (0..w * h).map(|i| (i * 7) % 5 == 0).collect();
        let counts = window_counts(&flags, w, h, 1);
        for y in 0..h {
            for x in 0..w {
                let mut n = 0;
                for yy in y.saturating_sub(1)..(y + 2).min(h) {
                    for xx in x.saturating_sub(1)..(x + 2).min(w) {
                        n += flags[yy * w + xx] as u32;
                    }
                }
                assert_eq!(counts[y * w + x], n, "({x}, {y})");
            }
        }
    }

    #[test]
    fn a_grey_wall_under_the_sky_is_not_ground() {
        // Grey stone, too busy for sky and not connected to the bottom: a building.
        let img = image::RgbImage::from_fn(20, 20, |x, y| {
            let v = 100 + (x % 2) as u8 * 60;
            image::Rgb(if y < 10 { [v, v, v] } else { [180, 60, 40] })
        });
        let labels = segment(&img);
        assert_eq!(labels.get_pixel(5, 5).0[0], Class::Building as u8);
    }

    #[test]
    fn a_sidecar_map_is_found_beside_its_style() {
        let dir = tempfile::tempdir().unwrap();
        let style = dir.path().join("photo.png");
        let img = postcard();
        img.save(&style).unwrap();
        let (labels, source) = resolve(None, &style, &img).unwrap();
        assert_eq!((labels, source), (segment(&img), "heuristic"));
        let map = image::GrayImage::from_pixel(40, 30, image::Luma([5]));
        map.save(dir.path().join("photo.labels.png")).unwrap();
        assert_eq!(
            resolve(None, &style, &img).unwrap(),
            (map.clone(), "sidecar")
        );
        let given = dir.path().join("mine.png");
        image::GrayImage::from_pixel(40, 30, image::Luma([3]))
            .save(&given)
            .unwrap();
        assert_eq!(resolve(Some(&given), &style, &img).unwrap().1, "file");
        // A sidecar of the wrong size is an error, not silently ignored.
        image::GrayImage::new(4, 3)
            .save(dir.path().join("photo.labels.png"))
            .unwrap();
        assert!(resolve(None, &style, &img).is_err());
    }

    /// The bundled map is the photo's size, and its pine (the canopy above the colonnade) is
    /// plant where the heuristic calls it building.
    #[test]
    fn the_bundled_venice_map_labels_the_pine() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/data/styles");
        let style = root.join("venice_sunset.png");
        let img = image::open(&style).unwrap().to_rgb8();
        let (labels, source) = resolve(None, &style, &img).unwrap();
        assert_eq!(source, "sidecar");
        let heuristic = segment(&img);
        let at = |m: &image::GrayImage, x, y| m.get_pixel(x, y).0[0];
        assert_eq!(at(&labels, 300, 40), Class::Plant as u8);
        assert_eq!(at(&heuristic, 300, 40), Class::Building as u8);
        assert_eq!(at(&labels, 150, 150), Class::Building as u8);
        assert_eq!(at(&labels, 300, 300), Class::Road as u8);
        assert_eq!(at(&labels, 450, 20), Class::Sky as u8);
    }

    #[test]
    fn label_maps_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("labels.png");
        let mut map = image::GrayImage::from_pixel(8, 6, image::Luma([5]));
        map.save(&path).unwrap();
        assert_eq!(load(&path, 8, 6).unwrap(), map);
        let err = load(&path, 9, 6).unwrap_err().to_string();
        assert!(err.contains("8x6") && err.contains("9x6"), "{err}");
        map.put_pixel(1, 1, image::Luma([12]));
        map.save(&path).unwrap();
        let err = load(&path, 8, 6).unwrap_err().to_string();
        assert!(err.contains("class id 12"), "{err}");
    }
}
