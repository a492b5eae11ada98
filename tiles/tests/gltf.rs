mod common;

use common::*;
use serde_json::json;
use std::path::Path;
use stylecity_tiles::{
    copy, copy_replacing, CallbackError, Error, GltfAsset, ImageId, RgbaImage, Scene,
};

fn invert(_: &ImageId, mut img: RgbaImage) -> Result<RgbaImage, CallbackError> {
    for p in img.pixels_mut() {
        p.0 = [255 - p.0[0], 255 - p.0[1], 255 - p.0[2], p.0[3]];
    }
    Ok(img)
}

fn open_bytes(bytes: &[u8]) -> Result<GltfAsset, Error> {
    GltfAsset::from_bytes(bytes, Path::new("/nonexistent"), "test.glb")
}

#[test]
fn glb_meshes_apply_node_transform_and_texture_transform() {
    let a = open_bytes(&glb(&Spec {
        texture_transform: true,
        ..Spec::default()
    }))
    .unwrap();
    let m = a.meshes().unwrap();
    assert_eq!(m.len(), 1);
    let m = &m[0];
    assert_eq!(m.name.as_deref(), Some("quad"));
    assert_eq!(m.positions[2], [1.0, 1.0, 0.0]);
    assert_eq!(m.indices, vec![0, 1, 2, 0, 2, 3]);
    assert_eq!(m.transform[12], 10.0);
    assert_eq!(m.normals.as_ref().unwrap()[0], [0.0, 0.0, 1.0]);
    // uv' = offset + scale * uv
    assert_eq!(m.uvs.as_ref().unwrap()[2], [1.0, 0.75]);
    assert_eq!(m.base_color_image, Some(0));
    let img = a.decode_image(0).unwrap();
    assert_eq!(img.dimensions(), (8, 4));
    let s = a.stats().unwrap();
    assert_eq!((s.triangles, s.textures, s.texels), (2, 1, 32));
    assert!(s.extensions.contains("EXT_stylecity_unknown"));
}

#[test]
fn strips_fans_and_quantized_positions_become_triangles() {
    for (mode, expect) in [(5, vec![0, 1, 3, 1, 2, 3]), (6, vec![1, 2, 0, 2, 3, 0])] {
        let a = open_bytes(&glb(&Spec {
            mode,
            ..Spec::default()
        }))
        .unwrap();
        assert_eq!(a.meshes().unwrap()[0].indices, expect, "mode {mode}");
        assert_eq!(a.stats().unwrap().triangles, 2);
    }
    let a = open_bytes(&glb(&Spec {
        quantized: true,
        ..Spec::default()
    }))
    .unwrap();
    assert_eq!(a.meshes().unwrap()[0].positions[2], [100.0, 100.0, 0.0]);
}

#[test]
fn unknown_required_extension_is_refused_for_geometry_only() {
    let (mut doc, bin) = gltf_parts(&Spec::default());
    doc["extensionsRequired"] = json!(["EXT_stylecity_required_unknown"]);
    let a = open_bytes(&glb_from(&doc, &bin)).unwrap();
    let e = a.meshes().unwrap_err();
    assert!(matches!(e, Error::Unsupported { .. }), "{e}");
    assert_eq!(a.stats().unwrap().triangles, 2);
}

/// glTF 1.0 (the version a string or a number) is refused as such, naming a converter, not as
/// invalid JSON; a texture extension's refusal says to re-encode the textures.
#[test]
fn gltf_1_and_texture_extensions_are_refused_with_what_to_do() {
    for version in [json!("1.0"), json!(1)] {
        let (mut doc, bin) = gltf_parts(&Spec::default());
        doc["asset"]["version"] = version.clone();
        let e = open_bytes(&glb_from(&doc, &bin)).map(|_| ()).unwrap_err();
        assert!(matches!(e, Error::Unsupported { .. }), "{e}");
        assert!(e.to_string().contains("gltf-pipeline"), "{version}: {e}");
    }
    let (mut doc, bin) = gltf_parts(&Spec::default());
    doc["extensionsRequired"] = json!(["EXT_texture_avif"]);
    let e = open_bytes(&glb_from(&doc, &bin))
        .unwrap()
        .meshes()
        .unwrap_err();
    assert!(e.to_string().contains("re-encode them as PNG"), "{e}");
}

