//! References of the loss kernels in `glsl/loss/` (a `weight` of `None` is the kernel with
//! `MASKED` false: every position weighs 1), and [`perceptual_loss`], the whole of
//! `PerceptualLoss::eval` (with its semantic term) composed from them and the VGG-19 reference.

use crate::cpu::matmul_tiled::matmul_tiled;
use crate::cpu::vgg;
use crate::gpu::kernels;
use crate::loss::semantic::{class_masks, present, without_sky};
use crate::loss::{
    feature_unit2, gram_push, pool_mask2x2, style_term, LossConfig, StyleKind, STD_EPS,
};
use crate::vgg::net::Tap;
use crate::vgg::weights::VggWeights;

/// The buffers of `content_mse.comp`; `weight` is `None` for the kernel with `MASKED` false.
pub struct ContentMse<'a> {
    /// Features of the stylised view at the content tap, `[channels][positions]`.
    pub feat: &'a [f32],
    /// Content image's features at the same tap, same layout.
    pub target: &'a [f32],
    /// Per-position weights (the pooled view mask), `[positions]`.
    pub weight: Option<&'a [f32]>,
    /// Gradient with respect to `feat`, written or added to as `push.accumulate` says.
    pub grad: &'a mut [f32],
    /// Squared difference per feature, `[channels][positions]`, unweighted.
    pub sq: &'a mut [f32],
}

/// `content_mse.comp`: `grad (+)= scale·w[p]·(feat − target)`, `sq = (feat − target)²` over
/// `[n / positions][positions]` features.
pub fn content_mse(b: ContentMse<'_>, push: &kernels::content_mse::Push) {
    let positions = push.positions as usize;
    for i in 0..push.n as usize {
        let d = b.feat[i] - b.target[i];
        let g = push.scale * d * b.weight.map_or(1.0, |w| w[i % positions]);
        b.grad[i] = if push.accumulate != 0 { b.grad[i] } else { 0.0 } + g;
        b.sq[i] = d * d;
    }
}

/// `masked_moments.comp`: (Σw, mean, M2) of each row of `[rows][n]` values with column weights,
/// two-pass in f64; without weights, the (count, mean, M2) of `reduce_moments.comp`.
pub fn masked_moments(src: &[f32], weight: Option<&[f32]>, rows: usize, n: usize) -> Vec<[f32; 3]> {
    let w = |i: usize| weight.map_or(1.0, |w| w[i] as f64);
    let sum_w: f64 = (0..n).map(w).sum();
    (0..rows)
        .map(|r| {
            if sum_w == 0.0 {
                return [0.0; 3];
            }
            let xs = &src[r * n..(r + 1) * n];
            let mean = (0..n).map(|i| w(i) * xs[i] as f64).sum::<f64>() / sum_w;
            let m2: f64 = (0..n).map(|i| w(i) * (xs[i] as f64 - mean).powi(2)).sum();
            [sum_w as f32, mean as f32, m2 as f32]
        })
        .collect()
}

/// The flat `[C][mean, std]` of (Σw, mean, M2) moments, σ = sqrt(M2 / Σw + eps).
pub fn mean_std(moments: &[[f32; 3]]) -> Vec<f32> {
    let std = |m: &[f32; 3]| (m[2] as f64 / m[0] as f64 + STD_EPS as f64).sqrt() as f32;
    moments.iter().flat_map(|m| [m[1], std(m)]).collect()
}

/// The buffers of `style_meanstd_bwd.comp`, with the (Σw, mean, M2) `moments` as triplets;
/// `weight` is `None` for the kernel with `MASKED` false.
pub struct StyleMeanstdBwd<'a> {
    /// Features at the tap, `[channels][pixels]`.
    pub feat: &'a [f32],
    /// Per-pixel weights (view mask, or a class's share), `[pixels]`.
    pub weight: Option<&'a [f32]>,
    /// Per-channel (Σw, mean, M2) of `feat` under `weight`, `[channels]`.
    pub moments: &'a [[f32; 3]],
    /// Style statistics to match, flat `[channels][mean, std]`.
    pub target: &'a [f32],
    /// Gradient with respect to `feat`, written or added to as `push.accumulate` says.
    pub grad: &'a mut [f32],
}

