//! VGG kernels, network and losses against their `src/cpu/` references, finite differences of
//! the whole loss chain, and a sanity check of the real weights.

use stylecity::cpu::{loss as cpu_loss, vgg as cpu};
use stylecity::gpu::kernels::{
    conv3x3, maxpool2x2_bwd, maxpool2x2_fwd, relu_bwd, vgg_preprocess_bwd, vgg_preprocess_fwd,
};
use stylecity::gpu::{Buffer, BufferDesc};
use stylecity::loss::kernels::LossKernels;
use stylecity::loss::{pool_mask2x2, LossConfig, PerceptualLoss, StyleKind, STD_EPS};
use stylecity::vgg::net::{Activations, Network, Tap};
use stylecity::vgg::ops::{self, Shape, VggKernels};
use stylecity::vgg::weights::{Conv3x3, Preprocess, VggWeights, VGG19_CONVS};

use crate::common::{assert_close, gpu, random_f32, Tol, AWKWARD};

/// (images, cin, cout, width, height): odd sizes, 1×1, channel counts off multiples of 4 and of
/// the 8-channel block.
const CONV_SHAPES: &[(u32, u32, u32, u32, u32)] = &[
    (1, 3, 5, 7, 5),
    (2, 6, 9, 1, 1),
    (1, 13, 4, 13, 9),
    (2, 4, 17, 9, 13),
    (1, 1, 1, 2, 3),
];

fn shape(images: u32, channels: u32, width: u32, height: u32) -> Shape {
    Shape {
        images,
        channels,
        width,
        height,
    }
}

fn zeros(ctx: &std::sync::Arc<stylecity::gpu::Context>, n: usize) -> Buffer {
    Buffer::new(ctx, "out", BufferDesc::storage((n as u64 * 4).max(4))).unwrap()
}

#[test]
fn conv3x3_matches_cpu() {
    let ctx = gpu();
    let k = VggKernels::new(&ctx).unwrap();
    for (i, &(n, cin, cout, w, h)) in CONV_SHAPES.iter().enumerate() {
        let (ni, ci, co, wi, hi) = (
            n as usize,
            cin as usize,
            cout as usize,
            w as usize,
            h as usize,
        );
        let seed = 100 * i as u64;
        let x = random_f32(seed, ni * ci * wi * hi, -1.0, 1.0);
        let weight = random_f32(seed + 1, co * ci * 9, -0.5, 0.5);
        let bias = random_f32(seed + 2, co, -0.3, 0.3);
        let prior = random_f32(seed + 3, ni * co * wi * hi, -1.0, 1.0);
        let src = ctx.buffer_from("x", &x).unwrap();
        let wbuf = ctx
            .buffer_from("w", &ops::pack_conv_weights(&weight, ci, co))
            .unwrap();
        let bbuf = ctx.buffer_from("b", &ops::pack_bias(&bias)).unwrap();
        for (relu, accumulate) in [(true, false), (false, true)] {
            let dst = ctx.buffer_from("y", &prior).unwrap();
            ctx.submit(|rec| {
                k.conv3x3(
                    rec,
                    &conv3x3::Bindings {
                        src: src.bind(),
                        weights: wbuf.bind(),
                        bias: bbuf.bind(),
                        dst: dst.bind(),
                    },
                    shape(n, cin, w, h),
                    cout,
                    relu,
                    accumulate,
                )
            })
            .unwrap();
            let got: Vec<f32> = ctx.readback(&dst, 0, prior.len()).unwrap();
            let mut want = prior.clone();
            cpu::conv3x3(
                &x,
                &weight,
                Some(&bias),
                &mut want,
                ni,
                ci,
                co,
                wi,
                hi,
                relu,
                accumulate,
            );
            assert_close(
                &format!("conv3x3 {n}x{cin}->{cout} {w}x{h} relu={relu}"),
                &got,
                &want,
                Tol::F32.summing(ci * 9),
            );
        }
    }
}

