//! CLIP's towers (`stylecity::cpu::clip`, the reference the Vulkan kernels are held to) and its
//! weight loaders against an independent numpy implementation (`tools/clip_reference.py`), on
//! seeded random weights written in every layout the loaders read: no CLIP weights can be had
//! here.

use std::path::Path;
use std::process::Command;

use stylecity::clip::tokenizer::{Tokenizer, Tokens};
use stylecity::clip::weights::{ClipConfig, ClipWeights};
use stylecity::cpu::clip::{cosine, encode_image, encode_text, end_token};

#[path = "support/clip_layouts.rs"]
mod layouts;
use layouts::Storage;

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

/// The reference's embeddings of one weights file: `(layout it read, image, text)`.
fn reference(weights: &Path, image: &Path, tokens: &Tokens) -> (String, Vec<f64>, Vec<f64>) {
    let ids = weights.with_extension("tokens.json");
    std::fs::write(&ids, serde_json::to_vec(&tokens.to_vec()).unwrap()).unwrap();
    let run = Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tools/clip_reference.py"
        ))
        .arg(weights)
        .arg(image)
        .arg(&ids)
        .output()
        .expect("run python3");
    assert!(
        run.status.success(),
        "{}: {}",
        weights.display(),
        String::from_utf8_lossy(&run.stderr)
    );
    let out: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let floats = |key: &str| -> Vec<f64> {
        out[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let layout = out["layout"].as_str().unwrap().to_string();
    (layout, floats("image"), floats("text"))
}

/// The same seeded weights written in each layout CLIP weights come in, each read by our loader
/// and by the reference's own parser and name mapping, both towers compared.
#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs python3 with numpy and pillow (tools/setup.sh); CI runs it"
)]
fn towers_match_an_independent_numpy_clip() {
    let random = ClipWeights::random(SMALL, 7).unwrap();
    let openai = random.to_safetensors().unwrap();
    let tensors = layouts::read_f32(&openai);
    let hugging_face =
        layouts::hugging_face_safetensors(&layouts::as_hugging_face(tensors.clone()));
    let dir = tempfile::tempdir().unwrap();
    let files = [
        ("clip.safetensors", openai, "openai safetensors"),
        ("hf.safetensors", hugging_face, "hugging face safetensors"),
        (
            "ViT-B-32.pt",
            layouts::torchscript(tensors.clone(), Storage::Half, false, |_| {}),
            "torchscript",
        ),
        (
            "open_clip_pytorch_model.bin",
            layouts::torchscript(tensors, Storage::Float, true, |_| {}),
            "torch.save state dict",
        ),
    ];

    let s = SMALL.image_size;
    let image: Vec<f32> = (0..3 * s * s)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 1.5)
        .collect();
    let raw: Vec<u8> = image.iter().flat_map(|v| v.to_le_bytes()).collect();
    let image_file = dir.path().join("image.f32");
    std::fs::write(&image_file, raw).unwrap();
    let tokenizer = Tokenizer::bundled().unwrap();
    let tokens = tokenizer
        .tokenize("a city at night with lit windows")
        .unwrap();
    // Hugging Face's tokenizer pads with the end-of-text id where OpenAI's pads with 0: both
    // sides must still pool at the first end-of-text token.
    let end = tokens.iter().position(|&t| t == tokenizer.end).unwrap();
    let mut padded = tokens;
    padded[end..].fill(tokenizer.end);

    for (name, bytes, layout) in files {
        let file = dir.path().join(name);
        std::fs::write(&file, bytes).unwrap();
        // What the file reads back as is what our side runs.
        let weights = ClipWeights::load(&file).unwrap();
        assert_eq!(weights.config, SMALL, "{name}");
        let ours_text = encode_text(&weights, &tokens);
        let prompt = if layout.starts_with("hugging face") {
            assert_close(
                &format!("{name}: text embedding of the padded context"),
                &encode_text(&weights, &padded),
                &ours_text.iter().map(|&v| v as f64).collect::<Vec<_>>(),
            );
            &padded
        } else {
            &tokens
        };
        let (read_as, image_ref, text_ref) = reference(&file, &image_file, prompt);
        assert_eq!(read_as, layout, "{name}: the reference read another layout");
        let image_embedding = encode_image(&weights, &image);
        assert_close(
            &format!("{name}: image embedding"),
            &image_embedding,
            &image_ref,
        );
        assert_close(&format!("{name}: text embedding"), &ours_text, &text_ref);
        // Another prompt moves the text embedding (the causal mask and the end-token pooling
        // see the prompt), and the image embedding is not the text one.
        let other = encode_text(&weights, &tokenizer.tokenize("a photo of a cat").unwrap());
        assert!(cosine(&other, &ours_text) < 0.999, "{name}");
        assert!(cosine(&image_embedding, &ours_text).abs() < 0.999, "{name}");
    }
}

/// The text tower pools at the first largest id, as torch's `argmax` finds it: a context padded
/// with the end-of-text id (as Hugging Face's tokenizer pads) pools where one padded with 0 does.
#[test]
fn text_pools_at_the_first_end_of_text_token() {
    let tokenizer = Tokenizer::bundled().unwrap();
    let tokens = tokenizer.tokenize("a photo of a city").unwrap();
    assert_eq!(&tokens[..7], &[49406, 320, 1125, 539, 320, 1305, 49407]);
    let mut padded = tokens;
    padded[6..].fill(tokenizer.end);
    assert_eq!(end_token(&tokens), 6);
    assert_eq!(end_token(&padded), 6);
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
