//! References of `glsl/clip/layer_norm_fwd.comp` and `layer_norm_bwd.comp`.

use crate::gpu::kernels::{layer_norm_bwd, layer_norm_fwd};

/// The buffers of `layer_norm_fwd.comp`: `x` and `y` are `[rows][width]`, `stats` `[rows][2]`.
pub struct LayerNormFwd<'a> {
    /// Input rows, `[rows][width]`.
    pub x: &'a [f32],
    /// Per-column scale (γ), `[width]`.
    pub weight: &'a [f32],
    /// Per-column offset (β), `[width]`.
    pub bias: &'a [f32],
    /// Normalised output, `[rows][width]`.
    pub y: &'a mut [f32],
    /// Per-row (mean, 1/sqrt(var + eps)) pairs, `[rows][2]`, kept for the backward pass.
    pub stats: &'a mut [f32],
}

/// `layer_norm_fwd.comp`: per row, the mean, then the biased variance about it, then
/// y = (x − mean)·inv·weight + bias with inv = 1/sqrt(var + eps).
pub fn layer_norm_fwd(b: LayerNormFwd<'_>, push: &layer_norm_fwd::Push) {
    let width = push.width as usize;
    for row in 0..push.rows as usize {
        let x = &b.x[row * width..(row + 1) * width];
        let mean = x.iter().sum::<f32>() / width as f32;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / width as f32;
        let inv = 1.0 / (var + push.eps).sqrt();
        for (i, &xi) in x.iter().enumerate() {
            b.y[row * width + i] = (xi - mean) * inv * b.weight[i] + b.bias[i];
        }
        b.stats[row * 2] = mean;
        b.stats[row * 2 + 1] = inv;
    }
}

/// The buffers of `layer_norm_bwd.comp`: `x`, `dy` and `dx` are `[rows][width]`, `stats`
/// the forward's `[rows][2]`.
pub struct LayerNormBwd<'a> {
    /// Forward input rows, `[rows][width]`.
    pub x: &'a [f32],
    /// Per-column scale (γ) the forward used, `[width]`.
    pub weight: &'a [f32],
    /// Per-row (mean, 1/sqrt(var + eps)) pairs the forward wrote, `[rows][2]`.
    pub stats: &'a [f32],
    /// Gradient with respect to the forward output, `[rows][width]`.
    pub dy: &'a [f32],
    /// Gradient with respect to `x`, `[rows][width]`, overwritten.
    pub dx: &'a mut [f32],
}

/// `layer_norm_bwd.comp`: g = dy·weight, dx = inv·(g − mean(g) − x̂·mean(g·x̂)).
pub fn layer_norm_bwd(b: LayerNormBwd<'_>, push: &layer_norm_bwd::Push) {
    let width = push.width as usize;
    for row in 0..push.rows as usize {
        let (mean, inv) = (b.stats[row * 2], b.stats[row * 2 + 1]);
        let at = row * width;
        let xhat = |i: usize| (b.x[at + i] - mean) * inv;
        let g = |i: usize| b.dy[at + i] * b.weight[i];
        let mg = (0..width).map(g).sum::<f32>() / width as f32;
        let mgx = (0..width).map(|i| g(i) * xhat(i)).sum::<f32>() / width as f32;
        for i in 0..width {
            b.dx[at + i] = inv * (g(i) - mg - xhat(i) * mgx);
        }
    }
}
