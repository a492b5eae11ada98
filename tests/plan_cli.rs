//! `stylecity plan` end to end without a GPU (`--no-coverage`), and its errors.

use std::process::Command;

use stylecity::render::ViewPlan;

#[path = "support/cli.rs"]
mod cli;

fn stylecity() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stylecity"))
}

#[test]
fn plan_writes_a_documented_views_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("views.json");
    let scene = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tiles/tests/fixtures/box_meshopt.glb"
    );
    let line = cli::stdout_of(&[
        "plan",
        "--scene",
        scene,
        "--out",
        out.to_str().unwrap(),
        "--pivots",
        "3",
        "--regions",
        "2",
        "--levels",
        "3",
        "--views-per-level",
        "6,8,10",
        "--no-coverage",
    ]);
    assert!(
        line.contains("views=24") && line.contains("pivot_views=6"),
        "{line}"
    );
    let plan = ViewPlan::load(&out).expect("load");
    assert_eq!(plan.views.len(), 24);
    assert_eq!(plan.version, 1);
    let text = std::fs::read_to_string(&out).expect("read");
    for key in [
        "intrinsics",
        "world_to_camera",
        "parents",
        "level",
        "origin",
        "fov_y",
    ] {
        assert!(text.contains(key), "views.json lacks {key}");
    }
}

#[test]
fn plan_rejects_bad_input_clearly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("views.json");
    let missing = stylecity()
        .args(["plan", "--scene", "/nonexistent/city.glb", "--out"])
        .arg(&out)
        .output()
        .expect("run stylecity");
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("city.glb"));
    let scene = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tiles/tests/fixtures/box_meshopt.glb"
    );
    let few = stylecity()
        .args(["plan", "--scene", scene, "--out"])
        .arg(&out)
        .args([
            "--pivots",
            "4",
            "--regions",
            "2",
            "--levels",
            "1",
            "--views-per-level",
            "3",
            "--no-coverage",
        ])
        .output()
        .expect("run stylecity");
    assert!(!few.status.success());
    assert!(String::from_utf8_lossy(&few.stderr).contains("pivot views"));
    assert!(!out.exists());
}
