//! Text guidance (paper §3.3, "Text-guided style loss"), so far: CLIP's tokenizer, its weights
//! in OpenAI's naming, the plain-Rust reference of both towers (`cpu::clip`), and the first of
//! their Vulkan kernels (`ops`: layer norm, forward and input gradient). The other kernels, the
//! differentiable preprocessing and the global and directional CLIP losses are still to come, so
//! `stylize --text` only records its prompt.

pub mod attention;
pub mod block;
pub mod ops;
pub mod tokenizer;
pub mod vision;
pub mod weights;