/// A real glTF 1.0 file (assimp-testmodels' CesiumMilkTruck, objects in maps) is refused as
/// glTF 1, naming the converter that was checked to convert it.
#[test]
#[ignore = "needs assimp-testmodels (/usr/share/assimp/models); tools/test.sh runs it"]
fn a_real_gltf_1_file_is_refused_as_such() {
    let truck = Path::new("/usr/share/assimp/models/glTF/CesiumMilkTruck/CesiumMilkTruck.gltf");
    let e = Scene::open(truck).map(|_| ()).unwrap_err();
    assert!(matches!(e, Error::Unsupported { .. }), "{e}");
    assert!(
        e.to_string().contains("glTF 1 ") && e.to_string().contains("gltf-pipeline"),
        "{e}"
    );
}

#[test]
fn glb_copy_replaces_only_the_image() {
    let dir = scratch("glb_copy");
    let input = glb(&Spec {
        texture_transform: true,
        ..Spec::default()
    });
    write(&dir, "in/model.glb", &input);
    let report = copy(&dir.join("in/model.glb"), &dir.join("out"), &mut invert).unwrap();
    assert_eq!(report.images_replaced, 1);
    let before = GltfAsset::open(&dir.join("in/model.glb")).unwrap();
    let after = GltfAsset::open(&dir.join("out/model.glb")).unwrap();
    assert_eq!(before.meshes().unwrap(), after.meshes().unwrap());
    // Geometry buffer views keep their bytes exactly.
    let (doc, bin) = gltf_parts(&Spec {
        texture_transform: true,
        ..Spec::default()
    });
    let out = std::fs::read(dir.join("out/model.glb")).unwrap();
    let out_bin = stylecity_tiles::glb::parse(&out, "out")
        .unwrap()
        .bin
        .unwrap();
    for v in 0..4 {
        let (o, l) = (
            doc["bufferViews"][v]["byteOffset"].as_u64().unwrap() as usize,
            doc["bufferViews"][v]["byteLength"].as_u64().unwrap() as usize,
        );
        let nv = &after.document().buffer_views[v];
        let no = nv.byte_offset.map_or(0, |x| x.0) as usize;
        assert_eq!(&bin[o..o + l], &out_bin[no..no + l], "view {v}");
    }
    let a = before.decode_image(0).unwrap();
    let b = after.decode_image(0).unwrap();
    assert_eq!(b.get_pixel(3, 1).0[0], 255 - a.get_pixel(3, 1).0[0]);
    let json: serde_json::Value = serde_json::from_slice(
        &out[20..20 + u32::from_le_bytes(out[12..16].try_into().unwrap()) as usize],
    )
    .unwrap();
    assert_eq!(
        json["extensions"]["EXT_stylecity_unknown"]["keep"],
        json!([1, 2, 3])
    );
    assert_eq!(
        json["materials"][0]["extensions"]["EXT_stylecity_unknown"]["x"],
        1
    );
    // Copying to a file name with the same extension works too.
    copy(
        &dir.join("in/model.glb"),
        &dir.join("out2/renamed.glb"),
        &mut invert,
    )
    .unwrap();
    assert!(dir.join("out2/renamed.glb").is_file());
    // The input folder itself is refused.
    assert!(copy(&dir.join("in/model.glb"), &dir.join("in"), &mut invert).is_err());
    // A callback's own error stays the cause, not a string in a message.
    let mut refuse = |_: &ImageId, _: RgbaImage| -> Result<RgbaImage, CallbackError> {
        Err(std::io::Error::other("no paint left").into())
    };
    let e = copy(&dir.join("in/model.glb"), &dir.join("out3"), &mut refuse).unwrap_err();
    let Error::Callback { source, .. } = &e else {
        panic!("{e}")
    };
    assert!(source.downcast_ref::<std::io::Error>().is_some(), "{e}");
    assert_eq!(
        std::error::Error::source(&e).unwrap().to_string(),
        "no paint left"
    );
}
/// A folder written whole replaces an earlier copy whole: that scene's files there (and a
/// crashed run's leftovers beside it) are gone. A folder of files this did not write, a
/// folder holding the input and a symbolic link are refused, and left as they were.
#[test]
fn copy_replacing_swaps_in_the_whole_folder() {
    let dir = scratch("copy_replacing");
    write(&dir, "in/model.glb", &glb(&Spec::default()));
    let input = dir.join("in/model.glb");
    let out = dir.join("out/scene");
    let names = |d: &Path| {
        let mut n: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        n.sort();
        n
    };
    write(&dir, "out/scene/mine.txt", b"a user's own file");
    let e = copy_replacing(&input, &out, &mut invert).unwrap_err();
    assert!(e.to_string().contains("did not write"), "{e}");
    assert_eq!(names(&out), ["mine.txt"]);
    std::fs::remove_file(out.join("mine.txt")).unwrap();
    // An earlier copy of another scene: marked, so replaced whole.
    write(&dir, "out/scene/tileset.json", b"{}");
    write(&dir, "out/scene/tiles/0.glb", b"an earlier scene's tile");
    write(&dir, "out/scene/.stylecity-scene", b"");
    write(
        &dir,
        "out/.scene.partial/half.glb",
        b"a killed run's leftover",
    );
    write(&dir, "out/.scene.old/x", b"a killed swap's leftover");
    let report = copy_replacing(&input, &out, &mut invert).unwrap();
    assert_eq!(report.images_replaced, 1);
    assert_eq!(names(&dir.join("out")), ["scene"]);
    assert_eq!(names(&out), [".stylecity-scene", "model.glb"]);
    // Again over its own output: replaced, the same.
    copy_replacing(&input, &out, &mut invert).unwrap();
    assert!(out.join("model.glb").is_file());
    let e = copy_replacing(&input, &dir.join("in"), &mut invert).unwrap_err();
    assert!(matches!(e, Error::Unsupported { .. }), "{e}");
    assert!(input.is_file());
    std::os::unix::fs::symlink(&out, dir.join("out/link")).unwrap();
    let e = copy_replacing(&input, &dir.join("out/link"), &mut invert).unwrap_err();
    assert!(e.to_string().contains("symbolic link"), "{e}");
    assert!(out.join("model.glb").is_file());
}

