//! The style stage: progressive levels of views, each step λ_c·L_c + λ_gs·L_gs (+ λ_ls·L_ls,
//! λ_col·L_col, λ_pht·L_pht, λ_ts·L_clip) on one view against one style patch, pulled back into
//! the field.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::field::{AdamConfig, Batch, Evaluator, Paging};
use crate::gpu::Context;
use crate::labels;
use crate::loss::matting::{MattingLoss, MattingStats};
use crate::loss::{ContentTargets, PerceptualLoss};
use crate::render::gbuffer::GBufferRenderer;
use crate::render::plan::ViewPlan;
use crate::scene::seam::SeamGraph;
use crate::scene::texture::RegionTexture;
use crate::vgg::weights::VggWeights;

use super::checkpoint::{Checkpoints, Stage, Start, State};
use super::deferred::{
    compose, content_colours, fill_in, learn_offsets, scatter, survives_pooling, view_samples,
};
use super::edit::{Edit, EditTerm, KeepTarget};
use super::patches::{nearest_patch, Crops, PatchBank, StoredTargets, StyleBank};
use super::seams::SeamStep;
use super::text::TextTerm;
use super::{checkpointed, Event, Progress, StylizeConfig};

/// What a view's steps compare against, made once per view: c's VGG features, the nearest
/// style patch, c's matting statistics (with the photorealism term) and E_I(c) (with the text
/// term).
type ViewTargets = (
    ContentTargets,
    usize,
    Option<MattingStats>,
    Option<Vec<f32>>,
);

/// The batch capacity a view needs: every sample may be foreground, rounded up to 4.
fn view_batch(cfg: &StylizeConfig) -> u32 {
    (cfg.resolution * cfg.resolution).div_ceil(4) * 4
}

/// The planned views of `level`, as indices into the plan.
fn level_views(views: &ViewPlan, level: u32) -> Vec<usize> {
    (0..views.views.len())
        .filter(|&i| views.views[i].level == level as usize)
        .collect()
}

/// The steps of a level of `views` views: its epochs, cut at the cap if there is one.
pub(super) fn level_steps(cfg: &StylizeConfig, views: usize) -> u32 {
    let epochs = cfg.epochs_per_level.saturating_mul(views as u32);
    cfg.steps_per_level.map_or(epochs, |cap| cap.min(epochs))
}

/// Which of a level's `n` views its `step` trains on: epoch `step / n` goes through all of them
/// in an order shuffled by (seed, level, epoch), so that every view comes once per epoch and a
/// resumed run takes the same order.
fn epoch_view(seed: u64, level: u32, step: u32, n: usize) -> usize {
    let epoch = step as u64 / n as u64;
    let mut order: Vec<usize> = (0..n).collect();
    let key = seed ^ 0xe90c_0000_0000 ^ ((level as u64) << 32) ^ epoch;
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(key));
    order[step as usize % n]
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
    pub paging: &'a Paging,
    pub seams: &'a SeamGraph,
    /// An edit run's edited view, whose term joins every step.
    pub edit: Option<&'a Edit>,
    /// The distilled field's file, and the paging it is read with, when the bake adds the
    /// original's detail: an edit's keep term then holds the field to it ([`KeepTarget`]).
    pub distilled: Option<(&'a Path, &'a Paging)>,
    /// A render-farm job's patch bank, made once for all its shards.
    pub stored_bank: Option<&'a StyleBank>,
    /// And the style statistics of its patches, computed once with it.
    pub stored_targets: Option<&'a StoredTargets>,
}

