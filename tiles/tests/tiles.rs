mod common;

use common::*;
use serde_json::json;
use std::path::Path;
use stylecity_tiles::content::{self, ContentData};
use stylecity_tiles::{copy, Error, Filter, Refine, Scene, Tileset};

fn identity(
    _: &stylecity_tiles::ImageId,
    img: stylecity_tiles::RgbaImage,
) -> Result<stylecity_tiles::RgbaImage, stylecity_tiles::CallbackError> {
    Ok(img)
}

/// A 1.1 tileset: b3dm root (RTC_CENTER) with a translated child holding glb + pnts in
/// `contents[]`, a legacy `url` cmpt child, a gzip b3dm child, and an external tileset.
fn explicit_set(dir: &Path) {
    let g = glb(&Spec::default());
    write(dir, "in/root.b3dm", &b3dm(&g, [100.0, 0.0, 0.0]));
    write(dir, "in/a/model.glb", &g);
    write(dir, "in/a/points.pnts", &pnts());
    write(
        dir,
        "in/c.cmpt",
        &cmpt(&[b3dm(&g, [0.0; 3]), pnts(), i3dm_uri("trees/tree.gltf")]),
    );
    let (mut tree, tree_bin) = gltf_parts(&Spec::default());
    tree["buffers"][0]["uri"] = json!("tree.bin");
    write(
        dir,
        "in/trees/tree.gltf",
        &serde_json::to_vec(&tree).unwrap(),
    );
    write(dir, "in/trees/tree.bin", &tree_bin);
    write(dir, "in/z.b3dm", &gzip(&b3dm(&g, [0.0; 3])));
    write(dir, "in/ext/tileset.json", &serde_json::to_vec(&json!({
        "asset": {"version": "1.0"}, "geometricError": 5.0,
        "root": tile(sphere(), 5.0, Some("../root.b3dm"), vec![tile(sphere(), 0.0, Some("leaf.glb"), vec![])])
    })).unwrap());
    write(dir, "in/ext/leaf.glb", &g);
    let mut child = tile(
        json!({"box": [0,0,0, 1,0,0, 0,1,0, 0,0,1]}),
        1.0,
        None,
        vec![],
    );
    child["transform"] = json!([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 0, 0, 1]);
    child["contents"] = json!([{"uri": "a/model.glb"}, {"uri": "a/points.pnts"}]);
    child["refine"] = json!("ADD");
    let mut legacy = tile(sphere(), 1.0, None, vec![]);
    legacy["content"] = json!({"url": "c.cmpt"});
    let mut root = tile(
        json!({"sphere": [0.0, 0.0, 0.0, 1000.0]}),
        100.0,
        Some("root.b3dm"),
        vec![
            child,
            legacy,
            tile(sphere(), 1.0, Some("z.b3dm"), vec![]),
            tile(sphere(), 10.0, Some("ext/tileset.json"), vec![]),
        ],
    );
    root["transform"] = json!([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 7, 1]);
    write(
        dir,
        "in/tileset.json",
        &serde_json::to_vec_pretty(&json!({
            "asset": {"version": "1.1"}, "geometricError": 200.0, "root": root
        }))
        .unwrap(),
    );
}

