//! The atlas store on the CPU: seamless tile borders, mips, corrupt files, image round trips.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::atlas::cache::plan;
use stylecity::atlas::{
    export, ingest, Atlas, AtlasWriter, IngestOptions, TexelFormat, WriterOptions,
};
use stylecity::cpu::atlas_sample::{atlas_sample, full_residency};
use stylecity::Error;

fn random_bytes(seed: u64, n: usize) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.gen()).collect()
}

fn options(tile: u32) -> WriterOptions {
    WriterOptions {
        tile,
        ..WriterOptions::default()
    }
}

/// A store of `data` (level 0, in the store's format), pushed in uneven chunks of rows.
fn write_store(path: &Path, format: TexelFormat, w: u32, h: u32, tile: u32, data: &[u8]) {
    let mut writer = AtlasWriter::create(path, format, w, h, options(tile)).unwrap();
    let rb = writer.row_bytes();
    for chunk in data.chunks(rb * 7) {
        writer.push_rows(chunk).unwrap();
    }
    writer.finish().unwrap();
}

fn decode_all(format: TexelFormat, data: &[u8]) -> Vec<[f32; 4]> {
    data.chunks_exact(format.bytes_per_texel())
        .map(|t| format.decode(t))
        .collect()
}

/// Plain bilinear on a whole image, clamped to the edge, texel centres at (i + 0.5) / size.
fn bilinear_full(img: &[[f32; 4]], w: u32, h: u32, uv: [f32; 2]) -> [f32; 4] {
    let px = uv[0].clamp(0.0, 1.0) * w as f32 - 0.5;
    let py = uv[1].clamp(0.0, 1.0) * h as f32 - 0.5;
    let (x0, y0) = (px.floor(), py.floor());
    let (fx, fy) = (px - x0, py - y0);
    let at = |x: f32, y: f32| {
        let x = (x as i64).clamp(0, w as i64 - 1) as usize;
        let y = (y as i64).clamp(0, h as i64 - 1) as usize;
        img[y * w as usize + x]
    };
    let (a, b, c, d) = (
        at(x0, y0),
        at(x0 + 1.0, y0),
        at(x0, y0 + 1.0),
        at(x0 + 1.0, y0 + 1.0),
    );
    std::array::from_fn(|i| {
        let top = a[i] * (1.0 - fx) + b[i] * fx;
        let bottom = c[i] * (1.0 - fx) + d[i] * fx;
        top * (1.0 - fy) + bottom * fy
    })
}

/// UVs at random, on every tile edge and at the corners.
fn probe_uvs(seed: u64, w: u32, h: u32, tile: u32) -> Vec<[f32; 2]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut uvs: Vec<[f32; 2]> = (0..2000).map(|_| [rng.gen(), rng.gen()]).collect();
    for k in 0..=w / tile {
        for d in [-0.6f32, -0.5, -0.1, 0.0, 0.1, 0.5, 0.6] {
            let u = ((k * tile) as f32 + d) / w as f32;
            let v = ((k * tile).min(h) as f32 + d) / h as f32;
            uvs.push([u, rng.gen()]);
            uvs.push([rng.gen(), v]);
            uvs.push([u, v]);
        }
    }
    uvs.extend([[0.0, 0.0], [1.0, 1.0], [0.0, 1.0], [1.0, 0.0]]);
    uvs
}

