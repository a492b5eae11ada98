//! The style stage: progressive levels of views, each step λ_c·L_c + λ_gs·L_gs (+ λ_ls·L_ls,
//! λ_pht·L_pht) on one view against one style patch, pulled back into the field.

use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::field::{AdamConfig, Batch, Field, Trainer};
use crate::gpu::Context;
use crate::labels;
use crate::loss::matting::{MattingLoss, MattingStats};
use crate::loss::{ContentTargets, LossConfig, PerceptualLoss, StyleTargets};
use crate::render::gbuffer::GBufferRenderer;
use crate::render::plan::ViewPlan;
use crate::scene::texture::RegionTexture;
use crate::vgg::weights::VggWeights;

use super::checkpoint::{Checkpoints, Stage, State};
use super::deferred::{compose, content_colours, scatter, survives_pooling, view_samples};
use super::patches::{nearest_patch, PatchBank};
use super::{Progress, StylizeConfig};

/// The batch capacity a view needs: every sample may be foreground, rounded up to 4.
fn view_batch(cfg: &StylizeConfig) -> u32 {
    (cfg.resolution * cfg.resolution).div_ceil(4) * 4
}

/// What the style stage reads and never changes.
pub(super) struct StyleInputs<'a> {
    pub ctx: &'a Arc<Context>,
    pub weights: &'a VggWeights,
    pub cfg: &'a StylizeConfig,
    pub style_img: &'a image::RgbImage,
    pub style_labels: &'a image::GrayImage,
    pub views: &'a ViewPlan,
    pub textures: &'a [RegionTexture],
}

/// Level by level, style steps over the level's views until the schedule ends; the field and
/// the schedule position are checkpointed at every level boundary and every interval.
pub(super) fn optimise(
    inputs: &StyleInputs<'_>,
    renderer: &mut GBufferRenderer,
    state: &mut State,
    field: &mut Field,
    checkpoints: &mut Checkpoints,
    progress: Progress<'_>,
) -> Result<()> {
    let StyleInputs {
        ctx,
        weights,
        cfg,
        style_img,
        style_labels,
        views,
        textures,
    } = *inputs;
    let adam = AdamConfig {
        lr: cfg.style_lr,
        ..AdamConfig::default()
    };
    let mut trainer = Trainer::new(ctx, field, view_batch(cfg), adam)?;
    let loss_cfg = LossConfig {
        content_weight: cfg.content_weight,
        style_weight: cfg.style_weight,
        semantic_weight: cfg.semantic_weight,
        ..LossConfig::default()
    };
    let deepest_pools = (loss_cfg.style_taps.iter())
        .chain([&loss_cfg.content_tap])
        .map(|t| t.pools())
        .max()
        .unwrap_or(0);
    let mut loss = PerceptualLoss::new(ctx, weights, cfg.resolution, cfg.resolution, loss_cfg)?;
    let (res, pht) = (cfg.resolution, cfg.photoreal_weight);
    let matting = (pht > 0.0)
        .then(|| MattingLoss::new(ctx, res, res, pht))
        .transpose()?;
    let bank = PatchBank::new(
        ctx,
        weights,
        style_img,
        Some(style_labels),
        cfg.style_patches,
        cfg.seed,
    )?;
    let mut style_targets: Vec<StyleTargets> = Vec::with_capacity(bank.patches.len());
    for p in &bank.patches {
        let (rgb, labels) = (&p.rgb, p.labels.as_deref());
        style_targets.push(loss.style_targets(&rgb.data, rgb.width, rgb.height, labels)?);
    }
    let total_steps = cfg.levels as u64 * cfg.steps_per_level as u64;
    let mut last_save = Instant::now();
    while state.level < cfg.levels {
        let level = state.level;
        let level_views: Vec<usize> = (0..views.views.len())
            .filter(|&i| views.views[i].level == level as usize)
            .collect();
        if level_views.is_empty() {
            return Err(Error::InvalidInput(format!(
                "the view plan has no views at level {level}"
            )));
        }
        // Per view: c's features, its nearest style patch and, with the photorealism term, its
        // matting statistics.
        let mut content_cache: Vec<Option<(ContentTargets, usize, Option<MattingStats>)>> =
            level_views.iter().map(|_| None).collect();
        while state.step < cfg.steps_per_level {
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (0x57e9 << 32) ^ state.style_steps);
            let which = rng.gen_range(0..level_views.len());
            let view = &views.views[level_views[which]];
            let g = renderer.render(&view.camera())?;
            let s = view_samples(&g, textures);
            // The sky is masked out of the losses (paper §3.3): each pixel weighs its coverage.
            let mask = g.coverage();
            if !survives_pooling(&mask, res, res, deepest_pools) {
                // A view that sees nothing, or nothing the deepest tap keeps, teaches nothing;
                // it still counts as a step so that the schedule ends.
                state.step += 1;
                state.style_steps += 1;
                continue;
            }
            if content_cache[which].is_none() {
                let c = compose(&g, &s, &content_colours(&s, textures), cfg.sky);
                let stats = matting.as_ref().map(|m| m.stats(&c.data)).transpose()?;
                let patch = nearest_patch(&bank.descriptor(&c)?, &bank);
                content_cache[which] = Some((loss.content_targets(&c.data)?, patch, stats));
            }
            let z_samples = trainer.forward(&s.uv, &s.region)?;
            let z = compose(&g, &s, &z_samples, cfg.sky);
            let (content, patch, stats) = content_cache[which].as_ref().expect("filled");
            let view_labels = (cfg.semantic_weight > 0.0).then(|| labels::pixel_labels(&g));
            let mut value = loss.eval(
                &z.data,
                Some(&mask),
                view_labels.as_deref(),
                content,
                &style_targets[*patch],
            )?;
            // L_pht is unmasked: the sky is flat in c and in z, so L costs nothing there.
            let photoreal = match (&matting, stats) {
                (Some(m), Some(stats)) if level >= cfg.photoreal_warmup => {
                    let p = m.eval(&z.data, stats)?;
                    value
                        .grad
                        .iter_mut()
                        .zip(&p.grad)
                        .for_each(|(g, d)| *g += d);
                    p.loss
                }
                _ => 0.0,
            };
            let (uv, region, grad) = scatter(&g, &s, &value.grad);
            trainer.step_output_grad(&Batch {
                uv: &uv,
                region: &region,
                target: &grad,
                ranges: &[],
            })?;
            state.content_loss.push(value.content);
            state.style_loss.push(value.style);
            state.photoreal_loss.push(photoreal);
            state.semantic_loss.push(value.semantic);
            state.step += 1;
            state.style_steps += 1;
            progress("stylize", state.style_steps, total_steps);
            if last_save.elapsed() >= cfg.checkpoint_interval {
                *field = trainer.download()?;
                checkpoints.save(state, field)?;
                last_save = Instant::now();
            }
        }
        state.level += 1;
        state.step = 0;
        if state.level == cfg.levels {
            state.stage = Stage::Done;
        }
        *field = trainer.download()?;
        checkpoints.save(state, field)?;
        last_save = Instant::now();
    }
    Ok(())
}
