//! 2D-to-3D edit propagation on a tiny procedural city: one façade recoloured in one view shows
//! the new colour in a view the run never trained on, and the rest of the city keeps its own.

use std::collections::HashMap;

use stylecity::labels::scene::{label_scene, ClassMap};
use stylecity::labels::Class;
use stylecity::render::gbuffer::{GBufferRenderer, BACKGROUND};
use stylecity::render::plan::{plan, PlanConfig, ViewPlan};
use stylecity::render::preview::{self, Backdrop, RegionTextures};
use stylecity::scene::RenderScene;
use stylecity::stylize::edit::{self, RenderStyle, Request};
use stylecity::stylize::{propagate_edit, Job, Quiet, StylizeConfig};

use crate::common::{gpu, real_weights};
use crate::stylize::{tiny_city, tiny_config};

/// The colour painted over the façade: far from every colour of the city's atlases.
const MAGENTA: [u8; 3] = [235, 30, 215];

/// sRGB 0-1 mean colour of the pixels of a one-sample render `px` that `keep` selects.
fn mean_srgb(px: &[[f32; 3]], keep: &[bool]) -> [f32; 3] {
    let n = keep.iter().filter(|&&k| k).count() as f32;
    let mut sum = [0.0f32; 3];
    for (p, _) in px.iter().zip(keep).filter(|(_, &k)| k) {
        for c in 0..3 {
            sum[c] += preview::linear_to_srgb(p[c]);
        }
    }
    sum.map(|s| s / n)
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f32>().sqrt()
}

#[test]
#[ignore = "a long run: distillation and an edit run, 33 s on lavapipe beside another run (350 s \
            under heavy load); needs the real VGG-19 weights; cargo test --test gpu edit -- \
            --ignored"]
