//! Reference of `glsl/field/adam.comp`, and the host optimiser of `stylecity style2d`.

use crate::field::AdamConfig;

/// One Adam step at step `t` (1-based); entries with a zero gradient are skipped and gradients
/// are cleared after use.
pub fn adam(
    params: &mut [f32],
    grads: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    cfg: &AdamConfig,
    t: i32,
) {
    let bias1 = 1.0 - cfg.beta1.powi(t);
    let bias2 = 1.0 - cfg.beta2.powi(t);
    for i in 0..params.len() {
        let mut g = grads[i];
        if g == 0.0 {
            continue;
        }
        let p = params[i];
        g += cfg.weight_decay * p;
        let mi = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * g;
        let vi = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * g * g;
        m[i] = mi;
        v[i] = vi;
        params[i] = p - cfg.lr * (mi / bias1) / ((vi / bias2).sqrt() + cfg.eps);
        grads[i] = 0.0;
    }
}
