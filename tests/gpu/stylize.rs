//! The main job end to end on a tiny procedural city: a valid glTF comes out, its textures moved
//! towards the style while the structure stayed; bad inputs give clear errors.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use stylecity::city::{self, CityConfig};
use stylecity::field::FieldConfig;
use stylecity::gpu::Context;
use stylecity::loss::{LossConfig, PerceptualLoss, StyleKind};
use stylecity::stylize::style::Rgb;
use stylecity::stylize::{stylize, Job, StylizeConfig, StylizeReport};
use stylecity::vgg::weights::VggWeights;

use crate::common::{gpu, random_weights, real_weights};

/// Small enough to run in seconds on lavapipe.
pub fn tiny_config() -> StylizeConfig {
    StylizeConfig {
        resolution: 64,
        levels: 2,
        steps_per_level: Some(4),
        distill_steps: 60,
        distill_batch: 4096,
        style_patches: 1,
        previews: 2,
        // The training size: the end-to-end check runs VGG-19 on the previews.
        preview_size: 64,
        checkpoint_interval: Duration::from_secs(3600),
        style_lr: 2e-2,
        // The photorealism term on for the second of the two levels.
        photoreal_warmup: 1,
        // The default 4096-wide sky takes minutes of CPU in a debug build; no test here is
        // about its detail.
        sky_size: 64,
        field: FieldConfig {
            levels: 8,
            features: 2,
            log2_table: 14,
            base_resolution: 8,
            finest_resolution: 256,
            width: 16,
            hidden_layers: 1,
            regions: 1,
            mlp_per_region: false,
            region_grids: Vec::new(),
        },
        ..StylizeConfig::default()
    }
}

pub fn tiny_city(dir: &Path) -> std::path::PathBuf {
    let cfg = CityConfig {
        blocks: 1,
        texture_size: 128,
        ..CityConfig::default()
    };
    city::generate(&cfg, dir).unwrap().gltf
}

pub fn style_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/data/styles/venice_sunset.png")
}

fn read_rgb(path: &Path) -> Rgb {
    Rgb::from_image(&image::open(path).unwrap().to_rgb8())
}

/// Sobel edge magnitude of the luminance.
fn edges(img: &Rgb) -> Vec<f32> {
    let (w, h) = (img.width as usize, img.height as usize);
    let lum = |x: usize, y: usize| {
        let p = &img.data[(y * w + x) * 3..];
        0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]
    };
    let mut out = vec![0.0; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let gx = lum(x + 1, y - 1) + 2.0 * lum(x + 1, y) + lum(x + 1, y + 1)
                - lum(x - 1, y - 1)
                - 2.0 * lum(x - 1, y)
                - lum(x - 1, y + 1);
            let gy = lum(x - 1, y + 1) + 2.0 * lum(x, y + 1) + lum(x + 1, y + 1)
                - lum(x - 1, y - 1)
                - 2.0 * lum(x, y - 1)
                - lum(x + 1, y - 1);
            out[y * w + x] = (gx * gx + gy * gy).sqrt();
        }
    }
    out
}

fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (
        a.iter().map(|&v| v as f64).sum::<f64>() / n,
        b.iter().map(|&v| v as f64).sum::<f64>() / n,
    );
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x as f64 - ma, y as f64 - mb);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    ab / (aa * bb).sqrt().max(1e-12)
}

