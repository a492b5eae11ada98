//! `tools/viewer_check.sh` from tests: it loads an output in CesiumJS in headless Chromium and
//! fails on a console error, a failed request or a blank canvas.

use std::path::Path;
use std::process::{Command, Output};

/// Runs the check on a run folder `out` (the scene under `out/scene/`), screenshot to `shot`.
pub fn viewer_check(out: &Path, shot: &Path) -> Output {
    Command::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tools/viewer_check.sh"
    ))
    .arg(out)
    .arg(shot)
    .output()
    .expect("run tools/viewer_check.sh")
}

/// Asserts the check passed, and that its screenshot shows a scene.
pub fn assert_shown(run: &Output, shot: &Path) {
    let (out, err) = (
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr),
    );
    assert!(run.status.success(), "viewer check failed:\n{out}\n{err}");
    let seen: serde_json::Value = serde_json::from_str(out.trim()).expect("one JSON line");
    assert_eq!(seen["problems"], serde_json::json!([]), "{out}");
    assert!(seen["coverage"].as_f64().unwrap() > 0.05, "{out}");
    let image = image::open(shot).expect("the screenshot").into_rgb8();
    assert_eq!(image.dimensions(), (960, 640));
}
