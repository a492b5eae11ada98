//! The style image: reading it, and the RGB image the losses take (its patches are in
//! [`super::patches`]).

use crate::error::{Error, Result};

/// An RGB image in `[0, 1]`, interleaved, row-major: what the losses take.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width × height × 3` values, 0-1, sRGB-encoded as the image stores them.
    pub data: Vec<f32>,
}

impl Rgb {
    /// The image's 8-bit values divided by 255 (still sRGB-encoded, not linearised).
    pub fn from_image(img: &image::RgbImage) -> Rgb {
        Rgb {
            width: img.width(),
            height: img.height(),
            data: img.as_raw().iter().map(|&v| v as f32 / 255.0).collect(),
        }
    }

    /// Back to 8 bits: each value clamped to 0-1, times 255, rounded.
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

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> image::RgbImage {
        image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 128]))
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
