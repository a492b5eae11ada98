//! Killing `stylecity stylize` mid-run and re-running it with `--resume` finishes the schedule
//! with no step lost and none repeated.

mod cesium;
#[path = "support/vgg_weights.rs"]
mod vgg_weights;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use stylecity::city::{self, CityConfig};

fn state(out: &Path) -> Option<serde_json::Value> {
    let bytes = std::fs::read(out.join("checkpoint/state.json")).ok()?;
    serde_json::from_slice(&bytes).ok()
}

fn args(scene: &Path, style: &Path, out: &Path) -> Vec<String> {
    [
        "stylize",
        "--scene",
        scene.to_str().unwrap(),
        "--style",
        style.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--resolution",
        "64",
        "--levels",
        "2",
        "--steps-per-level",
        "4",
        "--distill-steps",
        "40",
        "--distill-batch",
        "4096",
        "--checkpoint-every",
        "0",
        // The default 4096-wide sky takes minutes in a debug build; the test is about steps.
        "--sky-size",
        "64",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// A one-block city with 128² atlases in a fresh folder, and the bundled style photo.
fn tiny_city() -> (tempfile::TempDir, PathBuf, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = CityConfig {
        blocks: 1,
        texture_size: 128,
        ..CityConfig::default()
    };
    let scene = city::generate(&cfg, &dir.path().join("city")).unwrap().gltf;
    let style = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/data/styles/venice_sunset.png");
    (dir, scene, style)
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`), Chromium and the \
              viewer's npm packages (tools/setup.sh); CI runs it"
)]
fn stylize_resumes_after_kill_without_losing_steps() {
    vgg_weights::require_vgg_weights();
    let (dir, scene, style) = tiny_city();
    let out = dir.path().join("out");
    let bin = env!("CARGO_BIN_EXE_stylecity");

    let mut child = Command::new(bin)
        .args(args(&scene, &style, &out))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let killed_at = loop {
        if let Some(s) = state(&out) {
            let steps = s["style_steps"].as_u64().unwrap();
            if steps >= 3 {
                child.kill().unwrap();
                child.wait().unwrap();
                break steps;
            }
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it could be killed"
        );
        assert!(started.elapsed() < Duration::from_secs(300), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    };
    // What the checkpoint holds after the kill is what the resumed run starts from.
    let at_kill = state(&out).unwrap();
    let resumed_from = at_kill["style_steps"].as_u64().unwrap();
    assert!(resumed_from >= killed_at);

    // Without --resume the checkpoint is kept and the run refused.
    let refused = Command::new(bin)
        .args(args(&scene, &style, &out))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--resume"));

    let done = Command::new(bin)
        .args(args(&scene, &style, &out))
        .arg("--resume")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&done.stdout);
    assert!(
        done.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&done.stderr)
    );
    assert!(
        stdout.contains(&format!("resumed_at_step={resumed_from}")),
        "{stdout}"
    );
    assert!(stdout.contains("steps=8"), "{stdout}");
    let end = state(&out).unwrap();
    assert_eq!(end["stage"], "done");
    // One loss entry per step: none lost to the kill, none done twice.
    assert_eq!(end["content_loss"].as_array().unwrap().len(), 8);
    let before: Vec<_> = at_kill["content_loss"].as_array().unwrap().clone();
    assert_eq!(
        &end["content_loss"].as_array().unwrap()[..before.len()],
        &before[..]
    );
    assert!(out.join("scene").join(scene.file_name().unwrap()).is_file());
    // Resumed once more, a finished run only bakes again, from its checkpoint's field read
    // straight into the bake's store: the same field, and no step done twice.
    let field = std::fs::read(out.join("field.field")).unwrap();
    let again = Command::new(bin)
        .args(args(&scene, &style, &out))
        .arg("--resume")
        .output()
        .unwrap();
    let again_out = String::from_utf8_lossy(&again.stdout);
    assert!(
        again.status.success(),
        "{again_out}\n{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert!(again_out.contains("resumed_at_step=8"), "{again_out}");
    assert_eq!(std::fs::read(out.join("field.field")).unwrap(), field);
    assert_eq!(state(&out).unwrap()["content_loss"], end["content_loss"]);
    // The finished run opens in a real viewer; its report shows `OUT/viewer.png`.
    let shot = out.join("viewer.png");
    cesium::assert_shown(&cesium::viewer_check(&out, &shot), &shot);
}

/// `--progress json` prints parseable events, and SIGTERM stops the run at its next step with a
/// checkpoint written and exit status 5 (interrupted), so that a farm can requeue it with
/// `--resume`.
#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn sigterm_checkpoints_and_exits_interrupted() {
    use std::io::BufRead;
    let (dir, scene, style) = tiny_city();
    let out = dir.path().join("out");
    let mut a = args(&scene, &style, &out);
    // Checkpoints only at stage ends and on the signal, and enough steps to be mid-stage.
    let every = a.iter().position(|s| s == "--checkpoint-every").unwrap();
    a[every + 1] = "3600".into();
    let steps = a.iter().position(|s| s == "--distill-steps").unwrap();
    a[steps + 1] = "100000".into();
    a.extend(["--progress", "json"].map(String::from));
    let mut child = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(&a)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let mut events = Vec::new();
    // Wait for a few distillation steps, then ask it to stop.
    while let Some(Ok(line)) = lines.next() {
        let event: serde_json::Value = serde_json::from_str(&line).expect("one JSON object a line");
        let distilling = event["event"] == "progress" && event["stage"] == "distill";
        let done = event["done"].as_u64().unwrap_or(0);
        events.push(event);
        if distilling && done >= 3 {
            let pid = child.id().to_string();
            assert!(Command::new("kill")
                .args(["-TERM", &pid])
                .status()
                .unwrap()
                .success());
            break;
        }
    }
    events.extend(
        lines
            .map_while(Result::ok)
            .map(|l| serde_json::from_str(&l).unwrap()),
    );
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(5), "{events:?}");
    let last = events.last().expect("events");
    assert_eq!(last["event"], "checkpoint", "{events:?}");
    assert_eq!(last["stage"], "distill");
    let progress = events.iter().find(|e| e["event"] == "progress").unwrap();
    assert!(progress["total"].as_u64() == Some(100000) && progress.get("eta_s").is_some());
    // A farm monitor sees each stage begin and end: the sky and the scene were done, and
    // distillation had begun when the signal came.
    let stages = |kind: &str| -> Vec<String> {
        let of_kind = events.iter().filter(|e| e["event"] == kind);
        of_kind
            .filter(|e| kind == "stage_start" || e["seconds"].as_f64().is_some_and(|s| s >= 0.0))
            .map(|e| e["stage"].as_str().unwrap_or_default().to_string())
            .collect()
    };
    assert_eq!(
        stages("stage_start"),
        ["sky", "read", "distill"],
        "{events:?}"
    );
    assert_eq!(stages("stage_end"), ["sky", "read"], "{events:?}");
    let saved = state(&out).expect("a checkpoint");
    assert_eq!(saved["distill_step"], last["distill_step"]);

    // A texture repainted at its own size leaves the glTF, the geometry and every texture's
    // size as they were; the resume is still another run's, refused with the checkpoint kept.
    let facade = scene.with_file_name("facade.png");
    let mut painted = image::open(&facade).unwrap();
    painted.invert();
    painted.save(&facade).unwrap();
    // Were it taken, the resume would distil its 100,000 steps: it is given a minute.
    let mut resume = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(&a)
        .arg("--resume")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while resume.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(60) {
            resume.kill().unwrap();
            panic!("the resume of a repainted scene was taken");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let refused = resume.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{err}");
    assert!(err.contains("other inputs"), "{err}");
    assert_eq!(state(&out).unwrap(), saved);
}
