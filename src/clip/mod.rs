//! Text guidance (paper §3.3, "Text-guided style loss"): CLIP ViT-B/32's tokenizer today; the
//! image and text encoders and the global and directional CLIP losses are issue 21's remaining
//! work, so `stylize --text` still only records its prompt.

pub mod tokenizer;
