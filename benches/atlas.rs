//! Atlas store throughput: ingest, random tile reads and export of a generated RGB PNG.
//!
//! `cargo bench --bench atlas [-- --side 32768]` (or `STYLECITY_ATLAS_BENCH_SIDE`). The PNG is
//! generated row by row with a streaming encoder, never whole in memory. Files go to a temporary
//! folder, or stay in `STYLECITY_ATLAS_BENCH_DIR` when that is set. MB/s count raw texel bytes
//! (width·height·3). Random tile reads run right after ingest, so the page cache is warm.
//!
//! The GPU residency cache is then timed on the same store with a budget of
//! `STYLECITY_ATLAS_BENCH_BUDGET` (default 128MiB): a batch of random UVs over the whole level
//! (every group streams its tiles in), and a batch inside a 4×4-tile window sampled twice (the
//! second pass is all hits, so it times the kernel).

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use stylecity::atlas::cache::parse_byte_size;
use stylecity::atlas::{export, ingest, Atlas, AtlasCache, IngestOptions};
use stylecity::gpu::Context;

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

/// xorshift64: uniform floats in [0, 1) without a dependency.
fn next_unit(state: &mut u64) -> f32 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    (*state >> 40) as f32 / (1u64 << 24) as f32
}

/// Times the residency cache; returns its `key=value` figures.
fn gpu_figures(store: &Path) -> anyhow::Result<String> {
    let budget = parse_byte_size(
        &std::env::var("STYLECITY_ATLAS_BENCH_BUDGET").unwrap_or_else(|_| "128MiB".into()),
    )?;
    let ctx = Context::new()?;
    let mut cache = AtlasCache::new(&ctx, Atlas::open(store)?, budget)?;
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let n = 1 << 18;
    let random: Vec<[f32; 2]> = (0..n)
        .map(|_| [next_unit(&mut state), next_unit(&mut state)])
        .collect();
    let t = Instant::now();
    let colors = cache.sample(0, &random)?;
    let sum: f32 = ctx.readback::<f32>(&colors, 0, n * 4)?.iter().sum();
    let random_s = t.elapsed().as_secs_f64();
    let streamed = cache.stats();

    let l0 = cache.atlas().levels()[0];
    let window = [
        4.0 * cache.atlas().header().tile as f32 / l0.width as f32,
        4.0 * cache.atlas().header().tile as f32 / l0.height as f32,
    ];
    let local: Vec<[f32; 2]> = (0..n)
        .map(|_| {
            let u = next_unit(&mut state) * window[0].min(1.0);
            [u, next_unit(&mut state) * window[1].min(1.0)]
        })
        .collect();
    cache.sample(0, &local)?;
    let t = Instant::now();
    let colors = cache.sample(0, &local)?;
    let local_sum: f32 = ctx.readback::<f32>(&colors, 0, n * 4)?.iter().sum();
    let resident_s = t.elapsed().as_secs_f64();
    let stats = cache.stats();
    Ok(format!(
        "gpu_device={} gpu_budget_mb={} gpu_slots={} gpu_random_samples_per_s={:.0} \
         gpu_random_upload_mb_per_s={:.1} gpu_resident_samples_per_s={:.0} gpu_hits={} \
         gpu_misses={} gpu_checksum={:.3}",
        ctx.info().name.replace(' ', "_"),
        budget >> 20,
        stats.slots,
        n as f64 / random_s,
        streamed.uploaded_bytes as f64 / 1e6 / random_s,
        n as f64 / resident_s,
        stats.hits,
        stats.misses,
        sum + local_sum,
    ))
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
    // Before the GPU stage: on lavapipe device memory is host memory and would count here.
    let rss_mb = peak_rss_mb();
    let gpu =
        gpu_figures(&store).unwrap_or_else(|e| format!("gpu=unavailable({e})").replace(' ', "_"));

    println!(
        "side={side} png_mb={:.1} atlas_mb={:.1} generate_s={generate_s:.2} ingest_s={ingest_s:.2} \
         ingest_mb_per_s={} random_tile_read_mb_per_s={:.1} export_s={export_s:.2} \
         export_mb_per_s={} lossless={lossless} peak_rss_mb={} checksum={checksum:x} {gpu}",
        std::fs::metadata(&src)?.len() as f64 / 1e6,
        atlas.layout().file_len as f64 / 1e6,
        mbps(ingest_s),
        read_mbps,
        mbps(export_s),
        rss_mb,
    );
    Ok(())
}
