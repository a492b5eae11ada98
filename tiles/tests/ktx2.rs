//! KHR_texture_basisu: KTX2 textures written by Binomial's own `basisu` encoder (see
//! `fixtures/README.md`) are decoded as `basisu` itself unpacks them, written back as KTX2 of the
//! same kind, and a corrupt one is an error that names the file.

mod common;

use common::*;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use stylecity_tiles::gltf::{decode_image, encode_image, image_dimensions};
use stylecity_tiles::ktx2::{Codec, Kind};
use stylecity_tiles::{copy, CallbackError, Error, GltfAsset, ImageFormat, ImageId, RgbaImage};
use stylecity_tiles::{Filter, Scene, Tileset};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(fixtures().join("basisu").join(name)).unwrap()
}

/// Each `basisu` fixture with the kind it was written as.
fn basisu_fixtures() -> Vec<(&'static str, Kind)> {
    let kind = |codec, zstd, srgb, mipmaps| Kind {
        codec,
        zstd,
        srgb,
        mipmaps,
    };
    vec![
        ("milk_etc1s", kind(Codec::Etc1s, false, true, true)),
        ("logo_etc1s_alpha", kind(Codec::Etc1s, false, true, false)),
        ("milk_uastc_zstd", kind(Codec::Uastc, true, true, true)),
        ("logo_uastc_alpha", kind(Codec::Uastc, false, true, false)),
        (
            "milk_uastc_linear_zstd",
            kind(Codec::Uastc, true, false, false),
        ),
    ]
}

/// Mean and largest absolute channel difference; panics on a size mismatch.
fn diff(a: &RgbaImage, b: &RgbaImage) -> (f64, u8) {
    assert_eq!(a.dimensions(), b.dimensions());
    let d: Vec<u8> = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y))
        .collect();
    let mean = d.iter().map(|&v| f64::from(v)).sum::<f64>() / d.len() as f64;
    (mean, d.iter().copied().max().unwrap_or(0))
}

fn inverted(mut img: RgbaImage) -> RgbaImage {
    for p in img.pixels_mut() {
        p.0 = [255 - p.0[0], 255 - p.0[1], 255 - p.0[2], p.0[3]];
    }
    img
}

fn invert(_: &ImageId, img: RgbaImage) -> Result<RgbaImage, CallbackError> {
    Ok(inverted(img))
}

#[test]
fn basisu_fixtures_decode_as_basisu_unpacks_them() {
    for (name, kind) in basisu_fixtures() {
        let bytes = fixture(&format!("{name}.ktx2"));
        assert_eq!(
            ImageFormat::sniff(&bytes, name).unwrap(),
            Some(ImageFormat::Ktx2(kind)),
            "{name}"
        );
        let reference = image::load_from_memory(&fixture(&format!("{name}.png")))
            .unwrap()
            .to_rgba8();
        assert_eq!(
            image_dimensions(&bytes, name).unwrap(),
            reference.dimensions()
        );
        let (mean, max) = diff(&decode_image(&bytes, name).unwrap(), &reference);
        // The same transcoder as basisu's unpacker, so the same texels.
        assert!(max == 0, "{name}: mean {mean} max {max}");
    }
}

/// Bytes `[at, at + len)` of a KTX2 file's section `(offset field, length field)`.
fn section(bytes: &[u8], off_field: usize, len_field: usize) -> &[u8] {
    let at = u32::from_le_bytes(bytes[off_field..off_field + 4].try_into().unwrap()) as usize;
    let len = u32::from_le_bytes(bytes[len_field..len_field + 4].try_into().unwrap()) as usize;
    &bytes[at..at + len]
}