/// The flipped-weight convolution the GPU uses for dL/dx against the scatter formulation.
#[test]
fn conv3x3_input_grad_matches_cpu() {
    let ctx = gpu();
    let k = VggKernels::new(&ctx).unwrap();
    for (i, &(n, cin, cout, w, h)) in CONV_SHAPES.iter().enumerate() {
        let (ni, ci, co, wi, hi) = (
            n as usize,
            cin as usize,
            cout as usize,
            w as usize,
            h as usize,
        );
        let seed = 200 * i as u64;
        let gy = random_f32(seed, ni * co * wi * hi, -1.0, 1.0);
        let weight = random_f32(seed + 1, co * ci * 9, -0.5, 0.5);
        let src = ctx.buffer_from("gy", &gy).unwrap();
        let wbuf = ctx
            .buffer_from("w", &ops::pack_conv_input_grad(&weight, ci, co))
            .unwrap();
        let bbuf = ctx
            .buffer_from("b", &ops::pack_bias(&vec![0.0; ci]))
            .unwrap();
        let dst = zeros(&ctx, ni * ci * wi * hi);
        ctx.submit(|rec| {
            k.conv3x3(
                rec,
                &conv3x3::Bindings {
                    src: src.bind(),
                    weights: wbuf.bind(),
                    bias: bbuf.bind(),
                    dst: dst.bind(),
                },
                shape(n, cout, w, h),
                cin,
                false,
                false,
            )
        })
        .unwrap();
        let got: Vec<f32> = ctx.readback(&dst, 0, ni * ci * wi * hi).unwrap();
        let mut want = vec![0.0; got.len()];
        cpu::conv3x3_input_grad(&gy, &weight, &mut want, ni, ci, co, wi, hi);
        assert_close(
            &format!("conv3x3 input grad {n}x{cin}<-{cout} {w}x{h}"),
            &got,
            &want,
            Tol::F32.summing(co * 9),
        );
    }
}

#[test]
fn maxpool2x2_fwd_and_bwd_match_cpu() {
    let ctx = gpu();
    let k = VggKernels::new(&ctx).unwrap();
    for (i, &(planes, w, h)) in [
        (3u32, 7u32, 5u32),
        (2, 13, 9),
        (5, 2, 2),
        (1, 3, 3),
        (4, 16, 11),
    ]
    .iter()
    .enumerate()
    {
        let (p, wi, hi) = (planes as usize, w as usize, h as usize);
        let mut x = random_f32(300 + i as u64, p * wi * hi, -1.0, 1.0);
        // Ties: a flat plane and repeated values check the first-in-scan-order rule.
        x[..wi * hi].fill(0.25);
        let input = shape(1, planes, w, h);
        let out_len = p * (wi / 2) * (hi / 2);
        let gy = random_f32(400 + i as u64, out_len, -1.0, 1.0);
        let prior = random_f32(500 + i as u64, x.len(), -1.0, 1.0);
        let src = ctx.buffer_from("x", &x).unwrap();
        let gbuf = ctx.buffer_from("gy", &gy).unwrap();
        let dst = zeros(&ctx, out_len);
        let gx = ctx.buffer_from("gx", &prior).unwrap();
        ctx.submit(|rec| {
            k.maxpool_fwd(
                rec,
                &maxpool2x2_fwd::Bindings {
                    src: src.bind(),
                    dst: dst.bind(),
                },
                input,
            )?;
            k.maxpool_bwd(
                rec,
                &maxpool2x2_bwd::Bindings {
                    src: src.bind(),
                    grad_out: gbuf.bind(),
                    grad_in: gx.bind(),
                },
                input,
                true,
            )
        })
        .unwrap();
        let mut want = vec![0.0; out_len];
        cpu::maxpool2x2_fwd(&x, &mut want, p, wi, hi);
        let exact = Tol { abs: 0.0, rel: 0.0 };
        assert_close(
            &format!("maxpool {planes}x{w}x{h}"),
            &ctx.readback(&dst, 0, out_len).unwrap(),
            &want,
            exact,
        );
        let mut want_g = prior.clone();
        cpu::maxpool2x2_bwd(&x, &gy, &mut want_g, p, wi, hi, true);
        assert_close(
            &format!("maxpool bwd {planes}x{w}x{h}"),
            &ctx.readback(&gx, 0, x.len()).unwrap(),
            &want_g,
            Tol::F32,
        );
    }
    let one = ctx.buffer_from("x", &[1.0f32]).unwrap();
    let err = ctx
        .submit(|rec| {
            k.maxpool_fwd(
                rec,
                &maxpool2x2_fwd::Bindings {
                    src: one.bind(),
                    dst: one.bind(),
                },
                shape(1, 1, 1, 1),
            )
        })
        .unwrap_err();
    assert!(err.to_string().contains("at least 2x2"), "{err}");
}

