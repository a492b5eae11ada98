//! VGG kernels and network against their `src/cpu/` references, and the `vgg features` command.

use stylecity::cpu::vgg as cpu;
use stylecity::cpu::winograd as cpu_winograd;
use stylecity::gpu::kernels::{
    conv3x3, maxpool2x2_bwd, maxpool2x2_fwd, relu_bwd, vgg_preprocess_bwd, vgg_preprocess_fwd,
    winograd_gemm, winograd_input, winograd_output,
};
use stylecity::gpu::{Buffer, BufferDesc};
use stylecity::vgg::net::{Activations, Network, Tap};
use stylecity::vgg::ops::{self, ConvKernel, Shape, VggKernels};
use stylecity::vgg::weights::{Preprocess, VggWeights};

use crate::common::{assert_close, gpu, gpu_tuned, random_f32, random_weights, Tol};

/// (images, cin, cout, width, height): odd sizes, 1×1, channel counts off multiples of 4 and of
/// the 8-channel block.
const CONV_SHAPES: &[(u32, u32, u32, u32, u32)] = &[
    (1, 3, 5, 7, 5),
    (2, 6, 9, 1, 1),
    (1, 13, 4, 13, 9),
    (2, 4, 17, 9, 13),
    (1, 1, 1, 2, 3),
    // Two workgroups of pixel blocks (the second partial), subgroups straddling rows, and a
    // partial last channel block.
    (1, 19, 20, 37, 11),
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

/// The builds of the convolution this device runs: plain weight loads, and (with subgroup
/// broadcast, which lavapipe on an AVX2 CPU has) loads shared across subgroups; without it the
/// shared build is refused by name.
fn conv_builds(ctx: &std::sync::Arc<stylecity::gpu::Context>) -> Vec<(bool, VggKernels)> {
    let mut builds = vec![(false, VggKernels::with_shared_weights(ctx, false).unwrap())];
    match VggKernels::with_shared_weights(ctx, true) {
        Ok(k) => {
            assert!(ctx.features().subgroup_broadcast);
            builds.push((true, k));
        }
        Err(err) => {
            assert!(!ctx.features().subgroup_broadcast, "{err}");
            assert!(err.to_string().contains("GroupNonUniformBallot"), "{err}");
        }
    }
    builds
}

/// One GPU convolution of `x` (shape `input`) with packed `weights` and `bias` onto `prior`.
#[allow(clippy::too_many_arguments)]
fn gpu_conv(
    ctx: &std::sync::Arc<stylecity::gpu::Context>,
    k: &VggKernels,
    x: &[f32],
    weights: &[f32],
    bias: &[f32],
    prior: &[f32],
    input: Shape,
    cout: u32,
    (relu, accumulate): (bool, bool),
) -> Vec<f32> {
    let src = ctx.buffer_from("x", x).unwrap();
    let wbuf = ctx.buffer_from("w", weights).unwrap();
    let bbuf = ctx.buffer_from("b", bias).unwrap();
    let dst = ctx.buffer_from("y", prior).unwrap();
    ctx.submit(|rec| {
        k.conv3x3(
            rec,
            &conv3x3::Bindings {
                src: src.bind(),
                weights: wbuf.bind(),
                bias: bbuf.bind(),
                dst: dst.bind(),
            },
            input,
            cout,
            relu,
            accumulate,
        )
    })
    .unwrap();
    ctx.readback(&dst, 0, prior.len()).unwrap()
}

#[test]
fn conv3x3_matches_cpu() {
    let ctx = gpu();
    for (shared, k) in conv_builds(&ctx) {
        for (i, &(n, cin, cout, w, h)) in CONV_SHAPES.iter().enumerate() {
            let (ni, ci, co) = (n as usize, cin as usize, cout as usize);
            let (wi, hi) = (w as usize, h as usize);
            let seed = 100 * i as u64;
            let x = random_f32(seed, ni * ci * wi * hi, -1.0, 1.0);
            let weight = random_f32(seed + 1, co * ci * 9, -0.5, 0.5);
            let bias = random_f32(seed + 2, co, -0.3, 0.3);
            let prior = random_f32(seed + 3, ni * co * wi * hi, -1.0, 1.0);
            let packed = ops::pack_conv_weights(&weight, ci, co);
            for (relu, accumulate) in [(true, false), (false, true)] {
                let got = gpu_conv(
                    &ctx,
                    &k,
                    &x,
                    &packed,
                    &ops::pack_bias(&bias),
                    &prior,
                    shape(n, cin, w, h),
                    cout,
                    (relu, accumulate),
                );
                let mut want = prior.clone();
                let out = cpu::ConvOut { relu, accumulate };
                let shape = cpu_shape(ni, ci, co, wi, hi);
                cpu::conv3x3(&x, &weight, Some(&bias), &mut want, shape, out);
                assert_close(
                    &format!("conv3x3 {n}x{cin}->{cout} {w}x{h} relu={relu} shared={shared}"),
                    &got,
                    &want,
                    Tol::F32.summing(ci * 9),
                );
            }
        }
    }
}

/// The flipped-weight convolution the GPU uses for dL/dx against the scatter formulation.
#[test]
fn conv3x3_input_grad_matches_cpu() {
    let ctx = gpu();
    for (shared, k) in conv_builds(&ctx) {
        for (i, &(n, cin, cout, w, h)) in CONV_SHAPES.iter().enumerate() {
            let (ni, ci, co) = (n as usize, cin as usize, cout as usize);
            let (wi, hi) = (w as usize, h as usize);
            let seed = 200 * i as u64;
            let gy = random_f32(seed, ni * co * wi * hi, -1.0, 1.0);
            let weight = random_f32(seed + 1, co * ci * 9, -0.5, 0.5);
            let got = gpu_conv(
                &ctx,
                &k,
                &gy,
                &ops::pack_conv_input_grad(&weight, ci, co),
                &ops::pack_bias(&vec![0.0; ci]),
                &vec![0.0; ni * ci * wi * hi],
                shape(n, cout, w, h),
                cin,
                (false, false),
            );
            let mut want = vec![0.0; got.len()];
            cpu::conv3x3_input_grad(&gy, &weight, &mut want, cpu_shape(ni, ci, co, wi, hi));
            assert_close(
                &format!("conv3x3 input grad {n}x{cin}<-{cout} {w}x{h} shared={shared}"),
                &got,
                &want,
                Tol::F32.summing(co * 9),
            );
        }
    }
}

/// (images, cin, cout, width, height, chunk): the Winograd convolution's input channels are a
/// multiple of 4; odd sizes, 1×1, outputs off the 8-channel block, several images, and chunks
/// that split the tiles unevenly (one tile; a chunk ending inside an image).
const WINOGRAD_SHAPES: &[(u32, u32, u32, u32, u32, usize)] = &[
    (1, 4, 5, 7, 5, 3),
    (2, 8, 9, 1, 1, 1),
    (1, 4, 16, 13, 9, 100),
    (2, 12, 3, 6, 4, 5),
    // Three channel blocks, the last partial.
    (1, 16, 20, 37, 11, 40),
    // Chunks wider than one GEMM workgroup's 64 tiles (of either size), the last partial.
    (2, 4, 8, 64, 40, 1000),
];

/// Each Winograd kernel against its reference, both tiles, on one chunk of tiles in the middle
/// of the batch and a stride wider than the chunk.
#[test]
fn winograd_kernels_match_cpu() {
    let ctx = gpu();
    let k = VggKernels::with_winograd(&ctx).unwrap();
    for tile in [2u32, 4] {
        let xis = ops::winograd_xis(tile) as usize;
        for (i, &(n, cin, cout, w, h, chunk)) in WINOGRAD_SHAPES.iter().enumerate() {
            let (ci, co) = (cin as usize, cout as usize);
            let input = shape(n, cin, w, h);
            let total = ops::winograd_tiles(input, tile) as usize;
            let first = total / 3;
            let count = chunk.min(total - first);
            let c = ops::Chunk {
                tile,
                first,
                count,
                stride: count.next_multiple_of(8) + 8,
            };
            let planes = cpu_winograd::Planes {
                channels: ci,
                width: w as usize,
                height: h as usize,
            };
            let seed = 600 * i as u64 + tile as u64;
            let x = random_f32(seed, input.len(), -1.0, 1.0);
            let src = ctx.buffer_from("x", &x).unwrap();
            // Garbage where the kernel writes: every value it leaves must be its own.
            let tiles = ctx
                .buffer_from(
                    "tiles",
                    &random_f32(seed + 1, xis * ci * c.stride, 5.0, 9.0),
                )
                .unwrap();
            let b = winograd_input::Bindings {
                src: src.bind(),
                tiles: tiles.bind(),
            };
            ctx.submit(|rec| k.winograd_input(rec, &b, input, c))
                .unwrap();
            let want = cpu_winograd::winograd_input(&x, planes, c);
            let what = format!("winograd input {n}x{cin} {w}x{h} {c:?}");
            let got = ctx.readback(&tiles, 0, want.len()).unwrap();
            assert_close(&what, &got, &want, Tol::F32.summing(xis));

            let padded = co.next_multiple_of(8);
            let weights = random_f32(seed + 2, xis * ci * padded, -0.5, 0.5);
            let wbuf = ctx.buffer_from("u", &weights).unwrap();
            let garbage = random_f32(seed + 3, xis * padded * c.stride, 5.0, 9.0);
            let products = ctx.buffer_from("m", &garbage).unwrap();
            let b = winograd_gemm::Bindings {
                tiles: tiles.bind(),
                weights: wbuf.bind(),
                products: products.bind(),
            };
            let dims = [xis as u32, cin, padded as u32, c.stride as u32];
            ctx.submit(|rec| k.winograd_gemm(rec, &b, dims)).unwrap();
            let m = cpu_winograd::winograd_gemm(&want, &weights, xis, ci, padded, c.stride);
            let what = format!("winograd gemm {cin}->{padded} x{} tile {tile}", c.stride);
            let got = ctx.readback(&products, 0, m.len()).unwrap();
            assert_close(&what, &got, &m, Tol::F32.summing(ci * xis));

            let output = shape(n, cout, w, h);
            let bias = random_f32(seed + 4, co, -0.3, 0.3);
            let prior = random_f32(seed + 5, output.len(), -1.0, 1.0);
            let bbuf = ctx.buffer_from("b", &bias).unwrap();
            for flags in [(true, false), (false, true)] {
                let dst = ctx.buffer_from("y", &prior).unwrap();
                let b = winograd_output::Bindings {
                    products: products.bind(),
                    bias: bbuf.bind(),
                    dst: dst.bind(),
                };
                ctx.submit(|rec| k.winograd_output(rec, &b, output, c, flags))
                    .unwrap();
                let mut want_y = prior.clone();
                let outs = cpu_winograd::Planes {
                    channels: co,
                    ..planes
                };
                cpu_winograd::winograd_output(&m, &bias, &mut want_y, outs, padded, c, flags);
                let what = format!("winograd output {n}x{cout} {w}x{h} {c:?} {flags:?}");
                let got = ctx.readback(&dst, 0, prior.len()).unwrap();
                // The output sums (tile + 2)² products scaled by up to 8² in Aᵀ M A; these
                // products (5 to 9) cancel, so the rounding is measured against the terms.
                assert_close(&what, &got, &want_y, Tol::F32.summing(xis * 64));
            }
        }
    }
}

/// The whole Winograd convolution, both tiles, against the direct reference, forward and as the
/// input gradient, with scratch that holds only a third of the tiles so that they go in several
/// chunks; and its refusals.
#[test]
fn conv3x3_winograd_matches_cpu() {
    let ctx = gpu();
    let k = VggKernels::with_winograd(&ctx).unwrap();
    let run = |x: &[f32], u: &[f32], bias: &[f32], prior: &[f32], dims, flags| {
        let (input, cout, tile) = dims;
        let (tiles, products) = scratch_for(input, cout, tile);
        let (src, wbuf) = (
            ctx.buffer_from("x", x).unwrap(),
            ctx.buffer_from("u", u).unwrap(),
        );
        let bbuf = ctx.buffer_from("b", bias).unwrap();
        let dst = ctx.buffer_from("y", prior).unwrap();
        let tbuf = zeros(&ctx, tiles);
        let pbuf = zeros(&ctx, products);
        let b = ops::WinogradBindings {
            src: src.bind(),
            weights: wbuf.bind(),
            bias: bbuf.bind(),
            dst: dst.bind(),
            tiles: tbuf.bind(),
            products: pbuf.bind(),
        };
        ctx.submit(|rec| k.conv3x3_winograd(rec, &b, input, cout, tile, flags))
            .unwrap();
        ctx.readback(&dst, 0, prior.len()).unwrap()
    };
    for tile in [2u32, 4] {
        let xis = ops::winograd_xis(tile) as usize;
        for (i, &(n, cin, cout, w, h, _)) in WINOGRAD_SHAPES.iter().enumerate() {
            let (ni, ci, co) = (n as usize, cin as usize, cout as usize);
            let (wi, hi) = (w as usize, h as usize);
            let seed = 700 * i as u64 + tile as u64;
            let x = random_f32(seed, ni * ci * wi * hi, -1.0, 1.0);
            let weight = random_f32(seed + 1, co * ci * 9, -0.5, 0.5);
            let bias = random_f32(seed + 2, co, -0.3, 0.3);
            let prior = random_f32(seed + 3, ni * co * wi * hi, -1.0, 1.0);
            let u = ops::pack_winograd_weights(&weight, ci, co, tile).unwrap();
            let dims = (shape(n, cin, w, h), cout, tile);
            for flags in [(true, false), (false, true)] {
                let got = run(&x, &u, &ops::pack_bias(&bias), &prior, dims, flags);
                let mut want = prior.clone();
                let out = cpu::ConvOut {
                    relu: flags.0,
                    accumulate: flags.1,
                };
                let s = cpu_shape(ni, ci, co, wi, hi);
                cpu::conv3x3(&x, &weight, Some(&bias), &mut want, s, out);
                let what = format!("winograd {tile} conv3x3 {n}x{cin}->{cout} {w}x{h} {flags:?}");
                assert_close(&what, &got, &want, Tol::F32.summing(ci * xis));
            }
            // The input gradient needs a multiple of 4 outputs of the layer.
            if co % 4 == 0 {
                let gy = random_f32(seed + 4, ni * co * wi * hi, -1.0, 1.0);
                let u = ops::pack_winograd_input_grad(&weight, ci, co, tile).unwrap();
                let zero = vec![0.0; ci.next_multiple_of(8)];
                let blank = vec![0.0; x.len()];
                let dims = (shape(n, cout, w, h), cin, tile);
                let got = run(&gy, &u, &zero, &blank, dims, (false, false));
                let mut want = vec![0.0; x.len()];
                cpu::conv3x3_input_grad(&gy, &weight, &mut want, cpu_shape(ni, ci, co, wi, hi));
                let what = format!("winograd {tile} input grad {n}x{cin}<-{cout} {w}x{h}");
                assert_close(&what, &got, &want, Tol::F32.summing(co * xis));
            }
        }
    }
    // Three input channels, scratch too small for one chunk of 8 tiles and a tile of 3 are
    // refused.
    let one = zeros(&ctx, 8192);
    let small = zeros(&ctx, 16);
    let refused = |input: Shape, tiles: &Buffer, tile: u32| {
        let b = ops::WinogradBindings {
            src: one.bind(),
            weights: one.bind(),
            bias: one.bind(),
            dst: one.bind(),
            tiles: tiles.bind(),
            products: one.bind(),
        };
        ctx.submit(|rec| k.conv3x3_winograd(rec, &b, input, 8, tile, (true, false)))
            .unwrap_err()
            .to_string()
    };
    let err = refused(shape(1, 3, 4, 4), &one, 2);
    assert!(err.contains("multiple of 4 input channels"), "{err}");
    let err = refused(shape(1, 4, 4, 4), &small, 2);
    assert!(err.contains("holds no chunk"), "{err}");
    let err = refused(shape(1, 4, 4, 4), &one, 3);
    assert!(err.contains("tiles of 2 and 4"), "{err}");
}

/// Scratch for a Winograd convolution of `input` to `cout` channels at `tile` that holds a
/// third of its tiles (at least 8), in floats: (tiles, products).
fn scratch_for(input: Shape, cout: u32, tile: u32) -> (usize, usize) {
    let chunk = (ops::winograd_tiles(input, tile) as usize / 3)
        .next_multiple_of(8)
        .max(8);
    let padded = (cout as usize).next_multiple_of(8);
    let xis = ops::winograd_xis(tile) as usize;
    (xis * input.channels as usize * chunk, xis * padded * chunk)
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

/// The backward pass through the first three blocks against the CPU chain, at a size where the
/// network mixes the kernels: the direct one (conv1_1 both ways), F(4×4) (block 1: 90 tiles of
/// 4×4) and F(2×2) (block 2: 25 of 4×4, 90 of 2×2).
#[test]
fn network_backward_with_both_winograd_tiles_matches_cpu() {
    let ctx = gpu();
    let weights = random_weights(1100);
    let net = Network::new(&ctx, &weights).unwrap();
    let acts = Activations::new(&net, 1, 40, 36, &BACKWARD_TAPS, true).unwrap();
    backward_matches_cpu(&net, &acts, &weights);
}

const BACKWARD_TAPS: [Tap; 2] = [Tap::Relu2_1, Tap::Relu3_1];

/// Runs `acts` (one image, made for [`BACKWARD_TAPS`]) forward and back from random tap
/// gradients, and compares dL/dRGB with the CPU chain's.
fn backward_matches_cpu(net: &Network, acts: &Activations, weights: &VggWeights) {
    let ctx = net.context();
    let (w, h) = (acts.width, acts.height);
    let rgb = random_f32(11, (w * h * 3) as usize, 0.0, 1.0);
    let taps = BACKWARD_TAPS;
    ctx.upload(acts.rgb(), 0, &rgb).unwrap();
    let trace = cpu::forward(
        weights.convs(),
        &weights.preprocess().affine(),
        &rgb,
        w as usize,
        h as usize,
        Tap::Relu3_1.stages(),
    );
    let mut grads = vec![Vec::new(); trace.outputs.len()];
    for (i, tap) in taps.iter().enumerate() {
        let s = tap.stage().unwrap();
        let g = random_f32(12 + i as u64, trace.outputs[s].0.len(), -1.0, 1.0);
        ctx.upload(acts.grad(*tap).unwrap(), 0, &g).unwrap();
        grads[s] = g;
    }
    ctx.submit(|rec| {
        net.forward(rec, acts)?;
        net.backward(rec, acts, &taps)
    })
    .unwrap();
    let got: Vec<f32> = ctx.readback(acts.grad_rgb(), 0, rgb.len()).unwrap();
    let affine = weights.preprocess().affine();
    let want = cpu::backward(
        weights.convs(),
        &affine,
        &trace,
        grads,
        Vec::new(),
        w as usize,
        h as usize,
    );
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    let tol = Tol {
        abs: 1e-4 * scale,
        rel: 1e-3,
    };
    assert_close("grad rgb", &got, &want, tol);
}

/// With a tuning folder, each convolution pass that more than one kernel can run is timed once
/// per power of two of its pixels, and the fastest kept, in the device's cache file. Another
/// context reading that file takes its choices without measuring: with the slowest kernel
/// planted in every choice, and made-up times, the network runs the planted kernels, the file
/// keeps the made-up times, and the gradient still matches the CPU chain.
#[test]
fn measured_conv_choices_are_cached_and_obeyed() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_weights(1200);
    let (w, h) = (40u32, 36u32);
    // Each pass of conv1_2 … conv3_1 (conv1_1 has one kernel either way), with the key it is
    // measured under: its channels and the power of two of its pixels.
    let passes = [
        (1, 64, 64, 10),
        (2, 64, 128, 8),
        (3, 128, 128, 8),
        (4, 128, 256, 6),
    ];
    let keyed = |choices: &std::collections::BTreeMap<String, _>| {
        let mut out = Vec::new();
        for (c, cin, cout, px) in passes {
            for back in [false, true] {
                let (i, o) = if back { (cout, cin) } else { (cin, cout) };
                let want = format!(" {i}>{o} 2^{px} px");
                let key = choices.keys().find(|k: &&String| k.ends_with(&want));
                out.push((c, back, key.unwrap_or_else(|| panic!("no{want}")).clone()));
            }
        }
        out
    };
    let ctx = gpu_tuned(dir.path(), false);
    let f = ctx.features();
    assert!(
        f.subgroup_broadcast && f.buffer_device_address,
        "the test device has one kernel per convolution: nothing to measure"
    );
    let net = Network::new(&ctx, &weights).unwrap();
    let acts = Activations::new(&net, 1, w, h, &BACKWARD_TAPS, true).unwrap();
    let tuning = ctx.tuning().unwrap();
    let choices = tuning.choices();
    // Six kinds of pass: conv1_2 and conv2_2 are the same either way.
    assert_eq!(choices.len(), 6, "{choices:#?}");
    for (key, c) in &choices {
        assert_eq!(c.ms.len(), 3, "{key}");
        let fastest = c.ms.iter().min_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        assert_eq!(&c.kernel, fastest.0, "{key}");
        assert!(c.ms.values().all(|&t| t > 0.0), "{key}: {:?}", c.ms);
    }
    for (c, back, key) in keyed(&choices) {
        let kernel = acts.conv_kernel(c, back).unwrap();
        assert_eq!(
            kernel.name(),
            choices[&key].kernel,
            "conv {c} backward {back}"
        );
    }
    assert_eq!(acts.conv_kernel(0, false), Some(ConvKernel::Direct));
    assert_eq!(acts.conv_kernel(0, true), Some(ConvKernel::Direct));
    backward_matches_cpu(&net, &acts, &weights);

    // Plant the slowest kernel of each choice, with times no device measured.
    let text = std::fs::read_to_string(tuning.path()).unwrap();
    let mut file: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut planted = std::collections::BTreeMap::new();
    for (key, c) in file["choices"].as_object_mut().unwrap() {
        let ms = c["ms"].as_object().unwrap();
        let slowest = (ms.iter())
            .max_by(|a, b| a.1.as_f64().unwrap().total_cmp(&b.1.as_f64().unwrap()))
            .map(|(k, _)| k.clone())
            .unwrap();
        c["kernel"] = slowest.clone().into();
        c["ms"] = serde_json::json!({"direct": 1001.0, "winograd2": 1002.0, "winograd4": 1003.0});
        planted.insert(key.clone(), slowest);
    }
    std::fs::write(tuning.path(), file.to_string()).unwrap();
    let ctx = gpu_tuned(dir.path(), false);
    let net = Network::new(&ctx, &weights).unwrap();
    let acts = Activations::new(&net, 1, w, h, &BACKWARD_TAPS, true).unwrap();
    let choices = ctx.tuning().unwrap().choices();
    for (c, back, key) in keyed(&choices) {
        let kernel = acts.conv_kernel(c, back).unwrap();
        assert_eq!(kernel.name(), planted[&key], "conv {c} backward {back}");
        assert_eq!(
            choices[&key].ms["winograd4"], 1003.0,
            "{key} was measured again"
        );
    }
    backward_matches_cpu(&net, &acts, &weights);
    // Written compact here, where the cache writes it pretty: any rewrite changes the text.
    let reread = std::fs::read_to_string(tuning.path()).unwrap();
    assert_eq!(reread, file.to_string(), "the file was rewritten");
}

/// Measuring is not the run's work: with profiling on, activations that measure their kernels
/// leave no convolution or zeroing in the profile, nor any submission of theirs.
#[test]
fn measuring_stays_out_of_the_profile() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = gpu_tuned(dir.path(), true);
    assert!(
        ctx.profiler().enabled(),
        "the test device has no timestamps"
    );
    let net = Network::new(&ctx, &random_weights(1300)).unwrap();
    let acts = Activations::new(&net, 1, 24, 20, &[Tap::Relu2_1], false).unwrap();
    assert_eq!(
        ctx.tuning().unwrap().choices().len(),
        2,
        "64>64 and 64>128 measured"
    );
    let rows: Vec<&str> = ctx.profiler().stats().iter().map(|(k, _)| *k).collect();
    for row in &rows {
        assert!(
            !(row.starts_with("conv3x3") || row.starts_with("winograd") || *row == "fill_buffer"),
            "{row} in the profile: {rows:?}"
        );
    }
    // The run's own work is still profiled.
    ctx.submit(|rec| net.forward(rec, &acts)).unwrap();
    let rows: Vec<&str> = ctx.profiler().stats().iter().map(|(k, _)| *k).collect();
    let convs = |r: &&str| r.starts_with("winograd") || r.starts_with("conv3x3");
    assert!(rows.iter().any(convs), "{rows:?}");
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
        // The input tap too: the preprocessed image, which the colour term reads.
        let input = (trace.input.clone(), 3, w as usize, h as usize);
        for tap in std::iter::once(Tap::Input).chain(Tap::ALL) {
            let s = acts.shape(tap).unwrap();
            let per_image = s.len() / 2;
            let got: Vec<f32> = ctx
                .readback(
                    acts.tap(tap).unwrap(),
                    (img * per_image * 4) as u64,
                    per_image,
                )
                .unwrap();
            let (want, c, tw, th) = tap.stage().map_or(&input, |s| &trace.outputs[s]);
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
        let (want, c, tw, th) = &trace.outputs[tap.stage().expect("a conv tap")];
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

fn cpu_shape(
    images: usize,
    cin: usize,
    cout: usize,
    width: usize,
    height: usize,
) -> cpu::ConvShape {
    cpu::ConvShape {
        images,
        cin,
        cout,
        width,
        height,
    }
}