#[test]
fn explicit_tileset_traversal_and_summary() {
    let dir = scratch("explicit");
    explicit_set(&dir);
    let set = Tileset::open(&dir.join("in/tileset.json")).unwrap();
    assert_eq!(set.version(), Some("1.1"));
    let tiles: Vec<_> = set.tiles(Filter::All).collect::<Result<_, _>>().unwrap();
    assert_eq!(tiles.len(), 7);
    let levels: Vec<u32> = tiles.iter().map(|t| t.level).collect();
    assert_eq!(levels, vec![0, 1, 1, 1, 1, 2, 3]);
    // Chained transforms: root z=7, child x=5.
    assert_eq!((tiles[1].transform[12], tiles[1].transform[14]), (5.0, 7.0));
    assert_eq!(tiles[1].refine, Refine::Add);
    // Inherited refine (root default REPLACE) and legacy url.
    assert_eq!(tiles[2].refine, Refine::Replace);
    assert_eq!(tiles[2].contents, vec!["c.cmpt"]);
    assert_eq!(tiles[1].contents, vec!["a/model.glb", "a/points.pnts"]);
    // External tileset root is a child; its `../root.b3dm` resolves inside the root folder.
    assert_eq!(tiles[5].contents, vec!["root.b3dm"]);
    assert_eq!(tiles[6].contents, vec!["ext/leaf.glb"]);
    assert!(!tiles[4].leaf && tiles[6].leaf);
    let leaves = set.tiles(Filter::Leaves).count();
    assert_eq!(leaves, 4);
    assert_eq!(set.tiles(Filter::Level(1)).count(), 4);
    let near = set
        .tiles(Filter::Intersects {
            min: [500.0, 0.0, 0.0],
            max: [600.0, 10.0, 10.0],
        })
        .filter_map(Result::ok)
        .count();
    assert_eq!(near, 1);
    let near = set
        .tiles(Filter::Intersects {
            min: [5.5, 0.0, 7.0],
            max: [6.0, 0.5, 7.5],
        })
        .filter_map(Result::ok)
        .count();
    assert_eq!(near, 7);
    // Regions are geographic: their box is Earth-centred, whatever the transform.
    let r = stylecity_tiles::BoundingVolume::Region([-0.1, 0.6, -0.09, 0.61, 0.0, 50.0]);
    let (lo, hi) = r.world_aabb(&stylecity_tiles::mesh::IDENTITY);
    assert!(
        lo[0] > 5.1e6 && hi[0] < 5.3e6 && lo[2] > 3.5e6 && hi[2] < 3.7e6,
        "{lo:?} {hi:?}"
    );

    // Meshes: RTC_CENTER then Y-up→Z-up then the tile transform, node translation x=10.
    let m = set.tile_meshes(&tiles[0]).unwrap();
    let p = stylecity_tiles::mesh::transform_point(&m[0].transform, [0.0, 1.0, 0.0]);
    assert_eq!(p, [110.0, 0.0, 8.0]);

    let s = Scene::open(&dir.join("in")).unwrap().summary().unwrap();
    assert_eq!(s.tiles, 7);
    assert_eq!(s.tiles_per_level, vec![1, 4, 1, 1]);
    assert_eq!(s.contents.get("b3dm"), Some(&2));
    assert_eq!(s.contents.get("glb"), Some(&2));
    assert_eq!(s.contents.get("cmpt"), Some(&1));
    assert_eq!(s.contents.get("pnts"), Some(&1));
    assert_eq!(s.contents.get("cmpt.i3dm"), Some(&1));
    // root.b3dm counted once though two tiles use it: b3dm×2, glb×2, cmpt's b3dm.
    assert_eq!(s.triangles, 2 * 5);
    assert_eq!(s.textures, 5);
    assert!(s
        .line()
        .starts_with("format=3dtiles version=1.1 tiles=7 levels=4"));
    assert!(serde_json::to_string(&s)
        .unwrap()
        .contains("\"tiles_per_level\":[1,4,1,1]"));
}

