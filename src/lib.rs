//! stylecity: a Vulkan-native engine that restyles the textures of very large textured meshes and
//! 3D Tiles sets from a style image, following StyleCity (ECCV 2024).

// Embedders read the API in `cargo doc`: every public item has a doc line (clippy's
// `-D warnings` in CI holds it), and `.ci/run` checks the intra-doc links.
#![warn(missing_docs)]

pub mod atlas;
pub mod bake;
pub mod city;
pub mod clip;
pub mod cpu;
pub mod error;
pub mod eval;
pub mod field;
pub mod gpu;
pub mod io;
pub mod job;
pub mod labels;
pub mod loss;
pub mod par;
pub mod render;
pub mod report;
pub mod scene;
pub mod sky;
pub mod stylize;
pub mod vgg;

pub use error::{Error, Result};
pub use stylize::Stylizer;
