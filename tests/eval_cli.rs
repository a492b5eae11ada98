//! `stylecity eval` end to end on real photos with the real VGG-19 weights.

use std::path::Path;
use std::process::{Command, Output};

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
