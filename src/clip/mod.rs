//! Text guidance (paper §3.3, "Text-guided style loss"), so far: CLIP's tokenizer, its weights
//! in OpenAI's, open_clip's, Hugging Face's and TorchScript's layouts (`weights`), the plain-Rust
//! reference of both towers (`cpu::clip`), and both towers on Vulkan: the image tower forward and
//! input gradient (`vision`), the text tower forward (`text`), built from one residual block
//! (`block`), multi-head attention (`attention`) and the kernels of `ops` (layer norm,
//! QuickGELU, softmax, linear layers over the batched `matmul_tiled`), fed by CLIP's
//! differentiable preprocessing (`preprocess`: a view of any size to the 224² input, Pillow's
//! bicubic, the centre crop, CLIP's mean and deviation). `loss` holds the global and directional
//! CLIP losses with the view's gradient, which `stylize --text` adds to the style step through
//! `stylize::text`.

pub mod attention;
pub mod block;
pub mod loss;
pub mod ops;
pub mod preprocess;
pub mod text;
pub mod tokenizer;
pub mod vision;
pub mod weights;
