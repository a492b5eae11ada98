mod common;

use common::*;
use stylecity_tiles::obj::ObjScene;
use stylecity_tiles::{copy, Error, Scene};

const OBJ: &str = "mtllib city.mtl\n\
v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\n\
vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
vn 0 0 1\n\
usemtl facade\n\
f 1/1/1 2/2/1 3/3/1 4/4/1\n\
usemtl roof\n\
f -4/-3/-1 5/2/1 -3/-2/-1\n";

const MTL: &str =
    "newmtl facade\nKd 1 1 1\nmap_Kd atlas.png\nnewmtl roof\nmap_Kd -s 1 1 1 atlas.png\n";

#[test]
fn obj_atlas_reads_groups_and_round_trips() {
    let dir = scratch("obj");
    write(&dir, "in/city.obj", OBJ.as_bytes());
    write(&dir, "in/city.mtl", MTL.as_bytes());
    write(&dir, "in/atlas.png", &png(16, 8, 3));
    write(&dir, "in/seg_texture_index.png", &png(16, 8, 9));
    let o = ObjScene::open(&dir.join("in/city.obj")).unwrap();
    assert_eq!(o.textures, vec!["atlas.png"]);
    assert_eq!(o.semantic_texture.as_deref(), Some("seg_texture_index.png"));
    assert_eq!(o.meshes.len(), 2);
    let facade = &o.meshes[0];
    assert_eq!(facade.indices, vec![0, 1, 2, 0, 2, 3]);
    // OBJ's v runs up, glTF's down.
    assert_eq!(facade.uvs.as_ref().unwrap()[2], [1.0, 0.0]);
    assert_eq!(
        o.meshes[1].positions,
        vec![[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 1.0, 0.0]]
    );
    assert_eq!(o.meshes[1].base_color_image, Some(0));
    let s = Scene::open(&dir.join("in/city.obj"))
        .unwrap()
        .summary()
        .unwrap();
    assert_eq!(
        (s.format.as_str(), s.triangles, s.textures, s.texels),
        ("obj", 3, 1, 128)
    );

    let r = copy(
        &dir.join("in/city.obj"),
        &dir.join("out"),
        &mut |id, mut img| {
            assert_eq!(id.uri.as_deref(), Some("atlas.png"));
            img.put_pixel(0, 0, image::Rgba([9, 9, 9, 9]));
            Ok(img)
        },
    )
    .unwrap();
    assert_eq!(r.images_replaced, 1);
    for f in ["city.obj", "city.mtl", "seg_texture_index.png"] {
        assert_eq!(
            std::fs::read(dir.join("in").join(f)).unwrap(),
            std::fs::read(dir.join("out").join(f)).unwrap()
        );
    }
    let out = ObjScene::open(&dir.join("out/city.obj")).unwrap();
    assert_eq!(
        out.decode_texture(0).unwrap().get_pixel(0, 0).0,
        [9, 9, 9, 9]
    );
    assert_eq!(out.meshes, o.meshes);
}

#[test]
fn malformed_obj_gives_errors() {
    let dir = scratch("obj_bad");
    for (text, needle) in [
        ("v 0 0 0\nf 1 2 3\n", "out of range"),
        ("v 0 0\n", "at least 3"),
        ("v 0 0 x\n", "not a number"),
        ("v 0 0 0\nf 1 1\n", "at least 3 corners"),
        ("mtllib ../x.mtl\n", "leaves the scene folder"),
    ] {
        write(&dir, "m.obj", text.as_bytes());
        let e = ObjScene::open(&dir.join("m.obj")).err().unwrap();
        assert!(e.to_string().contains(needle), "{text:?}: {e}");
        assert!(matches!(
            e,
            Error::Malformed { .. } | Error::UnsafePath { .. }
        ));
    }
}

#[test]
#[ignore = "needs assimp-testmodels (/usr/share/assimp/models); tools/test.sh runs it"]
fn assimp_obj_samples_parse() {
    let root = assimp_models("OBJ");
    let o = ObjScene::open(&root.join("spider.obj")).unwrap();
    assert!(o.meshes.iter().map(|m| m.triangle_count()).sum::<usize>() > 100);
    assert!(!o.textures.is_empty());
}