#[test]
fn gltf_with_external_and_data_uri_resources_round_trips() {
    let dir = scratch("gltf_ext");
    let (mut doc, bin) = gltf_parts(&Spec {
        embedded_image: false,
        image_uri: Some("tex/a b.png".into()),
        ..Spec::default()
    });
    doc["buffers"][0]["uri"] = json!("geo.bin");
    write(&dir, "in/m.gltf", &serde_json::to_vec(&doc).unwrap());
    write(&dir, "in/geo.bin", &bin);
    write(&dir, "in/tex/a b.png", &png(4, 4, 1));
    let r = copy(&dir.join("in/m.gltf"), &dir.join("out"), &mut invert).unwrap();
    assert_eq!(r.images_replaced, 1);
    assert_eq!(std::fs::read(dir.join("out/geo.bin")).unwrap(), bin);
    assert_ne!(
        std::fs::read(dir.join("out/tex/a b.png")).unwrap(),
        png(4, 4, 1)
    );
    let a = GltfAsset::open(&dir.join("in/m.gltf")).unwrap();
    let b = GltfAsset::open(&dir.join("out/m.gltf")).unwrap();
    assert_eq!(a.meshes().unwrap(), b.meshes().unwrap());

    // Everything embedded as data URIs.
    use base64::Engine as _;
    let b64 = |d: &[u8]| base64::engine::general_purpose::STANDARD.encode(d);
    doc["buffers"][0]["uri"] = json!(format!(
        "data:application/octet-stream;base64,{}",
        b64(&bin)
    ));
    doc["images"][0]["uri"] = json!(format!("data:image/png;base64,{}", b64(&png(4, 4, 1))));
    write(&dir, "in2/e.gltf", &serde_json::to_vec(&doc).unwrap());
    copy(&dir.join("in2/e.gltf"), &dir.join("out2"), &mut invert).unwrap();
    let e = GltfAsset::open(&dir.join("out2/e.gltf")).unwrap();
    assert_eq!(e.meshes().unwrap(), a.meshes().unwrap());
    assert_eq!(e.decode_image(0).unwrap().get_pixel(0, 0).0[0], 255 - 1);
    let sum = Scene::open(&dir.join("out2/e.gltf"))
        .unwrap()
        .summary()
        .unwrap();
    assert_eq!(
        (sum.format.as_str(), sum.triangles, sum.textures, sum.texels),
        ("gltf", 2, 1, 16)
    );
}