#[test]
fn tile_borders_are_seamless() {
    let dir = tempfile::tempdir().unwrap();
    for (format, w, h) in [
        (TexelFormat::Rgba8, 300, 257),
        (TexelFormat::Rgba16f, 129, 65),
    ] {
        let path = dir.path().join("seam.atlas");
        let data = match format {
            TexelFormat::Rgba16f => {
                let mut rng = ChaCha8Rng::seed_from_u64(5);
                let colors: Vec<[f32; 4]> = (0..w * h)
                    .map(|_| std::array::from_fn(|_| rng.gen_range(-2.0..2.0)))
                    .collect();
                let mut out = Vec::new();
                format.encode(&colors, &mut out);
                out
            }
            _ => random_bytes(3, (w * h) as usize * format.bytes_per_texel()),
        };
        write_store(&path, format, w, h, 32, &data);
        let atlas = Atlas::open(&path).unwrap();
        let (table, texels) = full_residency(&atlas).unwrap();
        let mut level_img = decode_all(format, &data);
        for level in 0..3u32 {
            let l = atlas.levels()[level as usize];
            if level > 0 {
                let mut region = Vec::new();
                atlas
                    .read_region(level, 0, 0, l.width, l.height, &mut region)
                    .unwrap();
                level_img = decode_all(format, &region);
            }
            let uvs = probe_uvs(level as u64, l.width, l.height, 32);
            let (points, push) = plan(&atlas, level, &uvs).unwrap();
            let mut got = vec![[0.0f32; 4]; uvs.len()];
            atlas_sample(
                &table,
                &texels,
                &points,
                &mut got,
                &push,
                format == TexelFormat::Rgba16f,
            );
            for (i, uv) in uvs.iter().enumerate() {
                let want = bilinear_full(&level_img, l.width, l.height, *uv);
                for c in 0..4 {
                    assert!(
                        (got[i][c] - want[c]).abs() <= 1e-5 * (1.0 + want[c].abs()),
                        "{format:?} level {level} uv {uv:?}: tiled {:?} full {want:?}",
                        got[i]
                    );
                }
            }
        }
    }
}

/// The 2×2 box filter written out independently of the writer: rounded mean for 8-bit.
fn box_filter_u8(src: &[u8], w: usize, h: usize, bpp: usize) -> Vec<u8> {
    let (w2, h2) = (w.div_ceil(2), h.div_ceil(2));
    let mut out = vec![0u8; w2 * h2 * bpp];
    for y in 0..h2 {
        for x in 0..w2 {
            for c in 0..bpp {
                let mut s = 0u32;
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let sx = (2 * x + dx).min(w - 1);
                    let sy = (2 * y + dy).min(h - 1);
                    s += src[(sy * w + sx) * bpp + c] as u32;
                }
                out[(y * w2 + x) * bpp + c] = ((s + 2) / 4) as u8;
            }
        }
    }
    out
}

