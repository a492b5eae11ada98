//! Implicit-tiling subtrees, binary and JSON, for quadtrees and octrees of a few depths.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Some((&shape, rest)) = data.split_first() else {
        return;
    };
    let branching = if shape & 1 == 0 { 4 } else { 8 };
    let levels = u32::from(shape >> 1) % 6 + 1;
    if let Ok(s) = stylecity_tiles::implicit::parse_subtree(
        rest,
        Path::new("/nonexistent-fuzz"),
        "f.subtree",
        branching,
        levels,
    ) {
        for i in 0..64 {
            let _ = s.tiles.get(i);
            let _ = s.child_subtrees.get(i);
        }
    }
});
