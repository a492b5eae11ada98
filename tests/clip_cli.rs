//! CLIP on the command line: `clip score` on small random weights against the references, and
//! `stylize --text` refused before any work when no CLIP weights are given.

use std::process::{Command, Output};

use stylecity::clip::preprocess::PreprocessPlan;
use stylecity::clip::tokenizer::Tokenizer;
use stylecity::clip::weights::ClipWeights;

#[path = "support/small_clip.rs"]
mod small_clip;
use small_clip::SMALL_CLIP;
use stylecity::cpu::clip::{cosine, encode_image, encode_text};
use stylecity::cpu::clip_preprocess::clip_preprocess;

fn stylecity(args: &[&str], weights_var: Option<&str>) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_stylecity"));
    cmd.args(args).env_remove("STYLECITY_CLIP_WEIGHTS");
    if let Some(w) = weights_var {
        cmd.env("STYLECITY_CLIP_WEIGHTS", w);
    }
    cmd.output().expect("run stylecity")
}

#[test]
fn text_without_clip_weights_is_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    // The scene does not exist: the refusal comes first, so nothing was read or made.
    let run = stylecity(
        &[
            "stylize",
            "--scene",
            "/nonexistent/scene.glb",
            "--style",
            "/nonexistent/style.png",
            "--out",
            out.to_str().unwrap(),
            "--text",
            "a city at night with lit windows",
        ],
        None,
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--text needs CLIP ViT weights")
            && err.contains("--clip-weights PATH")
            && err.contains("$STYLECITY_CLIP_WEIGHTS"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is written");
    // The text term's other flags mean nothing without a prompt: refused, not ignored.
    for flag in [
        ["--text-weight", "2"],
        ["--source-text", "a photo"],
        ["--clip-weights", "clip.pt"],
    ] {
        let scene = ["--scene", "scene.glb", "--style", "style.png"];
        let run = stylecity(
            &[&["stylize"], &scene[..], &["--out", "out"], &flag].concat(),
            None,
        );
        let err = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(2), "{flag:?}: {err}");
        assert!(err.contains("--text <TEXT>"), "{flag:?}: {err}");
    }
}

#[test]
fn clip_score_matches_the_references_on_random_weights() {
    let config = SMALL_CLIP;
    let weights = ClipWeights::random(config, 11).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("clip.safetensors");
    std::fs::write(&file, weights.to_safetensors().unwrap()).unwrap();
    let (w, h) = (50u32, 37u32);
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 5) as u8, (y * 7) as u8, ((x * y) % 256) as u8])
    });
    let png = dir.path().join("view.png");
    img.save(&png).unwrap();
    let prompt = "a city at night with lit windows";

    let rgb = image::open(&png).unwrap().to_rgb32f().into_raw();
    let plan = PreprocessPlan::new(w as usize, h as usize, config.image_size).unwrap();
    let t = &plan.forward;
    let mut input = vec![0.0; 3 * 32 * 32];
    clip_preprocess(
        false,
        &rgb,
        &t.rows,
        &t.index,
        &t.weight,
        &mut input,
        &plan.push(false),
    );
    let tokens = Tokenizer::bundled().unwrap().tokenize(prompt).unwrap();
    let expected = cosine(
        &encode_image(&weights, &input),
        &encode_text(&weights, &tokens),
    );

    let (file, png) = (file.to_str().unwrap(), png.to_str().unwrap());
    let run = stylecity(
        &[
            "--json",
            "clip",
            "score",
            "--weights",
            file,
            "--image",
            png,
            "--text",
            prompt,
        ],
        None,
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    let out: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let got = out["cosine"].as_f64().unwrap();
    assert!(
        (got - expected as f64).abs() < 1e-4,
        "{got} against {expected}"
    );
    assert_eq!(out["text"], prompt);
    // The variable gives the weights as well, and key=value is the default output.
    let run = stylecity(
        &["clip", "score", "--image", png, "--text", prompt],
        Some(file),
    );
    let line = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(line.starts_with("cosine="), "{line}");
    let run = stylecity(&["clip", "score", "--image", png, "--text", prompt], None);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("--weights PATH") && err.contains("$STYLECITY_CLIP_WEIGHTS"),
        "{err}"
    );
}