/// One fresh (not resumed) run of `scene` with the bundled style photo.
pub fn stylize_once(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    scene: &Path,
    out: &Path,
    cfg: &StylizeConfig,
) -> StylizeReport {
    let style = style_path();
    let job = Job {
        scene,
        style: &style,
        out,
        resume: false,
        part: None,
    };
    stylize(ctx, weights, &job, cfg, &stylecity::stylize::Quiet).unwrap()
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn stylize_tiny_city_end_to_end() {
    let weights = real_weights();
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_city(&dir.path().join("city"));
    let out = dir.path().join("out");
    let cfg = tiny_config();
    let report = stylize_once(&ctx, &weights, &scene, &out, &cfg);
    assert_eq!(report.style_steps, 8);
    // The photorealism term is off for the first level's four steps and on for the last's.
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("checkpoint").join("state.json")).unwrap())
            .unwrap();
    let pht: Vec<f64> = state["photoreal_loss"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(
        pht.len() == 8 && pht[..4].iter().all(|&v| v == 0.0) && pht[4..].iter().all(|&v| v > 0.0),
        "photorealism term per step: {pht:?}"
    );
    assert!(
        report.psnr_db > 15.0,
        "distillation psnr {}",
        report.psnr_db
    );

    // The written scene opens, has the same geometry, and its textures changed.
    let written = out.join("scene").join(scene.file_name().unwrap());
    let before = stylecity_tiles::Scene::open(&scene)
        .unwrap()
        .summary()
        .unwrap();
    let after = stylecity_tiles::Scene::open(&written)
        .unwrap()
        .summary()
        .unwrap();
    assert_eq!(before.triangles, after.triangles);
    assert_eq!(before.textures, after.textures);

    // Before/after renders: the after is closer to the style in mean/std VGG statistics, and
    // keeps the before's edges.
    let prev = out.join("previews");
    assert!(prev.join("contact_sheet.png").is_file());
    let page = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(page.contains("previews/after_01.png") && page.contains("<svg"));
    let b = read_rgb(&prev.join("before_00.png"));
    let a = read_rgb(&prev.join("after_00.png"));
    let corr = correlation(&edges(&b), &edges(&a));
    assert!(corr > 0.5, "edge correlation before/after {corr}");
    let mut loss = PerceptualLoss::new(
        &ctx,
        &weights,
        b.width,
        b.height,
        LossConfig {
            content_weight: 0.0,
            ..LossConfig::default()
        },
    )
    .unwrap();
    let style = Rgb::from_image(&image::imageops::resize(
        &image::open(style_path()).unwrap().to_rgb8(),
        b.width,
        b.height,
        image::imageops::FilterType::Triangle,
    ));
    let targets = loss
        .style_targets(&style.data, style.width, style.height, None)
        .unwrap();
    let content = loss.content_targets(&b.data).unwrap();
    // Over the scene only, as the style stage measures it: the sky behind is the same in both.
    let labels = image::open(prev.join("labels_00.png"))
        .unwrap()
        .into_luma8();
    let mask: Vec<f32> = labels
        .pixels()
        .map(|p| (p.0[0] != 0) as u8 as f32)
        .collect();
    let style_before = loss
        .eval(&b.data, Some(&mask), None, &content, &targets)
        .unwrap()
        .style;
    let style_after = loss
        .eval(&a.data, Some(&mask), None, &content, &targets)
        .unwrap()
        .style;
    assert!(
        style_after < style_before,
        "style distance before {style_before} after {style_after}"
    );

    // A second run into the same folder must not overwrite the checkpoint silently.
    let style = style_path();
    let job = Job {
        scene: &scene,
        style: &style,
        out: &out,
        resume: false,
        part: None,
    };
    let err = stylize(&ctx, &weights, &job, &cfg, &stylecity::stylize::Quiet)
        .unwrap_err()
        .to_string();
    assert!(err.contains("--resume"), "{err}");
}

/// Every refusal comes before the losses, so random weights serve.
#[test]
fn stylize_refuses_bad_inputs_clearly() {
    let weights = random_weights(4000);
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_city(&dir.path().join("city"));
    let cfg = tiny_config();
    let out = dir.path().join("o");
    let run = |scene: &Path, style: &Path| {
        let job = Job {
            scene,
            style,
            out: &out,
            resume: false,
            part: None,
        };
        stylize(&ctx, &weights, &job, &cfg, &stylecity::stylize::Quiet)
            .unwrap_err()
            .to_string()
    };
    // An unreadable style image.
    let bad_style = dir.path().join("style.png");
    std::fs::write(&bad_style, b"\x89PNG but not really").unwrap();
    let err = run(&scene, &bad_style);
    assert!(err.contains("cannot read the style image"), "{err}");
    // A missing texture.
    let png = std::fs::read_dir(scene.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "png"))
        .unwrap();
    let moved = dir.path().join("moved.png");
    std::fs::rename(&png, &moved).unwrap();
    let err = run(&scene, &style_path());
    assert!(
        err.contains(png.file_name().unwrap().to_str().unwrap()),
        "{err}"
    );
    std::fs::rename(&moved, &png).unwrap();
    // A scene without UVs.
    let obj = dir.path().join("plain.obj");
    std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let err = run(&obj, &style_path());
    assert!(err.contains("UVs"), "{err}");
}

