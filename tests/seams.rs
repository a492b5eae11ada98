//! The seam graph on scenes we did not hand-make: the generated tiled city (tiles with their own
//! textures, baked from the same atlases, so both sides of a tile border show the same texels)
//! assimp-testmodels' BoxTextured (a cube whose faces are separate UV charts) and the obj2tiles
//! duck (a photogrammetry-shaped tile set whose Draco tiles were quantized each in its own box).

use std::path::Path;

use stylecity::city::{generate_tiles, CityConfig, TilesConfig};
use stylecity::render::sampler::Texels;
use stylecity::scene::seam::{seam_delta, SeamConfig, SeamGraph};
use stylecity::scene::RenderScene;

/// Every pair's two sides sampled in the scene's original textures.
fn side_colours(scene: &RenderScene, g: &SeamGraph) -> Vec<[[f32; 3]; 2]> {
    let textures: Vec<Texels> = (0..scene.regions().len())
        .map(|r| Texels::from_rgba8(&scene.decode_region_texture(r).unwrap()))
        .collect();
    let at = |s: stylecity::scene::seam::SeamSide| {
        let r = s.region as usize;
        let wrap = scene.regions()[r].wrap;
        textures[r].sample(s.uv, wrap, stylecity::render::sampler::ColourSpace::Stored)
    };
    g.pairs.iter().map(|p| [at(p.a), at(p.b)]).collect()
}

/// `seam_delta` in the original textures over the pairs between two regions, and over the
/// same pairs' sides matched at random: where the graph joins the same surface, the first is
/// far below the second.
fn across_borders(scene: &RenderScene, g: &SeamGraph) -> (usize, f64, f64) {
    let colours = side_colours(scene, g);
    let across: Vec<[[f32; 3]; 2]> = (g.pairs.iter().zip(&colours))
        .filter(|(p, _)| p.a.region != p.b.region)
        .map(|(_, &c)| c)
        .collect();
    let matched = seam_delta(across.iter().copied());
    let shuffled = seam_delta(
        (0..across.len()).map(|i| [across[i][0], across[(i * 7919 + 13) % across.len()][1]]),
    );
    (across.len(), matched, shuffled)
}

#[test]
fn tile_borders_of_the_tiled_city_are_seams_whose_sides_agree() {
    let dir = tempfile::tempdir().unwrap();
    let city = CityConfig {
        texture_size: 256,
        ..CityConfig::default()
    };
    let tiles = TilesConfig {
        tiles_per_side: 2,
        lod_levels: 2,
        tile_texture_size: 256,
        origin: None,
    };
    generate_tiles(&city, &tiles, dir.path()).unwrap();
    let scene = RenderScene::open(dir.path()).unwrap();
    assert_eq!(scene.regions().len(), 4, "the four leaf tiles");
    let g = SeamGraph::build(&scene, &SeamConfig::default());
    let diagonal = scene.bounds.size().length();
    assert!((g.weld_distance - 1e-5 * diagonal).abs() < 1e-6 * diagonal);
    // The tile borders cut the ground and every building they cross.
    assert!(g.region_edges >= 10, "{} tile-border edges", g.region_edges);
    assert!(g.edges > g.region_edges, "chart seams inside tiles too");
    let border: Vec<_> = g
        .pairs
        .iter()
        .filter(|p| p.a.region != p.b.region)
        .collect();
    for p in &border {
        let (a, b) = (
            &scene.regions()[p.a.region as usize],
            &scene.regions()[p.b.region as usize],
        );
        assert_ne!(a.file, b.file, "a tile border joins two tiles' files");
    }
    // The tiles' textures are baked from one atlas: across the borders both sides show the same
    // surface, up to JPEG and resampling; pairs matched at random do not.
    let (_, matched, shuffled) = across_borders(&scene, &g);
    assert!(
        matched < 0.35 * shuffled,
        "seam_delta across tile borders {matched:.2}, of shuffled pairs {shuffled:.2}"
    );
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs Debian's assimp-testmodels (tools/setup.sh); CI runs it"
)]
fn the_box_has_its_cube_edges_as_seams() {
    let path = Path::new("/usr/share/assimp/models/glTF2/BoxTextured-glTF/BoxTextured.gltf");
    let scene = RenderScene::open(path).expect("assimp-testmodels (tools/setup.sh installs it)");
    let g = SeamGraph::build(&scene, &SeamConfig::default());
    // 24 vertices, 4 per face: 8 corners once welded.
    assert_eq!(g.welded_vertices, 8);
    // One texture; the faces are laid out as charts, so some cube edges are cuts and the
    // edges inside each face (its diagonal) are not.
    assert_eq!(g.region_edges, 0);
    assert!((1..=12).contains(&g.edges), "{} seam edges", g.edges);
    let half = scene.bounds.size() * 0.5;
    let c = scene.bounds.center();
    for p in &g.pairs {
        // On a cube edge: two of the three coordinates at a face.
        let at_face = (0..3)
            .filter(|&k| ((p.position[k] - c[k]).abs() - half[k]).abs() < 1e-4)
            .count();
        assert!(at_face >= 2, "{:?} is not on a cube edge", p.position);
        assert_ne!(p.a.uv, p.b.uv);
    }
    // Density follows texels: at least one pair per texel along each seam.
    let info = &scene.regions()[0];
    assert!(g.pairs.len() as u32 >= g.edges as u32 * info.width.min(info.height) / 8);
}

/// The duck's leaf tiles went through Draco at 14 bits, each tile quantized in its own box, so
/// where two tiles meet their vertices lie up to a quantization step apart, 4-10 times the
/// first weld's tolerance on this small scene. The second weld joins them: with it off, 32 of
/// the 455 edges between tiles are found.
#[test]
fn the_draco_tiles_of_a_photogrammetry_set_meet_at_seams() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tiles/tests/fixtures/obj2tiles/duck");
    let scene = RenderScene::open(&path.join("tileset.json")).unwrap();
    let first_only = SeamConfig {
        boundary_weld: 0.0,
        ..SeamConfig::default()
    };
    let before = SeamGraph::build(&scene, &first_only);
    let g = SeamGraph::build(&scene, &SeamConfig::default());
    assert!(before.region_edges < 50, "{}", before.region_edges);
    assert!(
        g.region_edges >= 400,
        "{} tile-border edges",
        g.region_edges
    );
    // Across the borders both sides show the same duck, up to ETC1S: pairs matched at random
    // do not.
    let (across, matched, shuffled) = across_borders(&scene, &g);
    assert!(across > 5000, "{across} pairs across tiles");
    assert!(
        matched < 0.1 * shuffled,
        "seam_delta across tile borders {matched:.2}, of shuffled pairs {shuffled:.2}"
    );
}
