//! Outputs open in a real viewer: `tools/viewer_check.sh` loads them in CesiumJS in headless
//! Chromium and fails on a console error, a failed request or a blank canvas. The scenes are the
//! procedural city written back by `stylecity tiles copy`, the writer `stylize` ends with; a
//! finished stylize run is checked in `tests/stylize_resume.rs`, which makes one anyway.

mod cesium;
#[path = "support/cli.rs"]
mod cli;

use std::path::{Path, PathBuf};

use cesium::{assert_shown, viewer_check};

fn stylecity(args: &[&str]) {
    cli::stdout_of(args);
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