#[test]
fn relu_and_preprocess_match_cpu() {
    let ctx = gpu();
    let k = VggKernels::new(&ctx).unwrap();
    for &n in &[1usize, 7, 257] {
        let act = random_f32(n as u64, n, -1.0, 1.0);
        let g = random_f32(n as u64 + 1, n, -1.0, 1.0);
        let abuf = ctx.buffer_from("act", &act).unwrap();
        let gbuf = ctx.buffer_from("g", &g).unwrap();
        ctx.submit(|rec| {
            k.relu_bwd(
                rec,
                &relu_bwd::Bindings {
                    act: abuf.bind(),
                    grad: gbuf.bind(),
                },
                n,
            )
        })
        .unwrap();
        let mut want = g.clone();
        cpu::relu_bwd(&act, &mut want);
        assert_close(
            "relu_bwd",
            &ctx.readback(&gbuf, 0, n).unwrap(),
            &want,
            Tol::F32,
        );
    }
    for pre in [Preprocess::CaffeBgr, Preprocess::TorchvisionRgb] {
        let affine = pre.affine();
        let (pixels, images) = (7 * 5, 2);
        let rgb = random_f32(7, pixels * images * 3, 0.0, 1.0);
        let g = random_f32(8, pixels * images * 3, -1.0, 1.0);
        let rbuf = ctx.buffer_from("rgb", &rgb).unwrap();
        let gbuf = ctx.buffer_from("g", &g).unwrap();
        let out = zeros(&ctx, rgb.len());
        let gout = zeros(&ctx, rgb.len());
        ctx.submit(|rec| {
            k.preprocess_fwd(
                rec,
                &vgg_preprocess_fwd::Bindings {
                    rgb: rbuf.bind(),
                    dst: out.bind(),
                },
                pixels as u32,
                images as u32,
                &affine,
            )?;
            k.preprocess_bwd(
                rec,
                &vgg_preprocess_bwd::Bindings {
                    grad: gbuf.bind(),
                    grad_rgb: gout.bind(),
                },
                pixels as u32,
                images as u32,
                &affine,
            )
        })
        .unwrap();
        let mut want = vec![0.0; rgb.len()];
        cpu::vgg_preprocess_fwd(&rgb, &mut want, pixels, images, &affine);
        assert_close(
            "preprocess fwd",
            &ctx.readback(&out, 0, rgb.len()).unwrap(),
            &want,
            Tol::F32,
        );
        cpu::vgg_preprocess_bwd(&g, &mut want, pixels, images, &affine);
        assert_close(
            "preprocess bwd",
            &ctx.readback(&gout, 0, rgb.len()).unwrap(),
            &want,
            Tol::F32,
        );
    }
}

/// VGG-19-shaped weights, seeded random, scaled (He-like) so that activations stay O(1) through
/// the 13 convolutions.
pub fn random_weights(seed: u64) -> VggWeights {
    let convs = VGG19_CONVS
        .iter()
        .enumerate()
        .map(|(i, &spec)| {
            let fan_in = (spec.in_channels * 9) as f32;
            let a = (6.0 / fan_in).sqrt();
            Conv3x3 {
                spec,
                weight: random_f32(
                    seed + 2 * i as u64,
                    spec.out_channels * spec.in_channels * 9,
                    -a,
                    a,
                ),
                bias: random_f32(seed + 2 * i as u64 + 1, spec.out_channels, -0.05, 0.1),
            }
        })
        .collect();
    // A unit affine (RGB, 0-1 scaled by 1) keeps finite differences on pixels well-conditioned.
    VggWeights::new(convs, Preprocess::TorchvisionRgb).unwrap()
}

#[test]
fn network_taps_match_cpu() {
    let ctx = gpu();
    let weights = random_weights(1000);
    let net = Network::new(&ctx, &weights).unwrap();
    // Two different images in one batch: each must match its own CPU run.
    let (w, h) = (19u32, 17u32);
    let n = (w * h * 3) as usize;
    let rgb = random_f32(9, 2 * n, 0.0, 1.0);
    let acts = Activations::new(&net, 2, w, h, &Tap::ALL, false).unwrap();
    ctx.upload(acts.rgb(), 0, &rgb).unwrap();
    ctx.submit(|rec| net.forward(rec, &acts)).unwrap();
    for img in 0..2 {
        let trace = cpu::forward(
            weights.convs(),
            &weights.preprocess().affine(),
            &rgb[img * n..][..n],
            w as usize,
            h as usize,
            17,
        );
        for tap in Tap::ALL {
            let s = acts.shape(tap).unwrap();
            let per_image = s.len() / 2;
            let got: Vec<f32> = ctx
                .readback(
                    acts.tap(tap).unwrap(),
                    (img * per_image * 4) as u64,
                    per_image,
                )
                .unwrap();
            let (want, c, tw, th) = &trace.outputs[tap.stage()];
            assert_eq!(
                (s.images, s.channels, s.width, s.height),
                (2, *c as u32, *tw as u32, *th as u32),
                "{tap}"
            );
            let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
            assert_close(
                &format!("image {img} {tap}"),
                &got,
                want,
                Tol {
                    abs: 1e-4 * scale,
                    rel: 1e-3,
                },
            );
        }
    }
    let err = Activations::new(&net, 1, 15, 40, &[Tap::Relu5_1], false)
        .err()
        .unwrap();
    assert!(err.to_string().contains("16x16"), "{err}");
}