#[path = "../scenes/mod.rs"]
mod scenes;

/// A tileset whose tile mixes an untextured glb with a textured one stylizes: the untextured
/// mesh is skipped and counted, and each texture's grid is sized from its own texels.
#[test]
fn stylize_mixed_tileset_sizes_each_region_from_its_texture() {
    // Structure, not looks: random weights suffice.
    let weights = random_weights(4001);
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let set_dir = dir.path().join("set");
    std::fs::create_dir_all(&set_dir).unwrap();
    let scene = scenes::mixed_tileset(&set_dir);
    let out = dir.path().join("out");
    let cfg = StylizeConfig {
        levels: 1,
        steps_per_level: Some(2),
        distill_steps: 20,
        previews: 1,
        ..tiny_config()
    };
    let report = stylize_once(&ctx, &weights, &scene, &out, &cfg);
    assert_eq!(report.regions, 2);
    assert_eq!(report.skipped_meshes, 1);
    assert_eq!(report.skipped_triangles, scenes::BOX_TRIANGLES);
    assert_eq!(report.texels, 64 * 48 + 16 * 16);

    let field = stylecity::field::load(&out.join("field.field")).unwrap();
    // The bake's detail was measured against the distilled field, which stays; its store and
    // the stylized field's are scratch.
    assert!(out.join("distilled.field").is_file());
    for scratch in ["distilled.pages", "field.pages"] {
        assert!(!out.join(scratch).exists(), "{scratch}");
    }
    let c = &field.config;
    // Regions in (file, image) order: child.glb's 16×16, then textured.glb's 64×48.
    let finest: Vec<[u32; 2]> = c.region_grids.iter().map(|g| g.finest).collect();
    assert_eq!(finest, [[16, 16], [64, 48]]);
    for (g, texels) in c.region_grids.iter().zip([16 * 16, 64 * 48]) {
        let floats = c.grid_floats(*g) as f64;
        assert!(
            g.log2_table == 4 || floats <= cfg.field_budget * texels as f64,
            "{g:?}: {floats} floats for {texels} texels"
        );
    }

    let written = stylecity_tiles::Scene::open(&out.join("scene").join("tileset.json"))
        .unwrap()
        .summary()
        .unwrap();
    assert_eq!(written.triangles, 3 * scenes::BOX_TRIANGLES as u64);
    assert_eq!(written.untextured_triangles, scenes::BOX_TRIANGLES as u64);
    assert_eq!(written.textures, 2);
}