#[test]
fn tileset_copy_keeps_tree_containers_and_geometry() {
    let dir = scratch("copy");
    explicit_set(&dir);
    let mut calls = Vec::new();
    let r = copy(
        &dir.join("in/tileset.json"),
        &dir.join("out"),
        &mut |id, mut img| {
            calls.push(id.file.clone());
            img.put_pixel(0, 0, image::Rgba([1, 2, 3, 4]));
            Ok(img)
        },
    )
    .unwrap();
    assert_eq!(r.images_replaced, 5);
    let read = |p: &str| std::fs::read(dir.join(p)).unwrap();
    assert_eq!(read("in/tileset.json"), read("out/tileset.json"));
    assert_eq!(read("in/ext/tileset.json"), read("out/ext/tileset.json"));
    assert_eq!(read("in/a/points.pnts"), read("out/a/points.pnts"));
    // The i3dm inside the composite, and the model it names, come through untouched.
    assert_eq!(read("in/trees/tree.gltf"), read("out/trees/tree.gltf"));
    assert_eq!(read("in/trees/tree.bin"), read("out/trees/tree.bin"));
    let z = read("out/z.b3dm");
    assert_eq!(&z[..2], &[0x1f, 0x8b], "gzip kept");
    let a = Tileset::open(&dir.join("in/tileset.json")).unwrap();
    let b = Tileset::open(&dir.join("out/tileset.json")).unwrap();
    let ta: Vec<_> = a.tiles(Filter::All).map(Result::unwrap).collect();
    let tb: Vec<_> = b.tiles(Filter::All).map(Result::unwrap).collect();
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(&tb) {
        assert_eq!(
            (x.level, x.geometric_error, x.transform, &x.contents),
            (y.level, y.geometric_error, y.transform, &y.contents)
        );
        assert_eq!(a.tile_meshes(x).unwrap(), b.tile_meshes(y).unwrap());
        for rel in &x.contents {
            let (ca, cb) = (a.load_content(rel).unwrap(), b.load_content(rel).unwrap());
            assert_eq!(
                (ca.data.kind(), ca.gzip),
                (cb.data.kind(), cb.gzip),
                "{rel}"
            );
            if let (ContentData::B3dm { tables: t1, .. }, ContentData::B3dm { tables: t2, .. }) =
                (&ca.data, &cb.data)
            {
                assert_eq!(t1, t2, "b3dm tables verbatim");
            }
            for ((aa, _), (ab, _)) in ca.data.assets(false).iter().zip(cb.data.assets(false)) {
                for i in ab.base_color_images().unwrap() {
                    assert_eq!(ab.decode_image(i).unwrap().get_pixel(0, 0).0, [1, 2, 3, 4]);
                    assert_ne!(aa.decode_image(i).unwrap().get_pixel(0, 0).0, [1, 2, 3, 4]);
                }
            }
        }
    }
    let c = read("out/c.cmpt");
    assert_eq!(
        u32::from_le_bytes(c[8..12].try_into().unwrap()) as usize,
        c.len()
    );
}

#[test]
fn cyclic_external_tilesets_are_refused() {
    let dir = scratch("cycle");
    let set = |other: &str| {
        serde_json::to_vec(&json!({"asset": {"version": "1.0"}, "geometricError": 1.0, "root": tile(sphere(), 1.0, Some(other), vec![])})).unwrap()
    };
    write(&dir, "a.json", &set("b.json"));
    write(&dir, "b.json", &set("a.json"));
    let e = Tileset::open(&dir.join("a.json"))
        .unwrap()
        .tiles(Filter::All)
        .find_map(Result::err)
        .unwrap();
    assert!(matches!(e, Error::Cycle { .. }), "{e}");
    assert!(e.to_string().contains("a.json -> b.json -> a.json"));
    let e = Scene::open(&dir.join("a.json"))
        .unwrap()
        .summary()
        .unwrap_err();
    assert!(matches!(e, Error::Cycle { .. }));
}

#[test]
fn content_uri_escaping_the_folder_is_refused() {
    let dir = scratch("escape");
    write(&dir, "secret.b3dm", &b3dm(&glb(&Spec::default()), [0.0; 3]));
    for uri in [
        "../secret.b3dm",
        "/tmp/x.b3dm",
        "https://example.com/x.b3dm",
    ] {
        write(&dir, "set/tileset.json", &serde_json::to_vec(&json!({"asset": {"version": "1.0"}, "geometricError": 1.0, "root": tile(sphere(), 1.0, Some(uri), vec![])})).unwrap());
        let e = Scene::open(&dir.join("set"))
            .unwrap()
            .summary()
            .unwrap_err();
        assert!(matches!(e, Error::UnsafePath { .. }), "{uri}: {e}");
        let e = copy(
            &dir.join("set/tileset.json"),
            &dir.join("out"),
            &mut identity,
        )
        .unwrap_err();
        assert!(matches!(e, Error::UnsafePath { .. }), "{uri}: {e}");
    }
    assert!(!dir.join("out/secret.b3dm").exists());
}