#[test]
fn mips_match_cpu_box_filter() {
    let dir = tempfile::tempdir().unwrap();
    for (format, w, h) in [
        (TexelFormat::Rgb8, 255u32, 130u32),
        (TexelFormat::Rgba8, 1, 7),
        (TexelFormat::Rgba16f, 37, 20),
    ] {
        let path = dir.path().join("mips.atlas");
        let bpp = format.bytes_per_texel();
        let data = if format == TexelFormat::Rgba16f {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let colors: Vec<[f32; 4]> = (0..w * h)
                .map(|_| std::array::from_fn(|_| rng.gen_range(0.0..1.0)))
                .collect();
            let mut out = Vec::new();
            format.encode(&colors, &mut out);
            out
        } else {
            random_bytes(1, (w * h) as usize * bpp)
        };
        write_store(&path, format, w, h, 16, &data);
        let atlas = Atlas::open(&path).unwrap();
        let mut expected = data.clone();
        let mut region = Vec::new();
        let mut expected_f: Vec<[f32; 4]> = decode_all(format, &data);
        for (k, l) in atlas.levels().iter().enumerate() {
            atlas
                .read_region(k as u32, 0, 0, l.width, l.height, &mut region)
                .unwrap();
            if format == TexelFormat::Rgba16f {
                let got = decode_all(format, &region);
                for (g, e) in got.iter().zip(&expected_f) {
                    for c in 0..4 {
                        // Each level rounds to half once more than an f32 reference would.
                        assert!((g[c] - e[c]).abs() <= 2e-3, "level {k}: {g:?} vs {e:?}");
                    }
                }
                let (pw, ph) = (l.width as usize, l.height as usize);
                let (w2, h2) = (pw.div_ceil(2), ph.div_ceil(2));
                expected_f = (0..w2 * h2)
                    .map(|i| {
                        let (x, y) = (i % w2, i / w2);
                        std::array::from_fn(|c| {
                            [(0, 0), (1, 0), (0, 1), (1, 1)]
                                .iter()
                                .map(|(dx, dy)| {
                                    let sx = (2 * x + dx).min(pw - 1);
                                    let sy = (2 * y + dy).min(ph - 1);
                                    got[sy * pw + sx][c]
                                })
                                .sum::<f32>()
                                / 4.0
                        })
                    })
                    .collect();
            } else {
                assert_eq!(
                    region, expected,
                    "{format:?} level {k} ({}x{})",
                    l.width, l.height
                );
                expected = box_filter_u8(&region, l.width as usize, l.height as usize, bpp);
            }
        }
        let last = atlas.levels().last().unwrap();
        assert_eq!((last.width, last.height), (1, 1));
    }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn open_err(path: &Path) -> String {
    match Atlas::open(path) {
        Ok(_) => panic!("{} opened although it is broken", path.display()),
        Err(e @ Error::Format { .. }) => e.to_string(),
        Err(other) => panic!("expected a format error, got {other}"),
    }
}

#[test]
fn corrupt_stores_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.atlas");
    write_store(
        &good,
        TexelFormat::Rgb8,
        70,
        40,
        16,
        &random_bytes(2, 70 * 40 * 3),
    );
    let bytes = std::fs::read(&good).unwrap();
    let case = |name: &str, data: &[u8]| -> String {
        let p = dir.path().join(name);
        std::fs::write(&p, data).unwrap();
        open_err(&p)
    };
    let resum = |mut b: Vec<u8>| {
        let sum = fnv1a(&b[..120]);
        b[120..128].copy_from_slice(&sum.to_le_bytes());
        b
    };

    assert!(case("empty.atlas", &[]).contains("shorter"));
    assert!(case("short.atlas", &bytes[..50]).contains("shorter"));
    assert!(case("cut.atlas", &bytes[..bytes.len() - 1]).contains("truncated"));
    let mut magic = bytes.clone();
    magic[0] = b'X';
    assert!(case("magic.atlas", &magic).contains("magic"));
    let mut flipped = bytes.clone();
    flipped[17] ^= 0x40;
    assert!(case("flipped.atlas", &flipped).contains("checksum"));
    let mut version = bytes.clone();
    version[8] = 2;
    assert!(case("version.atlas", &resum(version)).contains("version 2"));
    // A header that lies consistently about a huge size, checksum and all.
    let mut huge = bytes.clone();
    huge[16..20].copy_from_slice(&(1u32 << 17).to_le_bytes());
    huge[20..24].copy_from_slice(&(1u32 << 17).to_le_bytes());
    assert!(case("huge.atlas", &resum(huge)).contains("header states"));
    let mut side = bytes.clone();
    side[16..20].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(case("side.atlas", &resum(side)).contains("outside"));
    let mut tile = bytes.clone();
    tile[24..28].copy_from_slice(&17u32.to_le_bytes());
    assert!(case("tile.atlas", &resum(tile)).contains("power of two"));
    let mut format = bytes.clone();
    format[12] = 9;
    assert!(case("format.atlas", &resum(format)).contains("texel format"));
    assert!(Atlas::open(&good).is_ok());
}

fn write_png(path: &Path, color: png::ColorType, w: u32, h: u32, data: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(color);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().unwrap().write_image_data(data).unwrap();
}

fn read_png(path: &Path) -> (png::ColorType, u32, u32, Vec<u8>) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.color_type, info.width, info.height, buf)
}

fn no_temp_files(dir: &Path) {
    let temps: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tmp"))
        .collect();
    assert!(temps.is_empty(), "left behind: {temps:?}");
}

