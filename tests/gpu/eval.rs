//! `stylecity::eval` on real photos with known answers: a view against itself is perfect, and a
//! blurred view loses structure and edge energy.

use stylecity::eval::Evaluator;
use stylecity::stylize::style::Rgb;

use crate::common::{gpu, random_weights};

fn photo(name: &str, w: u32, h: u32) -> Rgb {
    let path = format!("{}/tools/data/styles/{name}", env!("CARGO_MANIFEST_DIR"));
    let img = image::open(&path).unwrap().to_rgb8();
    Rgb::from_image(&image::imageops::resize(
        &img,
        w,
        h,
        image::imageops::FilterType::Triangle,
    ))
}

/// A 3×3 box blur, borders clamped.
fn blur(img: &Rgb) -> Rgb {
    let (w, h) = (img.width as i64, img.height as i64);
    let mut data = Vec::with_capacity(img.data.len());
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut sum = 0.0;
                for (dx, dy) in (0..9).map(|k| (k % 3 - 1, k / 3 - 1)) {
                    let (xx, yy) = ((x + dx).clamp(0, w - 1), (y + dy).clamp(0, h - 1));
                    sum += img.data[((yy * w + xx) * 3 + c) as usize];
                }
                data.push(sum / 9.0);
            }
        }
    }
    Rgb { data, ..*img }
}

#[test]
fn eval_of_identical_views_is_perfect_and_blur_is_not() {
    let ctx = gpu();
    let weights = random_weights(5);
    let style = photo("venice_sunset.png", 48, 40);
    let mut eval = Evaluator::new(&ctx, &weights, style);
    let view = photo("city_overcast.png", 64, 48);
    let same = eval.pair(&view, &view).unwrap();
    assert_eq!(same.essim, 1.0);
    assert_eq!(same.perceptual, 0.0);
    assert_eq!(same.style_before, same.style_after);
    assert!(
        same.style_after > 0.0,
        "a city photo is not the style photo"
    );
    assert_eq!(same.edge_energy_before, same.edge_energy_after);
    assert_eq!(
        same.relative_edge_energy_before,
        same.relative_edge_energy_after
    );

    let blurred = eval.pair(&view, &blur(&view)).unwrap();
    assert!(
        blurred.essim < 0.9 && blurred.essim > 0.0,
        "eSSIM of a blurred view is {}",
        blurred.essim
    );
    assert!(blurred.perceptual > 0.0);
    let ratio = blurred.edge_energy_after / blurred.edge_energy_before;
    assert!(ratio < 0.8, "a blur keeps {ratio} of the edge energy");
    let relative = blurred.relative_edge_energy_after / blurred.relative_edge_energy_before;
    assert!(
        relative < 0.8,
        "a blur keeps {relative} of the relative edge energy"
    );
    assert!(eval
        .pair(&view, &photo("city_overcast.png", 48, 64))
        .is_err());
}
