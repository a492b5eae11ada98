//! `stylecity eval` end to end: on real photos with the real VGG-19 weights, and with its CLIP
//! score on random weights.

use std::path::Path;
use std::process::{Command, Output};

use stylecity::clip::weights::ClipWeights;

#[path = "support/small_clip.rs"]
mod small_clip;
use small_clip::SMALL_CLIP;

// Seeded random VGG-19 weights, as the GPU tests make them.
#[path = "gpu/vgg_weights.rs"]
mod vgg_weights;

const STYLES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/data/styles");

/// `stylecity eval` of `dir`'s before/ against after/ with the bundled sunset as the style, and
/// `extra` arguments.
fn eval(dir: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .arg("eval")
        .arg("--before")
        .arg(dir.join("before"))
        .arg("--after")
        .arg(dir.join("after"))
        .args(extra)
        .args(["--style", &format!("{STYLES}/venice_sunset.png")])
        .output()
        .expect("run stylecity")
}

/// The figures of a successful `eval --json`.
fn figures(run: &Output) -> serde_json::Value {
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_slice(&run.stdout).expect("one JSON object")
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn eval_of_identical_folders_is_perfect() {
    let dir = tempfile::tempdir().expect("tempdir");
    for name in ["before", "after"] {
        let folder = dir.path().join(name);
        std::fs::create_dir(&folder).unwrap();
        for photo in ["city_overcast.png", "field_night.png"] {
            let img = image::open(format!("{STYLES}/{photo}")).unwrap();
            img.resize_exact(96, 64, image::imageops::FilterType::Triangle)
                .save(folder.join(photo))
                .unwrap();
        }
    }
    let figures = figures(&eval(dir.path(), &["--json"]));
    assert_eq!(figures["pairs"], 2);
    assert_eq!(figures["essim"], 1.0);
    assert_eq!(figures["perceptual"], 0.0);
    assert_eq!(figures["edge_energy_ratio"], 1.0);
    assert_eq!(figures["relative_edge_energy_ratio"], 1.0);
    assert_eq!(figures["style_before"], figures["style_after"]);
    assert!(figures["style_after"].as_f64().unwrap() > 0.0);
}

/// Two copies of one view, for the runs below that need a before/after pair.
fn one_pair(dir: &Path) {
    for name in ["before", "after"] {
        let folder = dir.join(name);
        std::fs::create_dir(&folder).unwrap();
        image::RgbImage::from_pixel(64, 64, image::Rgb([90, 120, 150]))
            .save(folder.join("v.png"))
            .unwrap();
    }
}

const BOX: &str = "/usr/share/assimp/models/glTF2/BoxTextured-glTF/BoxTextured.gltf";

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn eval_reports_seam_delta_of_both_scenes() {
    let dir = tempfile::tempdir().expect("tempdir");
    one_pair(dir.path());
    let figures = figures(&eval(
        dir.path(),
        &["--scene", BOX, "--stylized-scene", BOX, "--json"],
    ));
    // The box's faces are separate charts of one logo texture; their cut edges all lie on the
    // logo's plain border, so both sides agree (measured: 1688 pairs, seam_delta 0).
    assert!(figures["seam_pairs"].as_u64().unwrap() > 1000);
    assert!(figures["seam_delta_before"].as_f64().unwrap() < 0.5);
    assert_eq!(figures["seam_delta_before"], figures["seam_delta_after"]);
}

/// The same box packed as a GLB names its regions by another file: it is not the written-back
/// copy of the glTF, whose regions the seam pairs index.
#[test]
fn eval_refuses_a_stylized_scene_that_is_not_a_copy() {
    let dir = tempfile::tempdir().expect("tempdir");
    one_pair(dir.path());
    let glb = "/usr/share/assimp/models/glTF2/BoxTextured-glTF-Binary/BoxTextured.glb";
    let run = eval(dir.path(), &["--scene", BOX, "--stylized-scene", glb]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(err.contains("is not a restyle of"), "{err}");
}

/// `stylecity clip score`'s cosine of `image` against `prompt`.
fn clip_cosine(weights: &Path, image: &Path, prompt: &str) -> f64 {
    let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(["--json", "clip", "score", "--text", prompt])
        .arg("--weights")
        .arg(weights)
        .arg("--image")
        .arg(image)
        .output()
        .expect("run stylecity");
    figures(&run)["cosine"].as_f64().unwrap()
}

/// `eval --text` on small random VGG-19 and CLIP weights: its CLIP score before and after is the
/// mean over the views of max(cos, 0) of `clip score`'s cosines of the same files.
#[test]
fn eval_reports_the_clip_score_that_clip_score_gives() {
    let dir = tempfile::tempdir().expect("tempdir");
    let vgg = dir.path().join("vgg.safetensors");
    let random_vgg = vgg_weights::random_weights(5).to_safetensors().unwrap();
    std::fs::write(&vgg, random_vgg).unwrap();
    let clip = dir.path().join("clip.safetensors");
    let random_clip = ClipWeights::random(SMALL_CLIP, 11)
        .unwrap()
        .to_safetensors()
        .unwrap();
    std::fs::write(&clip, random_clip).unwrap();
    let views = ["a.png", "b.png"];
    for (side, k) in [("before", 1u32), ("after", 3)] {
        let folder = dir.path().join(side);
        std::fs::create_dir(&folder).unwrap();
        for (i, view) in views.iter().enumerate() {
            let i = i as u32 + 1;
            image::RgbImage::from_fn(48, 40, |x, y| {
                image::Rgb([
                    (x * 5 * k) as u8,
                    (y * 7 * i) as u8,
                    ((x * y * k) % 256) as u8,
                ])
            })
            .save(folder.join(view))
            .unwrap();
        }
    }
    let prompt = "a city at night with lit windows";
    let (vgg_arg, clip_arg) = (vgg.to_str().unwrap(), clip.to_str().unwrap());
    let figures = figures(&eval(
        dir.path(),
        &[
            "--json",
            // The smallest style statistics: VGG-19 on lavapipe is most of the test's time.
            "--style-size",
            "16",
            "--weights",
            vgg_arg,
            "--clip-weights",
            clip_arg,
            "--text",
            prompt,
        ],
    ));
    let mut cosines = Vec::new();
    for (side, key) in [
        ("before", "clip_score_before"),
        ("after", "clip_score_after"),
    ] {
        let cos: Vec<f64> = views
            .iter()
            .map(|v| clip_cosine(&clip, &dir.path().join(side).join(v), prompt))
            .collect();
        let expected = cos.iter().map(|c| c.max(0.0)).sum::<f64>() / cos.len() as f64;
        let got = figures[key].as_f64().unwrap();
        assert!(
            (got - expected).abs() < 1e-4,
            "{key} {got} against `clip score`'s {cos:?}"
        );
        cosines.extend(cos);
    }
    // The views score apart, and not all at the clamp.
    assert!(
        cosines.iter().filter(|&&c| c > 0.0).count() >= 2,
        "{cosines:?}"
    );
    assert_ne!(figures["clip_score_before"], figures["clip_score_after"]);
    assert_eq!(figures["clip_text"], prompt);

    // Without CLIP weights --text is refused before any work (the folders are not even read).
    let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args([
            "eval",
            "--before",
            "/nonexistent/b",
            "--after",
            "/nonexistent/a",
        ])
        .args(["--style", "/nonexistent/style.png", "--text", prompt])
        .env_remove("STYLECITY_CLIP_WEIGHTS")
        .output()
        .expect("run stylecity");
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(
        err.contains("eval --text needs CLIP ViT weights") && err.contains("--clip-weights PATH"),
        "{err}"
    );
}
