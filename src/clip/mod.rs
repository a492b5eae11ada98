//! Text guidance (paper §3.3, "Text-guided style loss"), so far: CLIP's tokenizer, its weights
//! in OpenAI's naming, the plain-Rust reference of both towers (`cpu::clip`), and on Vulkan the
//! image tower, forward and input gradient (`vision`), built from one residual block (`block`),
//! multi-head attention (`attention`) and the kernels of `ops` (layer norm, QuickGELU, softmax,
//! linear layers over the batched `matmul_tiled`). The text tower has no GPU path yet (its
//! blocks are `block`'s with the causal mask), nor do CLIP's differentiable preprocessing and the
//! global and directional CLIP losses, so `stylize --text` only records its prompt.

pub mod attention;
pub mod block;
pub mod ops;
pub mod text;
pub mod tokenizer;
pub mod vision;
pub mod weights;