fn image_gradient_problem(seed: u64, w: u32, h: u32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = (w * h * 3) as usize;
    (
        random_f32(seed, n, 0.0, 1.0),
        random_f32(seed + 1, n, 0.0, 1.0),
        random_f32(seed + 2, (2 * w * 2 * h * 3) as usize, 0.0, 1.0),
    )
}

/// The CPU value and gradient of the same loss, from the reference forward and backward chain.
fn cpu_loss_and_grad(
    weights: &VggWeights,
    cfg: &LossConfig,
    z: &[f32],
    content: &[f32],
    style: (&[f32], usize, usize),
    w: usize,
    h: usize,
) -> (f64, f64, Vec<f32>) {
    let affine = weights.preprocess().affine();
    let convs = weights.convs();
    let deepest = cfg
        .style_taps
        .iter()
        .chain([&cfg.content_tap])
        .map(|t| t.stage())
        .max()
        .unwrap()
        + 1;
    let zt = cpu::forward(convs, &affine, z, w, h, deepest);
    let ct = cpu::forward(convs, &affine, content, w, h, deepest);
    let st = cpu::forward(convs, &affine, style.0, style.1, style.2, deepest);
    let mut grads = vec![Vec::new(); deepest];
    let ci = cfg.content_tap.stage();
    let (feat, ..) = &zt.outputs[ci];
    let mut g = vec![0.0; feat.len()];
    let mut sq = vec![0.0; feat.len()];
    cpu_loss::content_mse(
        feat,
        &ct.outputs[ci].0,
        &mut g,
        &mut sq,
        2.0 * cfg.content_weight / feat.len() as f32,
        false,
    );
    let content_loss =
        cfg.content_weight as f64 * sq.iter().map(|&v| v as f64).sum::<f64>() / sq.len() as f64;
    grads[ci] = g;
    let mut style_loss = 0.0;
    for tap in &cfg.style_taps {
        let s = tap.stage();
        let (feat, c, tw, th) = &zt.outputs[s];
        let (c, pixels) = (*c, tw * th);
        let (sfeat, _, sw, sh) = &st.outputs[s];
        if grads[s].is_empty() {
            grads[s] = vec![0.0; feat.len()];
        }
        let mut gs = std::mem::take(&mut grads[s]);
        match cfg.style {
            StyleKind::MeanStd => {
                let target = cpu_loss::mean_std(sfeat, c, sw * sh, STD_EPS);
                style_loss += cfg.style_weight as f64
                    * cpu_loss::style_meanstd(
                        &cpu_loss::mean_std(feat, c, pixels, STD_EPS),
                        &target,
                    );
                cpu_loss::style_meanstd_bwd(
                    feat,
                    &target,
                    &mut gs,
                    c,
                    pixels,
                    2.0 * cfg.style_weight,
                    STD_EPS,
                    true,
                );
            }
            StyleKind::Gram => {
                let target = cpu_loss::gram(sfeat, c, sw * sh);
                let raw: Vec<f32> = cpu_loss::gram(feat, c, pixels)
                    .iter()
                    .map(|g| g * pixels as f32)
                    .collect();
                let (mut diff, mut sq) = (vec![0.0; c * c], vec![0.0; c * c]);
                let scale = 4.0 * cfg.style_weight / (c * c * pixels) as f32;
                cpu_loss::gram_diff(
                    &raw,
                    &target,
                    &mut diff,
                    &mut sq,
                    1.0 / pixels as f32,
                    scale,
                );
                style_loss += cfg.style_weight as f64 * sq.iter().map(|&v| v as f64).sum::<f64>()
                    / sq.len() as f64;
                // dL/dF = diff · F
                for i in 0..c {
                    for p in 0..pixels {
                        gs[i * pixels + p] += (0..c)
                            .map(|j| diff[i * c + j] * feat[j * pixels + p])
                            .sum::<f32>();
                    }
                }
            }
        }
        grads[s] = gs;
    }
    let grad = cpu::backward(convs, &affine, &zt, grads, w, h);
    (content_loss, style_loss, grad)
}

#[test]
fn perceptual_loss_matches_cpu_and_finite_differences() {
    check_perceptual_loss(StyleKind::MeanStd, &[0, 5, 58, 150, 296]);
}

