//! The loss kernels against their `src/cpu/loss.rs` references, unmasked and masked, on awkward
//! sizes; the whole loss against its CPU composition and central differences (with the local
//! semantic style term too); the real weights.

use stylecity::cpu::loss::{self as cpu, Rgb, Semantics};
use stylecity::gpu::kernels::{content_mse, gram_diff, mask_features, style_meanstd_bwd};
use stylecity::gpu::{Buffer, BufferDesc};
use stylecity::labels::Class;
use stylecity::loss::kernels::LossKernels;
use stylecity::loss::semantic::class_masks;
use stylecity::loss::{LossConfig, PerceptualLoss, StyleKind, StyleLayer, STD_EPS};
use stylecity::vgg::net::Tap;

use crate::common::{
    assert_close, check_gradient, gpu, random_f32, random_weights, real_weights, Tol, AWKWARD,
};

/// Seeded weights in [0,1] with about a third exact zeros and some exact ones.
fn random_mask(seed: u64, n: usize) -> Vec<f32> {
    let pick = random_f32(seed + 1, n, 0.0, 1.0);
    random_f32(seed, n, 0.0, 1.0)
        .iter()
        .zip(&pick)
        .map(|(&m, &p)| match p {
            p if p < 0.3 => 0.0,
            p if p > 0.9 => 1.0,
            _ => m,
        })
        .collect()
}

fn zeros(ctx: &std::sync::Arc<stylecity::gpu::Context>, n: usize) -> Buffer {
    Buffer::new(ctx, "out", BufferDesc::storage(n as u64 * 4)).unwrap()
}

const CHANNELS: usize = 3;

#[test]
fn content_mse_matches_cpu() {
    let ctx = gpu();
    let kernels = LossKernels::new(&ctx).unwrap();
    for (k, &positions) in AWKWARD.iter().enumerate() {
        let n = CHANNELS * positions;
        let seed = 100 + 10 * k as u64;
        let feat = random_f32(seed, n, -1.0, 2.0);
        let target = random_f32(seed + 1, n, -1.0, 2.0);
        let weight = random_mask(seed + 2, positions);
        let grad0 = random_f32(seed + 4, n, -1.0, 1.0);
        let (fb, tb, wb) = (
            ctx.buffer_from("feat", &feat).unwrap(),
            ctx.buffer_from("target", &target).unwrap(),
            ctx.buffer_from("weight", &weight).unwrap(),
        );
        for masked in [false, true] {
            for accumulate in [false, true] {
                let (gb, sb) = (ctx.buffer_from("grad", &grad0).unwrap(), zeros(&ctx, n));
                let w = masked.then_some(&wb);
                let (c, p) = (CHANNELS as u32, positions as u32);
                let bindings = content_mse::Bindings {
                    feat: fb.bind(),
                    target: tb.bind(),
                    weight: kernels.weight(w, p),
                    grad: gb.bind(),
                    sq: sb.bind(),
                };
                let push = content_mse::Push {
                    n: c * p,
                    positions: p,
                    scale: 0.7,
                    accumulate: accumulate as u32,
                };
                ctx.submit(|rec| kernels.content_mse(rec, &bindings, &push, masked))
                    .unwrap();
                let (mut grad, mut sq) = (grad0.clone(), vec![0.0; n]);
                let w = masked.then_some(weight.as_slice());
                let bindings = cpu::ContentMse {
                    feat: &feat,
                    target: &target,
                    weight: w,
                    grad: &mut grad,
                    sq: &mut sq,
                };
                cpu::content_mse(bindings, &push);
                let what = format!("content_mse {n} masked={masked} accumulate={accumulate}");
                let got: Vec<f32> = ctx.readback(&gb, 0, n).unwrap();
                assert_close(&format!("{what} grad"), &got, &grad, Tol::F32);
                let got: Vec<f32> = ctx.readback(&sb, 0, n).unwrap();
                assert_close(&format!("{what} sq"), &got, &sq, Tol::F32);
                if positions <= 257 && !accumulate {
                    // The gradient of 0.7/2 · Σ w·(feat − target)².
                    let f = |x: &[f32]| {
                        let d2 = |i: usize| (x[i] as f64 - target[i] as f64).powi(2);
                        let wi = |i: usize| w.map_or(1.0, |w| w[i % positions] as f64);
                        0.35 * (0..n).map(|i| wi(i) * d2(i)).sum::<f64>()
                    };
                    check_gradient(
                        &what,
                        f,
                        &feat,
                        &grad,
                        1e-3,
                        Tol {
                            abs: 1e-4,
                            rel: 1e-3,
                        },
                    );
                }
            }
        }
    }
}