/// `style_meanstd_bwd.comp`: grad (+)= d/dF of scale/2 · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)² for
/// `[channels][pixels]` features, given their `moments` and the flat `[C][mean, std]` `target`.
pub fn style_meanstd_bwd(b: StyleMeanstdBwd<'_>, push: &kernels::style_meanstd_bwd::Push) {
    let (target, pixels) = (b.target, push.pixels as usize);
    for c in 0..push.channels as usize {
        let [sum_w, mean, m2] = b.moments[c];
        let sigma = (m2 / sum_w + push.eps).sqrt();
        for p in 0..pixels {
            let i = c * pixels + p;
            let w = b.weight.map_or(1.0, |w| w[p]);
            let g = push.scale * w / sum_w
                * ((mean - target[2 * c])
                    + (sigma - target[2 * c + 1]) * (b.feat[i] - mean) / sigma);
            b.grad[i] = if push.accumulate != 0 { b.grad[i] } else { 0.0 } + g;
        }
    }
}

/// `gram_diff.comp`: diff = scale·(raw·inv_sum_w − target), sq = (raw·inv_sum_w − target)².
pub fn gram_diff(
    raw: &[f32],
    target: &[f32],
    diff: &mut [f32],
    sq: &mut [f32],
    inv_sum_w: f32,
    scale: f32,
) {
    for i in 0..raw.len() {
        let d = raw[i] * inv_sum_w - target[i];
        diff[i] = scale * d;
        sq[i] = d * d;
    }
}

/// `mask_features.comp`: `out = feat · w[p]` over `[channels][positions]` features.
pub fn mask_features(feat: &[f32], weight: &[f32], out: &mut [f32]) {
    for i in 0..feat.len() {
        out[i] = feat[i] * weight[i % weight.len()];
    }
}

/// An interleaved H×W×3 RGB image.
#[derive(Clone, Copy)]
pub struct Rgb<'a> {
    /// RGB values in 0-1, row-major `[height][width][3]`.
    pub data: &'a [f32],
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
}

/// The class ids of z (its width×height) and of the style image (its own size).
#[derive(Clone, Copy)]
pub struct Semantics<'a> {
    /// Class id per pixel of the view z, row-major width×height ([`crate::labels::Class`] ids).
    pub view: &'a [u8],
    /// Class id per pixel of the style image, row-major at its own size.
    pub style: &'a [u8],
}

/// The loss terms (weights applied, in f64) and dL/dz.
pub struct Loss {
    /// Content term, weight applied.
    pub content: f64,
    /// Global style term (mean/std or Gram, as `cfg.style` says), weight applied.
    pub style: f64,
    /// Local semantic style term L_ls (paper Eq. 6), weight applied; 0 without semantics.
    pub semantic: f64,
    /// Colour term (mean/std of the RGB input), weight applied; 0 when its weight is 0.
    pub colour: f64,
    /// dL/dz, the total's gradient with respect to the view, interleaved `[height][width][3]`.
    pub grad: Vec<f32>,
}

/// One mean/std style term at a tap, the global and the per-class ones alike (as
/// `loss::meanstd_term` on the GPU): λ·Σ_c (Δμ² + Δσ²) / (C·unit²) of the `weight`-masked
/// [C][pixels] features `feat` against `target`, its gradient added into `grad`. `shape` is
/// (channels, pixels, the feature unit²).
fn meanstd_term(
    feat: &[f32],
    weight: Option<&[f32]>,
    target: &[f32],
    (c, pixels, unit2): (usize, usize, f64),
    lambda: f64,
    grad: &mut [f32],
) -> f64 {
    let moments = masked_moments(feat, weight, c, pixels);
    let norm = c as f64 * unit2;
    let push = kernels::style_meanstd_bwd::Push {
        channels: c as u32,
        pixels: pixels as u32,
        scale: (2.0 * lambda / norm) as f32,
        eps: STD_EPS,
        accumulate: 1,
    };
    let bindings = StyleMeanstdBwd {
        feat,
        weight,
        moments: &moments,
        target,
        grad,
    };
    style_meanstd_bwd(bindings, &push);
    lambda * style_term(&mean_std(&moments), target) / norm
}

/// A tap's features in `trace` (of an image of width×height), [C][pixels], with C and the
/// tap's width and height.
fn tap_features(
    trace: &vgg::Trace,
    tap: Tap,
    width: usize,
    height: usize,
) -> (&[f32], usize, usize, usize) {
    match tap.stage() {
        Some(s) => {
            let (f, c, w, h) = &trace.outputs[s];
            (f, *c, *w, *h)
        }
        None => (&trace.input, 3, width, height),
    }
}