#[test]
fn gram_style_loss_matches_cpu_and_finite_differences() {
    check_perceptual_loss(StyleKind::Gram, &[7, 101, 222]);
}

fn check_perceptual_loss(style_kind: StyleKind, fd_points: &[usize]) {
    let ctx = gpu();
    let weights = random_weights(2000);
    let (w, h) = (11u32, 9u32);
    let (z, content, style) = image_gradient_problem(20, w, h);
    // Content at relu3_1 and a style tap shared with it check gradients meeting at one tap.
    let cfg = LossConfig {
        content_tap: Tap::Relu3_1,
        style_taps: vec![Tap::Relu1_1, Tap::Relu2_1, Tap::Relu3_1, Tap::Relu4_1],
        style: style_kind,
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg.clone()).unwrap();
    let st = loss.style_targets(&style, 2 * w, 2 * h).unwrap();
    let ct = loss.content_targets(&content).unwrap();
    let got = loss.eval(&z, &ct, &st).unwrap();
    let (c_loss, s_loss, grad) = cpu_loss_and_grad(
        &weights,
        &cfg,
        &z,
        &content,
        (&style, 2 * w as usize, 2 * h as usize),
        w as usize,
        h as usize,
    );
    assert!(c_loss > 0.0 && s_loss > 0.0);
    assert!(
        (got.content as f64 - c_loss).abs() < 1e-3 * c_loss,
        "content {} vs {c_loss}",
        got.content
    );
    assert!(
        (got.style as f64 - s_loss).abs() < 1e-3 * s_loss,
        "style {} vs {s_loss}",
        got.style
    );
    assert!((got.total - got.content - got.style).abs() <= 1e-6 * got.total.abs());
    let gmax = grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    assert_close(
        "dL/dz",
        &got.grad,
        &grad,
        Tol {
            abs: 2e-3 * gmax,
            rel: 1e-2,
        },
    );

    // Central differences of the GPU loss itself at a few pixels.
    let step = 2e-3f32;
    for &i in fd_points {
        let mut zp = z.clone();
        zp[i] += step;
        let up = loss.eval(&zp, &ct, &st).unwrap().total as f64;
        zp[i] = z[i] - step;
        let down = loss.eval(&zp, &ct, &st).unwrap().total as f64;
        let fd = (up - down) / (2.0 * step as f64);
        assert!(
            (fd - got.grad[i] as f64).abs() < 0.05 * gmax + 0.05 * fd.abs(),
            "dL/dz[{i}]: finite difference {fd}, analytic {}",
            got.grad[i]
        );
    }

    let err = loss.eval(&z[1..], &ct, &st).unwrap_err();
    assert!(err.to_string().contains("floats"), "{err}");
}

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
            let out = ctx
                .submit(|rec| kernels.masked_moments(rec, &sb, &wb, rows as u32, n as u32))
                .unwrap();
            let got: Vec<f32> = ctx.readback(&out, 0, rows * 3).unwrap();
            let want: Vec<f32> = cpu_loss::masked_moments(&src, &weight, rows, n)
                .into_iter()
                .flatten()
                .collect();
            assert_close(
                &format!("masked moments {rows}x{n}"),
                &got,
                &want,
                Tol {
                    abs: 1e-5 * n as f64,
                    rel: 1e-4,
                },
            );
        }
    }
}