/// The masked mean/std style term of [C][pixels] features in f64, for finite differences:
/// scale/2 · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)².
fn style_meanstd_f64(x: &[f32], weight: Option<&[f32]>, target: &[f32], scale: f64) -> f64 {
    let pixels = x.len() / CHANNELS;
    let w = |p: usize| weight.map_or(1.0, |w| w[p] as f64);
    let sum_w: f64 = (0..pixels).map(w).sum();
    (0..CHANNELS)
        .map(|c| {
            let xs = &x[c * pixels..][..pixels];
            let mean = (0..pixels).map(|p| w(p) * xs[p] as f64).sum::<f64>() / sum_w;
            let var = (0..pixels)
                .map(|p| w(p) * (xs[p] as f64 - mean).powi(2))
                .sum::<f64>()
                / sum_w;
            let sigma = (var + STD_EPS as f64).sqrt();
            (mean - target[2 * c] as f64).powi(2) + (sigma - target[2 * c + 1] as f64).powi(2)
        })
        .sum::<f64>()
        * scale
        / 2.0
}

#[test]
fn style_meanstd_bwd_matches_cpu() {
    let ctx = gpu();
    let kernels = LossKernels::new(&ctx).unwrap();
    for (k, &pixels) in AWKWARD.iter().enumerate() {
        let n = CHANNELS * pixels;
        let seed = 200 + 10 * k as u64;
        let feat = random_f32(seed, n, -1.0, 2.0);
        let mut weight = random_mask(seed + 1, pixels);
        // Some weight must be left: the loss refuses a mask that covers nothing.
        weight[0] = weight[0].max(0.5);
        let target: Vec<f32> = random_f32(seed + 2, 2 * CHANNELS, 0.1, 1.0);
        let grad0 = random_f32(seed + 3, n, -1.0, 1.0);
        for masked in [false, true] {
            let w = masked.then_some(weight.as_slice());
            let moments = cpu::masked_moments(&feat, w, CHANNELS, pixels);
            let flat: Vec<f32> = moments.iter().flatten().copied().collect();
            for accumulate in [false, true] {
                let (fb, wb, mb, tb, gb) = (
                    ctx.buffer_from("feat", &feat).unwrap(),
                    ctx.buffer_from("weight", &weight).unwrap(),
                    ctx.buffer_from("moments", &flat).unwrap(),
                    ctx.buffer_from("target", &target).unwrap(),
                    ctx.buffer_from("grad", &grad0).unwrap(),
                );
                let (c, p, gw) = (CHANNELS as u32, pixels as u32, masked.then_some(&wb));
                let bindings = style_meanstd_bwd::Bindings {
                    feat: fb.bind(),
                    weight: kernels.weight(gw, p),
                    moments: mb.bind(),
                    target: tb.bind(),
                    grad: gb.bind(),
                };
                let push = style_meanstd_bwd::Push {
                    channels: c,
                    pixels: p,
                    scale: 1.3,
                    eps: STD_EPS,
                    accumulate: accumulate as u32,
                };
                ctx.submit(|rec| kernels.style_meanstd_bwd(rec, &bindings, &push, masked))
                    .unwrap();
                let mut grad = grad0.clone();
                let bindings = cpu::StyleMeanstdBwd {
                    feat: &feat,
                    weight: w,
                    moments: &moments,
                    target: &target,
                    grad: &mut grad,
                };
                cpu::style_meanstd_bwd(bindings, &push);
                let what = format!("style_meanstd_bwd {n} masked={masked} accumulate={accumulate}");
                let got: Vec<f32> = ctx.readback(&gb, 0, n).unwrap();
                let gmax = grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
                let tol = Tol {
                    abs: 1e-5 * gmax,
                    rel: 1e-4,
                };
                assert_close(&what, &got, &grad, tol);
                if pixels <= 257 && !accumulate {
                    let f = |x: &[f32]| style_meanstd_f64(x, w, &target, 1.3);
                    let tol = Tol {
                        abs: 1e-3 * gmax,
                        rel: 1e-2,
                    };
                    check_gradient(&what, f, &feat, &grad, 1e-3, tol);
                }
            }
        }
    }
}