/// `PerceptualLoss::eval` of `z` against the features of `content` (an image of z's size) and
/// the statistics of `style`, under `mask` (z's width×height) if given, with the semantic term
/// if `semantics` are given and the colour term if `cfg.colour_weight` is not 0, in the order
/// the GPU takes: forward, the terms and their gradients at each tap, backward.
pub fn perceptual_loss(
    weights: &VggWeights,
    cfg: &LossConfig,
    z: Rgb<'_>,
    content: &[f32],
    style: Rgb<'_>,
    mask: Option<&[f32]>,
    semantics: Option<Semantics<'_>>,
) -> Loss {
    let (affine, convs) = (weights.preprocess().affine(), weights.convs());
    let taps = || cfg.style_taps.iter().chain([&cfg.content_tap]);
    let stages = taps().map(|t| t.stages()).max().expect("a tap");
    let (w, h) = (z.width, z.height);
    let zt = vgg::forward(convs, &affine, z.data, w, h, stages);
    let ct = vgg::forward(convs, &affine, content, w, h, stages);
    let st = vgg::forward(
        convs,
        &affine,
        style.data,
        style.width,
        style.height,
        stages,
    );
    // The mask after each pool of the network.
    let mut levels = vec![mask.map(<[f32]>::to_vec)];
    let (mut lw, mut lh) = (w, h);
    for _ in 0..taps().map(|t| t.pools()).max().expect("a tap") {
        let next = levels[levels.len() - 1].as_ref();
        levels.push(next.map(|m| pool_mask2x2(m, lw, lh).0));
        (lw, lh) = (lw / 2, lh / 2);
    }
    let weight_at = |tap: Tap| levels[tap.pools() as usize].as_deref();
    let sum_of = |weight: Option<&[f32]>, positions: usize| {
        weight.map_or(positions as f64, |w| w.iter().map(|&v| v as f64).sum())
    };

    // Per tap, by `Tap::stages`: the input's gradient first, then each stage's.
    let mut grads = vec![Vec::new(); stages + 1];
    let ci = cfg.content_tap.stage().expect("a VGG content tap");
    let (feat, c, tw, th) = &zt.outputs[ci];
    let positions = tw * th;
    let weight = weight_at(cfg.content_tap);
    let unit2 = feature_unit2(weights);
    let norm = *c as f64 * sum_of(weight, positions) * unit2;
    let (mut g, mut sq) = (vec![0.0; feat.len()], vec![0.0; feat.len()]);
    let scale = (2.0 * cfg.content_weight as f64 / norm) as f32;
    let target = &ct.outputs[ci].0;
    let push = kernels::content_mse::Push {
        n: feat.len() as u32,
        positions: positions as u32,
        scale,
        accumulate: 0,
    };
    let bindings = ContentMse {
        feat,
        target,
        weight,
        grad: &mut g,
        sq: &mut sq,
    };
    content_mse(bindings, &push);
    let w_of = |i: usize| weight.map_or(1.0, |w| w[i % positions] as f64);
    let weighted: f64 = sq
        .iter()
        .enumerate()
        .map(|(i, &v)| w_of(i) * v as f64)
        .sum();
    let content_loss = cfg.content_weight as f64 * weighted / norm;
    grads[ci + 1] = g;

    // The style image's weights: without its sky, and per class present at every style tap.
    let pools = cfg
        .style_taps
        .iter()
        .map(|t| t.pools())
        .max()
        .expect("a tap");
    let (sw, sh) = (style.width, style.height);
    let style_whole = semantics.map(|s| without_sky(s.style, sw, sh, pools));
    let mut style_classes =
        semantics.map_or(Vec::new(), |s| class_masks(s.style, None, sw, sh, pools));
    let kept = present(&style_classes, &cfg.style_taps);
    style_classes.retain(|m| kept.contains(&m.class));
    let whole_at = |tap: Tap| {
        style_whole
            .as_ref()
            .map(|l| l[tap.pools() as usize].0.as_slice())
    };

    // The style taps, then the input when the colour term is on: its global form without
    // labels, and always mean/std.
    let colour_w = cfg.colour_weight as f64;
    let colour = (colour_w != 0.0).then_some(Tap::Input);
    let stat_taps: Vec<Tap> = cfg.style_taps.iter().copied().chain(colour).collect();
    let (mut style_loss, mut colour_loss) = (0.0, 0.0);
    for &tap in &stat_taps {
        let (feat, c, tw, th) = tap_features(&zt, tap, w, h);
        let pixels = tw * th;
        let (sfeat, _, sw, sh) = tap_features(&st, tap, style.width, style.height);
        let weight = weight_at(tap);
        let sum_w = sum_of(weight, pixels);
        let g = &mut grads[tap.stages()];
        if g.is_empty() {
            *g = vec![0.0; feat.len()];
        }
        if tap == Tap::Input {
            if semantics.is_none() {
                let target = mean_std(&masked_moments(sfeat, whole_at(tap), c, sw * sh));
                let shape = (c, pixels, unit2);
                colour_loss += meanstd_term(feat, weight, &target, shape, colour_w, g);
            }
            continue;
        }
        let style_w = cfg.style_weight as f64;
        match cfg.style {
            StyleKind::MeanStd => {
                let target = mean_std(&masked_moments(sfeat, whole_at(tap), c, sw * sh));
                let shape = (c, pixels, unit2);
                style_loss += meanstd_term(feat, weight, &target, shape, style_w, g);
            }
            StyleKind::Gram => {
                // The style image's G = F·diag(w)·Fᵀ / Σw under its weight without sky (every
                // position 1 without labels); z's raw F·diag(w)·Fᵀ and dL/dF = D·F·diag(w).
                let mut target = vec![0.0; c * c];
                let mut sfw = sfeat.to_vec();
                if let Some(weight) = whole_at(tap) {
                    mask_features(sfeat, weight, &mut sfw);
                }
                let push = gram_push(c as u32, (sw * sh) as u32);
                matmul_tiled(&sfw, sfeat, &mut target, &push, false, true);
                let inv = (1.0 / sum_of(whole_at(tap), sw * sh)) as f32;
                target.iter_mut().for_each(|t| *t *= inv);
                let mut fw = feat.to_vec();
                if let Some(weight) = weight {
                    mask_features(feat, weight, &mut fw);
                }
                let n = c * c;
                let (mut raw, mut diff, mut sq) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
                matmul_tiled(
                    &fw,
                    feat,
                    &mut raw,
                    &gram_push(c as u32, pixels as u32),
                    false,
                    true,
                );
                let norm = n as f64 * unit2 * unit2;
                let scale = (4.0 * style_w / (norm * sum_w)) as f32;
                let inv_sum_w = (1.0 / sum_w) as f32;
                gram_diff(&raw, &target, &mut diff, &mut sq, inv_sum_w, scale);
                style_loss += style_w * sq.iter().map(|&v| v as f64).sum::<f64>() / norm;
                let push = kernels::matmul_tiled::Push {
                    m: c as u32,
                    n: pixels as u32,
                    k: c as u32,
                    accumulate: 1,
                };
                matmul_tiled(&diff, &fw, g, &push, false, false);
            }
        }
    }

    // Per class: the semantic term at the style taps, the colour term at the input.
    let mut semantic_loss = 0.0;
    let view_classes = semantics.map_or(Vec::new(), |s| class_masks(s.view, mask, w, h, pools));
    for m in &view_classes {
        let find = |c| style_classes.iter().find(|k| k.class == c);
        let matched = m.class.rematch(|c| find(c).is_some()).and_then(find);
        for &tap in &stat_taps {
            let (lambda, sum) = match tap {
                Tap::Input => (colour_w, &mut colour_loss),
                _ => (cfg.semantic_weight as f64, &mut semantic_loss),
            };
            let Some(weight) = m.at(tap).filter(|_| lambda != 0.0) else {
                continue;
            };
            let (feat, c, tw, th) = tap_features(&zt, tap, w, h);
            let (sfeat, _, sw, sh) = tap_features(&st, tap, style.width, style.height);
            let style_weight = matched.map_or(whole_at(tap), |k| k.at(tap));
            let target = mean_std(&masked_moments(sfeat, style_weight, c, sw * sh));
            let shape = (c, tw * th, unit2);
            let g = &mut grads[tap.stages()];
            *sum += meanstd_term(feat, Some(weight), &target, shape, lambda, g);
        }
    }
    let grad_input = grads.remove(0);
    Loss {
        content: content_loss,
        style: style_loss,
        semantic: semantic_loss,
        colour: colour_loss,
        grad: vgg::backward(convs, &affine, &zt, grads, grad_input, w, h),
    }
}
