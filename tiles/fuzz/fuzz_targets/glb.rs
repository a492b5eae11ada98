//! GLB and glTF JSON: parse, then decode meshes and summarise (every accessor path).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    // A root that does not exist: external URIs fail to read instead of touching real files.
    if let Ok(a) =
        stylecity_tiles::GltfAsset::from_bytes(data, Path::new("/nonexistent-fuzz"), "f.glb")
    {
        let _ = a.meshes();
        let _ = a.stats();
    }
});