#[test]
fn gram_diff_matches_cpu() {
    let ctx = gpu();
    let kernels = LossKernels::new(&ctx).unwrap();
    for (k, &n) in AWKWARD.iter().enumerate() {
        let seed = 300 + 10 * k as u64;
        let raw = random_f32(seed, n, -50.0, 80.0);
        let target = random_f32(seed + 1, n, -1.0, 1.0);
        let (rb, tb, db, sb) = (
            ctx.buffer_from("raw", &raw).unwrap(),
            ctx.buffer_from("target", &target).unwrap(),
            zeros(&ctx, n),
            zeros(&ctx, n),
        );
        let (inv_sum_w, scale) = (1.0 / 37.5, 0.03);
        let bindings = gram_diff::Bindings {
            gram: rb.bind(),
            target: tb.bind(),
            diff: db.bind(),
            sq: sb.bind(),
        };
        let push = gram_diff::Push {
            n: n as u32,
            inv_sum_w,
            scale,
        };
        ctx.submit(|rec| kernels.gram_diff(rec, &bindings, &push))
            .unwrap();
        let (mut diff, mut sq) = (vec![0.0; n], vec![0.0; n]);
        cpu::gram_diff(&raw, &target, &mut diff, &mut sq, inv_sum_w, scale);
        let got: Vec<f32> = ctx.readback(&db, 0, n).unwrap();
        assert_close(&format!("gram_diff {n} diff"), &got, &diff, Tol::F32);
        let got: Vec<f32> = ctx.readback(&sb, 0, n).unwrap();
        assert_close(&format!("gram_diff {n} sq"), &got, &sq, Tol::F32);
    }
}

#[test]
fn mask_features_matches_cpu() {
    let ctx = gpu();
    let kernels = LossKernels::new(&ctx).unwrap();
    for (k, &positions) in AWKWARD.iter().enumerate() {
        let n = CHANNELS * positions;
        let seed = 400 + 10 * k as u64;
        let feat = random_f32(seed, n, -1.0, 2.0);
        let weight = random_mask(seed + 1, positions);
        let (fb, wb, ob) = (
            ctx.buffer_from("feat", &feat).unwrap(),
            ctx.buffer_from("weight", &weight).unwrap(),
            zeros(&ctx, n),
        );
        let (c, p) = (CHANNELS as u32, positions as u32);
        let bindings = mask_features::Bindings {
            feat: fb.bind(),
            weight: wb.bind(),
            out: ob.bind(),
        };
        let push = mask_features::Push {
            n: c * p,
            positions: p,
        };
        ctx.submit(|rec| kernels.mask_features(rec, &bindings, &push))
            .unwrap();
        let mut want = vec![0.0; n];
        cpu::mask_features(&feat, &weight, &mut want);
        let got: Vec<f32> = ctx.readback(&ob, 0, n).unwrap();
        assert_close(&format!("mask_features {n}"), &got, &want, Tol::F32);
    }
}

/// `masked_moments.comp` with weights, and `reduce_moments.comp` without, against the two-pass
/// reference.
#[test]
fn masked_moments_matches_cpu() {
    let ctx = gpu();
    let kernels = LossKernels::new(&ctx).unwrap();
    for (k, &n) in AWKWARD.iter().enumerate() {
        for rows in [1usize, 7] {
            let seed = 40 + 10 * k as u64 + rows as u64;
            let src = random_f32(seed, rows * n, -2.0, 3.0);
            let mut weight = random_mask(seed + 2, n);
            if n == 7 {
                // A row of weights that are all zero gives (0, 0, 0), not NaN.
                weight.iter_mut().for_each(|w| *w = 0.0);
            }
            let (sb, wb) = (
                ctx.buffer_from("src", &src).unwrap(),
                ctx.buffer_from("weight", &weight).unwrap(),
            );
            for masked in [false, true] {
                let w = masked.then_some(&wb);
                let out = ctx
                    .submit(|rec| kernels.moments(rec, &sb, w, rows as u32, n as u32))
                    .unwrap();
                let got: Vec<f32> = ctx.readback(&out, 0, rows * 3).unwrap();
                let w = masked.then_some(weight.as_slice());
                let want: Vec<f32> = cpu::masked_moments(&src, w, rows, n)
                    .into_iter()
                    .flatten()
                    .collect();
                let tol = Tol {
                    abs: 1e-5 * n as f64,
                    rel: 1e-4,
                };
                let what = format!("moments {rows}x{n} masked={masked}");
                assert_close(&what, &got, &want, tol);
            }
        }
    }
}

