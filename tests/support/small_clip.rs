//! The small random CLIP the command-line tests run (`tests/clip_cli.rs`, `tests/eval_cli.rs`)
//! and the GPU text tower's test starts from: CLIP's vocabulary and context, so that the real
//! tokenizer feeds it, and one small layer a tower.

use stylecity::clip::weights::ClipConfig;

pub const SMALL_CLIP: ClipConfig = ClipConfig {
    embed: 24,
    image_size: 32,
    patch: 16,
    vision_width: 64,
    vision_layers: 1,
    context: 77,
    vocab: 49408,
    text_width: 64,
    text_layers: 1,
};