/// assimp's glTF exporter declares JPEG images `image/JPG`, which the glTF validator refuses; a
/// rewritten image gets the canonical type of what it holds.
#[test]
fn a_rewritten_image_gets_its_canonical_mime_type() {
    let dir = scratch("mime");
    let input = glb(&Spec::default());
    let json_len = u32::from_le_bytes(input[12..16].try_into().unwrap()) as usize;
    let text = std::str::from_utf8(&input[20..20 + json_len]).unwrap();
    // Same length, so the GLB's chunk sizes still hold.
    let text = text.replace("\"image/png\"", "\"image/PNG\"");
    assert_eq!(text.len(), json_len);
    let mut wild = input.clone();
    wild[20..20 + json_len].copy_from_slice(text.as_bytes());
    write(&dir, "in/model.glb", &wild);
    copy(&dir.join("in/model.glb"), &dir.join("out"), &mut invert).unwrap();
    let out = GltfAsset::open(&dir.join("out/model.glb")).unwrap();
    let image = serde_json::to_value(&out.document().images[0]).unwrap();
    assert_eq!(image["mimeType"], "image/png");
}

#[test]
fn jpeg_textures_stay_jpeg() {
    let dir = scratch("jpeg");
    let (doc, bin) = gltf_parts(&Spec {
        embedded_image: false,
        image_uri: Some("t.jpg".into()),
        ..Spec::default()
    });
    write(&dir, "in/m.glb", &glb_from(&doc, &bin));
    let img = RgbaImage::from_pixel(16, 16, image::Rgba([200, 100, 50, 255]));
    let mut jpg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new(&mut jpg)
        .encode_image(&image::DynamicImage::ImageRgba8(img).to_rgb8())
        .unwrap();
    write(&dir, "in/t.jpg", &jpg);
    let mut seen = Vec::new();
    copy(&dir.join("in/m.glb"), &dir.join("out"), &mut |id, img| {
        seen.push((id.uri.clone(), id.format));
        invert(id, img)
    })
    .unwrap();
    assert_eq!(
        seen,
        vec![(
            Some("t.jpg".to_string()),
            stylecity_tiles::ImageFormat::Jpeg
        )]
    );
    let out = std::fs::read(dir.join("out/t.jpg")).unwrap();
    assert_eq!(&out[..2], &[0xFF, 0xD8]);
    let px = GltfAsset::open(&dir.join("out/m.glb"))
        .unwrap()
        .decode_image(0)
        .unwrap()
        .get_pixel(8, 8)
        .0;
    assert!(
        (px[0] as i32 - 55).abs() < 8 && (px[2] as i32 - 205).abs() < 8,
        "{px:?}"
    );
}

#[test]
fn uris_leaving_the_folder_are_refused() {
    let dir = scratch("gltf_escape");
    for uri in [
        "../secret.png",
        "/etc/passwd",
        "file:///etc/passwd",
        "sub/../../x.png",
    ] {
        let (doc, bin) = gltf_parts(&Spec {
            embedded_image: false,
            image_uri: Some(uri.into()),
            ..Spec::default()
        });
        write(&dir, "in/m.glb", &glb_from(&doc, &bin));
        let e = copy(&dir.join("in/m.glb"), &dir.join("out"), &mut invert).unwrap_err();
        assert!(matches!(e, Error::UnsafePath { .. }), "{uri}: {e}");
        assert!(e.to_string().contains("leaves the scene folder"));
    }
}