/// A loss image z, a content image of its size and a style image of twice its size.
fn image_gradient_problem(seed: u64, w: u32, h: u32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = (w * h * 3) as usize;
    (
        random_f32(seed, n, 0.0, 1.0),
        random_f32(seed + 1, n, 0.0, 1.0),
        random_f32(seed + 2, 4 * n, 0.0, 1.0),
    )
}

/// The GPU loss against its CPU composition, and central differences of the GPU loss itself at
/// `fd_points` (and, masked, at a pixel of mask zero).
fn check_loss(style_kind: StyleKind, masked: bool, fd_points: &[usize]) {
    let ctx = gpu();
    let weights = random_weights(2000);
    // Odd sizes, so that the pools' floor drops a row and a column (of the mask too):
    // 11x9 → 5x4 → 2x2 → 1x1.
    let (w, h) = (11u32, 9u32);
    let (z, content, style) = image_gradient_problem(20, w, h);
    let mask = masked.then(|| random_mask(33, (w * h) as usize));
    // Content at relu3_1 and a style tap shared with it check gradients meeting at one tap.
    let cfg = LossConfig {
        content_tap: Tap::Relu3_1,
        style_taps: vec![Tap::Relu1_1, Tap::Relu2_1, Tap::Relu3_1, Tap::Relu4_1],
        style: style_kind,
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg.clone()).unwrap();
    let st = loss.style_targets(&style, 2 * w, 2 * h, None).unwrap();
    let ct = loss.content_targets(&content).unwrap();
    let got = loss.eval(&z, mask.as_deref(), None, &ct, &st).unwrap();
    let rgb = |data, width, height| Rgb {
        data,
        width: width as usize,
        height: height as usize,
    };
    let want = cpu::perceptual_loss(
        &weights,
        &cfg,
        rgb(&z, w, h),
        &content,
        rgb(&style, 2 * w, 2 * h),
        mask.as_deref(),
        None,
    );
    assert!(want.content > 0.0 && want.style > 0.0 && want.colour > 0.0);
    for (what, got, want) in [
        ("content", got.content, want.content),
        ("style", got.style, want.style),
        ("colour", got.colour, want.colour),
    ] {
        assert!(
            (got as f64 - want).abs() < 1e-3 * want,
            "{what} {got} vs {want}"
        );
    }
    let sum = got.content + got.style + got.colour;
    assert!((got.total - sum).abs() <= 1e-6 * got.total.abs());
    let gmax = want.grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    let tol = Tol {
        abs: 2e-3 * gmax,
        rel: 1e-2,
    };
    assert_close("dL/dz", &got.grad, &want.grad, tol);

    let mut points = fd_points.to_vec();
    if let Some(mask) = &mask {
        // The mask changes the loss: z's weighted statistics are not the unmasked ones. (The
        // content term of these random images averages alike over any positions.)
        let plain = loss.eval(&z, None, None, &ct, &st).unwrap();
        assert!(
            (plain.style - got.style).abs() > 1e-3 * plain.style,
            "masked style {} against unmasked {}",
            got.style,
            plain.style
        );
        points.push(3 * mask.iter().position(|&m| m == 0.0).unwrap() + 1);
    }
    let f = |zp: &[f32]| {
        loss.eval(zp, mask.as_deref(), None, &ct, &st)
            .unwrap()
            .total as f64
    };
    check_points(f, &z, &got.grad, points, gmax);

    let err = loss
        .eval(&z[1..], mask.as_deref(), None, &ct, &st)
        .unwrap_err();
    assert!(err.to_string().contains("floats"), "{err}");
    if let Some(mask) = &mask {
        let err = loss.eval(&z, Some(&mask[1..]), None, &ct, &st).unwrap_err();
        assert!(err.to_string().contains("mask of 11x9"), "{err}");
        let mut bad = mask.clone();
        bad[4] = 1.5;
        let err = loss.eval(&z, Some(&bad), None, &ct, &st).unwrap_err();
        assert!(err.to_string().contains("[0, 1]"), "{err}");
        bad[4] = f32::NAN;
        assert!(loss.eval(&z, Some(&bad), None, &ct, &st).is_err());
        // Only the last row and column (dropped by the first pool) are visible: nothing is left.
        let edge: Vec<f32> = (0..(w * h) as usize)
            .map(|p| (p % w as usize == 10 || p / w as usize == 8) as u32 as f32)
            .collect();
        let err = loss.eval(&z, Some(&edge), None, &ct, &st).unwrap_err();
        assert!(err.to_string().contains("covers nothing"), "{err}");
    }
}

