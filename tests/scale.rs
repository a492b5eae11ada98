//! Real scenes without a GPU: a tileset that mixes textured and untextured glbs opens in every
//! command, its untextured meshes skipped and counted; grids are sized from each texture.

mod scenes;

use std::process::Command;

use stylecity::field::{FieldConfig, RegionGrid};
use stylecity::scene::RenderScene;
use stylecity_tiles::Scene;

use scenes::{mixed_tileset, BOX_TRIANGLES};

fn stylecity() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stylecity"))
}

fn stdout_of(cmd: &mut Command) -> String {
    let run = cmd.output().expect("run stylecity");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    String::from_utf8_lossy(&run.stdout).into_owned()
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

#[test]
fn plan_and_tiles_info_read_the_mixed_tileset() {
    let dir = tempfile::tempdir().unwrap();
    let set = mixed_tileset(dir.path());
    let line = stdout_of(
        stylecity()
            .args(["plan", "--scene"])
            .arg(&set)
            .arg("--out")
            .arg(dir.path().join("views.json"))
            .args(["--pivots", "3", "--regions", "2", "--levels", "2"])
            .args(["--views-per-level", "6,8", "--no-coverage"]),
    );
    assert!(line.contains("skipped_meshes=1"), "{line}");
    assert!(line.contains("regions=2"), "{line}");

    let line = stdout_of(stylecity().args(["tiles", "info"]).arg(&set));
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
    for (w, h) in [(1024u32, 1024u32), (640, 480), (250, 250), (7, 3)] {
        for budget in [0.1, 0.5, 2.0] {
            let g = cfg.grid_for_texels(w, h, budget);
            assert_eq!(g.finest_resolution, w.max(h).max(16));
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
        let mut c = stylecity();
        if cmd == "field" {
            c.args(["field", "fit", "--help"]);
        } else {
            c.args([cmd, "--help"]);
        }
        let help = stdout_of(&mut c);
        for f in flags {
            assert!(help.contains(f), "{cmd} --help lacks {f}:\n{help}");
        }
    }
}