/// The CPU value and gradient of the masked mean/std loss, from the reference chain.
#[allow(clippy::too_many_arguments)]
fn cpu_masked_loss_and_grad(
    weights: &VggWeights,
    cfg: &LossConfig,
    z: &[f32],
    content: &[f32],
    style: (&[f32], usize, usize),
    mask: &[f32],
    w: usize,
    h: usize,
) -> (f64, f64, Vec<f32>) {
    let affine = weights.preprocess().affine();
    let convs = weights.convs();
    let taps: Vec<Tap> = cfg
        .style_taps
        .iter()
        .chain([&cfg.content_tap])
        .copied()
        .collect();
    let deepest = taps.iter().map(|t| t.stage()).max().unwrap() + 1;
    let zt = cpu::forward(convs, &affine, z, w, h, deepest);
    let ct = cpu::forward(convs, &affine, content, w, h, deepest);
    let st = cpu::forward(convs, &affine, style.0, style.1, style.2, deepest);
    let mut levels = vec![(mask.to_vec(), w, h)];
    while levels.len() <= taps.iter().map(|t| t.pools()).max().unwrap() as usize {
        let (m, lw, lh) = levels.last().unwrap();
        levels.push(pool_mask2x2(m, *lw, *lh));
    }
    let weight_at = |tap: Tap| &levels[tap.pools() as usize].0;
    let mut grads = vec![Vec::new(); deepest];
    let ci = cfg.content_tap.stage();
    let (feat, c, ..) = &zt.outputs[ci];
    let wc = weight_at(cfg.content_tap);
    let sum_w: f64 = wc.iter().map(|&v| v as f64).sum();
    let mut g = vec![0.0; feat.len()];
    let mut sq = vec![0.0; feat.len()];
    cpu_loss::content_mse_masked(
        feat,
        &ct.outputs[ci].0,
        wc,
        &mut g,
        &mut sq,
        (2.0 * cfg.content_weight as f64 / (*c as f64 * sum_w)) as f32,
        false,
    );
    let weighted: f64 = sq
        .iter()
        .enumerate()
        .map(|(i, &v)| wc[i % wc.len()] as f64 * v as f64)
        .sum();
    let content_loss = cfg.content_weight as f64 * weighted / (*c as f64 * sum_w);
    grads[ci] = g;
    let mut style_loss = 0.0;
    for &tap in &cfg.style_taps {
        let s = tap.stage();
        let (feat, c, tw, th) = &zt.outputs[s];
        let (c, pixels) = (*c, tw * th);
        let (sfeat, _, sw, sh) = &st.outputs[s];
        if grads[s].is_empty() {
            grads[s] = vec![0.0; feat.len()];
        }
        let wt = weight_at(tap);
        match cfg.style {
            StyleKind::MeanStd => {
                let target = cpu_loss::mean_std(sfeat, c, sw * sh, STD_EPS);
                style_loss += cfg.style_weight as f64
                    * cpu_loss::style_meanstd(
                        &cpu_loss::mean_std_masked(feat, wt, c, pixels, STD_EPS),
                        &target,
                    );
                cpu_loss::style_meanstd_masked_bwd(
                    feat,
                    wt,
                    &target,
                    &mut grads[s],
                    c,
                    pixels,
                    2.0 * cfg.style_weight,
                    STD_EPS,
                    true,
                );
            }
            StyleKind::Gram => {
                let target = cpu_loss::gram(sfeat, c, sw * sh);
                let sum_w: f64 = wt.iter().map(|&v| v as f64).sum();
                let mut fw = vec![0.0; feat.len()];
                cpu_loss::mask_features(feat, wt, &mut fw);
                let raw: Vec<f32> = (0..c * c)
                    .map(|ij| {
                        let (a, b) = (
                            &fw[ij / c * pixels..][..pixels],
                            &feat[ij % c * pixels..][..pixels],
                        );
                        a.iter()
                            .zip(b)
                            .map(|(&x, &y)| x as f64 * y as f64)
                            .sum::<f64>() as f32
                    })
                    .collect();
                let (mut diff, mut sq) = (vec![0.0; c * c], vec![0.0; c * c]);
                let scale = (4.0 * cfg.style_weight as f64 / ((c * c) as f64 * sum_w)) as f32;
                cpu_loss::gram_diff(
                    &raw,
                    &target,
                    &mut diff,
                    &mut sq,
                    (1.0 / sum_w) as f32,
                    scale,
                );
                style_loss += cfg.style_weight as f64 * sq.iter().map(|&v| v as f64).sum::<f64>()
                    / sq.len() as f64;
                // dL/dF = diff · F·diag(w)
                for i in 0..c {
                    for p in 0..pixels {
                        grads[s][i * pixels + p] += (0..c)
                            .map(|j| diff[i * c + j] * fw[j * pixels + p])
                            .sum::<f32>();
                    }
                }
            }
        }
    }
    let grad = cpu::backward(convs, &affine, &zt, grads, w, h);
    (content_loss, style_loss, grad)
}

#[test]
fn masked_loss_matches_cpu_and_finite_differences() {
    check_masked_loss(StyleKind::MeanStd, &[250]);
}

#[test]
fn masked_gram_loss_matches_cpu_and_finite_differences() {
    check_masked_loss(StyleKind::Gram, &[222]);
}