#[test]
fn perceptual_loss_matches_cpu_and_finite_differences() {
    check_loss(StyleKind::MeanStd, false, &[0, 5, 58, 150, 296]);
}

#[test]
fn gram_style_loss_matches_cpu_and_finite_differences() {
    check_loss(StyleKind::Gram, false, &[7, 101, 222]);
}

#[test]
fn masked_loss_matches_cpu_and_finite_differences() {
    check_loss(StyleKind::MeanStd, true, &[250]);
}

#[test]
fn masked_gram_loss_matches_cpu_and_finite_differences() {
    check_loss(StyleKind::Gram, true, &[222]);
}

/// View labels in blocks: sky top-left, building, window top-right, car bottom-right, and a
/// 3x3 plant patch too small to survive two pools.
fn view_labels(w: usize, h: usize) -> Vec<u8> {
    (0..w * h)
        .map(|p| {
            let (x, y) = (p % w, p / w);
            let class = match (x, y) {
                (1..=3, 6..=8) => Class::Plant,
                (0..=5, 0..=2) => Class::Sky,
                (0..=5, _) => Class::Building,
                (_, 0..=4) => Class::Window,
                _ => Class::Car,
            };
            class as u8
        })
        .collect()
}

/// Style labels in bands: sky, building, road. Window, car and plant are missing.
fn style_labels(w: usize, h: usize) -> Vec<u8> {
    (0..w * h)
        .map(|p| match p / w {
            y if y < 6 => Class::Sky as u8,
            y if y < 14 => Class::Building as u8,
            _ => Class::Road as u8,
        })
        .collect()
}

/// The semantic term: GPU against the CPU composition, central differences, re-matching.
#[test]
fn semantic_loss_matches_cpu_and_finite_differences() {
    check_semantic_loss(StyleKind::MeanStd);
}

/// The semantic term (mean/std) beside a Gram global term, which leaves out the style's sky
/// as the mean/std one does; a class without a match is held to the whole image's mean/std.
#[test]
fn semantic_loss_beside_a_gram_global_term_matches_cpu_and_finite_differences() {
    check_semantic_loss(StyleKind::Gram);
}