#[test]
fn png_round_trip_is_lossless() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (517u32, 263u32);
    for (color, bpp, format) in [
        (png::ColorType::Rgb, 3, TexelFormat::Rgb8),
        (png::ColorType::Rgba, 4, TexelFormat::Rgba8),
    ] {
        let src = dir.path().join("src.png");
        let data = random_bytes(bpp as u64, (w * h) as usize * bpp);
        write_png(&src, color, w, h, &data);
        let store = dir.path().join("rt.atlas");
        let opts = IngestOptions {
            writer: options(64),
            ..IngestOptions::default()
        };
        let report = ingest(&src, &store, &opts).unwrap();
        assert_eq!((report.width, report.height, report.format), (w, h, format));
        let out = dir.path().join("out.png");
        export(&Atlas::open(&store).unwrap(), 0, &out).unwrap();
        let (c, ow, oh, back) = read_png(&out);
        assert_eq!((c, ow, oh), (color, w, h));
        assert!(back == data, "{color:?} round trip differs");
        no_temp_files(dir.path());
    }
    // Grey expands to RGB exactly.
    let grey = random_bytes(7, 33 * 9);
    let src = dir.path().join("grey.png");
    write_png(&src, png::ColorType::Grayscale, 33, 9, &grey);
    let store = dir.path().join("grey.atlas");
    ingest(&src, &store, &IngestOptions::default()).unwrap();
    let mut region = Vec::new();
    Atlas::open(&store)
        .unwrap()
        .read_region(0, 0, 0, 33, 9, &mut region)
        .unwrap();
    let want: Vec<u8> = grey.iter().flat_map(|&g| [g, g, g]).collect();
    assert_eq!(region, want);
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend((data.len() as u32).to_be_bytes());
    out.extend(kind);
    out.extend(data);
    let mut crc = crc32fast::Hasher::new();
    crc.update(kind);
    crc.update(data);
    out.extend(crc.finalize().to_be_bytes());
}

#[test]
fn decompression_bomb_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("bomb.png");
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend(1_000_000u32.to_be_bytes());
    ihdr.extend(1_000_000u32.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(&mut png, b"IEND", &[]);
    std::fs::write(&src, &png).unwrap();
    let dst = dir.path().join("bomb.atlas");
    let err = ingest(&src, &dst, &IngestOptions::default())
        .expect_err("a 10^12-texel PNG must be refused");
    let msg = err.to_string();
    assert!(msg.contains("declares 1000000x1000000"), "{msg}");
    assert!(!dst.exists());
    no_temp_files(dir.path());

    // A truncated stream of a plausible size fails cleanly and leaves nothing behind.
    let good = dir.path().join("good.png");
    write_png(
        &good,
        png::ColorType::Rgb,
        64,
        64,
        &random_bytes(4, 64 * 64 * 3),
    );
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.path().join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    assert!(ingest(&cut, &dst, &IngestOptions::default()).is_err());
    assert!(!dst.exists());
    no_temp_files(dir.path());
}