#[test]
fn ktx2_is_written_back_as_the_same_kind() {
    for (name, kind) in basisu_fixtures() {
        let bytes = fixture(&format!("{name}.ktx2"));
        let inverted = inverted(decode_image(&bytes, name).unwrap());
        let out = encode_image(&inverted, ImageFormat::Ktx2(kind), name).unwrap();
        assert_eq!(
            ImageFormat::sniff(&out, name).unwrap(),
            Some(ImageFormat::Ktx2(kind)),
            "{name}"
        );
        // Header fields past the magic (format, sizes, levels, supercompression) and the data
        // format descriptor are what basisu writes for the same kind.
        assert_eq!(out[12..48], bytes[12..48], "{name}: header");
        assert_eq!(
            section(&out, 48, 52),
            section(&bytes, 48, 52),
            "{name}: DFD"
        );
        let back = decode_image(&out, name).unwrap();
        let (mean, _) = diff(&back, &inverted);
        // Texels that came out of this codec go back into it almost unchanged.
        assert!(mean < 0.5, "{name}: mean error {mean}");

        // From the uncompressed source: the loss and the size of basisu's own encoding.
        let source = if name.starts_with("milk") {
            "milk_source.png"
        } else {
            "logo_source.png"
        };
        let source = image::load_from_memory(&fixture(source))
            .unwrap()
            .to_rgba8();
        let out = encode_image(&source, ImageFormat::Ktx2(kind), name).unwrap();
        let (mean, _) = diff(&decode_image(&out, name).unwrap(), &source);
        let (basisu_mean, _) = diff(&decode_image(&bytes, name).unwrap(), &source);
        assert!(
            mean < basisu_mean * 1.25 + 0.25,
            "{name}: mean error {mean} from the source, basisu's {basisu_mean}"
        );
        let ratio = out.len() as f64 / bytes.len() as f64;
        assert!(
            (0.67..1.5).contains(&ratio),
            "{name}: {} bytes against basisu's {}",
            out.len(),
            bytes.len()
        );
    }
}

/// A GLB with a Draco mesh (box_draco.glb, from `@gltf-transform/cli`) whose texture is the
/// KTX2 fixture `ktx2`, through `KHR_texture_basisu` alone (required, no PNG fallback).
fn draco_ktx2_glb(ktx2: &[u8]) -> Vec<u8> {
    let src = std::fs::read(fixtures().join("box_draco.glb")).unwrap();
    let g = stylecity_tiles::glb::parse(&src, "box_draco.glb").unwrap();
    let mut doc: Value = serde_json::from_slice(g.json).unwrap();
    let mut bin = g.bin.unwrap().to_vec();
    bin.resize(bin.len().next_multiple_of(4), 0);
    let view = doc["bufferViews"].as_array().unwrap().len();
    doc["bufferViews"]
        .as_array_mut()
        .unwrap()
        .push(json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": ktx2.len()}));
    bin.extend_from_slice(ktx2);
    bin.resize(bin.len().next_multiple_of(4), 0);
    doc["buffers"][0]["byteLength"] = json!(bin.len());
    let old_view = doc["images"][0]["bufferView"].as_u64().unwrap() as usize;
    doc["images"][0] = json!({"bufferView": view, "mimeType": "image/ktx2"});
    // The PNG's view stays, unused, so that its bytes need no moving.
    doc["bufferViews"][old_view]["name"] = json!("unused PNG");
    doc["textures"][0] = json!({"sampler": doc["textures"][0]["sampler"],
        "extensions": {"KHR_texture_basisu": {"source": 0}}});
    for key in ["extensionsUsed", "extensionsRequired"] {
        let list = doc[key].as_array_mut().unwrap();
        list.push(json!("KHR_texture_basisu"));
    }
    glb_from(&doc, &bin)
}

#[test]
fn draco_ktx2_tileset_reads_and_copies_as_ktx2() {
    for (name, kind) in basisu_fixtures() {
        let dir = scratch(&format!("ktx2-set-{name}"));
        let ktx2 = fixture(&format!("{name}.ktx2"));
        write(&dir, "in/box.glb", &draco_ktx2_glb(&ktx2));
        let root = tile(sphere(), 0.0, Some("box.glb"), vec![]);
        write(
            &dir,
            "in/tileset.json",
            &serde_json::to_vec(&json!({"asset": {"version": "1.1"}, "geometricError": 10.0,
                "root": root}))
            .unwrap(),
        );
        let s = Scene::open(&dir.join("in/tileset.json"))
            .unwrap()
            .summary()
            .unwrap();
        let (w, h) = image_dimensions(&ktx2, name).unwrap();
        assert_eq!(
            (s.triangles, s.textures, s.texels),
            (12, 1, u64::from(w * h))
        );
        let set = Tileset::open(&dir.join("in/tileset.json")).unwrap();
        let t = set.tiles(Filter::All).next().unwrap().unwrap();
        let meshes = set.tile_meshes(&t).unwrap();
        assert_eq!(meshes[0].base_color_image, Some(0));
        let original = GltfAsset::open(&dir.join("in/box.glb"))
            .unwrap()
            .decode_image(0)
            .unwrap();

        let r = copy(&dir.join("in/tileset.json"), &dir.join("out"), &mut invert).unwrap();
        assert_eq!((r.images_replaced, r.images_kept), (1, 0), "{name}");
        let out = GltfAsset::open(&dir.join("out/box.glb")).unwrap();
        let bytes = out.image_bytes(0).unwrap();
        assert_eq!(
            ImageFormat::sniff(&bytes, name).unwrap(),
            Some(ImageFormat::Ktx2(kind)),
            "{name}"
        );
        assert_eq!(
            out.document().images[0].mime_type.as_ref().unwrap().0,
            "image/ktx2"
        );
        let (mean, _) = diff(&out.decode_image(0).unwrap(), &inverted(original));
        assert!(mean < 0.5, "{name}: mean error {mean}");
        let set = Tileset::open(&dir.join("out/tileset.json")).unwrap();
        let t = set.tiles(Filter::All).next().unwrap().unwrap();
        assert_eq!(set.tile_meshes(&t).unwrap(), meshes, "{name}: geometry");

        // An unchanged texture keeps its bytes instead of losing a little to re-encoding.
        copy(
            &dir.join("in/tileset.json"),
            &dir.join("same"),
            &mut |_, img| Ok(img),
        )
        .unwrap();
        let same = GltfAsset::open(&dir.join("same/box.glb")).unwrap();
        assert_eq!(&*same.image_bytes(0).unwrap(), &ktx2[..], "{name}");
    }
}

fn expect_error(bytes: &[u8], case: &str) {
    let what = format!("tile.glb: image 0 ({case})");
    match decode_image(bytes, &what) {
        Ok(_) => panic!("{case}: decoded"),
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains(&what), "{case}: {msg}");
            assert!(
                matches!(
                    e,
                    Error::Malformed { .. } | Error::Unsupported { .. } | Error::Image { .. }
                ),
                "{case}: {e:?}"
            );
        }
    }
}

