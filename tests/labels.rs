//! The 3D semantic texture's sources: the demo city's atlases come back exactly, a scene with no
//! labels gets the heuristic's.

use std::collections::BTreeSet;

use stylecity::city::{generate, CityConfig};
use stylecity::labels::scene::{label_scene, ClassMap, Source};
use stylecity::labels::Class;
use stylecity::scene::{Aabb, Chunk, RasterVertex, RenderScene};
use stylecity_tiles::GltfAsset;

#[test]
fn demo_city_labels_are_its_semantic_atlases() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = CityConfig {
        blocks: 1,
        texture_size: 128,
        ..CityConfig::default()
    };
    let report = generate(&cfg, dir.path()).unwrap();
    let scene = RenderScene::open(&report.gltf).unwrap();
    let labels = label_scene(&scene, &ClassMap::default()).unwrap();
    assert_eq!(labels.summary(), "city_atlases");
    let asset = GltfAsset::open(&report.gltf).unwrap();
    let doc = asset.document();
    assert_eq!(labels.maps.len(), scene.regions().len());
    let mut classes = BTreeSet::new();
    for (region, map) in scene.regions().iter().zip(&labels.maps) {
        let uri = doc.images[region.image].uri.clone().unwrap();
        let semantic = uri.replace(".png", "_semantic.png");
        let want = image::open(dir.path().join(&semantic))
            .unwrap()
            .into_luma8();
        assert_eq!((map.width, map.height), want.dimensions(), "{semantic}");
        assert!(map.labels == want.as_raw().as_slice(), "{semantic} differs");
        classes.extend(map.labels.iter().copied());
    }
    // The atlases hold every class but the sky.
    assert!(classes.len() >= 8, "{classes:?}");
}

fn vertex(position: [f32; 3], uv: [f32; 2]) -> RasterVertex {
    RasterVertex {
        position,
        uv,
        semantic: 0,
    }
}

/// A 20 m ground square (UV left half) and a 10 m wall on its edge (UV right half), one
/// texture: grey on the left except a green patch, brick red on the right.
#[test]
fn unlabelled_scenes_get_the_heuristic() {
    let vertices = vec![
        vertex([-10.0, 0.0, -10.0], [0.0, 0.0]),
        vertex([10.0, 0.0, -10.0], [0.5, 0.0]),
        vertex([10.0, 0.0, 10.0], [0.5, 1.0]),
        vertex([-10.0, 0.0, 10.0], [0.0, 1.0]),
        vertex([-10.0, 0.0, -10.0], [0.5, 1.0]),
        vertex([10.0, 0.0, -10.0], [1.0, 1.0]),
        vertex([10.0, 10.0, -10.0], [1.0, 0.0]),
        vertex([-10.0, 10.0, -10.0], [0.5, 0.0]),
    ];
    let chunk = Chunk {
        vertices,
        indices: vec![0, 1, 2, 0, 2, 3, 4, 5, 6, 4, 6, 7],
        region: 0,
        triangle_base: 0,
        bounds: Aabb::EMPTY,
    };
    let texture = image::RgbaImage::from_fn(32, 16, |x, y| {
        image::Rgba(match x {
            0..=15 if (2..6).contains(&x) && (2..6).contains(&y) => [60, 140, 50, 255],
            0..=15 => [128, 126, 124, 255],
            _ => [170, 80, 60, 255],
        })
    });
    let scene = RenderScene::from_chunks(vec![chunk], vec![texture]).unwrap();
    let labels = label_scene(&scene, &ClassMap::default()).unwrap();
    assert_eq!(labels.summary(), "heuristic");
    assert_eq!(labels.sources[0], BTreeSet::from([Source::Heuristic]));
    let map = &labels.maps[0];
    let at = |x: u32, y: u32| map.labels[(y * map.width + x) as usize];
    assert_eq!(at(10, 10), Class::Road as u8);
    assert_eq!(at(3, 3), Class::Plant as u8);
    assert_eq!(at(24, 8), Class::Building as u8);
}

/// A glTF made by 3d-tiles-tools (`tools/fixtures/mesh_features.mjs`): a feature ID attribute
/// whose property table names the classes 'grass' (the UV left half) and 'car' (the right).
#[test]
fn mesh_features_give_their_classes() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/mesh_features.glb");
    let scene = RenderScene::open(&path).unwrap();
    let labels = label_scene(&scene, &ClassMap::default()).unwrap();
    assert_eq!(labels.summary(), "mesh_features");
    let map = &labels.maps[0];
    let at = |x: u32, y: u32| map.labels[(y * map.width + x) as usize];
    assert_eq!((map.width, map.height), (16, 16));
    assert_eq!(at(3, 8), Class::Plant as u8);
    assert_eq!(at(12, 8), Class::Car as u8);
    // The user's class map comes before the name table.
    let json = serde_json::json!({"grass": "road"});
    let mapped = label_scene(&scene, &ClassMap::from_json(&json).unwrap()).unwrap();
    assert_eq!(mapped.maps[0].labels[8 * 16 + 3], Class::Road as u8);
}

/// A real glTF with no labels (assimp-testmodels' BoxTextured: material "Texture", mesh
/// "Mesh"): the heuristic labels it, and a class map naming its material takes over.
#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs Debian's assimp-testmodels (tools/setup.sh); CI runs it"
)]
fn names_come_from_the_class_map_before_the_heuristic() {
    let path =
        std::path::Path::new("/usr/share/assimp/models/glTF2/BoxTextured-glTF/BoxTextured.gltf");
    let scene = RenderScene::open(path).expect("assimp-testmodels (tools/setup.sh installs it)");
    let labels = label_scene(&scene, &ClassMap::default()).unwrap();
    assert_eq!(labels.summary(), "heuristic");
    let json = serde_json::json!({"texture": "car"});
    let named = label_scene(&scene, &ClassMap::from_json(&json).unwrap()).unwrap();
    assert_eq!(named.summary(), "names");
    let map = &named.maps[0];
    let cars = map
        .labels
        .iter()
        .filter(|&&l| l == Class::Car as u8)
        .count();
    let others = map
        .labels
        .iter()
        .filter(|&&l| l != 0 && l != Class::Car as u8)
        .count();
    assert!(
        cars > 0 && others == 0,
        "{cars} car texels, {others} others"
    );
}
