//! Outputs open in a real viewer: `tools/viewer_check.sh` loads them in CesiumJS in headless
//! Chromium and fails on a console error, a failed request or a blank canvas. The scenes are the
//! procedural city written back by `stylecity tiles copy`, the writer `stylize` ends with (a
//! stylize run is minutes on lavapipe; the viewer only sees the written files).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn stylecity(args: &[&str]) {
    let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(args)
        .output()
        .expect("run stylecity");
    assert!(
        run.status.success(),
        "stylecity {args:?}: {}",
        String::from_utf8_lossy(&run.stderr)
    );
}

fn viewer_check(scene: &Path, screenshot: &Path) -> Output {
    Command::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tools/viewer_check.sh"
    ))
    .arg(scene)
    .arg(screenshot)
    .output()
    .expect("run tools/viewer_check.sh")
}

/// Asserts the check passed, and that its screenshot shows a scene.
fn assert_shown(run: &Output, screenshot: &Path) {
    let (out, err) = (
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr),
    );
    assert!(run.status.success(), "viewer check failed:\n{out}\n{err}");
    let seen: serde_json::Value = serde_json::from_str(out.trim()).expect("one JSON line");
    assert_eq!(seen["problems"], serde_json::json!([]), "{out}");
    assert!(seen["coverage"].as_f64().unwrap() > 0.05, "{out}");
    let shot = image::open(screenshot).expect("the screenshot").into_rgb8();
    assert_eq!(shot.dimensions(), (960, 640));
}

/// The small city, written out and copied as a run's scene/ would be.
fn city(dir: &Path, tiles: bool) -> PathBuf {
    let src = dir.join("city");
    let src = src.to_str().unwrap();
    let mut args = vec![
        "city",
        "--out",
        src,
        "--blocks",
        "2",
        "--texture-size",
        "128",
    ];
    if tiles {
        args.extend([
            "--tiles",
            "--tiles-per-side",
            "2",
            "--lod-levels",
            "2",
            "--tile-texture-size",
            "256",
        ]);
    }
    stylecity(&args);
    let input = if tiles {
        src.to_string()
    } else {
        format!("{src}/city.gltf")
    };
    let out = dir.join("out").join("scene");
    stylecity(&["tiles", "copy", &input, out.to_str().unwrap()]);
    dir.join("out")
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs Chromium and the viewer's npm packages (tools/setup.sh); CI runs it"
)]
fn gltf_output_opens_in_cesium_and_a_broken_texture_fails() {
    let dir = tempfile::tempdir().unwrap();
    let out = city(dir.path(), false);
    let shot = dir.path().join("gltf.png");
    assert_shown(&viewer_check(&out, &shot), &shot);

    let gltf = out.join("scene").join("city.gltf");
    let text = std::fs::read_to_string(&gltf).unwrap();
    assert!(
        text.contains("\"facade.png\""),
        "the city names its façade atlas"
    );
    std::fs::write(&gltf, text.replace("\"facade.png\"", "\"facade_gone.png\"")).unwrap();
    let run = viewer_check(&out, &dir.path().join("broken.png"));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "a missing texture passed the check");
    assert!(err.contains("facade_gone.png"), "{err}");
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs Chromium and the viewer's npm packages (tools/setup.sh); CI runs it"
)]
fn tiles_output_opens_in_cesium() {
    let dir = tempfile::tempdir().unwrap();
    let out = city(dir.path(), true);
    let shot = dir.path().join("tiles.png");
    assert_shown(&viewer_check(&out, &shot), &shot);
}