#[test]
fn malformed_containers_give_errors_not_panics() {
    let g = glb(&Spec::default());
    let good = b3dm(&g, [1.0, 2.0, 3.0]);
    let root = Path::new("/nonexistent");
    let parse = |b: Vec<u8>| content::parse(b, root, "t.b3dm");
    assert!(parse(good.clone()).is_ok());
    for n in 0..good.len() {
        let _ = parse(good[..n].to_vec());
    }
    for (at, v) in [
        (8, u32::MAX),
        (12, 1 << 30),
        (20, 1 << 30),
        (12, good.len() as u32),
    ] {
        let mut b = good.clone();
        b[at..at + 4].copy_from_slice(&v.to_le_bytes());
        assert!(parse(b).is_err(), "header lie at {at}");
    }
    let c = cmpt(std::slice::from_ref(&good));
    for n in 0..c.len() {
        let _ = parse(c[..n].to_vec());
    }
    let mut lie = c.clone();
    lie[12..16].copy_from_slice(&1000u32.to_le_bytes());
    assert!(parse(lie).is_err());
    // Composites nested thousands deep are refused, not recursed into.
    let mut deep = pnts();
    for _ in 0..5000 {
        deep = cmpt(&[deep]);
    }
    assert!(matches!(parse(deep), Err(Error::Unsupported { .. })));
    assert!(parse(gzip(&good)).is_err(), "parse expects inflated bytes");
    assert!(content::gunzip_if_needed(gzip(&good)[..20].to_vec(), "t").is_err());
    // Bad tileset JSON.
    let dir = scratch("badjson");
    write(&dir, "tileset.json", b"{\"asset\": ");
    assert!(matches!(
        Scene::open(&dir.join("tileset.json")),
        Err(Error::Json { .. })
    ));
    write(
        &dir,
        "tileset.json",
        br#"{"asset": {"version": "1.0"}, "root": {"geometricError": 1}}"#,
    );
    assert!(Tileset::open(&dir.join("tileset.json"))
        .unwrap()
        .tiles(Filter::All)
        .next()
        .unwrap()
        .is_err());
}

fn bits(n: usize, set: &[usize]) -> Vec<u8> {
    let mut b = vec![0u8; n.div_ceil(8)];
    for &i in set {
        b[i / 8] |= 1 << (i % 8);
    }
    b
}