#[test]
fn exr_and_jpeg_ingest() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (45u32, 30u32);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let colors: Vec<[f32; 4]> = (0..w * h)
        .map(|_| std::array::from_fn(|_| rng.gen_range(0.0..4.0)))
        .collect();
    let mut half_bytes = Vec::new();
    TexelFormat::Rgba16f.encode(&colors, &mut half_bytes);
    let store = dir.path().join("hdr.atlas");
    write_store(&store, TexelFormat::Rgba16f, w, h, 16, &half_bytes);
    let exr_path = dir.path().join("hdr.exr");
    export(&Atlas::open(&store).unwrap(), 0, &exr_path).unwrap();
    let back = dir.path().join("back.atlas");
    let report = ingest(&exr_path, &back, &IngestOptions::default()).unwrap();
    assert_eq!(report.format, TexelFormat::Rgba16f);
    let mut region = Vec::new();
    Atlas::open(&back)
        .unwrap()
        .read_region(0, 0, 0, w, h, &mut region)
        .unwrap();
    assert!(
        region == half_bytes,
        "EXR half floats do not round-trip exactly"
    );

    // JPEG is lossy: compare by mean error.
    let rgb = random_bytes(12, (w * h) as usize * 3)
        .iter()
        .enumerate()
        .map(|(i, &b)| ((i / 3) as u8).wrapping_add(b / 16))
        .collect::<Vec<u8>>();
    let jpg = dir.path().join("in.jpg");
    jpeg_encoder::Encoder::new_file(&jpg, 95)
        .unwrap()
        .encode(&rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    let jstore = dir.path().join("jpg.atlas");
    ingest(&jpg, &jstore, &IngestOptions::default()).unwrap();
    Atlas::open(&jstore)
        .unwrap()
        .read_region(0, 0, 0, w, h, &mut region)
        .unwrap();
    let mean = region
        .iter()
        .zip(&rgb)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .sum::<f64>()
        / rgb.len() as f64;
    assert!(mean < 6.0, "JPEG mean error {mean}");

    // Whole-image decoders are bounded.
    let tiny = IngestOptions {
        max_whole_decode_texels: 100,
        ..IngestOptions::default()
    };
    let msg = ingest(&jpg, &jstore, &tiny).err().unwrap().to_string();
    assert!(msg.contains("refused before decoding"), "{msg}");
    // EXR streams, so only the store's own bound applies; here an RGB file of f32 samples.
    let rgb_exr = dir.path().join("rgb.exr");
    exr::prelude::write_rgb_file(&rgb_exr, w as usize, h as usize, |x, y| {
        (x as f32 * 0.25, y as f32 * 0.5, 1.5f32)
    })
    .unwrap();
    ingest(&rgb_exr, &jstore, &tiny).unwrap();
    let atlas = Atlas::open(&jstore).unwrap();
    for (x, y) in [(0, 0), (44, 29), (13, 7)] {
        let c = TexelFormat::Rgba16f.decode(atlas.texel(0, x, y).unwrap());
        assert_eq!(c, [x as f32 * 0.25, y as f32 * 0.5, 1.5, 1.0]);
    }
    let bounded = IngestOptions {
        writer: WriterOptions {
            max_texels: 100,
            ..WriterOptions::default()
        },
        ..IngestOptions::default()
    };
    let msg = ingest(&exr_path, &jstore, &bounded)
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("refused before decoding"), "{msg}");
}

#[test]
fn tile_writer_matches_row_writer() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h, t) = (77u32, 50u32, 16u32);
    let format = TexelFormat::Rgba8;
    let bpp = 4usize;
    let data = random_bytes(21, (w * h) as usize * bpp);
    let rows = dir.path().join("rows.atlas");
    write_store(&rows, format, w, h, t, &data);
    let tiles = dir.path().join("tiles.atlas");
    let mut writer = AtlasWriter::create(&tiles, format, w, h, options(t)).unwrap();
    for ty in 0..h.div_ceil(t) {
        for tx in 0..w.div_ceil(t) {
            let (tw, th) = (t.min(w - tx * t), t.min(h - ty * t));
            let mut tile = Vec::new();
            for y in ty * t..ty * t + th {
                let at = (y * w + tx * t) as usize * bpp;
                tile.extend_from_slice(&data[at..at + tw as usize * bpp]);
            }
            writer.push_tile(tx, ty, &tile).unwrap();
        }
    }
    assert!(writer.push_tile(0, 0, &[]).is_err());
    writer.finish().unwrap();
    assert!(std::fs::read(&rows).unwrap() == std::fs::read(&tiles).unwrap());

    // An unfinished writer leaves no file.
    let partial = dir.path().join("partial.atlas");
    let mut writer = AtlasWriter::create(&partial, format, w, h, options(t)).unwrap();
    writer.push_rows(&data[..w as usize * bpp * 3]).unwrap();
    drop(writer);
    assert!(!partial.exists());
    no_temp_files(dir.path());
}

