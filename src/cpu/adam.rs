//! Reference of `glsl/field/adam.comp`, and the host optimiser of `stylecity style2d`.

use crate::gpu::kernels::adam::Push;

/// One Adam step with the kernel's `push` block (its bias corrections already hold the step);
/// entries with a zero gradient are skipped and gradients are cleared after use.
pub fn adam(params: &mut [f32], grads: &mut [f32], m: &mut [f32], v: &mut [f32], push: &Push) {
    let Push {
        lr,
        beta1,
        beta2,
        eps,
        bias1,
        bias2,
        weight_decay,
        ..
    } = *push;
    for i in 0..push.n as usize {
        let mut g = grads[i];
        if g == 0.0 {
            continue;
        }
        let p = params[i];
        g += weight_decay * p;
        let mi = beta1 * m[i] + (1.0 - beta1) * g;
        let vi = beta2 * v[i] + (1.0 - beta2) * g * g;
        m[i] = mi;
        v[i] = vi;
        params[i] = p - lr * (mi / bias1) / ((vi / bias2).sqrt() + eps);
        grads[i] = 0.0;
    }
}