#[test]
fn malformed_glb_gives_errors_not_panics() {
    let good = glb(&Spec::default());
    // Every truncation.
    for n in 0..good.len() {
        if let Ok(a) = open_bytes(&good[..n]) {
            let _ = a.meshes();
            let _ = a.stats();
        }
    }
    // Bad header length, bad chunk length, bad JSON.
    let mut lie = good.clone();
    lie[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(open_bytes(&lie), Err(Error::Malformed { .. })));
    let mut lie = good.clone();
    lie[12..16].copy_from_slice(&(u32::MAX - 3).to_le_bytes());
    assert!(matches!(open_bytes(&lie), Err(Error::Malformed { .. })));
    let mut bad = good.clone();
    bad[20] = b'!';
    assert!(matches!(open_bytes(&bad), Err(Error::Json { .. })));
    // Out-of-range accessors, huge counts, wrong indices.
    let (doc, bin) = gltf_parts(&Spec::default());
    let cases: Vec<(&str, serde_json::Value)> = vec![
        ("/accessors/0/count", json!(1u64 << 40)),
        ("/accessors/0/byteOffset", json!(4000)),
        ("/accessors/0/byteOffset", json!(u64::MAX - 2)),
        (
            "/accessors/0/sparse",
            json!({"count": u64::MAX, "indices": {"bufferView": 3, "componentType": 5125}, "values": {"bufferView": 0}}),
        ),
        ("/accessors/0/bufferView", json!(99)),
        ("/meshes/0/primitives/0/indices", json!(42)),
        ("/bufferViews/0/byteLength", json!(1u64 << 33)),
        ("/bufferViews/1/byteStride", json!(4)),
        ("/buffers/0/byteLength", json!(1u64 << 34)),
        ("/nodes/0/children", json!([0])),
        (
            "/materials/0/pbrMetallicRoughness/baseColorTexture/index",
            json!(7),
        ),
        ("/images/0/bufferView", json!(77)),
    ];
    for (ptr, v) in cases {
        let mut d = doc.clone();
        let (parent, key) = ptr.rsplit_once('/').unwrap();
        d.pointer_mut(parent).unwrap_or_else(|| panic!("{ptr}"))[key] = v;
        let bytes = glb_from(&d, &bin);
        let outcome =
            open_bytes(&bytes).and_then(|a| a.meshes().map(|_| ()).and(a.stats().map(|_| ())));
        assert!(outcome.is_err(), "{ptr} was accepted");
    }
    // A node shared by two parents, nested: would be 2^40 instances if followed.
    let mut d = doc.clone();
    d["nodes"] = json!((0..40)
        .map(|i| json!({"children": [i + 1, i + 1]}))
        .chain([json!({"mesh": 0})])
        .collect::<Vec<_>>());
    let e = open_bytes(&glb_from(&d, &bin))
        .unwrap()
        .stats()
        .unwrap_err();
    assert!(e.to_string().contains("reached twice"), "{e}");
    // An index past the vertex count.
    let mut b = bin.clone();
    let iv = doc["bufferViews"][3]["byteOffset"].as_u64().unwrap() as usize;
    b[iv..iv + 2].copy_from_slice(&900u16.to_le_bytes());
    let e = open_bytes(&glb_from(&doc, &b))
        .unwrap()
        .meshes()
        .unwrap_err();
    assert!(e.to_string().contains("out of range"), "{e}");
    // Accessor without a buffer view declaring billions of elements.
    let mut d = doc.clone();
    d["accessors"][0] = json!({"componentType": 5126, "count": 4_000_000_000u64, "type": "VEC3"});
    assert!(open_bytes(&glb_from(&d, &bin)).unwrap().meshes().is_err());
}

/// Real third-party samples from Debian's assimp-testmodels.
#[test]
#[ignore = "needs assimp-testmodels (/usr/share/assimp/models); tools/test.sh runs it"]
fn assimp_box_textured_variants_round_trip() {
    let root = assimp_models("glTF2");
    let dir = scratch("assimp");
    for (i, rel) in [
        "BoxTextured-glTF/BoxTextured.gltf",
        "BoxTextured-glTF-Binary/BoxTextured.glb",
        "BoxTextured-glTF-Embedded/BoxTextured.gltf",
    ]
    .iter()
    .enumerate()
    {
        let input = root.join(rel);
        let s = Scene::open(&input).unwrap().summary().unwrap();
        assert_eq!((s.triangles, s.textures), (12, 1), "{rel}");
        let out = dir.join(format!("out{i}"));
        let r = copy(&input, &out, &mut |_, img| Ok(img)).unwrap();
        assert_eq!(r.images_replaced, 1);
        let name = input.file_name().unwrap();
        let a = GltfAsset::open(&input).unwrap().meshes().unwrap();
        let b = GltfAsset::open(&out.join(name)).unwrap().meshes().unwrap();
        assert_eq!(a, b, "{rel}");
        assert_eq!(a[0].triangle_count(), 12);
    }
    // assimp's own malformed samples are refused with errors.
    for (rel, needle) in [
        ("IndexOutOfRange/IndexOutOfRange.gltf", "out of range"),
        ("IndexOutOfRange/AllIndicesOutOfRange.gltf", "out of range"),
        ("RecursiveNodes/RecursiveNodes.gltf", "reached twice"),
        ("MissingBin/BoxTextured.gltf", "No such file"),
    ] {
        let e = GltfAsset::open(&root.join(rel))
            .and_then(|a| a.meshes())
            .unwrap_err();
        assert!(e.to_string().contains(needle), "{rel}: {e}");
    }
}

