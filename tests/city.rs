//! The procedural demo city: it opens as a scene with the counts it reports, every triangle maps
//! into one atlas cell, the label atlases hold the classes, same seed gives the same bytes. As 3D
//! Tiles it is a REPLACE-refined quadtree with a texture per tile that `tiles info` reads.

use std::collections::BTreeSet;
use std::path::Path;

use stylecity::city::texture::AtlasLayout;
use stylecity::city::{
    atlas_layouts, generate, generate_tiles, CityConfig, CityReport, Class, TilesConfig,
};
use stylecity::Error;
use stylecity_tiles::{Filter, GltfAsset, Refine, Scene};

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

fn small_tiles() -> (CityConfig, TilesConfig) {
    (
        CityConfig {
            seed: 2,
            blocks: 4,
            texture_size: 256,
        },
        TilesConfig {
            tiles_per_side: 4,
            lod_levels: 2,
            tile_texture_size: 256,
            origin: Some([45.43, 12.33, 2.0]),
        },
    )
}

#[test]
fn tiled_city_is_a_replace_refined_quadtree_with_a_texture_per_tile() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tiles");
    let (cfg, tiles) = small_tiles();
    let r = generate_tiles(&cfg, &tiles, &out).unwrap();
    // A content-less root over 2×2 coarse tiles over 4×4 leaves, one texture per content tile.
    assert_eq!((r.tiles, r.levels, r.leaves, r.textures), (21, 3, 16, 20));
    assert_eq!(r.texels, 20 * 256 * 256);
    let info = std::process::Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(["--json", "tiles", "info"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        info.status.success(),
        "{}",
        String::from_utf8_lossy(&info.stderr)
    );
    let s: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(s["format"], "3dtiles");
    assert_eq!(s["version"], "1.1");
    assert_eq!(s["tiles_per_level"], serde_json::json!([1, 4, 16]));
    assert_eq!(s["leaves"], 16);
    assert_eq!(s["contents"]["glb"], 20);
    assert_eq!(s["textures"], 20);
    assert_eq!(s["texels"], r.texels);
    assert_eq!(s["triangles"], r.triangles);
    let written: u64 = walk(&out)
        .iter()
        .map(|f| std::fs::metadata(f).unwrap().len())
        .sum();
    assert_eq!(written, r.bytes);
    // Nothing of the temporary folders is left.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    let Scene::Tileset(set) = Scene::open(&out).unwrap() else {
        panic!("not a tileset")
    };
    let root = &set.json()["root"];
    let t: Vec<f64> = serde_json::from_value(root["transform"].clone()).unwrap();
    let from_centre = (t[12] * t[12] + t[13] * t[13] + t[14] * t[14]).sqrt();
    assert!((6.36e6..6.39e6).contains(&from_centre), "{t:?}");
    let mut errors = [f64::NAN; 3];
    let mut triangles = [0u64; 3];
    let mut images = BTreeSet::new();
    for tile in set.tiles(Filter::All) {
        let tile = tile.unwrap();
        let level = tile.level as usize;
        assert_eq!(tile.refine, Refine::Replace);
        assert!(
            errors[level].is_nan() || errors[level] == tile.geometric_error,
            "{}",
            tile.id
        );
        errors[level] = tile.geometric_error;
        assert_eq!(tile.contents.len(), usize::from(level > 0), "{}", tile.id);
        let (lo, hi) = tile.bounding_volume.world_aabb(&tile.transform);
        for m in set.tile_meshes(&tile).unwrap() {
            for p in &m.positions {
                let w = stylecity_tiles::mesh::transform_point(&m.transform, p.map(f64::from));
                assert!((0..3).all(|d| w[d] >= lo[d] - 0.01 && w[d] <= hi[d] + 0.01));
            }
            triangles[level] += m.triangle_count() as u64;
        }
        for rel in &tile.contents {
            images.insert(rel.clone());
            check_tile_content(&set.root_dir().join(rel), tiles.tile_texture_size);
        }
    }
    assert_eq!(images.len(), 20);
    // Geometric error halves per level (up to JSON's decimal rounding); the coarse level leaves
    // out props the leaves have.
    let halves = |a: f64, b: f64| (b - a / 2.0).abs() < 1e-12 * a;
    assert!(
        errors[0] > 0.0 && halves(errors[0], errors[1]) && halves(errors[1], errors[2]),
        "{errors:?}"
    );
    assert!(
        triangles[1] > 0 && triangles[1] < triangles[2],
        "{triangles:?}"
    );
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// One tile: one mesh and one material whose JPEG and PNG label textures are its own, and every
/// triangle shows labelled texels.
fn check_tile_content(glb: &Path, size: u32) {
    let asset = GltfAsset::open(glb).unwrap();
    let meshes = asset.meshes().unwrap();
    assert_eq!(meshes.len(), 1);
    let bytes = std::fs::read(glb).unwrap();
    let chunks = stylecity_tiles::glb::parse(&bytes, "tile").unwrap();
    let json: serde_json::Value = serde_json::from_slice(chunks.json).unwrap();
    assert_eq!(json["materials"].as_array().unwrap().len(), 1);
    let image = meshes[0].base_color_image.unwrap();
    assert_eq!(json["images"][image]["mimeType"], "image/jpeg");
    let colour = asset.decode_image(image).unwrap();
    assert_eq!(colour.dimensions(), (size, size));
    let tex = json["materials"][0]["extras"]["stylecity_semantic"]["index"]
        .as_u64()
        .unwrap() as usize;
    let source = json["textures"][tex]["source"].as_u64().unwrap() as usize;
    assert_eq!(json["images"][source]["mimeType"], "image/png");
    let bytes = asset.image_bytes(source).unwrap();
    let labels = image::load_from_memory(&bytes).unwrap();
    assert!(matches!(labels, image::DynamicImage::ImageLuma8(_)));
    let labels = labels.into_luma8();
    let uvs = meshes[0].uvs.as_ref().unwrap();
    for t in meshes[0].indices.chunks_exact(3) {
        let uv = [0, 1, 2].map(|k| uvs[t[k] as usize]);
        assert!(uv.iter().flatten().all(|x| (0.0..=1.0).contains(x)));
        let c = [0, 1].map(|k| (uv[0][k] + uv[1][k] + uv[2][k]) / 3.0 * size as f32);
        let class = labels.get_pixel(c[0] as u32, c[1] as u32)[0];
        assert!(
            (1..Class::ALL.len() as u8).contains(&class),
            "{}: triangle {uv:?} shows class {class}",
            glb.display()
        );
    }
}