fn check_masked_loss(style_kind: StyleKind, fd_points: &[usize]) {
    let ctx = gpu();
    let weights = random_weights(2100);
    // Odd sizes, so that the pools' floor drops a row and a column of the mask: 11x9 → 5x4 → 2x2 → 1x1.
    let (w, h) = (11u32, 9u32);
    let (z, content, style) = image_gradient_problem(30, w, h);
    // A style image of the loss's own size keeps the CPU reference quick: only its statistics count.
    let style = &style[..z.len()];
    let mask = random_mask(33, (w * h) as usize);
    let cfg = LossConfig {
        content_tap: Tap::Relu3_1,
        style_taps: vec![Tap::Relu1_1, Tap::Relu2_1, Tap::Relu3_1, Tap::Relu4_1],
        style: style_kind,
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg.clone()).unwrap();
    let st = loss.style_targets(style, w, h).unwrap();
    let ct = loss.content_targets(&content).unwrap();
    let got = loss.eval_masked(&z, &mask, &ct, &st).unwrap();
    let (c_loss, s_loss, grad) = cpu_masked_loss_and_grad(
        &weights,
        &cfg,
        &z,
        &content,
        (style, w as usize, h as usize),
        &mask,
        w as usize,
        h as usize,
    );
    assert!(c_loss > 0.0 && s_loss > 0.0);
    assert!(
        (got.content as f64 - c_loss).abs() < 1e-3 * c_loss,
        "content {} vs {c_loss}",
        got.content
    );
    assert!(
        (got.style as f64 - s_loss).abs() < 1e-3 * s_loss,
        "style {} vs {s_loss}",
        got.style
    );
    let gmax = grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    assert_close(
        "masked dL/dz",
        &got.grad,
        &grad,
        Tol {
            abs: 2e-3 * gmax,
            rel: 1e-2,
        },
    );
    // The mask changes the loss: it is not the unmasked one.
    let plain = loss.eval(&z, &ct, &st).unwrap();
    assert!((plain.total - got.total).abs() > 1e-3 * plain.total);

    // Central differences of the GPU masked loss, including pixels of mask zero.
    let zero = mask.iter().position(|&m| m == 0.0).unwrap();
    let step = 2e-3f32;
    for &i in [3 * zero + 1].iter().chain(fd_points) {
        let mut zp = z.clone();
        zp[i] += step;
        let up = loss.eval_masked(&zp, &mask, &ct, &st).unwrap().total as f64;
        zp[i] = z[i] - step;
        let down = loss.eval_masked(&zp, &mask, &ct, &st).unwrap().total as f64;
        let fd = (up - down) / (2.0 * step as f64);
        assert!(
            (fd - got.grad[i] as f64).abs() < 0.05 * gmax + 0.05 * fd.abs(),
            "masked dL/dz[{i}]: finite difference {fd}, analytic {}",
            got.grad[i]
        );
    }

    let err = loss.eval_masked(&z, &mask[1..], &ct, &st).unwrap_err();
    assert!(err.to_string().contains("mask of 11x9"), "{err}");
    let mut bad = mask.clone();
    bad[4] = 1.5;
    let err = loss.eval_masked(&z, &bad, &ct, &st).unwrap_err();
    assert!(err.to_string().contains("[0, 1]"), "{err}");
    bad[4] = f32::NAN;
    assert!(loss.eval_masked(&z, &bad, &ct, &st).is_err());
    // Only the last row and column (dropped by the first pool) are visible: nothing is left.
    let edge: Vec<f32> = (0..(w * h) as usize)
        .map(|p| (p % w as usize == 10 || p / w as usize == 8) as u32 as f32)
        .collect();
    let err = loss.eval_masked(&z, &edge, &ct, &st).unwrap_err();
    assert!(err.to_string().contains("covers nothing"), "{err}");
}

#[test]
fn masked_loss_with_ones_equals_eval() {
    let ctx = gpu();
    let weights = random_weights(2200);
    let (w, h) = (13u32, 10u32);
    let (z, content, style) = image_gradient_problem(50, w, h);
    let cfg = LossConfig {
        content_tap: Tap::Relu2_1,
        style_taps: vec![Tap::Relu1_1, Tap::Relu2_1, Tap::Relu3_1],
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg.clone()).unwrap();
    let st = loss.style_targets(&style, 2 * w, 2 * h).unwrap();
    let ct = loss.content_targets(&content).unwrap();
    let plain = loss.eval(&z, &ct, &st).unwrap();
    let ones = vec![1.0; (w * h) as usize];
    let masked = loss.eval_masked(&z, &ones, &ct, &st).unwrap();
    for (what, a, b) in [
        ("content", masked.content, plain.content),
        ("style", masked.style, plain.style),
        ("total", masked.total, plain.total),
    ] {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs(),
            "{what}: masked {a}, plain {b}"
        );
    }
    let gmax = plain.grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    assert_close(
        "dL/dz, all-ones mask",
        &masked.grad,
        &plain.grad,
        Tol {
            abs: 1e-4 * gmax,
            rel: 1e-3,
        },
    );

    // The Gram option too: with Σw = H·W the masked Gram matrix is the plain one.
    let gram_cfg = LossConfig {
        style: StyleKind::Gram,
        ..cfg
    };
    let mut gram = PerceptualLoss::new(&ctx, &weights, w, h, gram_cfg).unwrap();
    let gst = gram.style_targets(&style, 2 * w, 2 * h).unwrap();
    let gct = gram.content_targets(&content).unwrap();
    let plain = gram.eval(&z, &gct, &gst).unwrap();
    let masked = gram.eval_masked(&z, &ones, &gct, &gst).unwrap();
    assert!(
        (masked.style - plain.style).abs() <= 1e-4 * plain.style.abs(),
        "Gram style: masked {}, plain {}",
        masked.style,
        plain.style
    );
    let gmax = plain.grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    assert_close(
        "Gram dL/dz, all-ones mask",
        &masked.grad,
        &plain.grad,
        Tol {
            abs: 1e-4 * gmax,
            rel: 1e-3,
        },
    );
}

