//! tileset.json: the whole traversal (transforms, volumes, refine, implicit roots) over one file.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // The traversal reads files; each fuzz process writes its input to its own scratch folder.
    let dir = std::env::temp_dir().join(format!("stylecity-fuzz-tileset-{}", std::process::id()));
    if std::fs::create_dir_all(&dir).is_err()
        || std::fs::write(dir.join("tileset.json"), data).is_err()
    {
        return;
    }
    if let Ok(set) = stylecity_tiles::Tileset::open(&dir.join("tileset.json")) {
        // Bounded: a fuzzed tree can be wide, and only parsing is under test.
        for t in set.tiles(stylecity_tiles::Filter::All).take(10_000) {
            if t.is_err() {
                break;
            }
        }
    }
});
