//! `stylecity tiles info` and `stylecity tiles copy`.

use std::path::PathBuf;

use serde_json::{json, Map, Value};
use stylecity_tiles::{copy, copy_replacing, Scene};

use super::{summary, Global};

#[derive(clap::Subcommand)]
pub enum TilesCommand {
    /// Summarise a glTF/GLB, OBJ or 3D Tiles scene: tiles per level, triangles, texels, textures.
    Info { path: PathBuf },
    /// Read a scene and write it back, every base-colour texture re-encoded through the path the
    /// stylizer uses; geometry is kept byte for byte.
    Copy { input: PathBuf, output: PathBuf },
}

pub fn run(global: &Global, cmd: &TilesCommand) -> anyhow::Result<()> {
    match cmd {
        TilesCommand::Info { path } => {
            let scene = Scene::open(path)?;
            let s = scene.summary()?;
            if global.json {
                if let Value::Object(m) = serde_json::to_value(&s)? {
                    summary(global, &m);
                }
            } else {
                println!("{}", s.line());
            }
            Ok(())
        }
        TilesCommand::Copy { input, output } => {
            let started = std::time::Instant::now();
            // Into a folder, the scene replaces the folder whole (and a folder of other files is
            // refused), so that it is never mixed with another scene's files; a file name of
            // the input's kind writes that one file and its resources beside it.
            let keep = &mut |_: &_, image| Ok(image);
            let report = match stylecity_tiles::scene::names_a_file(input, output) {
                true => copy(input, output, keep)?,
                false => copy_replacing(input, output, keep)?,
            };
            let mut m = match serde_json::to_value(&report)? {
                Value::Object(m) => m,
                _ => Map::new(),
            };
            m.insert(
                "seconds".into(),
                json!((started.elapsed().as_secs_f64() * 100.0).round() / 100.0),
            );
            summary(global, &m);
            Ok(())
        }
    }
}