fn set_u32(bytes: &mut [u8], at: usize, v: u32) {
    bytes[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn corrupt_ktx2_gives_errors_naming_the_file() {
    for (name, _) in basisu_fixtures() {
        let good = fixture(&format!("{name}.ktx2"));
        for n in (0..good.len()).step_by(7) {
            expect_error(&good[..n], &format!("{name} truncated to {n}"));
        }
        let mut b = good.clone();
        b[5] = b'3';
        // A wrong magic is no longer KTX2 at all: an encoding we do not read.
        expect_error(&b, &format!("{name} magic"));
        // (case, header byte, field width, value)
        let cases: [(&str, usize, usize, u64); 11] = [
            ("width", 20, 4, 1 << 30),
            ("height", 24, 4, u64::from(u32::MAX)),
            ("levels", 40, 4, 200),
            ("layers", 32, 4, 6),
            ("vkFormat", 12, 4, 37),
            ("scheme", 44, 4, 3),
            ("dfd length", 52, 4, u64::from(u32::MAX - 8)),
            ("sgd length", 72, 8, u64::MAX / 2),
            ("level 0 offset", 80, 8, u64::MAX - 3),
            ("level 0 length", 88, 8, 1 << 40),
            ("level 0 inflated", 96, 8, 1 << 40),
        ];
        for (case, at, width, v) in cases {
            // Only Zstandard levels have an inflated length that is read.
            if case == "level 0 inflated" && good[44] != 2 {
                continue;
            }
            let mut b = good.clone();
            b[at..at + width].copy_from_slice(&v.to_le_bytes()[..width]);
            expect_error(&b, &format!("{name} {case}"));
        }
    }
    // The BasisLZ global data's lengths and slice offsets are checked before the transcoder
    // sees them.
    let good = fixture("milk_etc1s.ktx2");
    let sgd = u64::from_le_bytes(good[64..72].try_into().unwrap()) as usize;
    for (field, v) in [
        (4, u32::MAX),
        (12, 1 << 30),
        (24, u32::MAX - 2),
        (28, 1 << 31),
    ] {
        let mut b = good.clone();
        set_u32(&mut b, sgd + field, v);
        expect_error(&b, &format!("BasisLZ field {field}"));
    }
    // Damaged payload bytes: an error or a picture of the declared size, never a panic.
    for name in [
        "milk_etc1s.ktx2",
        "milk_uastc_zstd.ktx2",
        "logo_uastc_alpha.ktx2",
    ] {
        let good = fixture(name);
        let size = image_dimensions(&good, name).unwrap();
        for seed in 0..64usize {
            let mut b = good.clone();
            let at = 200 + (seed * 131) % (good.len() - 200);
            b[at] ^= 1 << (seed % 8);
            if let Ok(img) = decode_image(&b, name) {
                assert_eq!(img.dimensions(), size, "{name} byte {at}");
            }
        }
    }
}