/// Binary subtree: JSON chunk + binary chunk holding bitstreams.
fn subtree_bin(tile_bits: &[u8], content_bits: &[u8], child: serde_json::Value) -> Vec<u8> {
    let mut bin = tile_bits.to_vec();
    bin.resize(8, 0);
    let coff = bin.len();
    bin.extend(content_bits);
    bin.resize(16, 0);
    let j = json!({
        "buffers": [{"byteLength": bin.len()}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": tile_bits.len()}, {"buffer": 0, "byteOffset": coff, "byteLength": content_bits.len()}],
        "tileAvailability": {"bitstream": 0},
        "contentAvailability": [{"bitstream": 1}],
        "childSubtreeAvailability": child
    });
    let mut js = serde_json::to_vec(&j).unwrap();
    js.resize(js.len().next_multiple_of(8), b' ');
    let mut out = b"subt".to_vec();
    out.extend(1u32.to_le_bytes());
    out.extend((js.len() as u64).to_le_bytes());
    out.extend((bin.len() as u64).to_le_bytes());
    out.extend(js);
    out.extend(bin);
    out
}

#[test]
fn implicit_quadtree_with_binary_and_json_subtrees() {
    let dir = scratch("implicit");
    let g = glb(&Spec::default());
    // Subtree levels 2: tiles 0 (root) and level-1 children 0 and 3 available; content on root
    // and child 3; child subtree under level-2 tile (2,3,3) (Morton 15) available.
    let tiles = bits(5, &[0, 1, 4]);
    let contents = bits(5, &[0, 4]);
    // Three bitstreams in the binary chunk: tiles, content, child subtrees.
    let mut bin = tiles.clone();
    bin.resize(8, 0);
    bin.extend(&contents);
    bin.resize(16, 0);
    bin.extend(bits(16, &[15]));
    let j = json!({
        "buffers": [{"byteLength": bin.len()}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 1}, {"buffer": 0, "byteOffset": 8, "byteLength": 1}, {"buffer": 0, "byteOffset": 16, "byteLength": 2}],
        "tileAvailability": {"bitstream": 0},
        "contentAvailability": [{"bitstream": 1}],
        "childSubtreeAvailability": {"bitstream": 2}
    });
    let mut js = serde_json::to_vec(&j).unwrap();
    js.resize(js.len().next_multiple_of(8), b' ');
    let mut st = b"subt".to_vec();
    st.extend(1u32.to_le_bytes());
    st.extend((js.len() as u64).to_le_bytes());
    st.extend((bin.len() as u64).to_le_bytes());
    st.extend(js);
    st.extend(bin);
    write(&dir, "in/subtrees/0.0.0.subtree", &st);
    // The child subtree at (2,3,3) is a JSON subtree (same name template, sniffed by content) with constants: all tiles and contents,
    // but availableLevels=3 stops at its root.
    write(&dir, "in/subtrees/2.3.3.subtree", &serde_json::to_vec(&json!({
        "tileAvailability": {"constant": 1}, "contentAvailability": [{"constant": 1}], "childSubtreeAvailability": {"constant": 0}
    })).unwrap());
    for rel in ["0/0/0", "1/1/1", "2/3/3"] {
        write(&dir, &format!("in/content/{rel}.glb"), &g);
    }
    let mut root = tile(
        json!({"box": [0,0,0, 4,0,0, 0,4,0, 0,0,1]}),
        64.0,
        Some("content/{level}/{x}/{y}.glb"),
        vec![],
    );
    root["implicitTiling"] = json!({"subdivisionScheme": "QUADTREE", "subtreeLevels": 2, "availableLevels": 3, "subtrees": {"uri": "subtrees/{level}.{x}.{y}.subtree"}});
    root["refine"] = json!("ADD");
    write(
        &dir,
        "in/tileset.json",
        &serde_json::to_vec(
            &json!({"asset": {"version": "1.1"}, "geometricError": 100.0, "root": root}),
        )
        .unwrap(),
    );
    let set = Tileset::open(&dir.join("in/tileset.json")).unwrap();
    let t: Vec<_> = set.tiles(Filter::All).collect::<Result<_, _>>().unwrap();
    let ids: Vec<(u32, Vec<String>, bool)> = t
        .iter()
        .map(|t| (t.level, t.contents.clone(), t.leaf))
        .collect();
    assert_eq!(
        ids,
        vec![
            (0, vec!["content/0/0/0.glb".to_string()], false),
            (1, vec![], true),
            (1, vec!["content/1/1/1.glb".to_string()], false),
            (2, vec!["content/2/3/3.glb".to_string()], true),
        ]
    );
    assert_eq!(t[2].geometric_error, 32.0);
    assert_eq!(t[2].refine, Refine::Add);
    let stylecity_tiles::BoundingVolume::Box(b) = t[3].bounding_volume else {
        panic!()
    };
    assert_eq!(&b[..6], &[3.0, 3.0, 0.0, 1.0, 0.0, 0.0]);
    let s = Scene::open(&dir.join("in")).unwrap().summary().unwrap();
    assert_eq!(
        (s.tiles, s.tiles_per_level.clone(), s.triangles),
        (4, vec![1, 2, 1], 6)
    );

    copy(&dir.join("in"), &dir.join("out"), &mut identity).unwrap();
    for f in [
        "tileset.json",
        "subtrees/0.0.0.subtree",
        "subtrees/2.3.3.subtree",
    ] {
        assert_eq!(
            std::fs::read(dir.join("in").join(f)).unwrap(),
            std::fs::read(dir.join("out").join(f)).unwrap(),
            "{f}"
        );
    }
    assert!(dir.join("out/content/2/3/3.glb").is_file());
    // A bitstream too short for the subtree's shape is an error.
    let short = subtree_bin(&[1], &[1], json!({"constant": 0}));
    assert!(stylecity_tiles::implicit::parse_subtree(
        &short[..short.len() - 16],
        Path::new("/x"),
        "s",
        4,
        2
    )
    .is_err());
    for n in 0..st.len() {
        let _ = stylecity_tiles::implicit::parse_subtree(&st[..n], Path::new("/x"), "s", 4, 2);
    }
}

