//! The CLI's exit status says what kind of failure it was (README, "Exit status"), so that a farm
//! can tell a job to fix from a node to change and a retry to make.

use std::process::Command;

fn status(args: &[&str], env: &[(&str, &str)]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("run stylecity");
    let code = out.status.code().expect("exited, not killed by a signal");
    (code, String::from_utf8_lossy(&out.stderr).into_owned())
}

const STYLE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tools/data/styles/venice_sunset.png"
);

#[test]
fn bad_input_exits_2() {
    let (code, err) = status(&["tiles", "info", "/nonexistent/scene.glb"], &[]);
    assert_eq!(code, 2, "{err}");
    let (code, err) = status(
        &["sky", "--style", STYLE, "--out", "/tmp/x", "--size", "15"],
        &[],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--size"), "{err}");
    // A usage error clap finds.
    let (code, _) = status(&["sky", "--bogus"], &[]);
    assert_eq!(code, 2);
    // A plan that cannot be made is refused before any work, naming the flag, and writes
    // nothing.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let scene = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tiles/tests/fixtures/box_webp.glb"
    );
    let args = [
        "stylize", "--scene", scene, "--style", STYLE, "--pivots", "0", "--out",
    ];
    let (code, err) = status(&[&args[..], &[out.to_str().unwrap()]].concat(), &[]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--pivots"), "{err}");
    assert!(!out.exists());
}

#[test]
fn a_device_that_cannot_serve_exits_3() {
    // Opening the device fails cleanly, naming the devices there are (this used to crash:
    // the Vulkan loader was unloaded before the instance was destroyed).
    let (code, err) = status(&["info"], &[("STYLECITY_DEVICE", "no-such-gpu")]);
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("matches no usable device"), "{err}");
}

#[test]
fn an_unwritable_output_exits_4() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let out = file.join("sky");
    let out = out.to_str().unwrap();
    let (code, err) = status(
        &["sky", "--style", STYLE, "--out", out, "--size", "64"],
        &[],
    );
    assert_eq!(code, 4, "{err}");
}