#[test]
fn tiff_ingest_streams_strips() {
    use tiff::encoder::{colortype, TiffEncoder};
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (517u32, 263u32);
    let rgb = random_bytes(31, (w * h) as usize * 3);
    let rgba = random_bytes(32, (w * h) as usize * 4);
    let cases: [(&str, &[u8], TexelFormat); 3] = [
        ("rgb.tif", &rgb, TexelFormat::Rgb8),
        ("big.tif", &rgb, TexelFormat::Rgb8),
        ("rgba.tif", &rgba, TexelFormat::Rgba8),
    ];
    for (name, data, format) in cases {
        let path = dir.path().join(name);
        let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        if name == "big.tif" {
            let mut enc = TiffEncoder::new_big(file).unwrap();
            let mut image = enc.new_image::<colortype::RGB8>(w, h).unwrap();
            image.rows_per_strip(7).unwrap();
            image.write_data(data).unwrap();
        } else {
            let mut enc = TiffEncoder::new(file).unwrap();
            if format == TexelFormat::Rgba8 {
                let mut image = enc.new_image::<colortype::RGBA8>(w, h).unwrap();
                image.rows_per_strip(5).unwrap();
                image.write_data(data).unwrap();
            } else {
                let mut image = enc.new_image::<colortype::RGB8>(w, h).unwrap();
                image.rows_per_strip(16).unwrap();
                image.write_data(data).unwrap();
            }
        }
        let store = dir.path().join("tif.atlas");
        let opts = IngestOptions {
            writer: options(64),
            ..IngestOptions::default()
        };
        let report = ingest(&path, &store, &opts).unwrap();
        assert_eq!((report.source, report.format), ("tiff", format));
        let mut region = Vec::new();
        Atlas::open(&store)
            .unwrap()
            .read_region(0, 0, 0, w, h, &mut region)
            .unwrap();
        assert!(region == data, "{name} differs");
    }
}

#[test]
fn every_damaged_header_byte_is_caught() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.atlas");
    write_store(
        &good,
        TexelFormat::Rgba8,
        40,
        33,
        16,
        &random_bytes(8, 40 * 33 * 4),
    );
    let bytes = std::fs::read(&good).unwrap();
    let bad = dir.path().join("bad.atlas");
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    for at in 0..128 {
        let mut damaged = bytes.clone();
        damaged[at] ^= 1 << rng.gen_range(0..8);
        std::fs::write(&bad, &damaged).unwrap();
        open_err(&bad);
    }
}

#[test]
fn export_writes_any_level_and_bounds_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (203u32, 77u32);
    let data = random_bytes(40, (w * h) as usize * 3);
    let store = dir.path().join("lv.atlas");
    write_store(&store, TexelFormat::Rgb8, w, h, 32, &data);
    let atlas = Atlas::open(&store).unwrap();
    let l = atlas.levels()[2];
    let out = dir.path().join("lv2.png");
    let report = export(&atlas, 2, &out).unwrap();
    assert_eq!((report.width, report.height), (l.width, l.height));
    let mut region = Vec::new();
    atlas
        .read_region(2, 0, 0, l.width, l.height, &mut region)
        .unwrap();
    assert_eq!(read_png(&out).3, region);

    let jpg = dir.path().join("lv.jpg");
    export(&atlas, 0, &jpg).unwrap();
    let back = dir.path().join("back.atlas");
    ingest(&jpg, &back, &IngestOptions::default()).unwrap();
    assert_eq!(Atlas::open(&back).unwrap().header().width, w);

    let msg = export(&atlas, 99, &out).err().unwrap().to_string();
    assert!(msg.contains("no level 99"), "{msg}");
    let msg = export(&atlas, 0, &dir.path().join("x.bmp"))
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains(".png"), "{msg}");
    no_temp_files(dir.path());
}

#[test]
fn byte_sizes_parse() {
    use stylecity::atlas::cache::parse_byte_size;
    assert_eq!(parse_byte_size("2GiB").unwrap(), 2 << 30);
    assert_eq!(parse_byte_size("512MiB").unwrap(), 512 << 20);
    assert_eq!(parse_byte_size("64m").unwrap(), 64 << 20);
    assert_eq!(parse_byte_size("1000").unwrap(), 1000);
    assert!(parse_byte_size("lots").is_err());
    assert!(parse_byte_size("2TiB").is_err());
    assert!(parse_byte_size("99999999999999G").is_err());
}
