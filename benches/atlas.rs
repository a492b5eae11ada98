//! Atlas store throughput: ingest, random tile reads and export of a generated RGB PNG.
//!
//! `cargo bench --bench atlas [-- --side 32768]` (or `STYLECITY_ATLAS_BENCH_SIDE`). The PNG is
//! generated row by row with a streaming encoder, never whole in memory. Files go to a temporary
//! folder, or stay in `STYLECITY_ATLAS_BENCH_DIR` when that is set. MB/s count raw texel bytes
//! (width·height·3). Random tile reads run right after ingest, so the page cache is warm.

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use stylecity::atlas::{export, ingest, Atlas, IngestOptions};

/// Row `y` of the test image: smooth gradients plus a per-texel hash in blue, so it compresses
/// like a photograph more than like a flat colour.
fn row(y: u32, w: u32, out: &mut Vec<u8>) {
    out.clear();
    for x in 0..w {
        let mut hsh = (x as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (y as u64) << 32;
        hsh ^= hsh >> 29;
        hsh = hsh.wrapping_mul(0xbf58_476d_1ce4_e5b9);
        out.extend([
            (x >> 6) as u8 ^ (y >> 7) as u8,
            ((x + y) >> 5) as u8,
            (hsh >> 56) as u8 & 0x3f,
        ]);
    }
}

fn generate(path: &Path, side: u32) -> anyhow::Result<()> {
    let mut enc = png::Encoder::new(BufWriter::new(File::create(path)?), side, side);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut stream = enc.write_header()?.into_stream_writer()?;
    let mut buf = Vec::new();
    for y in 0..side {
        row(y, side, &mut buf);
        stream.write_all(&buf)?;
    }
    stream.finish()?;
    Ok(())
}

/// Decodes `path` row by row and compares it with the generator.
fn verify(path: &Path, side: u32) -> anyhow::Result<bool> {
    let mut reader = png::Decoder::new(BufReader::new(File::open(path)?)).read_info()?;
    let mut want = Vec::new();
    let mut y = 0;
    while let Some(r) = reader.next_row()? {
        row(y, side, &mut want);
        if r.data() != want.as_slice() {
            return Ok(false);
        }
        y += 1;
    }
    Ok(y == side)
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| (kb / 1024.0).round())
        .unwrap_or(-1.0)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let side: u32 = args
        .iter()
        .position(|a| a == "--side")
        .and_then(|i| args.get(i + 1).cloned())
        .or_else(|| std::env::var("STYLECITY_ATLAS_BENCH_SIDE").ok())
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(16384);
    let temp;
    let dir: PathBuf = match std::env::var("STYLECITY_ATLAS_BENCH_DIR") {
        Ok(d) => {
            std::fs::create_dir_all(&d)?;
            d.into()
        }
        Err(_) => {
            temp = tempfile::tempdir()?;
            temp.path().to_path_buf()
        }
    };
    let src = dir.join(format!("bench_{side}.png"));
    let store = dir.join(format!("bench_{side}.atlas"));
    let out = dir.join(format!("bench_{side}_out.png"));
    let raw = side as f64 * side as f64 * 3.0;
    let mbps = |s: f64| (raw / 1e6 / s * 10.0).round() / 10.0;

    let t = Instant::now();
    generate(&src, side)?;
    let generate_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    ingest(&src, &store, &IngestOptions::default())?;
    let ingest_s = t.elapsed().as_secs_f64();

    let atlas = Atlas::open(&store)?;
    let l0 = atlas.levels()[0];
    let reads = 2000u64;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut checksum = 0u64;
    let t = Instant::now();
    for _ in 0..reads {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let tx = (state % l0.tiles_x as u64) as u32;
        let ty = ((state >> 32) % l0.tiles_y as u64) as u32;
        let tile = atlas.tile(0, tx, ty)?;
        checksum = tile.chunks_exact(8).fold(checksum, |c, w| {
            c.wrapping_add(u64::from_le_bytes(w.try_into().unwrap()))
        });
        atlas.release_tile(0, tx, ty)?;
    }
    let read_s = t.elapsed().as_secs_f64();
    let read_mbps = reads as f64 * atlas.layout().tile_bytes as f64 / 1e6 / read_s;

    let t = Instant::now();
    export(&atlas, 0, &out)?;
    let export_s = t.elapsed().as_secs_f64();
    let lossless = verify(&out, side)?;

    println!(
        "side={side} png_mb={:.1} atlas_mb={:.1} generate_s={generate_s:.2} ingest_s={ingest_s:.2} \
         ingest_mb_per_s={} random_tile_read_mb_per_s={:.1} export_s={export_s:.2} \
         export_mb_per_s={} lossless={lossless} peak_rss_mb={} checksum={checksum:x}",
        std::fs::metadata(&src)?.len() as f64 / 1e6,
        atlas.layout().file_len as f64 / 1e6,
        mbps(ingest_s),
        read_mbps,
        mbps(export_s),
        peak_rss_mb(),
    );
    Ok(())
}
