//! Reference of `glsl/field/field_train.comp` plus the weight-gradient GEMMs the host records
//! after it: the full gradient of the batch's mean squared error, or (the kernel's `OUTPUT_GRAD`
//! form, for deferred back-propagation) of a loss whose gradient at each sample's colour is given.

use crate::cpu::field_fwd::{encode, grid_corners, mlp_forward, sigmoid};
use crate::field::{FieldConfig, Layout};

/// Mean squared error (per channel) of the field on the samples.
pub fn loss(
    cfg: &FieldConfig,
    layout: &Layout,
    params: &[f32],
    uv: &[[f32; 2]],
    region: &[u32],
    target: &[[f32; 3]],
) -> f64 {
    let rgb = crate::cpu::field_fwd::field_fwd(cfg, layout, params, uv, region);
    let sum: f64 = rgb
        .iter()
        .zip(target)
        .flat_map(|(y, t)| (0..3).map(move |c| (y[c] as f64 - t[c] as f64).powi(2)))
        .sum();
    sum / (3 * uv.len()) as f64
}

/// Σ_s g_s · y_s: the loss whose gradient at sample s's colour y_s is g_s. Its parameter
/// gradient is what [`field_train_output_grad`] gives.
pub fn linear_loss(
    cfg: &FieldConfig,
    layout: &Layout,
    params: &[f32],
    uv: &[[f32; 2]],
    region: &[u32],
    grad: &[[f32; 3]],
) -> f64 {
    let rgb = crate::cpu::field_fwd::field_fwd(cfg, layout, params, uv, region);
    rgb.iter()
        .zip(grad)
        .flat_map(|(y, g)| (0..3).map(move |c| y[c] as f64 * g[c] as f64))
        .sum()
}

/// dL/dparams of [`loss`], accumulated per sample in the kernel's order.
pub fn field_train(
    cfg: &FieldConfig,
    layout: &Layout,
    params: &[f32],
    uv: &[[f32; 2]],
    region: &[u32],
    target: &[[f32; 3]],
) -> Vec<f32> {
    let scale = 1.0 / (3.0 * uv.len() as f32);
    backprop(cfg, layout, params, uv, region, |s, y| {
        std::array::from_fn(|c| scale * 2.0 * (y[c] - target[s][c]))
    })
}

/// dL/dparams of [`linear_loss`]: the colour gradients `grad` pulled back through the field.
pub fn field_train_output_grad(
    cfg: &FieldConfig,
    layout: &Layout,
    params: &[f32],
    uv: &[[f32; 2]],
    region: &[u32],
    grad: &[[f32; 3]],
) -> Vec<f32> {
    backprop(cfg, layout, params, uv, region, |s, _| grad[s])
}

/// Pulls dL/dy (given per sample by `dl_dy(sample, y)`) back to every parameter.
fn backprop(
    cfg: &FieldConfig,
    layout: &Layout,
    params: &[f32],
    uv: &[[f32; 2]],
    region: &[u32],
    dl_dy: impl Fn(usize, [f32; 3]) -> [f32; 3],
) -> Vec<f32> {
    let levels = cfg.grid_levels();
    let w = cfg.width as usize;
    let hidden = cfg.hidden_layers as usize;
    let input = cfg.input_dim() as usize;
    let feats = cfg.features as usize;
    let mut grads = vec![0.0f32; params.len()];
    let mut h = vec![0.0; hidden * w];
    for (s, (&p, &r)) in uv.iter().zip(region).enumerate() {
        let r_levels = &levels[r as usize * cfg.levels as usize..][..cfg.levels as usize];
        let mlp = layout.mlp_offset as usize + r as usize * layout.mlp_stride as usize;
        let x = encode(cfg, r_levels, params, p);
        let z = mlp_forward(cfg, params, mlp, &x, &mut h);
        let y = z.map(sigmoid);
        let g = dl_dy(s, y);
        let dz: [f32; 3] = std::array::from_fn(|c| g[c] * y[c] * (1.0 - y[c]));
        // Output matrix and the last hidden layer's delta.
        let w_out = mlp + w * input + (hidden - 1) * w * w;
        let last = (hidden - 1) * w;
        let mut d = vec![0.0f32; w];
        for i in 0..w {
            let mut g = 0.0;
            for c in 0..3 {
                g += params[w_out + c * w + i] * dz[c];
                grads[w_out + c * w + i] += dz[c] * h[last + i];
            }
            d[i] = if h[last + i] > 0.0 { g } else { 0.0 };
        }
        for layer in (1..hidden).rev() {
            let wm = mlp + w * input + (layer - 1) * w * w;
            let mut prev = vec![0.0f32; w];
            for i in 0..w {
                let mut g = 0.0;
                for o in 0..w {
                    g += params[wm + o * w + i] * d[o];
                    grads[wm + o * w + i] += d[o] * h[(layer - 1) * w + i];
                }
                prev[i] = if h[(layer - 1) * w + i] > 0.0 { g } else { 0.0 };
            }
            d = prev;
        }
        for o in 0..w {
            for i in 0..input {
                grads[mlp + o * input + i] += d[o] * x[i];
            }
        }
        for (l, lv) in r_levels.iter().enumerate() {
            let (entry, weight) = grid_corners(lv, p);
            for f in 0..feats {
                let i = l * feats + f;
                let mut g = 0.0;
                for o in 0..w {
                    g += params[mlp + o * input + i] * d[o];
                }
                for k in 0..4 {
                    grads[entry[k] as usize * feats + f] += weight[k] * g;
                }
            }
        }
    }
    grads
}