/// Each epoch of a level trains on every planned view of that level exactly once, and the
/// epochs' orders differ (shuffled by the seed). The run takes the Gram option, as a painting's
/// may (`--style-statistic gram`), beside the labels' mean/std terms.
#[test]
fn stylize_epochs_visit_every_view_once() {
    // The schedule, not the looks: random weights suffice.
    let weights = random_weights(4002);
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_city(&dir.path().join("city"));
    let out = dir.path().join("out");
    let cfg = StylizeConfig {
        epochs_per_level: 3,
        steps_per_level: None,
        distill_steps: 10,
        previews: 1,
        // Baked from the field alone, as the artistic mode bakes: no distilled field is kept.
        bake_detail: 0.0,
        style_statistic: StyleKind::Gram,
        // A plan of 2 views at level 0 and 4 at level 1.
        plan: stylecity::render::plan::PlanConfig {
            pivots: 2,
            regions: 1,
            ..StylizeConfig::default().plan
        },
        ..tiny_config()
    };
    let report = stylize_once(&ctx, &weights, &scene, &out, &cfg);
    assert_eq!(report.style_steps, 3 * (2 + 4));
    let (style, semantic) = (report.style_loss, report.semantic_loss);
    assert!(style.0 > 0.0 && style.1.is_finite(), "{style:?}");
    assert!(semantic.0 > 0.0 && semantic.1.is_finite(), "{semantic:?}");
    for kept in ["distilled.field", "distilled.pages", "field.pages"] {
        assert!(!out.join(kept).exists(), "{kept}");
    }
    let json = |p: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let plan = json(&out.join("views.json"));
    let level_of: Vec<u64> = plan["views"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["level"].as_u64().unwrap())
        .collect();
    let state = json(&out.join("checkpoint").join("state.json"));
    let seen: Vec<usize> = state["views"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(seen.len(), 18);
    assert_eq!(state["content_loss"].as_array().unwrap().len(), 18);
    let mut orders = Vec::new();
    for (level, (start, n)) in [(0, 2), (6, 4)].into_iter().enumerate() {
        let mut want: Vec<usize> = (0..level_of.len())
            .filter(|&i| level_of[i] == level as u64)
            .collect();
        want.sort();
        assert_eq!(want.len(), n, "views of level {level}");
        for epoch in seen[start..start + 3 * n].chunks(n) {
            let mut got = epoch.to_vec();
            got.sort();
            assert_eq!(got, want, "level {level}: epoch {epoch:?}");
            orders.push(epoch.to_vec());
        }
    }
    let level1 = &orders[3..];
    assert!(
        level1.iter().any(|o| o != &level1[0]),
        "the epochs of level 1 all took the order {:?}",
        level1[0]
    );
}

/// A field the GPU cannot hold whole: each step trains the most-sampled regions of its view
/// that fit beside each other, loading at most a sixteenth of the budget a step, and composes
/// the rest of the view from the original colours tinted by their regions' last offsets. The
/// run finishes under the budget, trains part of its samples and keeps the tints it learned.
#[test]
fn stylize_a_field_larger_than_the_gpu_trains_part_of_each_view() {
    // The paging, not the looks: random weights suffice.
    let weights = random_weights(4003);
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_city(&dir.path().join("city"));
    let once = StylizeConfig {
        levels: 1,
        steps_per_level: Some(1),
        distill_steps: 5,
        previews: 1,
        ..tiny_config()
    };
    // The regions' grids, from a run the default budget holds whole.
    let whole = stylize_once(&ctx, &weights, &scene, &dir.path().join("whole"), &once);
    assert_eq!(whole.trained_sample_share, Some(1.0));
    let c = stylecity::field::load(&dir.path().join("whole").join("field.field"))
        .unwrap()
        .config;
    let grids: Vec<u64> = c.region_grids.iter().map(|&g| c.grid_floats(g)).collect();
    let (largest, smallest) = (grids.iter().max().unwrap(), grids.iter().min().unwrap());
    // The arena rounds down to 64 floats and regions to 8: past 136 floats, half the smallest
    // grid is more than that slack.
    assert!(grids.len() >= 2 && *smallest > 136, "{grids:?}");
    // Room for the MLP and the largest grid, but not for it and any other (parameters,
    // gradients and moments: 16 bytes a float; the arena rounds to 64 floats).
    let mlp = c.layout().mlp_size as u64;
    let budget = 16 * (mlp + 128 + largest + smallest / 2);
    let cfg = StylizeConfig {
        steps_per_level: Some(6),
        distill_steps: 20,
        gpu_budget: budget,
        ..once
    };
    let out = dir.path().join("out");
    let report = stylize_once(&ctx, &weights, &scene, &out, &cfg);
    assert_eq!(report.style_steps, 6);
    assert!(report.field_gpu_bytes <= cfg.gpu_budget);
    let share = report.trained_sample_share.unwrap();
    assert!(share > 0.0 && share < 1.0, "trained share {share}");
    assert!(report.style_loss.1.is_finite() && report.content_loss.1.is_finite());
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("checkpoint").join("state.json")).unwrap())
            .unwrap();
    let offsets: Vec<f64> = (state["offsets"].as_array().unwrap().iter())
        .flat_map(|o| o.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    assert_eq!(offsets.len(), 3 * report.regions as usize);
    assert!(offsets.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
    assert!(
        offsets.iter().any(|&v| v != 0.0),
        "no region's tint was learned"
    );
}
