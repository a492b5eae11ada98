//! References of `glsl/clip/quick_gelu_fwd.comp` and `quick_gelu_bwd.comp`.

use crate::gpu::kernels::{quick_gelu_bwd, quick_gelu_fwd};

/// The buffers of `quick_gelu_fwd.comp`.
pub struct QuickGeluFwd<'a> {
    /// Input values (the first `push.n` are used).
    pub x: &'a [f32],
    /// Activations, written for the first `push.n` values.
    pub y: &'a mut [f32],
}

/// `quick_gelu_fwd.comp`: y = x·sigmoid(1.702·x).
pub fn quick_gelu_fwd(b: QuickGeluFwd<'_>, push: &quick_gelu_fwd::Push) {
    for i in 0..push.n as usize {
        let v = b.x[i];
        b.y[i] = v / (1.0 + (-1.702 * v).exp());
    }
}

/// The buffers of `quick_gelu_bwd.comp`.
pub struct QuickGeluBwd<'a> {
    /// Forward input values.
    pub x: &'a [f32],
    /// Gradient with respect to the forward output.
    pub dy: &'a [f32],
    /// Gradient with respect to `x`, overwritten for the first `push.n` values.
    pub dx: &'a mut [f32],
}

/// `quick_gelu_bwd.comp`: dx = dy·(s + 1.702·x·s·(1 − s)), s = sigmoid(1.702·x).
pub fn quick_gelu_bwd(b: QuickGeluBwd<'_>, push: &quick_gelu_bwd::Push) {
    for i in 0..push.n as usize {
        let v = b.x[i];
        let s = 1.0 / (1.0 + (-1.702 * v).exp());
        b.dx[i] = b.dy[i] * (s + 1.702 * v * s * (1.0 - s));
    }
}