fn check_semantic_loss(kind: StyleKind) {
    let ctx = gpu();
    let weights = random_weights(2100);
    // 12x10 → 6x5 → 3x2.
    let (w, h) = (12u32, 10u32);
    let (z, content, style) = image_gradient_problem(70, w, h);
    let mask = random_mask(71, (w * h) as usize);
    let (view, sty) = (
        view_labels(w as usize, h as usize),
        style_labels(2 * w as usize, 2 * h as usize),
    );
    let cfg = LossConfig {
        content_tap: Tap::Relu2_1,
        style_taps: vec![Tap::Relu1_1, Tap::Relu2_1, Tap::Relu3_1],
        // Weigh the semantic term like the global one so that it shows in the gradient.
        semantic_weight: 1.0,
        style: kind,
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg.clone()).unwrap();
    let st = loss
        .style_targets(&style, 2 * w, 2 * h, Some(&sty))
        .unwrap();
    let classes: Vec<Class> = st.classes.iter().map(|c| c.class).collect();
    assert_eq!(classes, [Class::Building, Class::Road]);
    // Window climbs to building, car to road; plant falls back to the whole image.
    let same = |a: &[_], b: &[_]| std::ptr::eq(a, b);
    assert!(same(st.matched(Class::Window), &st.classes[0].layers));
    assert!(same(st.matched(Class::Car), &st.classes[1].layers));
    let whole = st.unmatched.as_deref().unwrap_or(&st.layers);
    assert!(same(st.matched(Class::Plant), whole));
    let kinds = |layers: &[StyleLayer]| layers.iter().map(|l| l.kind).collect::<Vec<_>>();
    assert_eq!(kinds(&st.layers[..3]), [kind; 3]);
    assert_eq!(kinds(whole), [StyleKind::MeanStd; 4]);
    assert_eq!(kinds(&st.classes[1].layers), [StyleKind::MeanStd; 4]);
    assert_eq!(st.unmatched.is_some(), kind == StyleKind::Gram);
    // Without its sky, the style's global statistics are others.
    let plain = loss.style_targets(&style, 2 * w, 2 * h, None).unwrap();
    assert!(plain.classes.is_empty() && plain.unmatched.is_none());
    assert_ne!(plain.layers[0].target, st.layers[0].target);
    // The statistics go through the host and back unchanged.
    let again = loss.upload_style_targets(&st.stats()).unwrap();
    assert_eq!(again.stats(), st.stats());

    let view_masks = class_masks(&view, Some(&mask), w as usize, h as usize, 2);
    let plant = view_masks.iter().find(|m| m.class == Class::Plant).unwrap();
    assert!(plant.at(Tap::Relu1_1).is_some() && plant.at(Tap::Relu3_1).is_none());

    let ct = loss.content_targets(&content).unwrap();
    let got = loss.eval(&z, Some(&mask), Some(&view), &ct, &st).unwrap();
    let rgb = |data, width, height| Rgb {
        data,
        width: width as usize,
        height: height as usize,
    };
    let semantics = Semantics {
        view: &view,
        style: &sty,
    };
    let want = cpu::perceptual_loss(
        &weights,
        &cfg,
        rgb(&z, w, h),
        &content,
        rgb(&style, 2 * w, 2 * h),
        Some(&mask),
        Some(semantics),
    );
    assert!(want.semantic > 0.0 && want.style > 0.0 && want.colour > 0.0);
    for (what, got, want) in [
        ("content", got.content, want.content),
        ("style", got.style, want.style),
        ("semantic", got.semantic, want.semantic),
        ("colour", got.colour, want.colour),
    ] {
        assert!(
            (got as f64 - want).abs() < 1e-3 * want,
            "{what} {got} vs {want}"
        );
    }
    let sum = got.content + got.style + got.semantic + got.colour;
    assert!((got.total - sum).abs() <= 1e-6 * got.total.abs());
    let gmax = want.grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    let tol = Tol {
        abs: 2e-3 * gmax,
        rel: 1e-2,
    };
    assert_close("dL/dz with labels", &got.grad, &want.grad, tol);
    // The labels change the gradient: the semantic term is in it, and the colour term per
    // class instead of over the view.
    let global = loss.eval(&z, Some(&mask), None, &ct, &st).unwrap();
    assert_eq!(global.semantic, 0.0);
    assert!((global.colour - got.colour).abs() > 1e-3 * got.colour);
    let moved = got
        .grad
        .iter()
        .zip(&global.grad)
        .filter(|(a, b)| (*a - *b).abs() > 1e-3 * gmax as f32);
    assert!(moved.count() > 10);

    // A plant pixel, a window pixel and a car pixel (green channel).
    let points = [7 * 12 + 2, 2 * 12 + 9, 7 * 12 + 10].map(|p| 3 * p + 1);
    let f = |zp: &[f32]| {
        let v = loss.eval(zp, Some(&mask), Some(&view), &ct, &st);
        v.unwrap().total as f64
    };
    check_points(f, &z, &got.grad, points, gmax);

    let err = loss
        .eval(&z, Some(&mask), Some(&view[1..]), &ct, &st)
        .unwrap_err();
    assert!(err.to_string().contains("view's labels"), "{err}");
    let mut bad = view.clone();
    bad[3] = 9;
    let err = loss
        .eval(&z, Some(&mask), Some(&bad), &ct, &st)
        .unwrap_err();
    assert!(err.to_string().contains("class id 9"), "{err}");
    let all_sky = vec![0u8; sty.len()];
    let err = loss
        .style_targets(&style, 2 * w, 2 * h, Some(&all_sky))
        .err()
        .unwrap();
    assert!(err.to_string().contains("not sky"), "{err}");
    if kind == StyleKind::Gram {
        // Gram targets made without the style's labels have no mean/std for the classes.
        let err = loss
            .eval(&z, Some(&mask), Some(&view), &ct, &plain)
            .unwrap_err();
        assert!(err.to_string().contains("without the style's"), "{err}");
    }
}