/// Draco (the real Khronos sample in assimp-testmodels): decoded geometry matches the
/// uncompressed release of the same model, and `copy` keeps the compressed bytes.
#[test]
#[ignore = "needs assimp-testmodels (/usr/share/assimp/models); tools/test.sh runs it"]
fn assimp_draco_engine_matches_its_uncompressed_release() {
    let root = assimp_models("glTF2");
    let dir = scratch("assimp_draco");
    let draco = root.join("draco/2CylinderEngine.gltf");
    let plain = root.join("2CylinderEngine-glTF-Binary/2CylinderEngine.glb");
    for f in [&draco, &plain] {
        assert!(
            f.is_file(),
            "{} is missing from assimp-testmodels",
            f.display()
        );
    }
    let s = Scene::open(&draco).unwrap().summary().unwrap();
    assert!(s.extensions.contains("KHR_draco_mesh_compression"));
    let d = GltfAsset::open(&draco).unwrap().meshes().unwrap();
    let p = GltfAsset::open(&plain).unwrap().meshes().unwrap();
    assert_eq!(d.len(), p.len());
    // Draco's encoder drops degenerate triangles, and the Draco file's accessors say so.
    let corners = |m: &stylecity_tiles::TriangleMesh, t: &[u32]| {
        t.iter()
            .map(|&i| m.positions[i as usize].map(f64::from))
            .collect::<Vec<_>>()
    };
    let area = |c: &[[f64; 3]]| {
        let u = [c[1][0] - c[0][0], c[1][1] - c[0][1], c[1][2] - c[0][2]];
        let v = [c[2][0] - c[0][0], c[2][1] - c[0][1], c[2][2] - c[0][2]];
        let x = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt() / 2.0
    };
    let solid = |m: &stylecity_tiles::TriangleMesh| {
        m.indices
            .chunks(3)
            .map(|t| corners(m, t))
            .filter(|c| c[0] != c[1] && c[1] != c[2] && c[0] != c[2])
            .map(|c| area(&c))
            .collect::<Vec<_>>()
    };
    let total: usize = d.iter().map(|m| m.triangle_count()).sum();
    assert_eq!(s.triangles as usize, total);
    for (a, b) in d.iter().zip(&p) {
        let (sa, sb) = (solid(a), solid(b));
        assert_eq!(a.triangle_count(), sb.len());
        let (aa, ab) = (sa.iter().sum::<f64>(), sb.iter().sum::<f64>());
        assert!((aa - ab).abs() <= ab * 1e-2, "surface area {aa} vs {ab}");
        let bounds = |m: &stylecity_tiles::TriangleMesh| {
            let mut lo = [f32::MAX; 3];
            let mut hi = [f32::MIN; 3];
            for v in &m.positions {
                for k in 0..3 {
                    lo[k] = lo[k].min(v[k]);
                    hi[k] = hi[k].max(v[k]);
                }
            }
            (lo, hi)
        };
        let ((la, ha), (lb, hb)) = (bounds(a), bounds(b));
        let size = (0..3).map(|k| hb[k] - lb[k]).fold(0.0, f32::max).max(1e-6);
        for k in 0..3 {
            assert!(
                (la[k] - lb[k]).abs() <= size * 1e-3 && (ha[k] - hb[k]).abs() <= size * 1e-3,
                "{la:?}/{ha:?} vs {lb:?}/{hb:?}"
            );
        }
        assert_eq!(a.transform, b.transform);
    }
    copy(&draco, &dir.join("draco"), &mut |_, img| Ok(img)).unwrap();
    assert_eq!(
        std::fs::read(dir.join("draco/2CylinderEngine.bin")).unwrap(),
        std::fs::read(root.join("draco/2CylinderEngine.bin")).unwrap()
    );
}

