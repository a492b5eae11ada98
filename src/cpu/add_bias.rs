//! Reference of `glsl/clip/add_bias.comp`.

use crate::gpu::kernels::add_bias::Push;

/// `add_bias.comp`: `y[r][c] += bias[c]` over the `push.n` values of y's `[rows][push.width]`.
pub fn add_bias(bias: &[f32], y: &mut [f32], push: &Push) {
    let width = push.width as usize;
    for (i, v) in y[..push.n as usize].iter_mut().enumerate() {
        *v += bias[i % width];
    }
}