fn an_edited_facade_changes_in_a_held_out_view_and_nothing_else_does() {
    let weights = real_weights();
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let scene_path = tiny_city(&dir.path().join("city"));
    let mut scene = RenderScene::open(&scene_path).unwrap();
    label_scene(&scene, &ClassMap::default())
        .unwrap()
        .apply(&mut scene);
    let res = 64;
    let planned = |seed| -> ViewPlan {
        let cfg = PlanConfig {
            pivots: 3,
            regions: 2,
            levels: 1,
            resolution: res,
            seed,
            ..PlanConfig::default()
        };
        plan(&scene, &cfg).unwrap()
    };
    let views = planned(0);
    let mut renderer = GBufferRenderer::new(&ctx, &scene, res, res, 1).unwrap();

    // The edit: one building triangle painted magenta in a planned view; the held-out view is
    // one of another plan's. Of all such pairs, the triangle both see most of (the smaller of
    // its two pixel counts).
    let held_out = planned(7);
    let mut building_pixels = |plan: &ViewPlan| -> Vec<HashMap<u32, usize>> {
        (plan.views.iter())
            .map(|v| {
                let g = renderer.render(&v.camera()).unwrap();
                let mut count = HashMap::new();
                for (&t, &c) in g.triangle.iter().zip(&g.semantic) {
                    if t != BACKGROUND && c == Class::Building as u8 {
                        *count.entry(t).or_insert(0) += 1;
                    }
                }
                count
            })
            .collect()
    };
    let (planned_counts, mut held_counts) = (building_pixels(&views), building_pixels(&held_out));
    // Held out: no planned view looks from there (pivot views may coincide across seeds).
    for (v, counts) in held_out.views.iter().zip(&mut held_counts) {
        let same = |w: &stylecity::render::View| {
            (v.world_to_camera.iter().zip(&w.world_to_camera)).all(|(a, b)| (a - b).abs() < 1e-3)
        };
        if views.views.iter().any(same) {
            counts.clear();
        }
    }
    let (seen, view, triangle, held) = (planned_counts.iter().enumerate())
        .flat_map(|(a, counts)| {
            let held_counts = &held_counts;
            counts.iter().map(move |(&t, &n)| {
                let (m, b) = (held_counts.iter().enumerate())
                    .map(|(b, c)| (c.get(&t).copied().unwrap_or(0), b))
                    .max()
                    .unwrap();
                (n.min(m), a, t, b)
            })
        })
        .max()
        .unwrap();
    assert!(
        seen >= 20,
        "no held-out view sees an edited façade ({seen} px)"
    );
    let view = views.views[view].index;
    let g_edit = renderer.render(&views.views[view].camera()).unwrap();
    let look = RenderStyle {
        background: [0.3, 0.5, 0.8],
        samples: 1,
    };
    let textures = RegionTextures::load(&scene).unwrap();
    let original = preview::to_srgb8(
        &preview::shade(&g_edit, &textures, &Backdrop::Colour(look.background)),
        res,
        res,
    );
    let mut edited = original.clone();
    for (i, &t) in g_edit.triangle.iter().enumerate() {
        if t == triangle {
            edited.as_mut()[i * 3..i * 3 + 3].copy_from_slice(&MAGENTA);
        }
    }
    let g_held = renderer.render(&held_out.views[held].camera()).unwrap();
    let on_edit: Vec<bool> = g_held.triangle.iter().map(|&t| t == triangle).collect();
    // Unedited: what the other textures show (the ground, the props).
    let edited_region = g_edit.region[g_edit.triangle.iter().position(|&t| t == triangle).unwrap()];
    let elsewhere: Vec<bool> = (g_held.region.iter())
        .map(|&r| r != BACKGROUND && r != edited_region)
        .collect();
    assert!(elsewhere.iter().filter(|&&k| k).count() >= 100);
    drop(renderer);

    let prepared = edit::prepare(
        &ctx,
        &scene,
        Request {
            plan: views.clone(),
            view,
            edited: &edited,
            mask: None,
            threshold: edit::DEFAULT_THRESHOLD,
            look,
            weight: edit::DEFAULT_EDIT_WEIGHT,
            keep_weight: edit::DEFAULT_KEEP_WEIGHT,
        },
    )
    .unwrap();
    let painted = g_edit.triangle.iter().filter(|&&t| t == triangle).count();
    let masked = prepared.edit.mask.iter().filter(|&&m| m > 0.0).count();
    assert_eq!(masked, painted, "the mask is the painted pixels");
    let style = dir.path().join("edited.png");
    edited.save(&style).unwrap();
    let labels = dir.path().join("labels.png");
    prepared.labels.save(&labels).unwrap();
    let out = dir.path().join("out");
    let cfg = StylizeConfig {
        levels: 1,
        steps_per_level: Some(EDIT_STEPS),
        style_labels: Some(labels),
        photoreal_weight: 0.0,
        // The edit command's defaults: the style terms off, the edit and keep terms on.
        style_weight: edit::DEFAULT_EDIT_STYLE_WEIGHT,
        semantic_weight: edit::DEFAULT_EDIT_STYLE_WEIGHT,
        colour_weight: edit::DEFAULT_EDIT_STYLE_WEIGHT,
        previews: 1,
        // Enough that the distilled field's mean colours are the textures': the unedited
        // surfaces are compared with the original textures.
        distill_steps: 300,
        style_lr: 2e-2,
        ..tiny_config()
    };
    let job = Job {
        scene: &scene_path,
        style: &style,
        out: &out,
        resume: false,
        part: None,
    };
    let report = propagate_edit(&ctx, &weights, &job, &cfg, &prepared.edit, &Quiet).unwrap();

    // The held-out view before (original textures) and after (the baked scene written back).
    let after_scene = RenderScene::open(&out.join("scene").join("city.gltf")).unwrap();
    let shade = |textures: &RegionTextures| {
        preview::shade(&g_held, textures, &Backdrop::Colour(look.background))
    };
    let before = shade(&textures);
    let after = shade(&RegionTextures::load(&after_scene).unwrap());
    let magenta = MAGENTA.map(|c| c as f32 / 255.0);
    let (edit_before, edit_after) = (mean_srgb(&before, &on_edit), mean_srgb(&after, &on_edit));
    let (rest_before, rest_after) = (
        mean_srgb(&before, &elsewhere),
        mean_srgb(&after, &elsewhere),
    );
    let (towards, moved) = (
        distance(edit_after, magenta) / distance(edit_before, magenta),
        distance(edit_before, edit_after),
    );
    let rest_moved = distance(rest_before, rest_after);
    eprintln!(
        "held-out view: façade {edit_before:?} -> {edit_after:?} (distance to magenta x{towards:.2}, \
         moved {moved:.3}); elsewhere {rest_before:?} -> {rest_after:?} (moved {rest_moved:.3})"
    );
    eprintln!("L_edited {:?}", report.edited_loss);
    assert_eq!(report.style_steps, EDIT_STEPS as u64);
    // The keep term holds the field to what bakes back to the original (the distilled field,
    // under the default --bake-detail 1), which is where the style stage starts: nothing to
    // hold at the first step. Held to the original textures, it started at the distilled
    // field's own error (3.5 on the demo city).
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("checkpoint").join("state.json")).unwrap())
            .unwrap();
    let kept: Vec<f64> = (state["kept_loss"].as_array().unwrap().iter())
        .map(|v| v.as_f64().unwrap())
        .collect();
    eprintln!("L_kept by step {kept:?}");
    assert!(
        kept[0] < 1e-3 && kept[1..].iter().any(|&k| k > 1e-2),
        "{kept:?}"
    );
    // Measured (README, "Editing one view", the edit command's defaults): the façade moves
    // 0.355 in sRGB towards the magenta (its distance to it ×0.73), the other textures' mean
    // 0.068.
    assert!(
        towards < 0.9 && moved > 0.15,
        "the façade did not take the edit: {towards}"
    );
    assert!(
        rest_moved < 0.25 * moved,
        "the unedited surfaces changed: {rest_moved} against the façade's {moved}"
    );
}

/// Style steps of the test's one level.
const EDIT_STEPS: u32 = 6;