/// Real gltfpack output (BoxTextured with `-cc -noq`, and `-cc` which also quantizes with
/// octahedral normals, KHR_mesh_quantization and KHR_texture_transform).
#[test]
fn meshopt_compressed_files_from_gltfpack_decode() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let plain = GltfAsset::open(&fixtures.join("box_meshopt.glb")).unwrap();
    let quant = GltfAsset::open(&fixtures.join("box_meshopt_q.glb")).unwrap();
    let (p, q) = (plain.meshes().unwrap(), quant.meshes().unwrap());
    assert_eq!((p.len(), q.len()), (1, 1));
    assert_eq!((p[0].triangle_count(), q[0].triangle_count()), (12, 12));
    assert_eq!(p[0].indices, q[0].indices);
    for (i, (a, b)) in p[0].positions.iter().zip(&q[0].positions).enumerate() {
        let world = |m: &stylecity_tiles::TriangleMesh, v: [f32; 3]| {
            stylecity_tiles::mesh::transform_point(&m.transform, v.map(f64::from))
        };
        let (wa, wb) = (world(&p[0], *a), world(&q[0], *b));
        assert!(a.iter().all(|c| c.abs() == 0.5), "{a:?}");
        assert!(
            (0..3).all(|d| (wa[d] - wb[d]).abs() < 1e-3),
            "vertex {i}: {wa:?} vs {wb:?}"
        );
        let (na, nb) = (
            p[0].normals.as_ref().unwrap()[i],
            q[0].normals.as_ref().unwrap()[i],
        );
        assert!(
            (0..3).all(|d| (na[d] - nb[d]).abs() < 1e-2),
            "normal {i}: {na:?} vs {nb:?}"
        );
        let (ua, ub) = (p[0].uvs.as_ref().unwrap()[i], q[0].uvs.as_ref().unwrap()[i]);
        assert!(
            (0..2).all(|d| (ua[d] - ub[d]).abs() < 1e-3),
            "uv {i}: {ua:?} vs {ub:?}"
        );
    }
    // Copy keeps the compressed streams byte for byte.
    let dir = scratch("meshopt");
    copy(
        &fixtures.join("box_meshopt_q.glb"),
        &dir.join("out"),
        &mut invert,
    )
    .unwrap();
    let out = GltfAsset::open(&dir.join("out/box_meshopt_q.glb")).unwrap();
    assert_eq!(out.meshes().unwrap(), q);
    // A corrupt stream is an error.
    let mut bytes = std::fs::read(fixtures.join("box_meshopt.glb")).unwrap();
    let n = bytes.len();
    for b in &mut bytes[n - 400..n - 100] {
        *b = 0xA5;
    }
    if let Ok(a) = open_bytes(&bytes) {
        let _ = a.meshes();
    }
}

/// Triangles as sorted corner lists of (world position, uv) rounded to 0.01, independent of
/// vertex order and of whether a tool baked node transforms into the vertices.
fn triangle_set(m: &stylecity_tiles::TriangleMesh) -> Vec<Vec<[i64; 5]>> {
    let r = |x: f64| (x * 100.0).round() as i64;
    let uv = m.uvs.as_ref().unwrap();
    let mut out: Vec<Vec<[i64; 5]>> = m
        .indices
        .chunks(3)
        .map(|t| {
            let mut c: Vec<[i64; 5]> = t
                .iter()
                .map(|&i| {
                    let p = stylecity_tiles::mesh::transform_point(
                        &m.transform,
                        m.positions[i as usize].map(f64::from),
                    );
                    let u = uv[i as usize];
                    [r(p[0]), r(p[1]), r(p[2]), r(u[0] as f64), r(u[1] as f64)]
                })
                .collect();
            c.sort();
            c
        })
        .collect();
    out.sort();
    out
}

/// Draco-compressed BoxTextured written by `gltf-transform draco` (edgebreaker, and sequential
/// with 16-bit positions): decodes to the same triangles as the uncompressed box.
#[test]
fn draco_compressed_files_from_gltf_transform_decode() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let reference = GltfAsset::open(&fixtures.join("box_meshopt.glb"))
        .unwrap()
        .meshes()
        .unwrap();
    for name in ["box_draco.glb", "box_draco_seq.glb"] {
        let a = GltfAsset::open(&fixtures.join(name)).unwrap();
        let m = a.meshes().unwrap();
        assert_eq!(m.len(), 1, "{name}");
        assert_eq!(triangle_set(&m[0]), triangle_set(&reference[0]), "{name}");
        assert_eq!(
            m[0].normals.as_ref().map(Vec::len),
            Some(m[0].positions.len())
        );
        assert_eq!(a.stats().unwrap().triangles, 12);
        let dir = scratch(name);
        copy(&fixtures.join(name), &dir.join("out"), &mut invert).unwrap();
        assert_eq!(
            GltfAsset::open(&dir.join("out").join(name))
                .unwrap()
                .meshes()
                .unwrap(),
            m
        );
    }
    // A damaged Draco stream is an error, not a panic.
    let mut bytes = std::fs::read(fixtures.join("box_draco.glb")).unwrap();
    let n = bytes.len();
    for (i, b) in bytes[n / 2..n - 64].iter_mut().enumerate() {
        *b = (i * 37) as u8;
    }
    if let Ok(a) = open_bytes(&bytes) {
        let _ = a.meshes();
    }
}