#[test]
fn tiled_city_is_reproducible_replaces_itself_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, tiles) = small_tiles();
    let cfg = CityConfig { blocks: 1, ..cfg };
    let tiles = TilesConfig {
        tiles_per_side: 2,
        origin: None,
        ..tiles
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    generate_tiles(&cfg, &tiles, &a).unwrap();
    generate_tiles(&cfg, &tiles, &b).unwrap();
    let read = |d: &Path| {
        let mut v: Vec<_> = walk(d)
            .into_iter()
            .map(|p| {
                (
                    p.strip_prefix(d).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        v.sort();
        v
    };
    let first = read(&a);
    assert!(first == read(&b), "two runs with one seed differ");
    // A plain local frame has no root transform.
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("tileset.json")).unwrap()).unwrap();
    assert!(doc["root"].get("transform").is_none());
    // Writing again over an earlier tiled city replaces it.
    let other = CityConfig { seed: 3, ..cfg };
    generate_tiles(&other, &tiles, &a).unwrap();
    assert!(read(&a) != first);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    // A folder holding anything else is refused and left alone, and so are bad cuts.
    let c = dir.path().join("c");
    generate(&small(1), &c).unwrap();
    let err = generate_tiles(&cfg, &tiles, &c).unwrap_err();
    assert!(err.to_string().contains("not a tiled city"), "{err}");
    assert!(c.join("city.gltf").exists());
    for (bad, flag) in [
        (
            TilesConfig {
                tiles_per_side: 3,
                ..tiles.clone()
            },
            "--tiles-per-side",
        ),
        (
            TilesConfig {
                lod_levels: 3,
                ..tiles.clone()
            },
            "--lod-levels",
        ),
        (
            TilesConfig {
                tile_texture_size: 16,
                ..tiles.clone()
            },
            "--tile-texture-size",
        ),
        (
            TilesConfig {
                origin: Some([91.0, 0.0, 0.0]),
                ..tiles.clone()
            },
            "--origin",
        ),
    ] {
        let d = dir.path().join("d");
        let err = generate_tiles(&cfg, &bad, &d).unwrap_err();
        assert!(err.to_string().contains(flag), "{err}");
        assert!(!d.exists());
    }
}
