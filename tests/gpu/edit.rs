//! 2D-to-3D edit propagation on a tiny procedural city: one façade recoloured in one view shows
//! the new colour in a view the run never trained on, and the rest of the city keeps its own.

use std::collections::HashSet;

use stylecity::labels::scene::{label_scene, ClassMap};
use stylecity::labels::Class;
use stylecity::render::gbuffer::{GBufferRenderer, BACKGROUND};
use stylecity::render::plan::{plan, PlanConfig, ViewPlan};
use stylecity::render::preview::{self, Backdrop, RegionTextures};
use stylecity::render::GBuffer;
use stylecity::scene::RenderScene;
use stylecity::stylize::edit::{self, RenderStyle, Request};
use stylecity::stylize::{propagate_edit, Job, Quiet, StylizeConfig};

use crate::common::{gpu, real_weights};
use crate::stylize::{tiny_city, tiny_config};

/// The colour painted over the façade: far from every colour of the city's atlases.
const MAGENTA: [u8; 3] = [235, 30, 215];

/// The texel each foreground sample of `g` reads: (region, column, row).
fn texels(g: &GBuffer, scene: &RenderScene, sizes: &[(u32, u32)]) -> Vec<Option<[u32; 3]>> {
    g.region
        .iter()
        .zip(&g.uv)
        .map(|(&r, &uv)| {
            (r != BACKGROUND).then(|| {
                let wrap = scene.regions()[r as usize].wrap;
                let (w, h) = sizes[r as usize];
                let x = (wrap[0].fold_uv(uv[0]) * w as f32) as u32;
                let y = (wrap[1].fold_uv(uv[1]) * h as f32) as u32;
                [r, x.min(w - 1), y.min(h - 1)]
            })
        })
        .collect()
}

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
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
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
    let sizes: Vec<(u32, u32)> = (0..scene.regions().len())
        .map(|r| scene.decode_region_texture(r).unwrap().dimensions())
        .collect();
    let mut renderer = GBufferRenderer::new(&ctx, &scene, res, res, 1).unwrap();

    // The edit: in the planned view that sees most of one building triangle, that triangle's
    // pixels painted magenta.
    let (view, triangle) = (views.views.iter())
        .map(|v| {
            let g = renderer.render(&v.camera()).unwrap();
            let mut count = std::collections::HashMap::new();
            for (&t, &c) in g.triangle.iter().zip(&g.semantic) {
                if t != BACKGROUND && c == Class::Building as u8 {
                    *count.entry(t).or_insert(0u32) += 1;
                }
            }
            let best = count.into_iter().max_by_key(|&(t, n)| (n, t)).unwrap();
            (best.1, v.index, best.0)
        })
        .max()
        .map(|(_, v, t)| (v, t))
        .unwrap();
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
    let edited_texels: HashSet<[u32; 3]> = texels(&g_edit, &scene, &sizes)
        .into_iter()
        .zip(&g_edit.triangle)
        .filter_map(|(tx, &t)| tx.filter(|_| t == triangle))
        .collect();
    let edited_region = edited_texels.iter().next().unwrap()[0];

    // The held-out view: of another plan's views, the one that sees most of the edited texels.
    let held_out = planned(7);
    let (seen, camera) = (held_out.views.iter())
        .map(|v| {
            let g = renderer.render(&v.camera()).unwrap();
            let n = (texels(&g, &scene, &sizes).iter().flatten())
                .filter(|t| edited_texels.contains(*t))
                .count();
            (n, v.index)
        })
        .max()
        .map(|(n, i)| (n, held_out.views[i].camera()))
        .unwrap();
    assert!(seen >= 20, "no held-out view sees the edited façade ({seen} px)");
    let g_held = renderer.render(&camera).unwrap();
    let held_texels = texels(&g_held, &scene, &sizes);
    let on_edit: Vec<bool> = (held_texels.iter())
        .map(|t| t.is_some_and(|t| edited_texels.contains(&t)))
        .collect();
    // Unedited: what other textures show (the ground, the props), and façade texels the edit
    // did not touch.
    let elsewhere: Vec<bool> = held_texels
        .iter()
        .map(|t| t.is_some_and(|t| t[0] != edited_region))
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
        previews: 1,
        ..tiny_config()
    };
    let job = Job {
        scene: &scene_path,
        style: &style,
        out: &out,
        resume: false,
    };
    let report = propagate_edit(&ctx, &weights, &job, &cfg, &prepared.edit, &Quiet).unwrap();
    assert_eq!(report.style_steps, EDIT_STEPS as u64);
    assert!(
        report.edited_loss.1 < 0.5 * report.edited_loss.0,
        "L_edited fell too little: {:?}",
        report.edited_loss
    );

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
    assert!(towards < 0.6, "the façade did not take the edit: {towards}");
    assert!(
        rest_moved < 0.2 * moved && rest_moved < 0.04,
        "the unedited surfaces changed: {rest_moved} against the façade's {moved}"
    );
}

/// Style steps of the test's one level.
const EDIT_STEPS: u32 = 8;
