//! The style references: the style image at the scale of the widest views, and crops of it that
//! grow finer with the level, as the views zoom in (paper §3.3, multi-scale style patches whose
//! long side is at least 256 px). Structure-matched selection among patches comes with the
//! self-similarity descriptor; until then each level draws its patches at random.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};

/// The shortest long side a style patch has (paper §3.3), unless the image itself is smaller.
pub const MIN_PATCH: u32 = 256;

/// An RGB image in [0,1], interleaved, row-major: what the losses take.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl Rgb {
    pub fn from_image(img: &image::RgbImage) -> Rgb {
        Rgb {
            width: img.width(),
            height: img.height(),
            data: img.as_raw().iter().map(|&v| v as f32 / 255.0).collect(),
        }
    }

    pub fn to_image(&self) -> image::RgbImage {
        let bytes = self
            .data
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        image::RgbImage::from_raw(self.width, self.height, bytes).expect("sized by construction")
    }
}

/// Reads the style image, with a message that says what to do when it cannot be read.
pub fn load_style(path: &std::path::Path) -> Result<image::RgbImage> {
    let img = image::open(path).map_err(|e| {
        Error::format(
            path,
            format!("cannot read the style image ({e}); give a PNG, JPEG, TIFF or EXR file"),
        )
    })?;
    let img = img.to_rgb8();
    if img.width() < 16 || img.height() < 16 {
        return Err(Error::format(
            path,
            format!(
                "the style image is {}x{}; VGG-19's five pooling stages need at least 16x16",
                img.width(),
                img.height()
            ),
        ));
    }
    Ok(img)
}

/// Resizes so that the long side is `long` (never enlarging).
fn fit_long_side(img: &image::RgbImage, long: u32) -> image::RgbImage {
    let (w, h) = img.dimensions();
    let s = (long as f64 / w.max(h) as f64).min(1.0);
    let (nw, nh) = (
        ((w as f64 * s).round() as u32).max(1),
        ((h as f64 * s).round() as u32).max(1),
    );
    if (nw, nh) == (w, h) {
        return img.clone();
    }
    image::imageops::resize(img, nw, nh, image::imageops::FilterType::Triangle)
}

/// Resizes a label image to `width`×`height`, nearest class (labels are not interpolated).
fn fit_labels(labels: &image::GrayImage, width: u32, height: u32) -> Vec<u8> {
    if labels.dimensions() == (width, height) {
        return labels.as_raw().clone();
    }
    let nearest = image::imageops::FilterType::Nearest;
    image::imageops::resize(labels, width, height, nearest).into_raw()
}

/// One style patch, with the class id of each of its pixels when the style image has labels.
#[derive(Clone, Debug, PartialEq)]
pub struct Patch {
    pub rgb: Rgb,
    pub labels: Option<Vec<u8>>,
}

/// The style patches of `level` (of `levels`): at level 0 the whole image, then random crops
/// whose long side shrinks linearly to half the image's (but stays ≥ [`MIN_PATCH`]), each
/// resized so its long side is `scale` pixels, with the same crop of the style's `labels`
/// (the image's size) if given. Seeded by (seed, level), so a resumed run draws the same
/// patches.
pub fn patches(
    style: &image::RgbImage,
    labels: Option<&image::GrayImage>,
    level: u32,
    levels: u32,
    count: u32,
    scale: u32,
    seed: u64,
) -> Vec<Patch> {
    let (w, h) = style.dimensions();
    let patch = |x: u32, y: u32, cw: u32, ch: u32| {
        let crop = image::imageops::crop_imm(style, x, y, cw, ch).to_image();
        let rgb = Rgb::from_image(&fit_long_side(&crop, scale));
        let labels = labels.map(|l| {
            let crop = image::imageops::crop_imm(l, x, y, cw, ch).to_image();
            fit_labels(&crop, rgb.width, rgb.height)
        });
        Patch { rgb, labels }
    };
    if level == 0 || levels <= 1 {
        return vec![patch(0, 0, w, h)];
    }
    let t = level as f64 / (levels - 1) as f64;
    let long = w.max(h) as f64;
    let crop_long = (long * (1.0 - 0.5 * t)).max(MIN_PATCH.min(w.max(h)) as f64);
    let k = crop_long / long;
    let (cw, ch) = (
        ((w as f64 * k).round() as u32).clamp(1, w),
        ((h as f64 * k).round() as u32).clamp(1, h),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5717_1e00_u64.wrapping_mul(level as u64 + 1));
    (0..count.max(1))
        .map(|_| {
            let x = rng.gen_range(0..=w - cw);
            let y = rng.gen_range(0..=h - ch);
            patch(x, y, cw, ch)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> image::RgbImage {
        image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 128]))
    }

    #[test]
    fn level_zero_is_the_whole_image_and_crops_shrink() {
        let s = gradient(512, 384);
        let p0 = patches(&s, None, 0, 5, 3, 256, 1);
        assert_eq!(p0.len(), 1);
        assert_eq!((p0[0].rgb.width, p0[0].rgb.height), (256, 192));
        let p4 = patches(&s, None, 4, 5, 2, 256, 1);
        assert_eq!(p4.len(), 2);
        // Half the image (256 px long side), already at the scale: no resize.
        assert_eq!((p4[0].rgb.width, p4[0].rgb.height), (256, 192));
        // Deterministic per (seed, level), different across levels and seeds.
        assert_eq!(p4, patches(&s, None, 4, 5, 2, 256, 1));
        assert_ne!(p4, patches(&s, None, 4, 5, 2, 256, 2));
    }

    #[test]
    fn small_styles_are_never_enlarged() {
        let s = gradient(100, 60);
        let p = patches(&s, None, 3, 5, 1, 256, 0);
        assert_eq!((p[0].rgb.width, p[0].rgb.height), (100, 60));
    }

    #[test]
    fn labels_follow_their_patch() {
        // Red is half the column and the label the column's eighth, so that a patch's labels
        // can be checked against its colours.
        let s = image::RgbImage::from_fn(512, 384, |x, y| image::Rgb([(x / 2) as u8, y as u8, 0]));
        let labels = image::GrayImage::from_fn(512, 384, |x, _| image::Luma([(x / 64) as u8]));
        for level in [0, 4] {
            for p in patches(&s, Some(&labels), level, 5, 2, 256, 3) {
                let l = p.labels.unwrap();
                assert_eq!(l.len(), (p.rgb.width * p.rgb.height) as usize);
                for (i, &class) in l.iter().enumerate().step_by(97) {
                    let red = (p.rgb.data[3 * i] * 255.0).round() as u32;
                    let want = (red / 32) as i32;
                    assert!((class as i32 - want).abs() <= 1, "level {level} pixel {i}");
                }
            }
        }
    }

    #[test]
    fn unreadable_or_tiny_style_images_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.png");
        std::fs::write(&bad, b"not a png").unwrap();
        let err = load_style(&bad).unwrap_err().to_string();
        assert!(err.contains("cannot read the style image"), "{err}");
        let tiny = dir.path().join("tiny.png");
        gradient(8, 8).save(&tiny).unwrap();
        assert!(load_style(&tiny).unwrap_err().to_string().contains("16x16"));
    }
}