#[test]
fn implicit_octree_with_region_and_constant_availability() {
    let dir = scratch("octree");
    let g = glb(&Spec::default());
    write(
        &dir,
        "in/st/0/0/0/0.json",
        &serde_json::to_vec(&json!({
            "tileAvailability": {"constant": 1},
            "contentAvailability": [{"constant": 1}],
            "childSubtreeAvailability": {"constant": 0}
        }))
        .unwrap(),
    );
    for c in 0..8u32 {
        write(
            &dir,
            &format!("in/c/1/{}/{}/{}.glb", c & 1, c >> 1 & 1, c >> 2 & 1),
            &g,
        );
    }
    write(&dir, "in/c/0/0/0/0.glb", &g);
    let mut root = tile(
        json!({"region": [0.0, 0.0, 0.4, 0.2, 0.0, 100.0]}),
        8.0,
        Some("c/{level}/{x}/{y}/{z}.glb"),
        vec![],
    );
    // The pre-1.1 extension form, with maximumLevel.
    root["extensions"] = json!({"3DTILES_implicit_tiling": {"subdivisionScheme": "OCTREE", "subtreeLevels": 2, "maximumLevel": 1, "subtrees": {"uri": "st/{level}/{x}/{y}/{z}.json"}}});
    write(
        &dir,
        "in/tileset.json",
        &serde_json::to_vec(
            &json!({"asset": {"version": "1.0"}, "geometricError": 16.0, "root": root}),
        )
        .unwrap(),
    );
    let set = Tileset::open(&dir.join("in/tileset.json")).unwrap();
    let t: Vec<_> = set.tiles(Filter::All).collect::<Result<_, _>>().unwrap();
    assert_eq!(t.len(), 9);
    assert_eq!(set.tiles(Filter::Leaves).count(), 8);
    let last = t.iter().find(|t| t.contents == ["c/1/1/1/1.glb"]).unwrap();
    assert_eq!(
        last.bounding_volume,
        stylecity_tiles::BoundingVolume::Region([0.2, 0.1, 0.4, 0.2, 50.0, 100.0])
    );
    assert_eq!(last.geometric_error, 4.0);
    let s = Scene::open(&dir.join("in")).unwrap().summary().unwrap();
    assert_eq!((s.tiles_per_level.clone(), s.triangles), (vec![1, 8], 18));
    copy(&dir.join("in"), &dir.join("out"), &mut identity).unwrap();
    assert!(dir.join("out/st/0/0/0/0.json").is_file() && dir.join("out/c/1/1/1/1.glb").is_file());
}

