//! The optimizer: Adam over the whole flat parameter buffer.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, adam};
use crate::gpu::{Context, Pipeline, Recorder};

/// Adam's settings; the defaults are tiny-cuda-nn's for neural graphics primitives.
#[derive(Clone, Copy, Debug)]
pub struct AdamConfig {
    /// Learning rate (default 1e-2).
    pub lr: f32,
    /// Decay of the first moment's running mean (default 0.9).
    pub beta1: f32,
    /// Decay of the second moment's running mean (default 0.99).
    pub beta2: f32,
    /// Added to the second moment's square root, against division by zero (default 1e-15).
    pub eps: f32,
    /// L2 decay: `weight_decay · p` is added to each non-zero gradient (default 0, none).
    pub weight_decay: f32,
}

impl AdamConfig {
    /// The `adam` kernel's push block for step `t` (1-based) over `n` parameters: the bias
    /// corrections hold the step, so the GPU kernel and its CPU reference take the same block.
    pub fn push(&self, n: u32, t: i32) -> adam::Push {
        adam::Push {
            n,
            lr: self.lr,
            beta1: self.beta1,
            beta2: self.beta2,
            eps: self.eps,
            bias1: 1.0 - self.beta1.powi(t),
            bias2: 1.0 - self.beta2.powi(t),
            weight_decay: self.weight_decay,
        }
    }
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-2,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-15,
            weight_decay: 0.0,
        }
    }
}

const ADAM_GROUPS: u32 = 1024;

/// The `adam` kernel. Reading its four buffers through their device addresses, as the VGG's
/// Winograd kernels do, did not make it faster on lavapipe: 39.6 s against 40.0 s over the
/// demo's 1,120 steps (2026-12-25), the table's traffic being what it costs.
pub struct AdamKernel {
    pipe: Pipeline,
}

impl AdamKernel {
    /// Builds the kernel's pipeline.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(AdamKernel {
            pipe: Pipeline::compute(ctx, &kernels::ADAM, &[])?,
        })
    }

    /// Records Adam's step `step` (1-based: step 0 would divide by a zero bias correction) over
    /// the first `total` parameters of the bound windows, each of which must hold them.
    pub fn record(
        &self,
        rec: &mut Recorder<'_>,
        config: &AdamConfig,
        bindings: &adam::Bindings<'_>,
        total: u32,
        step: u64,
    ) -> Result<()> {
        if step == 0 {
            return Err(Error::InvalidInput("Adam's steps count from 1".into()));
        }
        let b = bindings;
        let bytes = total as u64 * 4;
        if [b.params, b.grads, b.m, b.v]
            .iter()
            .any(|w| w.range() < bytes)
        {
            return Err(Error::InvalidInput(format!(
                "Adam over {total} parameters: a bound window holds fewer"
            )));
        }
        let t = step.min(i32::MAX as u64) as i32;
        let groups = total.div_ceil(256).min(ADAM_GROUPS);
        rec.run(&self.pipe, bindings, &config.push(total, t), [groups, 1, 1])
    }
}
