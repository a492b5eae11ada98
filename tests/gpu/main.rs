//! GPU tests: every kernel against its `src/cpu/` reference, with validation on.

mod atlas_sample;
mod clip;
mod common;
mod copy;
mod edit;
mod eval;
mod field;
mod lod;
mod loss;
mod matmul_tiled;
mod matting;
mod patches;
mod raster;
mod recorder;
mod reduce_moments;
mod seam;
// The command-line tests' small CLIP, which the text tower's test gives a second layer.
#[path = "../support/small_clip.rs"]
mod small_clip;
mod stylize;
mod stylize_text;
mod validation;
mod vgg;
