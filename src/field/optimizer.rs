//! The optimizer: Adam over the whole flat parameter buffer.

use crate::error::Result;
use crate::gpu::kernels::adam;
use crate::gpu::{Pipeline, Recorder};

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

/// Records Adam's step `step` over the first `total` parameters.
pub(super) fn record_adam(
    rec: &mut Recorder<'_>,
    pipe: &Pipeline,
    config: &AdamConfig,
    bindings: &adam::Bindings<'_>,
    total: u32,
    step: u64,
) -> Result<()> {
    let t = step.min(i32::MAX as u64) as i32;
    rec.run(
        pipe,
        bindings,
        &config.push(total, t),
        [total.div_ceil(256).min(ADAM_GROUPS), 1, 1],
    )
}