/// Third-party tiles written by py3dtiles.
#[test]
fn py3dtiles_fixtures_summarise_and_copy() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/py3dtiles");
    let s = Scene::open(&fixtures.join("tileset_with_extension.json"))
        .unwrap()
        .summary()
        .unwrap();
    assert_eq!(
        (s.tiles, s.triangles, s.contents.get("b3dm")),
        (1, 59, Some(&1))
    );
    assert!(s.extensions.contains("Test"));
    let s = Scene::open(&fixtures.join("tiles"))
        .unwrap()
        .summary()
        .unwrap();
    assert_eq!(
        (s.tiles, s.tiles_per_level.clone(), s.contents.get("pnts")),
        (4, vec![1, 3], Some(&4))
    );
    let b = std::fs::read(fixtures.join("buildings.b3dm")).unwrap();
    let c = content::parse(b, &fixtures, "buildings.b3dm").unwrap();
    assert_eq!(
        c.assets(false)[0].0.meshes().unwrap()[0].triangle_count(),
        59
    );

    let dir = scratch("py3dtiles");
    copy(
        &fixtures.join("tileset_with_extension.json"),
        &dir.join("out"),
        &mut identity,
    )
    .unwrap();
    let a = Tileset::open(&fixtures.join("tileset_with_extension.json")).unwrap();
    let b = Tileset::open(&dir.join("out/tileset_with_extension.json")).unwrap();
    let (ta, tb) = (
        a.tiles(Filter::All).next().unwrap().unwrap(),
        b.tiles(Filter::All).next().unwrap().unwrap(),
    );
    assert_eq!(a.tile_meshes(&ta).unwrap(), b.tile_meshes(&tb).unwrap());
    let (ca, cb) = (
        a.load_content(&ta.contents[0]).unwrap(),
        b.load_content(&tb.contents[0]).unwrap(),
    );
    let (ContentData::B3dm { tables: t1, .. }, ContentData::B3dm { tables: t2, .. }) =
        (&ca.data, &cb.data)
    else {
        panic!("not b3dm")
    };
    assert_eq!(t1, t2);
    copy(&fixtures.join("tiles"), &dir.join("pnts"), &mut identity).unwrap();
    for f in ["tileset.json", "r.pnts", "r7.pnts"] {
        assert_eq!(
            std::fs::read(fixtures.join("tiles").join(f)).unwrap(),
            std::fs::read(dir.join("pnts").join(f)).unwrap()
        );
    }
}

/// A tileset written by CesiumGS's 3d-tiles-tools (b3dm, glb, i3dm), plain and gzipped.
#[test]
fn tilesets_from_3d_tiles_tools_round_trip() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ctt");
    let dir = scratch("ctt");
    for set in ["set", "setgz"] {
        let s = Scene::open(&fixtures.join(set)).unwrap().summary().unwrap();
        assert_eq!(
            (s.tiles, s.tiles_per_level.clone(), s.leaves),
            (4, vec![1, 3], 3),
            "{set}"
        );
        assert_eq!(
            (
                s.contents.get("b3dm"),
                s.contents.get("glb"),
                s.contents.get("i3dm")
            ),
            (Some(&1), Some(&1), Some(&1))
        );
        assert_eq!((s.triangles, s.textures, s.texels), (24, 2, 2 * 211 * 211));
        let r = copy(&fixtures.join(set), &dir.join(set), &mut |_, mut img| {
            img.put_pixel(0, 0, image::Rgba([0, 255, 0, 255]));
            Ok(img)
        })
        .unwrap();
        assert_eq!(r.images_replaced, 2);
        let a = Tileset::open(&fixtures.join(set).join("tileset.json")).unwrap();
        let b = Tileset::open(&dir.join(set).join("tileset.json")).unwrap();
        for (x, y) in a.tiles(Filter::All).zip(b.tiles(Filter::All)) {
            let (x, y) = (x.unwrap(), y.unwrap());
            assert_eq!(a.tile_meshes(&x).unwrap(), b.tile_meshes(&y).unwrap());
            for rel in &x.contents {
                assert_eq!(
                    a.load_content(rel).unwrap().gzip,
                    b.load_content(rel).unwrap().gzip
                );
            }
        }
        let read = |p: &Path| std::fs::read(p).unwrap();
        assert_eq!(
            read(&fixtures.join(set).join("tileset.json")),
            read(&dir.join(set).join("tileset.json"))
        );
        assert_eq!(
            read(&fixtures.join(set).join("box.i3dm")),
            read(&dir.join(set).join("box.i3dm"))
        );
    }
}

#[test]
fn scenes_and_tilesets_can_move_between_threads() {
    fn send<T: Send>() {}
    send::<Scene>();
    send::<Tileset>();
    send::<stylecity_tiles::Tiles<'static>>();
}
