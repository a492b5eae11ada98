//! Scene IO for stylecity: 3D Tiles, glTF/GLB and OBJ reading, writing and traversal.
//!
//! This crate has no Vulkan in it so that it can be fuzzed and used by tools on its own.
//!
//! ```no_run
//! use std::path::Path;
//! use stylecity_tiles::{copy, Filter, Scene};
//!
//! // `tiles info`
//! let scene = Scene::open(Path::new("city/tileset.json"))?;
//! let summary = scene.summary()?;
//! println!("{}", summary.line());
//!
//! // Walking a tileset lazily, one tile's meshes at a time.
//! if let Scene::Tileset(set) = &scene {
//!     for tile in set.tiles(Filter::Leaves) {
//!         let tile = tile?;
//!         for mesh in set.tile_meshes(&tile)? {
//!             println!("{} triangles, texture {:?}", mesh.triangle_count(), mesh.base_color_image);
//!         }
//!     }
//! }
//!
//! // `tiles copy`: every base-colour image goes through the closure.
//! let report = copy(Path::new("city"), Path::new("out"), &mut |_id, img| Ok(img))?;
//! println!("images_replaced={}", report.images_replaced);
//! # Ok::<(), stylecity_tiles::Error>(())
//! ```

pub mod content;
pub mod error;
pub mod glb;
pub mod gltf;
pub mod implicit;
pub mod ktx2;
pub mod mesh;
pub mod obj;
pub mod paths;
pub mod scene;
pub mod tileset;

pub use error::{Error, Result};
pub use gltf::{AssetStats, GltfAsset, ImageFormat};
pub use image::RgbaImage;
pub use mesh::{Mat4, TriangleMesh};
pub use obj::ObjScene;
pub use scene::{
    check_replacing, copy, copy_replacing, CallbackError, CopyReport, ImageId, Scene, Summary,
};
pub use tileset::{BoundingVolume, Filter, Refine, Tile, Tiles, Tileset};
