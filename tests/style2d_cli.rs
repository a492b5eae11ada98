//! `stylecity style2d --style-statistic`: both statistics the style terms can match, end to end
//! on small images and seeded random VGG-19 weights.

use std::process::Command;

// Seeded random VGG-19 weights, as the GPU tests make them.
#[path = "gpu/vgg_weights.rs"]
mod vgg_weights;

#[test]
fn both_style_statistics_lower_their_own_style_loss() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("vgg.safetensors");
    let random = vgg_weights::random_weights(5).to_safetensors().unwrap();
    std::fs::write(&weights, random).unwrap();
    // A smooth gradient as the content, stripes as the style.
    let content = dir.path().join("content.png");
    image::RgbImage::from_fn(48, 40, |x, y| {
        image::Rgb([(x * 5) as u8, (y * 6) as u8, 90])
    })
    .save(&content)
    .unwrap();
    let style = dir.path().join("style.png");
    image::RgbImage::from_fn(48, 40, |x, y| {
        image::Rgb([
            if x % 3 == 0 { 200 } else { 0 },
            30,
            if y % 4 == 0 { 255 } else { 0 },
        ])
    })
    .save(&style)
    .unwrap();
    let mut start = Vec::new();
    for statistic in ["meanstd", "gram"] {
        let out = dir.path().join(format!("{statistic}.png"));
        let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
            .args(["--json", "style2d", "--steps", "4", "--size", "32"])
            .args(["--style-statistic", statistic])
            // The style term alone, so that its own loss must fall.
            .args(["--content-weight", "0", "--colour-weight", "0"])
            .arg("--weights")
            .arg(&weights)
            .arg("--content")
            .arg(&content)
            .arg("--style")
            .arg(&style)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(run.status.success(), "{statistic}: {stderr}");
        let f: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
        let (a, b) = (f["style_loss_start"].as_f64(), f["style_loss_end"].as_f64());
        let (a, b) = (a.unwrap(), b.unwrap());
        assert!(b < a, "{statistic}: style loss {a} → {b}");
        assert_eq!(image::open(&out).unwrap().width(), 32, "{statistic}");
        start.push(a);
    }
    // The two terms measure different things: their losses differ.
    assert!((start[0] - start[1]).abs() > 1e-3 * start[0], "{start:?}");
}
