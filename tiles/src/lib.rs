//! Scene IO for stylecity: 3D Tiles, glTF/GLB and OBJ reading, writing and traversal.
//!
//! This crate has no Vulkan in it so that it can be fuzzed and used by tools on its own.
