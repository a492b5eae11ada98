//! Levels of detail on the generated tiled city (three content levels): coarse textures baked
//! from a restyled finest surface (`bake::lod`), and `lod_delta` over planned views.

use std::path::Path;

use stylecity::bake::lod::{bake_coarse, coarse_levels, SurfaceIndex, Transfer};
use stylecity::city::{generate_tiles, CityConfig, TilesConfig};
use stylecity::eval::lod::{content_levels, lod_delta};
use stylecity::render::camera::Camera;
use stylecity::render::plan::{plan, PlanConfig};
use stylecity::render::sampler::{ColourSpace, Texels};
use stylecity::scene::RenderScene;

use crate::common;

/// A strong recolouring standing in for a style: channels rotated (r, g, b) → (g, b, r).
fn restyle(img: &image::RgbaImage) -> image::RgbaImage {
    image::RgbaImage::from_fn(img.width(), img.height(), |x, y| {
        let [r, g, b, a] = img.get_pixel(x, y).0;
        image::Rgba([g, b, r, a])
    })
}

/// Writes `set` to `out` with each texture replaced by `pick`'s answer (or kept).
fn write_set(
    set: &Path,
    out: &Path,
    pick: &dyn Fn(&stylecity_tiles::ImageId) -> Option<image::RgbaImage>,
) {
    stylecity_tiles::scene::copy(set, out, &mut |id, img| Ok(pick(id).unwrap_or(img)))
        .expect("write the set back");
}

/// The cameras of a small plan of `finest`: two pivots, one region each.
fn cameras(finest: &RenderScene, levels: usize, resolution: u32) -> Vec<Camera> {
    let cfg = PlanConfig {
        pivots: 2,
        regions: 1,
        levels,
        resolution,
        ..PlanConfig::default()
    };
    let views = plan(finest, &cfg).unwrap();
    views.views.iter().map(|v| v.camera()).collect()
}

#[test]
fn lod_delta_after_a_lod_consistent_bake_is_no_larger_than_before() {
    let gpu = common::gpu();
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let city = CityConfig {
        seed: 5,
        blocks: 1,
        texture_size: 256,
    };
    let tiles = TilesConfig {
        tiles_per_side: 4,
        lod_levels: 3,
        tile_texture_size: 256,
        origin: None,
    };
    generate_tiles(&city, &tiles, &set).unwrap();
    let path = set.join("tileset.json");
    assert_eq!(content_levels(&path).unwrap().len(), 3);

    let finest = RenderScene::open(&path).unwrap();
    let styled: Vec<image::RgbaImage> = (0..finest.regions().len())
        .map(|r| restyle(&finest.decode_region_texture(r).unwrap()))
        .collect();
    let texels: Vec<Texels> = styled.iter().map(Texels::from_rgba8).collect();
    let wraps: Vec<_> = finest.regions().iter().map(|r| r.wrap).collect();
    let coarse = coarse_levels(&path, &finest)
        .unwrap()
        .expect("coarse tiles");
    // 1 root and 2×2 tiles above the 4×4 leaves.
    assert_eq!((finest.regions().len(), coarse.regions().len()), (16, 5));
    let index = SurfaceIndex::new(&finest);
    let mut colours = |uv: &[[f32; 2]], region: &[u32]| {
        Ok(uv
            .iter()
            .zip(region)
            .map(|(&uv, &r)| texels[r as usize].sample(uv, wraps[r as usize], ColourSpace::Stored))
            .collect())
    };
    let mut total = Transfer::default();
    let baked: Vec<image::RgbaImage> = (0..coarse.regions().len())
        .map(|r| {
            let original = coarse.decode_region_texture(r).unwrap();
            let (img, t) = bake_coarse(&coarse, r as u32, &original, &index, &mut colours, 8)
                .expect("bake a coarse texture");
            total += t;
            img
        })
        .collect();
    // The coarse tiles are the same city: nearly every chart texel has finer surface under it.
    assert!(total.texels_baked > 20 * total.texels_kept, "{total:?}");

    let find = |regions: &[stylecity::scene::RegionInfo], id: &stylecity_tiles::ImageId| {
        regions
            .iter()
            .position(|i| i.file == id.file && i.image == id.image)
    };
    let plain = dir.path().join("plain");
    write_set(&path, &plain, &|id| {
        find(finest.regions(), id).map(|r| styled[r].clone())
    });
    let lod = dir.path().join("lod");
    write_set(&path, &lod, &|id| {
        find(finest.regions(), id)
            .map(|r| styled[r].clone())
            .or_else(|| find(coarse.regions(), id).map(|r| baked[r].clone()))
    });

    let cameras = cameras(&finest, 2, 64);
    let delta = |p: &Path| {
        lod_delta(&gpu, p, finest.origin, &cameras, 64)
            .unwrap()
            .expect("the set has textured content at several depths")
    };
    let before = delta(&path);
    let without = delta(&plain.join("tileset.json"));
    let after = delta(&lod.join("tileset.json"));
    eprintln!(
        "lod_delta before={:.3} restyled_finest_only={:.3} after={:.3} {:?}",
        before.delta_e, without.delta_e, after.delta_e, after.pairs
    );
    assert_eq!(before.pairs.len(), 2);
    assert!(before.delta_e > 0.0 && before.delta_e.is_finite());
    assert!(
        after.delta_e <= before.delta_e,
        "{after:?} against {before:?}"
    );
    // Restyling the finest level alone makes colours jump; the metric must see it.
    assert!(without.delta_e > 2.0 * after.delta_e, "{without:?}");
}

/// The obj2tiles set (`tiles/tests/fixtures/obj2tiles/duck`) holds content at seven depths but
/// textures only at the finest: no untextured depth is compared (each would show only the
/// shallower content it keeps, compared with itself), and the coarse levels have nothing to bake.
#[test]
fn a_set_textured_only_at_its_finest_depth_has_no_lod_delta() {
    let gpu = common::gpu();
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tiles/tests/fixtures/obj2tiles/duck/tileset.json");
    let levels = content_levels(&path).unwrap();
    assert_eq!(
        levels.iter().map(|l| l.0).collect::<Vec<_>>(),
        (0..7).collect::<Vec<_>>()
    );
    assert_eq!(levels[6].1.len(), 15, "{levels:?}");
    let finest = RenderScene::open(&path).unwrap();
    assert_eq!(finest.regions().len(), 15);
    assert!(coarse_levels(&path, &finest).unwrap().is_none());
    // A single file is one level of detail: nothing in it is replaced.
    let glb = Path::new(env!("CARGO_MANIFEST_DIR")).join("tiles/tests/fixtures/box_draco.glb");
    let whole = RenderScene::open(&glb).unwrap();
    assert!(coarse_levels(&glb, &whole).unwrap().is_none());
    let cameras = cameras(&finest, 1, 32);
    assert!(lod_delta(&gpu, &path, finest.origin, &cameras, 32)
        .unwrap()
        .is_none());
}