/// Level by level, style steps over the level's views until the schedule ends; the field and
/// the schedule position are checkpointed at every level boundary and every interval. Returns
/// the field as an evaluator over the trainer's store, for baking.
pub(super) fn optimise(
    inputs: &StyleInputs<'_>,
    renderer: &mut GBufferRenderer,
    state: &mut State,
    field: Start,
    checkpoints: &mut Checkpoints,
    progress: Progress<'_>,
) -> Result<Evaluator> {
    let StyleInputs {
        ctx,
        weights,
        cfg,
        style_img,
        style_labels,
        views,
        textures,
        paging,
        seams,
        edit,
        distilled,
        stored_bank,
        stored_targets,
    } = *inputs;
    let adam = AdamConfig {
        lr: cfg.style_lr,
        ..AdamConfig::default()
    };
    let seam_step = SeamStep::new(ctx, seams, cfg.seam_weight)?;
    let edit = edit
        .map(|e| EditTerm::new(e, renderer, textures))
        .transpose()?;
    let distilled = match (&edit, distilled) {
        (Some(_), Some((path, paging))) => {
            Some(Evaluator::read(ctx, path, view_batch(cfg), paging)?)
        }
        _ => None,
    };
    let mut keep_target = KeepTarget::new(distilled, cfg.bake_detail);
    let batch = view_batch(cfg)
        + seam_step.as_ref().map_or(0, SeamStep::batch)
        + edit.as_ref().map_or(0, |e| e.len() as u32);
    let mut trainer = field.trainer(ctx, batch, adam, paging)?;
    let loss_cfg = cfg.loss_config();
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
    // The prompts' embeddings and the CLIP tower are made once for the run.
    let mut text = (cfg.text.as_ref())
        .filter(|t| t.weight > 0.0)
        .map(|t| TextTerm::new(ctx, t, res as usize, cfg.seed))
        .transpose()?;
    let crops = match stored_bank {
        Some(bank) => Crops::Stored(bank),
        None => Crops::Random {
            count: cfg.style_patches,
            seed: cfg.seed,
        },
    };
    let bank = PatchBank::new(
        ctx,
        weights,
        style_img,
        Some(style_labels),
        crops,
        cfg.resolution,
    )?;
    let style_targets = bank.style_targets(&mut loss, stored_targets)?;
    let total_steps: u64 = (0..cfg.levels)
        .map(|l| level_steps(cfg, level_views(views, l).len()) as u64)
        .sum();
    let mut last_save = Instant::now();
    while state.level < cfg.levels {
        let level = state.level;
        let level_views = level_views(views, level);
        if level_views.is_empty() {
            return Err(Error::InvalidInput(format!(
                "the view plan has no views at level {level}"
            )));
        }
        // Per view: c's features, its nearest style patch and, with the photorealism term, its
        // matting statistics, with the text term its CLIP image embedding, kept for the level's
        // later epochs.
        let mut content_cache: Vec<Option<ViewTargets>> =
            level_views.iter().map(|_| None).collect();
        let steps = level_steps(cfg, level_views.len());
        while state.step < steps {
            let which = epoch_view(cfg.seed, level, state.step, level_views.len());
            let view = &views.views[level_views[which]];
            state.views.push(level_views[which] as u32);
            let g = renderer.render(&view.camera())?;
            let s = view_samples(&g, textures);
            // The sky is masked out of the losses (paper §3.3): each pixel weighs its coverage.
            let mask = g.coverage();
            if !survives_pooling(&mask, res, res, deepest_pools) {
                // A view that sees nothing, or nothing the deepest tap keeps, teaches nothing;
                // it still counts as a step of its epoch, with no loss.
                state.content_loss.push(0.0);
                state.style_loss.push(0.0);
                state.photoreal_loss.push(0.0);
                state.semantic_loss.push(0.0);
                state.colour_loss.push(0.0);
                state.seam_loss.push(0.0);
                state.clip_loss.push(0.0);
                if edit.is_some() {
                    state.edited_loss.push(0.0);
                    state.kept_loss.push(0.0);
                }
                state.step += 1;
                state.style_steps += 1;
                continue;
            }
            // A view whose regions do not fit on the GPU together (a wide view of a large
            // scene) trains its most-sampled ones; the rest are composed from their original
            // colours, tinted by where their style stood when last trained, and get no
            // gradient this step. An edit's keep term needs every sample, so it pages instead.
            // Every step of a paged field learns the tints of the regions it evaluates.
            let paged = edit.is_none() && !trainer.holds_all();
            let trained = paged.then(|| trainer.step_regions(&s.region)).flatten();
            let colours = (content_cache[which].is_none() || paged)
                .then(|| content_colours(&s.uv, &s.region, textures));
            if content_cache[which].is_none() {
                let colours = colours.as_ref().expect("made for a new view");
                let c = compose(&g, &s, colours, cfg.sky);
                let stats = matting.as_ref().map(|m| m.stats(&c.data)).transpose()?;
                let patch = nearest_patch(&bank.descriptor(&c)?, &bank);
                let clip = text.as_ref().map(|t| t.content(&c.data)).transpose()?;
                content_cache[which] = Some((loss.content_targets(&c.data)?, patch, stats, clip));
            }
            if paged {
                state.offsets.resize(textures.len(), [0.0; 3]);
            }
            let (z_samples, part) = match (&trained, &colours) {
                (Some(regions), Some(colours)) => {
                    let (part, index) = s.part(regions);
                    let z_part = trainer.forward(&part.uv, &part.region)?;
                    let z = fill_in(&s, &index, &z_part, colours, &mut state.offsets);
                    (z, Some(part))
                }
                _ => {
                    let z = trainer.forward(&s.uv, &s.region)?;
                    if let (true, Some(colours)) = (paged, &colours) {
                        let all: Vec<usize> = (0..z.len()).collect();
                        learn_offsets(&s, &all, &z, colours, &mut state.offsets);
                    }
                    (z, None)
                }
            };
            let trains = part.as_ref().unwrap_or(&s);
            state.samples += s.uv.len() as u64;
            state.samples_trained += trains.uv.len() as u64;
            let z = compose(&g, &s, &z_samples, cfg.sky);
            let (content, patch, stats, clip_content) =
                content_cache[which].as_ref().expect("filled");
            // The class terms (semantic, colour) need the view's labels.
            let by_class = cfg.semantic_weight > 0.0 || cfg.colour_weight > 0.0;
            let view_labels = by_class.then(|| labels::pixel_labels(&g));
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
            // L_clip sees the whole of z, sky included.
            let clip = match (&mut text, clip_content) {
                (Some(t), Some(c)) => {
                    let v = t.eval(&z.data, c, state.style_steps)?;
                    (value.grad.iter_mut())
                        .zip(&v.grad)
                        .for_each(|(g, d)| *g += d);
                    v.loss
                }
                _ => 0.0,
            };
            // Each view comes once per epoch: with one epoch its targets are never read again,
            // and keeping the last level's hundreds would fill the device.
            if cfg.epochs_per_level == 1 {
                content_cache[which] = None;
            }
            let (mut uv, mut region, mut grad) = scatter(&g, trains, &value.grad);
            let seam = match &seam_step {
                Some(step) => {
                    let mut resident = vec![false; textures.len()];
                    trains
                        .region
                        .iter()
                        .for_each(|&r| resident[r as usize] = true);
                    let key = cfg.seed ^ 0x5ea3_0000_0000 ^ state.style_steps;
                    step.append(
                        &mut trainer,
                        &resident,
                        key,
                        (&mut uv, &mut region, &mut grad),
                    )?
                }
                None => 0.0,
            };
            if let Some(e) = &edit {
                // L_kept on this view's samples, in the view's own part of the batch.
                let c = |kept: &[usize]| keep_target.colours(&s, kept, textures);
                state.kept_loss.push(e.keep(&s, &z_samples, c, &mut grad)?);
                // One Adam step on the sum: the view's terms and L_edited at the edited view.
                let (loss, edit_grad) = e.at(&mut trainer)?;
                uv.extend_from_slice(&e.uv);
                region.extend_from_slice(&e.region);
                grad.extend(edit_grad);
                state.edited_loss.push(loss);
            }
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
            state.colour_loss.push(value.colour);
            state.seam_loss.push(seam);
            state.clip_loss.push(clip);
            state.step += 1;
            state.style_steps += 1;
            progress.event(&Event::Step {
                step: state.style_steps,
                level,
                content: value.content,
                style: value.style,
                semantic: value.semantic,
                colour: value.colour,
                photoreal,
                clip,
            });
            progress.event(&Event::Progress {
                stage: "stylize",
                done: state.style_steps,
                total: total_steps,
            });
            let cancelled = progress.cancelled();
            if cancelled || last_save.elapsed() >= cfg.checkpoint_interval {
                checkpoints.save_with(state, |path| trainer.save(path))?;
                checkpointed(progress, state);
                last_save = Instant::now();
            }
            if cancelled {
                return Err(Error::Cancelled);
            }
        }
        state.level += 1;
        state.step = 0;
        if state.level == cfg.levels {
            state.stage = Stage::Done;
        }
        checkpoints.save_with(state, |path| trainer.save(path))?;
        checkpointed(progress, state);
        last_save = Instant::now();
    }
    // Baking needs the parameters only; the moments stay in the checkpoint.
    drop((loss, matting, bank, style_targets, seam_step, text));
    trainer.into_evaluator(super::BAKE_CHUNK, paging)
}
