//! The procedural demo city: it opens as a scene with the counts it reports, every triangle maps
//! into one atlas cell, the label atlases hold the classes, same seed gives the same bytes.

use std::collections::BTreeSet;
use std::path::Path;

use stylecity::city::texture::AtlasLayout;
use stylecity::city::{atlas_layouts, generate, CityConfig, CityReport, Class};
use stylecity::Error;
use stylecity_tiles::{GltfAsset, Scene};

fn small(seed: u64) -> CityConfig {
    CityConfig {
        seed,
        texture_size: 256,
        ..CityConfig::default()
    }
}

fn make(cfg: &CityConfig, dir: &Path) -> CityReport {
    generate(cfg, dir).unwrap()
}

fn grey(path: &Path) -> image::GrayImage {
    let img = image::open(path).unwrap();
    assert!(
        matches!(img, image::DynamicImage::ImageLuma8(_)),
        "{} is not 8-bit grey",
        path.display()
    );
    img.into_luma8()
}

#[test]
fn scene_opens_and_counts_match_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let r = make(&small(1), dir.path());
    let s = Scene::open(&r.gltf).unwrap().summary().unwrap();
    assert_eq!(s.format, "gltf");
    assert_eq!(s.version.as_deref(), Some("2.0"));
    assert_eq!(s.triangles, r.triangles);
    assert_eq!(s.textures, r.textures);
    assert_eq!(s.texels, r.texels);
    assert_eq!(s.non_triangle_primitives, 0);
    assert_eq!(r.textures, 3);
    // The default city is a modest scene with something of everything.
    assert!((5_000..60_000).contains(&r.triangles), "{}", r.triangles);
    assert!(r.buildings >= 8 && r.trees > 0 && r.cars > 0 && r.people > 0 && r.lamps > 0);
    let written: u64 = r
        .files
        .iter()
        .map(|f| std::fs::metadata(f).unwrap().len())
        .sum();
    assert_eq!(written, r.bytes);
    assert_eq!(r.files.last(), Some(&r.gltf));
    // Metres, Y up, centred: about 200 m across, the canal below street level, no building
    // taller than the tallest tower the layout allows (22 floors).
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&r.gltf).unwrap()).unwrap();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for m in doc["meshes"].as_array().unwrap() {
        for p in m["primitives"].as_array().unwrap() {
            let a = &doc["accessors"][p["attributes"]["POSITION"].as_u64().unwrap() as usize];
            for i in 0..3 {
                lo[i] = lo[i].min(a["min"][i].as_f64().unwrap());
                hi[i] = hi[i].max(a["max"][i].as_f64().unwrap());
            }
        }
    }
    for i in [0, 2] {
        assert!((150.0..300.0).contains(&(hi[i] - lo[i])), "{lo:?} {hi:?}");
        assert!((lo[i] + hi[i]).abs() < 1.0, "not centred: {lo:?} {hi:?}");
    }
    assert!(
        lo[1] < -1.0 && hi[1] > 10.0 && hi[1] < 80.0,
        "{lo:?} {hi:?}"
    );
    // No temporary files are left behind by the atomic writes.
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        r.files.len()
    );
}

/// The layout whose base-colour or semantic file is `file`.
fn layout_of<'a>(layouts: &'a [AtlasLayout], file: &str) -> &'a AtlasLayout {
    layouts
        .iter()
        .find(|l| l.file == file)
        .unwrap_or_else(|| panic!("no atlas writes {file}"))
}

#[test]
fn every_triangle_stays_inside_one_atlas_cell_on_labelled_texels() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(3);
    let r = make(&cfg, dir.path());
    let layouts = atlas_layouts(cfg.texture_size);
    let asset = GltfAsset::open(&r.gltf).unwrap();
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&r.gltf).unwrap()).unwrap();
    let mut triangles = 0u64;
    for mesh in asset.meshes().unwrap() {
        let image = mesh.base_color_image.expect("textured");
        let file = asset.image_file(image).unwrap().expect("an external PNG");
        let layout = layout_of(&layouts, &file);
        // The material names its semantic texture, whose image is the matching label atlas.
        let material = &doc["materials"][mesh.material.unwrap()];
        let tex = material["extras"]["stylecity_semantic"]["index"]
            .as_u64()
            .unwrap() as usize;
        let source = doc["textures"][tex]["source"].as_u64().unwrap() as usize;
        assert_eq!(doc["images"][source]["uri"], layout.semantic_file.as_str());
        let labels = grey(&dir.path().join(&layout.semantic_file));
        let uvs = mesh.uvs.as_ref().expect("every primitive has UVs");
        for t in mesh.indices.chunks_exact(3) {
            let uv = [0, 1, 2].map(|k| uvs[t[k] as usize]);
            assert!(uv.iter().flatten().all(|x| (0.0..=1.0).contains(x)));
            let cell = layout
                .cells
                .iter()
                .find(|c| uv.iter().all(|&p| c.contains(p)))
                .unwrap_or_else(|| panic!("triangle {uv:?} crosses cells of {file}"));
            let centre = [
                (uv[0][0] + uv[1][0] + uv[2][0]) / 3.0,
                (uv[0][1] + uv[1][1] + uv[2][1]) / 3.0,
            ];
            assert!(cell.contains(centre));
            let n = layout.size as f32;
            let (x, y) = ((centre[0] * n) as u32, (centre[1] * n) as u32);
            let class = labels.get_pixel(x.min(layout.size - 1), y.min(layout.size - 1))[0];
            assert_ne!(
                class,
                Class::Sky as u8,
                "triangle {uv:?} shows unlabelled texels"
            );
            triangles += 1;
        }
    }
    assert_eq!(triangles, r.triangles);
}