/// The mean RGB of the pixels of `class` in an interleaved image with class ids `labels`.
fn class_mean(rgb: &[f32], labels: &[u8], class: Class) -> [f64; 3] {
    let mut sum = [0.0; 3];
    let mut n = 0.0;
    for (px, _) in rgb.chunks(3).zip(labels).filter(|(_, &l)| l == class as u8) {
        (0..3).for_each(|c| sum[c] += px[c] as f64);
        n += 1.0;
    }
    sum.map(|s| s / n)
}

/// The colour term alone, descended with Adam on the pixels: each class's mean colour goes to
/// its matched style class's (window climbs to building), and the sky, which has no term, is
/// never touched.
#[test]
fn colour_term_moves_class_means_to_the_style() {
    let ctx = gpu();
    let weights = random_weights(2300);
    let (w, h) = (14u32, 11u32);
    let n = (w * h) as usize;
    let mut z = random_f32(80, 3 * n, 0.0, 1.0);
    let view = view_labels(w as usize, h as usize);
    // The style: a dark red building band and a pale grey road band under its sky, each with
    // some spread.
    let (sw, sh) = (2 * w as usize, 2 * h as usize);
    let sty = style_labels(sw, sh);
    let noise = random_f32(81, 3 * sw * sh, -0.1, 0.1);
    let style: Vec<f32> = (0..3 * sw * sh)
        .map(|i| {
            let base = match Class::from_id(sty[i / 3]) {
                Some(Class::Building) => [0.55, 0.2, 0.15][i % 3],
                Some(Class::Road) => [0.8, 0.8, 0.75][i % 3],
                _ => [0.5, 0.7, 0.95][i % 3],
            };
            base + noise[i]
        })
        .collect();
    let cfg = LossConfig {
        content_weight: 0.0,
        style_weight: 0.0,
        semantic_weight: 0.0,
        colour_weight: 1.0,
        content_tap: Tap::Relu1_1,
        style_taps: vec![Tap::Relu1_1],
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg).unwrap();
    let st = loss
        .style_targets(&style, sw as u32, sh as u32, Some(&sty))
        .unwrap();
    let ct = loss.content_targets(&z).unwrap();
    let style_mean = |class| class_mean(&style, &sty, class);
    // View class → the style class it is matched to.
    let pairs = [
        (Class::Building, Class::Building),
        (Class::Window, Class::Building),
        (Class::Car, Class::Road),
    ];
    let distance = |z: &[f32], (view_class, style_class): (Class, Class)| {
        let (a, b) = (class_mean(z, &view, view_class), style_mean(style_class));
        (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>().sqrt()
    };
    let before: Vec<f64> = pairs.iter().map(|&p| distance(&z, p)).collect();
    let start = z.clone();
    let adam = stylecity::field::AdamConfig {
        lr: 0.02,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: 0.0,
    };
    let (mut m, mut v) = (vec![0.0; z.len()], vec![0.0; z.len()]);
    let mut values = Vec::new();
    for t in 1..=30 {
        let value = loss.eval(&z, None, Some(&view), &ct, &st).unwrap();
        assert_eq!(
            (value.content, value.style, value.semantic),
            (0.0, 0.0, 0.0)
        );
        let mut grad = value.grad.clone();
        let push = adam.push(z.len() as u32, t);
        stylecity::cpu::adam::adam(&mut z, &mut grad, &mut m, &mut v, &push);
        values.push(value.colour);
    }
    let after: Vec<f64> = pairs.iter().map(|&p| distance(&z, p)).collect();
    for ((pair, b), a) in pairs.iter().zip(&before).zip(&after) {
        assert!(*b > 0.2, "{pair:?} starts {b} from its target");
        assert!(a < &(0.2 * b), "{pair:?}: distance {b} → {a}");
    }
    assert!(values[29] < 0.1 * values[0], "colour term {values:?}");
    let sky = (0..n).filter(|&p| view[p] == Class::Sky as u8);
    assert!(sky.flat_map(|p| 3 * p..3 * p + 3).all(|i| z[i] == start[i]));
    // Without labels the term is the view's, sky included, against the whole style image.
    let whole = loss.eval(&start, None, None, &ct, &st).unwrap();
    let sky_pixel = 3 * view.iter().position(|&l| l == Class::Sky as u8).unwrap();
    assert!(whole.colour > 0.0 && whole.grad[sky_pixel] != 0.0);
}

/// The unmasked kernels (no weight read) against the masked ones with a mask of ones.
#[test]
fn masked_loss_with_ones_equals_eval() {
    let ctx = gpu();
    let weights = random_weights(2200);
    let (w, h) = (13u32, 10u32);
    let (z, content, style) = image_gradient_problem(50, w, h);
    let ones = vec![1.0; (w * h) as usize];
    for kind in [StyleKind::MeanStd, StyleKind::Gram] {
        let cfg = LossConfig {
            content_tap: Tap::Relu2_1,
            style_taps: vec![Tap::Relu1_1, Tap::Relu2_1, Tap::Relu3_1],
            style: kind,
            ..LossConfig::default()
        };
        let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg).unwrap();
        let st = loss.style_targets(&style, 2 * w, 2 * h, None).unwrap();
        let ct = loss.content_targets(&content).unwrap();
        let plain = loss.eval(&z, None, None, &ct, &st).unwrap();
        let masked = loss.eval(&z, Some(&ones), None, &ct, &st).unwrap();
        for (what, a, b) in [
            ("content", masked.content, plain.content),
            ("style", masked.style, plain.style),
            ("total", masked.total, plain.total),
        ] {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs(),
                "{kind:?} {what}: masked {a}, plain {b}"
            );
        }
        let gmax = plain.grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
        let tol = Tol {
            abs: 1e-4 * gmax,
            rel: 1e-3,
        };
        assert_close(
            &format!("{kind:?} dL/dz, all-ones mask"),
            &masked.grad,
            &plain.grad,
            tol,
        );
    }
}

