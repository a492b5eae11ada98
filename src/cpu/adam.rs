//! Reference of `glsl/field/adam.comp`.

/// One Adam step at step `t` (1-based); entries with a zero gradient are skipped and gradients
/// are cleared after use.
#[allow(clippy::too_many_arguments)]
pub fn adam(
    params: &mut [f32],
    grads: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    t: i32,
    weight_decay: f32,
) {
    let bias1 = 1.0 - beta1.powi(t);
    let bias2 = 1.0 - beta2.powi(t);
    for i in 0..params.len() {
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
