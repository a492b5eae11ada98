//! Tile containers (b3dm, cmpt, i3dm, pnts, glb), gzip included, and their write-back.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use stylecity_tiles::content;

fuzz_target!(|data: &[u8]| {
    let Ok((bytes, _)) = content::gunzip_if_needed(data.to_vec(), "f") else {
        return;
    };
    if let Ok(c) = content::parse(bytes, Path::new("/nonexistent-fuzz"), "f.b3dm") {
        let assets = c.assets(false);
        for (a, _) in &assets {
            let _ = a.meshes();
        }
        let mains: Vec<Vec<u8>> = assets.iter().map(|_| Vec::new()).collect();
        let _ = content::write(&c, &mut mains.into_iter(), "f.b3dm");
    }
});
