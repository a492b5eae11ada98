//! The seam term inside a style step ([`crate::loss::seam`]): which pairs a step ties, and
//! their gradient appended to the view's batch so that one field step takes both.

use std::sync::Arc;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::Result;
use crate::field::Trainer;
use crate::gpu::Context;
use crate::loss::seam::SeamLoss;
use crate::scene::seam::{SeamGraph, SeamPair};

/// Seam pairs a step ties at most: 2×2048 field samples beside a view's res² (9216 at the
/// quick schedule's 96²), a fifth of the step's field work there.
pub const SEAM_PAIRS_PER_STEP: usize = 2048;

pub(super) struct SeamStep<'a> {
    ctx: Arc<Context>,
    graph: &'a SeamGraph,
    loss: SeamLoss,
}

impl<'a> SeamStep<'a> {
    /// None when the term is off or the scene has no seams.
    pub fn new(ctx: &Arc<Context>, graph: &'a SeamGraph, weight: f32) -> Result<Option<Self>> {
        if weight == 0.0 || graph.pairs.is_empty() {
            return Ok(None);
        }
        Ok(Some(SeamStep {
            ctx: ctx.clone(),
            graph,
            loss: SeamLoss::new(ctx, weight)?,
        }))
    }

    /// Field samples a step adds to the view's batch at most.
    pub fn batch(&self) -> u32 {
        2 * SEAM_PAIRS_PER_STEP as u32
    }

    /// Appends to the step's batch the seam pairs whose two regions this step makes resident
    /// (`resident`, a mask over the regions: the view's), at most [`SEAM_PAIRS_PER_STEP`] of
    /// them drawn by `key`, with their gradient; returns the term's value (0 with no pair).
    /// An even number of pairs keeps the batch a multiple of 4.
    pub fn append(
        &self,
        trainer: &mut Trainer,
        resident: &[bool],
        key: u64,
        batch: (&mut Vec<[f32; 2]>, &mut Vec<u32>, &mut Vec<[f32; 3]>),
    ) -> Result<f32> {
        let both = |p: &&SeamPair| resident[p.a.region as usize] && resident[p.b.region as usize];
        let mut pairs: Vec<&SeamPair> = self.graph.pairs.iter().filter(both).collect();
        if pairs.len() > SEAM_PAIRS_PER_STEP {
            pairs = pairs
                .choose_multiple(&mut ChaCha8Rng::seed_from_u64(key), SEAM_PAIRS_PER_STEP)
                .copied()
                .collect();
        }
        pairs.truncate(pairs.len() / 2 * 2);
        if pairs.is_empty() {
            return Ok(0.0);
        }
        let sides = || pairs.iter().map(|p| p.a).chain(pairs.iter().map(|p| p.b));
        let uv: Vec<[f32; 2]> = sides().map(|s| s.uv).collect();
        let region: Vec<u32> = sides().map(|s| s.region).collect();
        let value = self.loss.eval(&self.ctx, &trainer.forward(&uv, &region)?)?;
        let (u, r, g) = batch;
        u.extend(uv);
        r.extend(region);
        g.extend(value.grad);
        Ok(value.loss)
    }
}