#[test]
fn semantic_atlases_hold_the_expected_classes() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(5);
    make(&cfg, dir.path());
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("city.gltf")).unwrap()).unwrap();
    let table = &doc["asset"]["extras"]["stylecity_semantic_classes"];
    for c in Class::ALL {
        assert_eq!(table[c.name()], c as u8 as u64);
        assert_eq!(Class::from_id(c as u8), Some(c));
    }
    assert_eq!(Class::from_id(9), None);
    let expect = [
        (
            "facade",
            vec![Class::Building, Class::Window, Class::Lights],
        ),
        (
            "ground",
            vec![Class::Road, Class::Plant, Class::Water, Class::Building],
        ),
        (
            "props",
            vec![
                Class::Plant,
                Class::Car,
                Class::Person,
                Class::Lights,
                Class::Building,
            ],
        ),
    ];
    let mut all = BTreeSet::new();
    for (name, classes) in expect {
        let labels = grey(&dir.path().join(format!("{name}_semantic.png")));
        let present: BTreeSet<u8> = labels.pixels().map(|p| p[0]).collect();
        assert!(present.iter().all(|&id| Class::from_id(id).is_some()));
        for c in classes {
            assert!(present.contains(&(c as u8)), "{name} has no {c:?} texels");
        }
        all.extend(present);
    }
    // Everything but sky, which only the background of a rendered view shows.
    let want: BTreeSet<u8> = Class::ALL[1..].iter().map(|&c| c as u8).collect();
    assert_eq!(all, want);
}

fn files_of(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn same_seed_gives_the_same_bytes_and_another_seed_another_city() {
    let cfg = CityConfig {
        seed: 7,
        blocks: 2,
        texture_size: 128,
    };
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let ra = make(&cfg, a.path());
    let rb = make(&cfg, b.path());
    assert_eq!(ra.triangles, rb.triangles);
    let (fa, fb) = (files_of(a.path()), files_of(b.path()));
    assert_eq!(fa.len(), 8);
    assert!(fa == fb, "two runs with seed 7 differ");
    make(&CityConfig { seed: 8, ..cfg }, c.path());
    let fc = files_of(c.path());
    for name in ["city.bin", "facade.png", "ground.png"] {
        let get = |f: &[(String, Vec<u8>)]| f.iter().find(|(n, _)| n == name).unwrap().1.clone();
        assert_ne!(get(&fa), get(&fc), "{name} does not depend on the seed");
    }
}

#[test]
fn bad_outputs_and_configurations_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-folder");
    std::fs::write(&file, b"x").unwrap();
    let err = generate(&small(1), &file).unwrap_err();
    assert!(matches!(err, Error::InvalidInput(_)), "{err}");
    assert!(err.to_string().contains("not a folder"), "{err}");
    let err = generate(&small(1), &file.join("below")).unwrap_err();
    assert!(matches!(err, Error::Io { .. }), "{err}");
    for (cfg, flag) in [
        (
            CityConfig {
                texture_size: 1000,
                ..small(1)
            },
            "--texture-size",
        ),
        (
            CityConfig {
                texture_size: 64,
                ..small(1)
            },
            "--texture-size",
        ),
        (
            CityConfig {
                blocks: 0,
                ..small(1)
            },
            "--blocks",
        ),
        (
            CityConfig {
                blocks: CityConfig::MAX_BLOCKS + 1,
                ..small(1)
            },
            "--blocks",
        ),
    ] {
        let out = dir.path().join("city");
        let err = generate(&cfg, &out).unwrap_err();
        assert!(err.to_string().contains(flag), "{err}");
        // A refused configuration writes nothing.
        assert!(!out.exists());
    }
}
