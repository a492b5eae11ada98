//! Real scenes without a GPU: a tileset that mixes textured and untextured glbs opens in every
//! command, its untextured meshes skipped and counted; grids are sized from each texture.

#[path = "support/cli.rs"]
mod cli;
mod scenes;

use std::process::Command;

use stylecity::field::{FieldConfig, RegionGrid};
use stylecity::scene::RenderScene;
use stylecity_tiles::Scene;

use cli::stdout_of;
use scenes::{mixed_tileset, BOX_TRIANGLES};

fn stylecity() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stylecity"))
}

#[test]
fn mixed_tileset_opens_with_untextured_meshes_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let set = mixed_tileset(dir.path());
    let scene = RenderScene::open(&set).expect("open the mixed tileset");
    assert_eq!(scene.skipped_meshes, 1);
    assert_eq!(scene.skipped_triangles, BOX_TRIANGLES);
    assert_eq!(scene.triangle_count(), 2 * BOX_TRIANGLES);
    let mut regions: Vec<(String, u32, u32)> = scene
        .regions()
        .iter()
        .map(|r| (r.file.clone(), r.width, r.height))
        .collect();
    regions.sort();
    assert_eq!(
        regions,
        [
            ("child.glb".to_string(), 16, 16),
            ("textured.glb".to_string(), 64, 48)
        ]
    );
    for r in 0..regions.len() {
        let img = scene.decode_region_texture(r).expect("decode");
        assert_eq!(
            (img.width(), img.height()),
            (scene.regions()[r].width, scene.regions()[r].height)
        );
    }

    let summary = Scene::open(&set).unwrap().summary().unwrap();
    assert_eq!(summary.triangles, 3 * BOX_TRIANGLES as u64);
    assert_eq!(summary.untextured_triangles, BOX_TRIANGLES as u64);
    assert_eq!(summary.textures, 2);
}

/// Triangles with a NaN or infinite corner are left out and counted; a scene of nothing else
/// is refused with a message that says why, not restyled as an empty scene.
#[test]
fn non_finite_corners_are_left_out_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let glb = scenes::box_glb([0.0; 3], Some(&scenes::ramp_png(8, 8)));
    // The BIN chunk follows the header (12 bytes) and the JSON chunk; positions lead it.
    let json_len = u32::from_le_bytes(glb[12..16].try_into().unwrap()) as usize;
    let bin = 12 + 8 + json_len + 8;
    let with = |vertices: std::ops::Range<usize>, value: f32| {
        let mut g = glb.clone();
        for c in vertices.start * 3..vertices.end * 3 {
            g[bin + 4 * c..bin + 4 * c + 4].copy_from_slice(&value.to_le_bytes());
        }
        g
    };
    // The first face's four corners: its two triangles go.
    let path = dir.path().join("one_face.glb");
    std::fs::write(&path, with(0..4, f32::NAN)).unwrap();
    let scene = RenderScene::open(&path).unwrap();
    assert_eq!(scene.triangle_count(), BOX_TRIANGLES - 2);
    assert_eq!(scene.skipped_triangles, 2);
    assert!(scene.bounds.min.x.is_finite() && scene.bounds.max.x.is_finite());
    let path = dir.path().join("all.glb");
    std::fs::write(&path, with(0..24, f32::INFINITY)).unwrap();
    let Err(err) = RenderScene::open(&path) else {
        panic!("a box of infinite corners opened")
    };
    let err = err.to_string();
    assert!(err.contains("finite positions and UVs"), "{err}");
}

#[test]
fn plan_and_tiles_info_read_the_mixed_tileset() {
    let dir = tempfile::tempdir().unwrap();
    let set = mixed_tileset(dir.path());
    let (set, views) = (set.to_str().unwrap(), dir.path().join("views.json"));
    let line = stdout_of(&[
        "plan",
        "--scene",
        set,
        "--out",
        views.to_str().unwrap(),
        "--pivots",
        "3",
        "--regions",
        "2",
        "--levels",
        "2",
        "--views-per-level",
        "6,8",
        "--no-coverage",
    ]);
    assert!(line.contains("skipped_meshes=1"), "{line}");
    assert!(line.contains("regions=2"), "{line}");

    let line = stdout_of(&["tiles", "info", set]);
    assert!(
        line.contains(&format!("untextured_triangles={BOX_TRIANGLES}")),
        "{line}"
    );
}