/// The real weights: a photo's features differ from a flat image's as they should.
#[test]
fn real_weights_photo_vs_flat() {
    let Some(weights) = crate::common::real_weights() else {
        return;
    };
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
    let photo_style = loss.style_targets(&photo, w, h).unwrap();
    let flat_style = loss.style_targets(&flat, w, h).unwrap();
    // Edges drive VGG's filters: the photo's channels vary far more than a flat image's, whose
    // only variation comes from the zero padding at the border.
    for (p, f) in photo_style.layers.iter().zip(&flat_style.layers) {
        let ps: f32 = p.target.iter().skip(1).step_by(2).sum();
        let fs: f32 = f.target.iter().skip(1).step_by(2).sum();
        assert!(ps > 1.5 * fs, "{}: photo sum of std {ps}, flat {fs}", p.tap);
    }
    let ct = loss.content_targets(&photo).unwrap();
    let same = loss.eval(&photo, &ct, &photo_style).unwrap();
    assert!(same.content < 1e-6 && same.style < 1e-6, "{same:?}");
    let other = loss.eval(&flat, &ct, &photo_style).unwrap();
    assert!(
        other.content > 1.0 && other.style > 1.0,
        "content {} style {}",
        other.content,
        other.style
    );
}

/// `stylecity vgg features` with a weights file of random VGG-19 weights: the six taps under
/// their names as f32 [C, H, W], equal to the CPU reference; bad input fails with a message.
#[test]
fn vgg_features_cli_writes_taps() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_weights(3000);
    let wpath = dir.path().join("w.safetensors");
    std::fs::write(&wpath, weights.to_safetensors().unwrap()).unwrap();
    let weights = VggWeights::load(&wpath).unwrap();
    let (w, h) = (20u32, 17u32);
    let pixels: Vec<u8> = random_f32(31, (w * h * 3) as usize, 0.0, 255.0)
        .iter()
        .map(|v| *v as u8)
        .collect();
    let img_path = dir.path().join("in.png");
    image::RgbImage::from_raw(w, h, pixels.clone())
        .unwrap()
        .save(&img_path)
        .unwrap();
    let out = dir.path().join("f.safetensors");
    let run = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_stylecity"))
            .args(args)
            .env("STYLECITY_VALIDATION", "1")
            .output()
            .unwrap()
    };
    let ok = run(&[
        "vgg".as_ref(),
        "features".as_ref(),
        img_path.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--weights".as_ref(),
        wpath.as_os_str(),
    ]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let bytes = std::fs::read(&out).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let rgb: Vec<f32> = pixels.iter().map(|&p| p as f32 / 255.0).collect();
    let trace = cpu::forward(
        weights.convs(),
        &weights.preprocess().affine(),
        &rgb,
        w as usize,
        h as usize,
        17,
    );
    for tap in Tap::ALL {
        let t = file.tensor(tap.name()).unwrap();
        let (want, c, tw, th) = &trace.outputs[tap.stage()];
        assert_eq!(t.dtype(), safetensors::Dtype::F32);
        assert_eq!(t.shape(), &[*c, *th, *tw], "{tap}");
        let got: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
        assert_close(
            tap.name(),
            &got,
            want,
            Tol {
                abs: 1e-4 * scale,
                rel: 1e-3,
            },
        );
    }
    let bad = run(&[
        "vgg".as_ref(),
        "features".as_ref(),
        img_path.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--weights".as_ref(),
        wpath.as_os_str(),
        "--layers".as_ref(),
        "relu9_9".as_ref(),
    ]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("relu4_2"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let missing = run(&[
        "vgg".as_ref(),
        "features".as_ref(),
        dir.path().join("nope.png").as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--weights".as_ref(),
        wpath.as_os_str(),
    ]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nope.png"));
}
