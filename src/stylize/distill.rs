//! The distillation stage (L_tex): the field learns the original textures before styling.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use crate::error::{Error, Result};
use crate::field::{psnr, AdamConfig, DistillConfig, Paging};
use crate::gpu::Context;
use crate::scene::texture::{ChartTexels, RegionTexture};

use super::checkpoint::{Checkpoints, Stage, Start, State};
use super::{checkpointed, Event, Progress, StylizeConfig};

/// Distils the field from the textures, sampling chart texels uniformly over all regions (over
/// one group of regions a step when the field is paged), until the PSNR target or the step
/// budget. Returns the bytes the field took on the GPU; the distilled field (without moments)
/// is the checkpoint it leaves, and is kept at `keep` too when given (the checkpoints after it
/// replace it, and the bake's detail is measured against it). While it trains, the field is in
/// memory only as the store's pages that a step touches.
pub(super) fn distill(
    (ctx, paging): (&Arc<Context>, &Paging),
    cfg: &StylizeConfig,
    textures: &[RegionTexture],
    state: &mut State,
    field: Start,
    (checkpoints, keep): (&mut Checkpoints, Option<&Path>),
    progress: Progress<'_>,
) -> Result<u64> {
    let adam = AdamConfig {
        lr: cfg.distill_lr,
        ..AdamConfig::default()
    };
    let mut trainer = field.trainer(ctx, cfg.distill_batch, adam, paging)?;
    let mut source = ChartTexels::new(textures);
    let distill_cfg = DistillConfig {
        steps: cfg.distill_steps,
        psnr_target: Some(cfg.distill_psnr_db),
        check_every: 50,
        // A sample is enough to decide whether to stop; the report measures more.
        check_texels: 1 << 16,
        seed: cfg.seed,
    };
    let mut last_save = Instant::now();
    let from = state.distill_step;
    crate::field::distill(
        &mut trainer,
        &mut source,
        &distill_cfg,
        from,
        &mut |trainer, s| {
            state.distill_step = s.step;
            state.psnr_db = s.psnr_db.or(state.psnr_db);
            progress.event(&Event::Progress {
                stage: "distill",
                done: s.step as u64,
                total: cfg.distill_steps as u64,
            });
            let cancelled = progress.cancelled();
            if cancelled || last_save.elapsed() >= cfg.checkpoint_interval {
                // From the trainer's store, where the field and its moments stay until the end.
                checkpoints.save_with(state, |path| trainer.save(path))?;
                checkpointed(progress, state);
                last_save = Instant::now();
            }
            if cancelled {
                return Err(Error::Cancelled);
            }
            Ok(())
        },
    )?;
    state.psnr_db = Some(psnr(&mut trainer, &mut source, 1 << 20, cfg.seed)?.db);
    // The style stage starts its own Adam moments: the distillation's are tuned to another loss.
    state.stage = Stage::Style;
    checkpoints.save_with(state, |path| {
        trainer.save_params(path)?;
        // Before the state that moves on to the style stage is written: a crash in between
        // redoes the end of distillation, and this with it.
        keep.map_or(Ok(()), |keep| crate::io::link_atomic(path, keep))
    })?;
    checkpointed(progress, state);
    Ok(trainer.gpu_bytes())
}