/// The budget rule: finest level one cell per texel, the largest table within the budget.
#[test]
fn grids_follow_each_texture_and_the_budget() {
    let cfg = FieldConfig {
        levels: 16,
        features: 2,
        log2_table: 18,
        base_resolution: 16,
        ..FieldConfig::default()
    };
    // One cell per texel along each axis; under the base resolution (16), the base along the
    // longer side, and over the 65535 cells a level holds that many, in the texture's aspect
    // (rounded up).
    let sizes = [
        ((1024u32, 1024u32), [1024, 1024]),
        ((640, 480), [640, 480]),
        ((250, 250), [250, 250]),
        ((300, 1000), [300, 1000]),
        ((7, 3), [16, 7]),
        ((70_000, 100), [65_535, 94]),
    ];
    for ((w, h), finest) in sizes {
        for budget in [0.1, 0.5, 2.0] {
            let g = cfg.grid_for_texels(w, h, budget);
            assert_eq!(g.finest, finest, "{w}x{h}");
            let limit = budget * (w * h) as f64;
            let floats = |log2_table| cfg.grid_floats(RegionGrid { log2_table, ..g }) as f64;
            assert!((4..=18).contains(&g.log2_table), "{g:?}");
            // Within the budget (or at the smallest table), and one size up is over it, past
            // the cap, or no larger.
            assert!(
                g.log2_table == 4 || floats(g.log2_table) <= limit,
                "{w}x{h} {budget}: {g:?}"
            );
            let up = g.log2_table + 1;
            assert!(
                up > 18 || floats(up) > limit || floats(up) == floats(g.log2_table),
                "{w}x{h} {budget}: {g:?}"
            );
        }
    }
    // Bigger textures get bigger grids, and a bigger budget never a smaller one.
    let t = |w, b| cfg.grid_for_texels(w, w, b).log2_table;
    assert!(t(1024, 0.5) > t(128, 0.5));
    assert!(t(1024, 2.0) >= t(1024, 0.5));
}

#[test]
fn stylize_and_field_fit_have_the_flags_their_errors_name() {
    for (cmd, flags) in [
        (
            "stylize",
            &[
                "--field-budget",
                "--grid-levels",
                "--log2-table",
                "--gpu-budget-mib",
                "--distill-batch",
            ][..],
        ),
        ("field", &["--grid-levels", "--log2-table"][..]),
    ] {
        let help = if cmd == "field" {
            stdout_of(&["field", "fit", "--help"])
        } else {
            stdout_of(&[cmd, "--help"])
        };
        for f in flags {
            assert!(help.contains(f), "{cmd} --help lacks {f}:\n{help}");
        }
    }
}

/// A one-quad glTF whose base colour is the KTX2 file `ktx2` (through `KHR_texture_basisu`
/// alone), written into `dir` as `name.gltf`.
fn ktx2_quad(dir: &std::path::Path, name: &str, ktx2: &[u8]) -> std::path::PathBuf {
    let pos: [[f32; 3]; 4] = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ];
    let uv: [[f32; 2]; 4] = [[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]];
    let idx: [u16; 6] = [0, 1, 2, 0, 2, 3];
    let mut bin = bytemuck::cast_slice(&pos).to_vec();
    bin.extend_from_slice(bytemuck::cast_slice(&uv));
    bin.extend_from_slice(bytemuck::cast_slice(&idx));
    std::fs::write(dir.join(format!("{name}.bin")), &bin).unwrap();
    std::fs::write(dir.join(format!("{name}.ktx2")), ktx2).unwrap();
    let doc = serde_json::json!({
        "asset": {"version": "2.0"},
        "extensionsUsed": ["KHR_texture_basisu"],
        "extensionsRequired": ["KHR_texture_basisu"],
        "buffers": [{"uri": format!("{name}.bin"), "byteLength": bin.len()}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 48},
            {"buffer": 0, "byteOffset": 48, "byteLength": 32},
            {"buffer": 0, "byteOffset": 80, "byteLength": 12},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5123, "count": 6, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1},
                                    "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"extensions": {"KHR_texture_basisu": {"source": 0}}}],
        "images": [{"uri": format!("{name}.ktx2"), "mimeType": "image/ktx2"}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    });
    let path = dir.join(format!("{name}.gltf"));
    std::fs::write(&path, serde_json::to_vec(&doc).unwrap()).unwrap();
    path
}

/// A truncated KTX2 texture stops `tiles info` and `plan` with an error that names the file,
/// the image and the format; the same scene with the whole file reads.
#[test]
fn a_corrupt_ktx2_texture_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tiles/tests/fixtures/basisu/milk_etc1s.ktx2");
    let ktx2 = std::fs::read(fixture).unwrap();
    let good = ktx2_quad(dir.path(), "good", &ktx2);
    let line = stdout_of(&["tiles", "info", good.to_str().unwrap()]);
    // The fixture is 64×48.
    assert!(line.contains("texels=3072"), "{line}");
    let bad = ktx2_quad(dir.path(), "bad", &ktx2[..ktx2.len() / 2]);
    let views = dir.path().join("views.json");
    for args in [
        vec!["tiles".into(), "info".into(), bad.clone().into_os_string()],
        vec![
            "plan".into(),
            "--scene".into(),
            bad.clone().into_os_string(),
            "--out".into(),
            views.clone().into_os_string(),
            "--no-coverage".into(),
        ],
    ] {
        let run = stylecity().args(&args).output().unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success(), "{args:?} accepted a truncated KTX2");
        assert!(
            stderr.contains("bad.gltf: image 0: KTX2:"),
            "{args:?}: {stderr}"
        );
    }
}