/// The real weights: a photo's features differ from a flat image's as they should.
#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn real_weights_photo_vs_flat() {
    let weights = real_weights();
    let ctx = gpu();
    let img = image::open(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tools/data/styles/city_overcast.png"
    ))
    .unwrap()
    .resize_exact(48, 32, image::imageops::FilterType::Triangle)
    .to_rgb32f();
    let (w, h) = (48u32, 32u32);
    let photo: Vec<f32> = img.into_raw();
    let mean: Vec<f32> = (0..3)
        .map(|c| photo.iter().skip(c).step_by(3).sum::<f32>() / (w * h) as f32)
        .collect();
    let flat: Vec<f32> = (0..(w * h) as usize).flat_map(|_| mean.clone()).collect();
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, LossConfig::default()).unwrap();
    let photo_style = loss.style_targets(&photo, w, h, None).unwrap();
    let flat_style = loss.style_targets(&flat, w, h, None).unwrap();
    // Edges drive VGG's filters: the photo's channels vary far more than a flat image's, whose
    // only variation comes from the zero padding at the border.
    for (p, f) in photo_style.layers.iter().zip(&flat_style.layers) {
        let ps: f32 = p.target.iter().skip(1).step_by(2).sum();
        let fs: f32 = f.target.iter().skip(1).step_by(2).sum();
        assert!(ps > 1.5 * fs, "{}: photo sum of std {ps}, flat {fs}", p.tap);
    }
    let ct = loss.content_targets(&photo).unwrap();
    let same = loss.eval(&photo, None, None, &ct, &photo_style).unwrap();
    assert!(same.content < 1e-6 && same.style < 1e-6, "{same:?}");
    let other = loss.eval(&flat, None, None, &ct, &photo_style).unwrap();
    assert!(
        other.content > 1e-2 && other.style > 1e-2,
        "content {} style {}",
        other.content,
        other.style
    );
}

/// Central differences of `f` at entries `points` of `z` against the analytic `grad`, within 5%
/// of the largest gradient `gmax` plus 5% of the difference. A step of 2e-3 keeps float rounding
/// of the loss out of the difference.
fn check_points(
    mut f: impl FnMut(&[f32]) -> f64,
    z: &[f32],
    grad: &[f32],
    points: impl IntoIterator<Item = usize>,
    gmax: f64,
) {
    let step = 2e-3f32;
    for i in points {
        let mut zp = z.to_vec();
        zp[i] += step;
        let up = f(&zp);
        zp[i] = z[i] - step;
        let down = f(&zp);
        let fd = (up - down) / (2.0 * step as f64);
        assert!(
            (fd - grad[i] as f64).abs() < 0.05 * gmax + 0.05 * fd.abs(),
            "dL/dz[{i}]: finite difference {fd}, analytic {}",
            grad[i]
        );
    }
}
