//! `stylecity atlas ingest|export|info`: the out-of-core texture store.

use std::path::PathBuf;
use std::time::Instant;

use serde_json::{json, Map};
use stylecity::atlas::{self, Atlas, IngestOptions, TexelFormat};

use super::{summary, Global};

#[derive(clap::Subcommand)]
pub enum AtlasCommand {
    /// Read a PNG, EXR or JPEG into a tiled, mip-mapped store, in bounded memory.
    Ingest {
        image: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// rgb8, rgba8 or rgba16f (default: RGB8/RGBA8 by the source's alpha, RGBA16F for EXR).
        #[arg(long)]
        format: Option<String>,
        /// Tile payload side in texels (a power of two).
        #[arg(long, default_value_t = 256)]
        tile: u32,
        /// Refuse images that declare more texels than this.
        #[arg(long)]
        max_texels: Option<u64>,
    },
    /// Write one level of a store to a PNG, JPEG or EXR (chosen by the extension).
    Export {
        atlas: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        level: u32,
    },
    /// Print a store's header and levels.
    Info { atlas: PathBuf },
}

fn seconds(started: Instant) -> f64 {
    (started.elapsed().as_secs_f64() * 1000.0).round() / 1000.0
}

fn mb_per_s(bytes: u64, s: f64) -> f64 {
    (bytes as f64 / 1e6 / s.max(1e-9) * 10.0).round() / 10.0
}

pub fn run(global: &Global, cmd: &AtlasCommand) -> anyhow::Result<()> {
    let mut m = Map::new();
    match cmd {
        AtlasCommand::Ingest {
            image,
            out,
            format,
            tile,
            max_texels,
        } => {
            let mut options = IngestOptions {
                format: format.as_deref().map(TexelFormat::parse).transpose()?,
                ..IngestOptions::default()
            };
            options.writer.tile = *tile;
            if let Some(limit) = max_texels {
                options.writer.max_texels = *limit;
            }
            let started = Instant::now();
            let report = atlas::ingest(image, out, &options)?;
            let s = seconds(started);
            let texel_bytes =
                report.width as u64 * report.height as u64 * report.format.bytes_per_texel() as u64;
            m.insert("out".into(), json!(out.display().to_string()));
            m.insert("source".into(), json!(report.source));
            m.insert("width".into(), json!(report.width));
            m.insert("height".into(), json!(report.height));
            m.insert("format".into(), json!(report.format.name()));
            m.insert("levels".into(), json!(report.levels));
            m.insert("tiles".into(), json!(report.tiles));
            m.insert("bytes_in".into(), json!(report.bytes_in));
            m.insert("bytes_out".into(), json!(report.bytes_out));
            m.insert("seconds".into(), json!(s));
            m.insert("texel_mb_per_s".into(), json!(mb_per_s(texel_bytes, s)));
        }
        AtlasCommand::Export { atlas, out, level } => {
            let store = Atlas::open(atlas)?;
            let started = Instant::now();
            let report = atlas::export(&store, *level, out)?;
            let s = seconds(started);
            let texel_bytes = report.width as u64
                * report.height as u64
                * store.format().bytes_per_texel() as u64;
            m.insert("out".into(), json!(out.display().to_string()));
            m.insert("kind".into(), json!(report.kind));
            m.insert("level".into(), json!(report.level));
            m.insert("width".into(), json!(report.width));
            m.insert("height".into(), json!(report.height));
            m.insert("bytes_out".into(), json!(report.bytes_out));
            m.insert("seconds".into(), json!(s));
            m.insert("texel_mb_per_s".into(), json!(mb_per_s(texel_bytes, s)));
        }
        AtlasCommand::Info { atlas } => {
            let store = Atlas::open(atlas)?;
            let h = store.header();
            let layout = store.layout();
            let sizes: Vec<String> = store
                .levels()
                .iter()
                .map(|l| format!("{}x{}", l.width, l.height))
                .collect();
            m.insert("path".into(), json!(atlas.display().to_string()));
            m.insert("width".into(), json!(h.width));
            m.insert("height".into(), json!(h.height));
            m.insert("format".into(), json!(h.format.name()));
            m.insert("tile".into(), json!(h.tile));
            m.insert("border".into(), json!(h.border));
            m.insert("levels".into(), json!(store.levels().len()));
            m.insert("level_sizes".into(), json!(sizes.join(",")));
            m.insert("tiles".into(), json!(layout.total_tiles));
            m.insert("tile_stride".into(), json!(layout.tile_stride));
            m.insert("file_bytes".into(), json!(layout.file_len));
        }
    }
    summary(global, &m);
    Ok(())
}
