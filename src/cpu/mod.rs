//! Plain-Rust references of every kernel, with the shaders' loop structure, for the tests.

pub mod adam;
pub mod add_bias;
pub mod atlas_sample;
pub mod attention_heads;
pub mod clip;
pub mod clip_preprocess;
pub mod copy;
pub mod cosine_loss;
pub mod embed_tokens;
pub mod field_fwd;
pub mod field_train;
pub mod layer_norm;
pub mod loss;
pub mod matmul_tiled;
pub mod matting;
pub mod patchify;
pub mod quick_gelu;
pub mod raster;
pub mod reduce_moments;
pub mod seam_l2;
pub mod softmax;
pub mod vgg;
pub mod winograd;
