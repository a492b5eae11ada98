//! CLIP's towers (`stylecity::cpu::clip`, the reference the Vulkan kernels will be held to)
//! against an independent numpy implementation (`tools/clip_reference.py`), on seeded random
//! weights in OpenAI's naming: no CLIP weights can be had here.

use std::process::Command;

use stylecity::clip::tokenizer::Tokenizer;
use stylecity::clip::weights::{ClipConfig, ClipWeights};
use stylecity::cpu::clip::{cosine, encode_image, encode_text};

/// A small CLIP of ViT-B/32's shape: 64-px images in 16-px patches, two 64-wide layers a tower,
/// CLIP's real vocabulary and context so the real tokenizer feeds it.
const SMALL: ClipConfig = ClipConfig {
    embed: 24,
    image_size: 64,
    patch: 16,
    vision_width: 128,
    vision_layers: 2,
    context: 77,
    vocab: 49408,
    text_width: 64,
    text_layers: 2,
};

fn assert_close(what: &str, ours: &[f32], reference: &[f64]) {
    assert_eq!(ours.len(), reference.len(), "{what}: lengths");
    let scale = reference.iter().map(|v| v.abs()).fold(0.0, f64::max);
    assert!(scale > 1e-3, "{what}: a degenerate embedding");
    for (i, (&a, &b)) in ours.iter().zip(reference).enumerate() {
        assert!(a.is_finite(), "{what}[{i}] is {a}");
        let err = (a as f64 - b).abs() / scale;
        assert!(
            err < 1e-4,
            "{what}[{i}]: {a} against {b} (error {err:.2e} of the largest)"
        );
    }
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs python3 with numpy and pillow (tools/setup.sh); CI runs it"
)]
fn towers_match_an_independent_numpy_clip() {
    let weights = ClipWeights::random(SMALL, 7).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("clip.safetensors");
    std::fs::write(&file, weights.to_safetensors().unwrap()).unwrap();
    // What the file reads back as is what both sides run.
    let weights = ClipWeights::load(&file).unwrap();
    assert_eq!(weights.config, SMALL);

    let s = SMALL.image_size;
    let image: Vec<f32> = (0..3 * s * s)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 1.5)
        .collect();
    let raw: Vec<u8> = image.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(dir.path().join("image.f32"), raw).unwrap();
    let tokenizer = Tokenizer::bundled().unwrap();
    let tokens = tokenizer
        .tokenize("a city at night with lit windows")
        .unwrap();
    std::fs::write(
        dir.path().join("tokens.json"),
        serde_json::to_vec(&tokens.to_vec()).unwrap(),
    )
    .unwrap();

    let run = Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tools/clip_reference.py"
        ))
        .arg(&file)
        .arg(dir.path().join("image.f32"))
        .arg(dir.path().join("tokens.json"))
        .output()
        .expect("run python3");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let reference: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let floats = |key: &str| -> Vec<f64> {
        reference[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let (image_embedding, text_embedding) = (
        encode_image(&weights, &image),
        encode_text(&weights, &tokens),
    );
    assert_close("image embedding", &image_embedding, &floats("image"));
    assert_close("text embedding", &text_embedding, &floats("text"));
    // Another prompt moves the text embedding (the causal mask and the end-token pooling see the
    // prompt), and the image embedding is not the text one.
    let other = encode_text(&weights, &tokenizer.tokenize("a photo of a cat").unwrap());
    assert!(cosine(&other, &text_embedding) < 0.999);
    assert!(cosine(&image_embedding, &text_embedding).abs() < 0.999);
}

/// CLIP's preprocessing (`cpu::clip_preprocess` over `clip::preprocess`'s taps) against Pillow's
/// bicubic resize and torchvision's crop as OpenAI's CLIP runs them
/// (`tools/clip_preprocess_reference.py`), shrinking and enlarging, landscape and portrait.
#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs python3 with numpy and pillow (tools/setup.sh); CI runs it"
)]
fn preprocess_matches_pillow() {
    use stylecity::clip::preprocess::PreprocessPlan;
    use stylecity::cpu::clip_preprocess::clip_preprocess;
    let dir = tempfile::tempdir().unwrap();
    for &(w, h, size) in &[
        (96usize, 64usize, 224usize),
        (37, 53, 224),
        (301, 203, 48),
        (50, 81, 32),
    ] {
        let view: Vec<f32> = (0..3 * w * h)
            .map(|i| (i * 7919 % 1013) as f32 / 1012.0)
            .collect();
        let file = dir.path().join("view.f32");
        let raw: Vec<u8> = view.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(&file, raw).unwrap();
        let run = Command::new("python3")
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tools/clip_preprocess_reference.py"
            ))
            .arg(&file)
            .args([w, h, size].map(|v| v.to_string()))
            .output()
            .expect("run python3");
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let reference: Vec<f64> = serde_json::from_slice(&run.stdout).unwrap();
        let plan = PreprocessPlan::new(w, h, size).unwrap();
        let t = &plan.forward;
        let mut ours = vec![0.0; 3 * size * size];
        clip_preprocess(
            false,
            &view,
            &t.rows,
            &t.index,
            &t.weight,
            &mut ours,
            &plan.push(false),
        );
        let what = format!("{w}×{h} → {size}²");
        assert_eq!(ours.len(), reference.len(), "{what}: lengths");
        for (i, (&a, &b)) in ours.iter().zip(&reference).enumerate() {
            assert!(
                (a as f64 - b).abs() < 1e-4,
                "{what}[{i}]: {a} against Pillow's {b}"
            );
        }
    }
}