/// BoxTextured through `gltf-transform webp` (also what `gltf-transform optimize` does by
/// default): EXT_texture_webp required, the texture's only image a lossy WebP. Its geometry
/// and its texture are read, the texture close to the PNG original's, and it copies back.
#[test]
fn webp_only_textures_from_gltf_transform_are_read() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let png = GltfAsset::open(&fixtures.join("box_draco.glb")).unwrap();
    let a = GltfAsset::open(&fixtures.join("box_webp.glb")).unwrap();
    let m = a.meshes().unwrap();
    assert_eq!(triangle_set(&m[0]), triangle_set(&png.meshes().unwrap()[0]));
    assert_eq!(m[0].base_color_image, Some(0));
    let (want, got) = (png.decode_image(0).unwrap(), a.decode_image(0).unwrap());
    assert_eq!(want.dimensions(), got.dimensions());
    let diff: u64 = (want.as_raw().iter().zip(got.as_raw()))
        .map(|(p, q)| p.abs_diff(*q) as u64)
        .sum();
    let mean = diff as f64 / want.as_raw().len() as f64;
    assert!(mean < 4.0, "WebP against PNG: {mean:.2} levels on average");
    let dir = scratch("webp_only");
    let r = copy(
        &fixtures.join("box_webp.glb"),
        &dir.join("out"),
        &mut invert,
    )
    .unwrap();
    assert_eq!(r.images_replaced, 1);
    let back = GltfAsset::open(&dir.join("out/box_webp.glb")).unwrap();
    let inverted = back.decode_image(0).unwrap();
    assert_eq!(
        inverted.get_pixel(5, 5).0[0],
        255 - got.get_pixel(5, 5).0[0]
    );
}

/// A WebP alternative (EXT_texture_webp) is restyled with its PNG fallback; a GIF image, which
/// we cannot decode, is left as it was and counted.
#[test]
fn webp_alternatives_and_undecodable_images() {
    let dir = scratch("webp");
    let (mut doc, mut bin) = gltf_parts(&Spec::default());
    let img = RgbaImage::from_pixel(4, 2, image::Rgba([10, 20, 30, 255]));
    let mut webp = Vec::new();
    image::codecs::webp::WebPEncoder::new_lossless(&mut webp)
        .encode(img.as_raw(), 4, 2, image::ExtendedColorType::Rgba8)
        .unwrap();
    let at = bin.len();
    bin.extend(&webp);
    bin.resize(bin.len().next_multiple_of(4), 0);
    doc["bufferViews"]
        .as_array_mut()
        .unwrap()
        .push(json!({"buffer": 0, "byteOffset": at, "byteLength": webp.len()}));
    doc["images"]
        .as_array_mut()
        .unwrap()
        .push(json!({"bufferView": 5, "mimeType": "image/webp"}));
    doc["textures"][0]["extensions"] = json!({"EXT_texture_webp": {"source": 1}});
    doc["buffers"][0]["byteLength"] = json!(bin.len());
    write(&dir, "in/w.glb", &glb_from(&doc, &bin));
    let r = copy(&dir.join("in/w.glb"), &dir.join("out"), &mut invert).unwrap();
    assert_eq!((r.images_replaced, r.images_kept), (2, 0));
    let out = GltfAsset::open(&dir.join("out/w.glb")).unwrap();
    assert_eq!(
        out.decode_image(1).unwrap().get_pixel(0, 0).0,
        [245, 235, 225, 255]
    );
    assert_eq!(
        stylecity_tiles::ImageFormat::sniff(&out.image_bytes(1).unwrap(), "w.glb").unwrap(),
        Some(stylecity_tiles::ImageFormat::Webp)
    );

    let gif = b"GIF89a-not-really-a-picture-";
    let at = bin.len();
    bin.extend(gif);
    bin.resize(bin.len().next_multiple_of(4), 0);
    doc["bufferViews"]
        .as_array_mut()
        .unwrap()
        .push(json!({"buffer": 0, "byteOffset": at, "byteLength": gif.len()}));
    doc["images"] = json!([{"bufferView": 6, "mimeType": "image/gif"}]);
    doc["textures"][0] = json!({"source": 0});
    doc["buffers"][0]["byteLength"] = json!(bin.len());
    write(&dir, "in/k.glb", &glb_from(&doc, &bin));
    let s = Scene::open(&dir.join("in/k.glb"))
        .unwrap()
        .summary()
        .unwrap();
    assert_eq!((s.textures, s.texels), (1, 0));
    let r = copy(&dir.join("in/k.glb"), &dir.join("out"), &mut invert).unwrap();
    assert_eq!((r.images_replaced, r.images_kept), (0, 1));
    assert_eq!(
        &*GltfAsset::open(&dir.join("out/k.glb"))
            .unwrap()
            .image_bytes(0)
            .unwrap(),
        &gif[..]
    );
}
