//! Text guidance in the style step (`StylizeConfig::text`) on the tiny city and a small random
//! CLIP written to a file as a user's weights would be: the term's gradient reaches the field
//! (its loss falls over its steps on one view), and a guided run's stylized views score higher
//! against the prompt (the CLIP score) than the same run without text.

use std::path::{Path, PathBuf};
use std::process::Command;

use stylecity::clip::weights::{ClipConfig, ClipWeights};
use stylecity::render::plan::PlanConfig;
use stylecity::stylize::{Init, StylizeConfig, TextGuidance};

use crate::clip::SMALL_IMAGE_TOWER;
use crate::common::{gpu, random_weights};
use crate::stylize::{stylize_once, tiny_city, tiny_config};

const PROMPT: &str = "a city at night with lit windows";

/// How much higher the guided run's mean CLIP score must be: measured 0.0342 without text and
/// 0.0366 and 0.0365 with it (two runs, +0.0023) on 2026-12-22; the tiny run's 8 steps move it
/// little, so the bound keeps about half of that.
const MARGIN: f64 = 0.001;

/// The small image tower of the CLIP tests with CLIP's vocabulary and context, so that the real
/// tokenizer feeds its text tower, written as open_clip's safetensors.
fn small_clip(dir: &Path) -> PathBuf {
    let config = ClipConfig {
        context: 77,
        vocab: 49408,
        ..SMALL_IMAGE_TOWER
    };
    let file = dir.join("clip.safetensors");
    let weights = ClipWeights::random(config, 21).unwrap();
    std::fs::write(&file, weights.to_safetensors().unwrap()).unwrap();
    file
}

fn state(out: &Path) -> serde_json::Value {
    let bytes = std::fs::read(out.join("checkpoint/state.json")).unwrap();
    serde_json::from_slice(&bytes).unwrap()
}

fn numbers(v: &serde_json::Value) -> Vec<f64> {
    (v.as_array().unwrap().iter())
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// The text term alone (every other weight 0) on one view, twelve steps from the field's
/// initialisation: λ_ts·L_clip of the last three steps is below that of the first three, so the
/// term's gradient reaches the field through the deferred back-propagation.
#[test]
#[ignore = "over a minute on lavapipe: cargo test --test gpu -- --ignored text_term_alone"]
fn text_term_alone_lowers_its_loss() {
    let ctx = gpu();
    let weights = random_weights(4010);
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_city(&dir.path().join("city"));
    let clip = small_clip(dir.path());
    let out = dir.path().join("out");
    let cfg = StylizeConfig {
        levels: 1,
        epochs_per_level: 12,
        // No distillation: the term alone moves the field from its initialisation, and there
        // is no distilled field's detail to bake back.
        init: Init::Random,
        bake_detail: 0.0,
        style_lr: 0.1,
        previews: 1,
        steps_per_level: None,
        content_weight: 0.0,
        style_weight: 0.0,
        semantic_weight: 0.0,
        colour_weight: 0.0,
        photoreal_weight: 0.0,
        seam_weight: 0.0,
        text: Some(TextGuidance::load(&clip, PROMPT).unwrap()),
        plan: PlanConfig {
            pivots: 1,
            regions: 1,
            ..PlanConfig::default()
        },
        ..tiny_config()
    };
    let report = stylize_once(&ctx, &weights, &scene, &out, &cfg);
    assert_eq!(report.style_steps, 12);
    let s = state(&out);
    let (losses, views) = (numbers(&s["clip_loss"]), numbers(&s["views"]));
    assert_eq!(losses.len(), 12);
    assert!(views.iter().all(|&v| v == 0.0), "one view: {views:?}");
    // Each step draws other crops, so single steps are noisy: the first three against the last.
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&losses[..3]), mean(&losses[9..]));
    assert!(
        first > 0.0 && last < first,
        "λ_ts·L_clip per step {losses:?}"
    );
}

/// The acceptance check of issue 21: the tiny run twice, the same seed, with and without
/// `--text`; each written scene is rendered (`stylecity render`) at the views the style stage
/// trained on, over the training sky, and the guided run's views score higher against the
/// prompt (the CLIP score, cosine of their embeddings, on the same random CLIP).
#[test]
#[ignore = "about four minutes on lavapipe: cargo test --test gpu -- --ignored text_guidance"]
fn text_guidance_raises_the_clip_score() {
    use stylecity::clip::loss::{ClipLoss, Guidance};
    use stylecity::clip::text::embed_texts;
    use stylecity::cpu::clip::cosine;
    let ctx = gpu();
    let weights = random_weights(4011);
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_city(&dir.path().join("city"));
    let clip = small_clip(dir.path());
    let plain_cfg = tiny_config();
    let guided_cfg = StylizeConfig {
        text: Some(TextGuidance::load(&clip, PROMPT).unwrap()),
        ..tiny_config()
    };
    let (plain_out, guided_out) = (dir.path().join("plain"), dir.path().join("guided"));
    let plain = stylize_once(&ctx, &weights, &scene, &plain_out, &plain_cfg);
    let guided = stylize_once(&ctx, &weights, &scene, &guided_out, &guided_cfg);
    assert_eq!(plain.clip_loss, (0.0, 0.0));
    assert!(guided.clip_loss.0 > 0.0, "{:?}", guided.clip_loss);
    let trained = numbers(&state(&guided_out)["views"]);
    assert_eq!(trained, numbers(&state(&plain_out)["views"]));
    let limit = trained.iter().map(|&v| v as usize + 1).max().unwrap();

    let g = guided_cfg.text.as_ref().unwrap();
    let mut texts = embed_texts(&ctx, &g.clip, &[PROMPT, &g.source]).unwrap();
    let guidance = Guidance {
        source: texts.pop().unwrap(),
        text: texts.pop().unwrap(),
    };
    let res = plain_cfg.resolution as usize;
    let tower = ClipLoss::new(&ctx, &g.clip, res, res, &guidance).unwrap();
    let sky = plain_cfg
        .sky
        .map(|v| ((v * 255.0).round() as u8).to_string());
    let score = |out: &Path| -> f64 {
        let rendered = out.join("rendered");
        let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
            .args(["render", "--samples", "1", "--background", &sky.join(",")])
            .arg("--scene")
            .arg(out.join("scene").join(scene.file_name().unwrap()))
            .arg("--views")
            .arg(out.join("views.json"))
            .arg("--out")
            .arg(&rendered)
            .args(["--limit", &limit.to_string()])
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let scores: Vec<f64> = (trained.iter())
            .map(|&v| {
                let path = rendered.join(format!("view_{:04}.png", v as usize));
                let rgb = image::open(&path).unwrap().to_rgb32f().into_raw();
                cosine(&tower.embed(&rgb).unwrap(), &guidance.text) as f64
            })
            .collect();
        scores.iter().sum::<f64>() / scores.len() as f64
    };
    let (p, g) = (score(&plain_out), score(&guided_out));
    eprintln!("CLIP score of the trained views: without text {p:.4}, with text {g:.4}");
    assert!(g > p + MARGIN, "with text {g}, without {p}");
}
