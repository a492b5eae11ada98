//! CLIP's kernels against their `src/cpu/` references on awkward sizes; the backward also by
//! finite differences of the reference forward.

use stylecity::clip::ops::LayerNorm;
use stylecity::cpu::clip::LN_EPS;
use stylecity::cpu::layer_norm::{layer_norm_fwd, LayerNormFwd};
use stylecity::gpu::kernels::{layer_norm_bwd, layer_norm_fwd as fwd};
use stylecity::gpu::{Buffer, BufferDesc};

use crate::common::{assert_close, check_gradient, gpu, random_f32, Tol, AWKWARD};

/// Σ a·b in f64: the loss L = Σ dy·y whose differences check a gradient are then the
/// gradient's alone.
/// The preprocessing and loss tests' CLIP: a one-layer, 64-wide image tower on 32² images in
/// 16-px patches (its small text tower is never run there).
pub const SMALL_IMAGE_TOWER: stylecity::clip::weights::ClipConfig =
    stylecity::clip::weights::ClipConfig {
        embed: 24,
        image_size: 32,
        patch: 16,
        vision_width: 64,
        vision_layers: 1,
        context: 8,
        vocab: 600,
        text_width: 64,
        text_layers: 1,
    };

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

/// The reference forward: y and the rows' stats.
fn reference(x: &[f32], weight: &[f32], bias: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut y, mut stats) = (vec![0.0; x.len()], vec![0.0; 2 * rows]);
    let push = fwd::Push {
        rows: rows as u32,
        width: weight.len() as u32,
        eps: LN_EPS,
    };
    let b = LayerNormFwd {
        x,
        weight,
        bias,
        y: &mut y,
        stats: &mut stats,
    };
    layer_norm_fwd(b, &push);
    (y, stats)
}

#[test]
fn layer_norm_fwd_and_bwd_match_cpu_and_finite_differences() {
    let ctx = gpu();
    let kernel = LayerNorm::new(&ctx).unwrap();
    // CLIP's widths (64-wide test towers, 512 text, 768 vision, 3072 MLP) and awkward ones.
    let shapes: Vec<(usize, usize)> = AWKWARD
        .iter()
        .map(|&w| (3, w))
        .chain([(50, 768), (77, 512), (5, 64), (2, 3072)])
        .collect();
    for (k, &(rows, width)) in shapes.iter().enumerate() {
        let seed = 100 * k as u64;
        // An offset keeps the two-pass variance honest (a one-pass one loses digits to it).
        let x = random_f32(seed, rows * width, 3.0, 5.0);
        let weight = random_f32(seed + 1, width, 0.5, 1.5);
        let bias = random_f32(seed + 2, width, -0.3, 0.3);
        let dy = random_f32(seed + 3, rows * width, -1.0, 1.0);
        let buf = |name: &str, v: &[f32]| ctx.buffer_from(name, v).unwrap();
        let (xb, wb, bb, dyb) = (
            buf("x", &x),
            buf("w", &weight),
            buf("b", &bias),
            buf("dy", &dy),
        );
        let out = |name: &str, n: usize| {
            Buffer::new(&ctx, name, BufferDesc::storage(4 * n as u64)).unwrap()
        };
        let (yb, sb, dxb) = (
            out("y", rows * width),
            out("stats", 2 * rows),
            out("dx", rows * width),
        );
        ctx.submit(|rec| {
            let f = fwd::Bindings {
                x: xb.bind(),
                weight: wb.bind(),
                bias: bb.bind(),
                y: yb.bind(),
                stats: sb.bind(),
            };
            kernel.forward(rec, &f, rows, width, LN_EPS)?;
            let b = layer_norm_bwd::Bindings {
                x: xb.bind(),
                weight: wb.bind(),
                stats: sb.bind(),
                dy: dyb.bind(),
                dx: dxb.bind(),
            };
            kernel.backward(rec, &b, rows, width)
        })
        .unwrap();
        let what = format!("layer norm {rows}x{width}");
        let (y, stats) = reference(&x, &weight, &bias, rows);
        let got_y: Vec<f32> = ctx.readback(&yb, 0, rows * width).unwrap();
        let got_stats: Vec<f32> = ctx.readback(&sb, 0, 2 * rows).unwrap();
        // The statistics are sums over the row in another order: tolerance grows with width.
        assert_close(&format!("{what} y"), &got_y, &y, Tol::F32.summing(width));
        assert_close(
            &format!("{what} stats"),
            &got_stats,
            &stats,
            Tol::F32.summing(width),
        );
        let got_dx: Vec<f32> = ctx.readback(&dxb, 0, rows * width).unwrap();
        let mut dx = vec![0.0; rows * width];
        let push = layer_norm_bwd::Push {
            rows: rows as u32,
            width: width as u32,
        };
        let b = stylecity::cpu::layer_norm::LayerNormBwd {
            x: &x,
            weight: &weight,
            stats: &stats,
            dy: &dy,
            dx: &mut dx,
        };
        stylecity::cpu::layer_norm::layer_norm_bwd(b, &push);
        assert_close(&format!("{what} dx"), &got_dx, &dx, Tol::F32.summing(width));
        if rows * width <= 400 {
            // L = Σ dy·y in f64, so that its differences are the gradient's alone.
            let f = |xs: &[f32]| {
                let (y, _) = reference(xs, &weight, &bias, rows);
                dot(&y, &dy)
            };
            check_gradient(
                &format!("{what} dx"),
                f,
                &x,
                &got_dx,
                1e-2,
                Tol {
                    abs: 2e-3,
                    rel: 2e-2,
                },
            );
        }
    }
}

#[test]
fn quick_gelu_fwd_and_bwd_match_cpu_and_finite_differences() {
    use stylecity::clip::ops::QuickGelu;
    use stylecity::cpu::quick_gelu::{quick_gelu_bwd, quick_gelu_fwd, QuickGeluBwd, QuickGeluFwd};
    use stylecity::gpu::kernels::{quick_gelu_bwd as bwd, quick_gelu_fwd as qfwd};
    let ctx = gpu();
    let kernel = QuickGelu::new(&ctx).unwrap();
    for &n in AWKWARD {
        let x = random_f32(n as u64, n, -6.0, 6.0);
        let dy = random_f32(n as u64 + 1, n, -1.0, 1.0);
        let (xb, dyb) = (
            ctx.buffer_from("x", &x).unwrap(),
            ctx.buffer_from("dy", &dy).unwrap(),
        );
        let out = |name: &str| Buffer::new(&ctx, name, BufferDesc::storage(4 * n as u64)).unwrap();
        let (yb, dxb) = (out("y"), out("dx"));
        ctx.submit(|rec| {
            kernel.forward(
                rec,
                &qfwd::Bindings {
                    x: xb.bind(),
                    y: yb.bind(),
                },
                n,
            )?;
            let b = bwd::Bindings {
                x: xb.bind(),
                dy: dyb.bind(),
                dx: dxb.bind(),
            };
            kernel.backward(rec, &b, n)
        })
        .unwrap();
        let (mut y, mut dx) = (vec![0.0; n], vec![0.0; n]);
        quick_gelu_fwd(
            QuickGeluFwd { x: &x, y: &mut y },
            &qfwd::Push { n: n as u32 },
        );
        let b = QuickGeluBwd {
            x: &x,
            dy: &dy,
            dx: &mut dx,
        };
        quick_gelu_bwd(b, &bwd::Push { n: n as u32 });
        let got_y: Vec<f32> = ctx.readback(&yb, 0, n).unwrap();
        let got_dx: Vec<f32> = ctx.readback(&dxb, 0, n).unwrap();
        // exp is approximate on a GPU (a few ulp), hence more than F32's rounding.
        let tol = Tol {
            abs: 1e-5,
            rel: 1e-4,
        };
        assert_close(&format!("quick_gelu {n} y"), &got_y, &y, tol);
        assert_close(&format!("quick_gelu {n} dx"), &got_dx, &dx, tol);
        if n <= 257 {
            let f = |xs: &[f32]| {
                let mut y = vec![0.0; n];
                quick_gelu_fwd(
                    QuickGeluFwd { x: xs, y: &mut y },
                    &qfwd::Push { n: n as u32 },
                );
                dot(&y, &dy)
            };
            check_gradient(
                &format!("quick_gelu {n} dx"),
                f,
                &x,
                &got_dx,
                1e-3,
                Tol {
                    abs: 2e-3,
                    rel: 2e-2,
                },
            );
        }
    }
}

#[test]
fn softmax_fwd_and_bwd_match_cpu_and_finite_differences() {
    use stylecity::clip::ops::Softmax;
    use stylecity::cpu::softmax::{softmax_bwd, softmax_fwd, SoftmaxBwd, SoftmaxFwd};
    use stylecity::gpu::kernels::{softmax_bwd as sbwd, softmax_fwd as sfwd};
    let ctx = gpu();
    let kernel = Softmax::new(&ctx).unwrap();
    // (rows, width, causal): the vision tower's 50 tokens, the text tower's 77 (causal), a stack
    // of 12 heads' score blocks, rows and widths off the 64-thread workgroup, awkward widths.
    let mut shapes = vec![
        (50, 50, false),
        (77, 77, true),
        (3, 7, false),
        (3, 7, true),
        (7, 7, true),
        (12 * 50, 50, false),
        (8 * 77, 77, true),
    ];
    shapes.extend(AWKWARD.iter().map(|&w| (2, w, false)));
    for (k, &(rows, width, causal)) in shapes.iter().enumerate() {
        let n = rows * width;
        let seed = 500 + 10 * k as u64;
        // Logits as large as attention's (|q·k| up to ~100 before the 1/8 scale).
        let x = random_f32(seed, n, -80.0, 80.0);
        let dy = random_f32(seed + 1, n, -1.0, 1.0);
        let scale = 0.125;
        let fpush = sfwd::Push {
            rows: rows as u32,
            width: width as u32,
            scale,
            causal: causal as u32,
        };
        let bpush = sbwd::Push {
            rows: rows as u32,
            width: width as u32,
            scale,
        };
        let (xb, dyb) = (
            ctx.buffer_from("x", &x).unwrap(),
            ctx.buffer_from("dy", &dy).unwrap(),
        );
        let out = |name: &str| Buffer::new(&ctx, name, BufferDesc::storage(4 * n as u64)).unwrap();
        let (yb, dxb) = (out("y"), out("dx"));
        ctx.submit(|rec| {
            let f = sfwd::Bindings {
                x: xb.bind(),
                y: yb.bind(),
            };
            kernel.forward(rec, &f, &fpush)?;
            let b = sbwd::Bindings {
                y: yb.bind(),
                dy: dyb.bind(),
                dx: dxb.bind(),
            };
            kernel.backward(rec, &b, &bpush)
        })
        .unwrap();
        let forward = |xs: &[f32]| {
            let mut y = vec![0.0; n];
            softmax_fwd(SoftmaxFwd { x: xs, y: &mut y }, &fpush);
            y
        };
        let y = forward(&x);
        let mut dx = vec![0.0; n];
        let b = SoftmaxBwd {
            y: &y,
            dy: &dy,
            dx: &mut dx,
        };
        softmax_bwd(b, &bpush);
        let what = format!("softmax {rows}x{width} causal={causal}");
        let got_y: Vec<f32> = ctx.readback(&yb, 0, n).unwrap();
        let got_dx: Vec<f32> = ctx.readback(&dxb, 0, n).unwrap();
        // exp is a few ulp off on a GPU, and the row sums run in another order.
        let tol = Tol {
            abs: 1e-6,
            rel: 1e-4,
        }
        .summing(width);
        assert_close(&format!("{what} y"), &got_y, &y, tol);
        assert_close(&format!("{what} dx"), &got_dx, &dx, tol);
        if causal {
            let masked = (0..n).filter(|&i| i % width > (i / width) % width);
            assert!(masked.clone().all(|i| got_y[i] == 0.0 && got_dx[i] == 0.0));
        }
        if n <= 64 {
            let f = |xs: &[f32]| dot(&forward(xs), &dy);
            check_gradient(
                &format!("{what} dx"),
                f,
                &x,
                &got_dx,
                1e-3,
                Tol {
                    abs: 2e-3,
                    rel: 2e-2,
                },
            );
        }
    }
}

/// `kernel`'s pipeline with its boolean specialization constant `flag` set to `value`.
fn flagged(
    ctx: &crate::common::Gpu,
    kernel: &'static stylecity::gpu::kernel::KernelInfo,
    flag: &'static str,
    value: bool,
) -> stylecity::gpu::Pipeline {
    stylecity::gpu::Pipeline::compute(ctx, kernel, &[stylecity::gpu::Spec::bool(flag, value)])
        .unwrap()
}

/// Random weights of a linear layer, small enough that deep products stay O(1).
fn random_linear(seed: u64, inputs: usize, outputs: usize) -> stylecity::clip::weights::Linear {
    let bound = 1.0 / (inputs as f32).sqrt();
    stylecity::clip::weights::Linear {
        weight: random_f32(seed, inputs * outputs, -bound, bound),
        bias: random_f32(seed + 1, outputs, -0.1, 0.1),
        inputs,
        outputs,
    }
}

#[test]
fn attention_heads_and_add_bias_match_cpu() {
    use stylecity::clip::attention::heads_push;
    use stylecity::cpu::add_bias::add_bias;
    use stylecity::cpu::attention_heads::attention_heads;
    use stylecity::gpu::kernels::{self, add_bias as bias, attention_heads as heads};
    use stylecity::gpu::Pipeline;
    let ctx = gpu();
    let pipe = |merge| flagged(&ctx, &kernels::ATTENTION_HEADS, "MERGE", merge);
    let (split, merge) = (pipe(false), pipe(true));
    // Token-major rows wider than the heads, the heads at an odd offset, as K sits in QKV.
    for &(tokens, nheads, hw) in &[(7, 3, 5), (50, 4, 8), (77, 1, 1)] {
        let (stride, offset) = (3 * nheads * hw + 2, nheads * hw + 1);
        let rows = random_f32(tokens as u64, tokens * stride, -1.0, 1.0);
        let n = tokens * nheads * hw;
        let push = heads_push(tokens, nheads, hw, stride, offset);
        let src = ctx.buffer_from("rows", &rows).unwrap();
        let split_b = Buffer::new(&ctx, "heads", BufferDesc::storage(4 * n as u64)).unwrap();
        let merged = ctx
            .buffer_from("merged", &vec![0.0f32; rows.len()])
            .unwrap();
        ctx.submit(|rec| {
            let b = heads::Bindings {
                src: src.bind(),
                dst: split_b.bind(),
            };
            rec.run_threads(&split, &b, &push, [n as u32, 1, 1])?;
            let b = heads::Bindings {
                src: split_b.bind(),
                dst: merged.bind(),
            };
            rec.run_threads(&merge, &b, &push, [n as u32, 1, 1])
        })
        .unwrap();
        let mut want = vec![0.0; n];
        attention_heads(&rows, &mut want, &push, false);
        let got: Vec<f32> = ctx.readback(&split_b, 0, n).unwrap();
        assert_close(
            &format!("split {tokens}x{nheads}x{hw}"),
            &got,
            &want,
            Tol::F32,
        );
        let mut want_rows = vec![0.0; rows.len()];
        attention_heads(&want, &mut want_rows, &push, true);
        let got: Vec<f32> = ctx.readback(&merged, 0, rows.len()).unwrap();
        let what = format!("merge {tokens}x{nheads}x{hw}");
        assert_close(&what, &got, &want_rows, Tol::F32);
    }
    let add = Pipeline::compute(&ctx, &kernels::ADD_BIAS, &[]).unwrap();
    for &width in AWKWARD {
        let rows = 3;
        let y0 = random_f32(width as u64, rows * width, -1.0, 1.0);
        let b = random_f32(width as u64 + 1, width, -1.0, 1.0);
        let (yb, bb) = (
            ctx.buffer_from("y", &y0).unwrap(),
            ctx.buffer_from("bias", &b).unwrap(),
        );
        let push = bias::Push {
            n: (rows * width) as u32,
            width: width as u32,
        };
        ctx.submit(|rec| {
            let bindings = bias::Bindings {
                bias: bb.bind(),
                y: yb.bind(),
            };
            rec.run_threads(&add, &bindings, &push, [push.n, 1, 1])
        })
        .unwrap();
        let mut want = y0.clone();
        add_bias(&b, &mut want, &push);
        let got: Vec<f32> = ctx.readback(&yb, 0, rows * width).unwrap();
        assert_close(&format!("add_bias 3x{width}"), &got, &want, Tol::F32);
    }
}

/// The GPU's attention sublayer (projections included) against `cpu::clip::self_attention`, with
/// and without the causal mask; its input gradient against central differences of the reference.
#[test]
fn attention_fwd_and_bwd_match_cpu_and_finite_differences() {
    use stylecity::clip::attention::{Attention, AttentionState, AttentionWeights};
    use stylecity::clip::ops::LinearView;
    use stylecity::cpu::clip::self_attention;
    let ctx = gpu();
    let kernel = Attention::new(&ctx).unwrap();
    // (tokens, width, heads, causal): the vision tower's 50 tokens and the text tower's 77 in
    // narrow heads, CLIP's own 64-wide heads, a prompt-sized 7, and tiny ones for the differences.
    let cases = [
        (50, 32, 4, false),
        (77, 32, 4, true),
        (7, 32, 4, true),
        (7, 32, 4, false),
        (50, 128, 2, false),
        (5, 6, 2, false),
        (6, 6, 3, true),
    ];
    for (c, &(tokens, width, heads, causal)) in cases.iter().enumerate() {
        let seed = 900 + 10 * c as u64;
        let in_proj = random_linear(seed, width, 3 * width);
        let out_proj = random_linear(seed + 2, width, width);
        let x = random_f32(seed + 4, tokens * width, -2.0, 2.0);
        let dy = random_f32(seed + 5, tokens * width, -1.0, 1.0);
        let buf = |name: &str, v: &[f32]| ctx.buffer_from(name, v).unwrap();
        let (wi, bi, wo, bo) = (
            buf("in w", &in_proj.weight),
            buf("in b", &in_proj.bias),
            buf("out w", &out_proj.weight),
            buf("out b", &out_proj.bias),
        );
        let (xb, dyb) = (buf("x", &x), buf("dy", &dy));
        let out = |name: &str| {
            Buffer::new(&ctx, name, BufferDesc::storage(4 * (tokens * width) as u64)).unwrap()
        };
        let (yb, dxb) = (out("y"), out("dx"));
        let state = AttentionState::new(&ctx, tokens, width, heads, causal).unwrap();
        let w = AttentionWeights {
            in_proj: LinearView {
                weight: wi.bind(),
                bias: bi.bind(),
                inputs: width,
                outputs: 3 * width,
            },
            out_proj: LinearView {
                weight: wo.bind(),
                bias: bo.bind(),
                inputs: width,
                outputs: width,
            },
        };
        ctx.submit(|rec| {
            kernel.forward(rec, &w, xb.bind(), yb.bind(), &state)?;
            kernel.backward(rec, &w, dyb.bind(), dxb.bind(), &state)
        })
        .unwrap();
        let what = format!("attention {tokens}x{width} in {heads} heads causal={causal}");
        let reference = |xs: &[f32]| self_attention(xs, &in_proj, &out_proj, tokens, heads, causal);
        let got_y: Vec<f32> = ctx.readback(&yb, 0, tokens * width).unwrap();
        // Sums over the width, the tokens and the width again, in the tiles' order.
        let tol = Tol {
            abs: 1e-5,
            rel: 1e-4,
        }
        .summing(width + tokens);
        assert_close(&format!("{what} y"), &got_y, &reference(&x), tol);
        let got_dx: Vec<f32> = ctx.readback(&dxb, 0, tokens * width).unwrap();
        // L = Σ dy·y in f64, so that its differences are the gradient's alone.
        let loss = |xs: &[f32]| dot(&reference(xs), &dy);
        if tokens * width <= 36 {
            let tol = Tol {
                abs: 2e-3,
                rel: 2e-2,
            };
            check_gradient(&format!("{what} dx"), loss, &x, &got_dx, 1e-3, tol);
        } else {
            check_directional(&format!("{what} dx"), loss, &x, &got_dx, seed + 6);
        }
    }
}

/// The directional derivative of `loss` at `x` along three random directions against `grad`:
/// for inputs too many to difference one by one.
fn check_directional(what: &str, loss: impl Fn(&[f32]) -> f64, x: &[f32], grad: &[f32], seed: u64) {
    for d in 0..3 {
        let u = random_f32(seed + d, x.len(), -1.0, 1.0);
        let h = 1e-2f32;
        let at =
            |sign: f32| -> Vec<f32> { x.iter().zip(&u).map(|(&a, &b)| a + sign * h * b).collect() };
        let fd = (loss(&at(1.0)) - loss(&at(-1.0))) / (2.0 * h as f64);
        let along = dot(grad, &u);
        assert!(
            (fd - along).abs() <= 1e-3 + 1e-2 * fd.abs(),
            "{what}: grad·u = {along}, finite differences {fd}"
        );
    }
}

/// A random pre-LN block of `width` (CLIP's 64-wide heads).
fn random_block(seed: u64, width: usize) -> stylecity::clip::weights::Block {
    use stylecity::clip::weights::{Block, Norm};
    let norm = |s: u64| Norm {
        weight: random_f32(s, width, 0.5, 1.5),
        bias: random_f32(s + 1, width, -0.2, 0.2),
    };
    Block {
        ln_1: norm(seed),
        in_proj: random_linear(seed + 2, width, 3 * width),
        out_proj: random_linear(seed + 4, width, width),
        ln_2: norm(seed + 6),
        fc: random_linear(seed + 8, width, 4 * width),
        proj: random_linear(seed + 10, 4 * width, width),
    }
}

/// One whole residual block on the GPU against `cpu::clip::block`; its input gradient against
/// finite differences of the reference along random directions.
#[test]
fn block_fwd_and_bwd_match_cpu_and_finite_differences() {
    use stylecity::clip::block::{BlockBuffers, BlockKernels, BlockState};
    use stylecity::clip::weights::HEAD_WIDTH;
    let ctx = gpu();
    let kernels = BlockKernels::new(&ctx).unwrap();
    for (c, &(tokens, width, causal)) in [(50, 128, false), (7, 64, true)].iter().enumerate() {
        let seed = 2000 + 100 * c as u64;
        let block = random_block(seed, width);
        let x = random_f32(seed + 50, tokens * width, -2.0, 2.0);
        let dy = random_f32(seed + 51, tokens * width, -1.0, 1.0);
        let uploaded = BlockBuffers::upload(&ctx, &block).unwrap();
        let w = uploaded.view();
        let buf = |name: &str, v: &[f32]| ctx.buffer_from(name, v).unwrap();
        let (xb, dyb) = (buf("x", &x), buf("dy", &dy));
        let out = |name: &str| {
            Buffer::new(&ctx, name, BufferDesc::storage(4 * (tokens * width) as u64)).unwrap()
        };
        let (yb, dxb) = (out("y"), out("dx"));
        let state = BlockState::new(&ctx, tokens, width, width / HEAD_WIDTH, causal).unwrap();
        ctx.submit(|rec| {
            kernels.forward(rec, &w, xb.bind(), yb.bind(), &state)?;
            kernels.backward(rec, &w, xb.bind(), dyb.bind(), dxb.bind(), &state)
        })
        .unwrap();
        let what = format!("block {tokens}x{width} causal={causal}");
        let reference = |xs: &[f32]| {
            let mut y = xs.to_vec();
            stylecity::cpu::clip::block(&mut y, &block, tokens, causal);
            y
        };
        let got_y: Vec<f32> = ctx.readback(&yb, 0, tokens * width).unwrap();
        let tol = Tol {
            abs: 1e-5,
            rel: 1e-4,
        }
        .summing(4 * width + tokens);
        assert_close(&format!("{what} y"), &got_y, &reference(&x), tol);
        let got_dx: Vec<f32> = ctx.readback(&dxb, 0, tokens * width).unwrap();
        let loss = |xs: &[f32]| dot(&reference(xs), &dy);
        check_directional(&format!("{what} dx"), loss, &x, &got_dx, seed + 60);
    }
}

/// The image tower on the GPU against `cpu::clip::encode_image` on a small random CLIP of
/// ViT-B/32's shape; the image's gradient against finite differences along random directions.
#[test]
fn vision_tower_fwd_and_bwd_match_cpu_and_finite_differences() {
    use stylecity::clip::vision::VisionTower;
    use stylecity::clip::weights::{ClipConfig, ClipWeights};
    use stylecity::cpu::clip::encode_image;
    let ctx = gpu();
    // 48-px images in 16-px patches (10 tokens), two 128-wide layers of two 64-wide heads.
    let config = ClipConfig {
        embed: 24,
        image_size: 48,
        patch: 16,
        vision_width: 128,
        vision_layers: 2,
        context: 8,
        vocab: 600,
        text_width: 64,
        text_layers: 1,
    };
    let weights = ClipWeights::random(config, 3).unwrap();
    let tower = VisionTower::new(&ctx, &weights).unwrap();
    let n = 3 * 48 * 48;
    let image = random_f32(40, n, -2.0, 2.0);
    let d_embedding = random_f32(41, config.embed, -1.0, 1.0);
    let (ib, db) = (
        ctx.buffer_from("image", &image).unwrap(),
        ctx.buffer_from("d embedding", &d_embedding).unwrap(),
    );
    let eb = Buffer::new(
        &ctx,
        "embedding",
        BufferDesc::storage(4 * config.embed as u64),
    )
    .unwrap();
    let dib = Buffer::new(&ctx, "d image", BufferDesc::storage(4 * n as u64)).unwrap();
    ctx.submit(|rec| {
        tower.forward(rec, ib.bind(), eb.bind())?;
        tower.backward(rec, db.bind(), dib.bind())
    })
    .unwrap();
    let got: Vec<f32> = ctx.readback(&eb, 0, config.embed).unwrap();
    let tol = Tol {
        abs: 1e-5,
        rel: 1e-4,
    }
    .summing(3 * 16 * 16 + 4 * 128);
    assert_close(
        "image embedding",
        &got,
        &encode_image(&weights, &image),
        tol,
    );
    let got_d: Vec<f32> = ctx.readback(&dib, 0, n).unwrap();
    let loss = |xs: &[f32]| dot(&encode_image(&weights, xs), &d_embedding);
    check_directional("d image", loss, &image, &got_d, 42);
}

#[test]
fn patchify_fwd_and_bwd_match_cpu() {
    use stylecity::cpu::patchify::{patchify_bwd, patchify_fwd};
    use stylecity::gpu::kernels::{self, patchify};
    let ctx = gpu();
    let pipe = |backward| flagged(&ctx, &kernels::PATCHIFY, "BACKWARD", backward);
    let (fwd, bwd) = (pipe(false), pipe(true));
    // ViT-B/32's 224² in 32-px patches, and odd sides and patches.
    for &(size, p) in &[(224usize, 32usize), (21, 7), (5, 1), (9, 9)] {
        let push = patchify::Push {
            size: size as u32,
            patch_size: p as u32,
        };
        let (pixels, values) = (3 * size * size, ((size / p).pow(2) + 1) * 3 * p * p);
        let image = random_f32(size as u64, pixels, -1.0, 1.0);
        let d_patches = random_f32(size as u64 + 1, values, -1.0, 1.0);
        let (ib, dpb) = (
            ctx.buffer_from("image", &image).unwrap(),
            ctx.buffer_from("d patches", &d_patches).unwrap(),
        );
        let out = |name: &str, n: usize| {
            Buffer::new(&ctx, name, BufferDesc::storage(4 * n as u64)).unwrap()
        };
        let (pb, dib) = (out("patches", values), out("d image", pixels));
        ctx.submit(|rec| {
            let b = patchify::Bindings {
                src: ib.bind(),
                dst: pb.bind(),
            };
            rec.run_threads(&fwd, &b, &push, [values as u32, 1, 1])?;
            let b = patchify::Bindings {
                src: dpb.bind(),
                dst: dib.bind(),
            };
            rec.run_threads(&bwd, &b, &push, [pixels as u32, 1, 1])
        })
        .unwrap();
        let (mut patches, mut d_image) = (vec![0.0; values], vec![0.0; pixels]);
        patchify_fwd(&image, &mut patches, &push);
        patchify_bwd(&d_patches, &mut d_image, &push);
        let got: Vec<f32> = ctx.readback(&pb, 0, values).unwrap();
        assert_close(&format!("patchify {size}/{p}"), &got, &patches, Tol::F32);
        let got: Vec<f32> = ctx.readback(&dib, 0, pixels).unwrap();
        assert_close(
            &format!("patchify bwd {size}/{p}"),
            &got,
            &d_image,
            Tol::F32,
        );
        // The backward is the forward's adjoint, <P x, d> = <x, Pᵀ d>: it is the gradient.
        let (lhs, rhs) = (dot(&patches, &d_patches), dot(&image, &got));
        assert!(
            (lhs - rhs).abs() < 1e-9 * values as f64,
            "adjoint: {lhs} against {rhs}"
        );
    }
}

/// The text tower on the GPU against `cpu::clip::encode_text`, on a small random CLIP with
/// CLIP's vocabulary and context fed by the real tokenizer; ids outside the vocabulary refused.
#[test]
fn text_tower_fwd_matches_cpu() {
    use stylecity::clip::text::TextTower;
    use stylecity::clip::tokenizer::Tokenizer;
    use stylecity::clip::weights::{ClipConfig, ClipWeights};
    use stylecity::cpu::clip::encode_text;
    let ctx = gpu();
    let config = ClipConfig {
        text_layers: 2,
        ..crate::small_clip::SMALL_CLIP
    };
    let weights = ClipWeights::random(config, 5).unwrap();
    let tower = TextTower::new(&ctx, &weights).unwrap();
    let tokenizer = Tokenizer::bundled().unwrap();
    let eb = Buffer::new(
        &ctx,
        "embedding",
        BufferDesc::storage(4 * config.embed as u64),
    )
    .unwrap();
    let tol = Tol {
        abs: 1e-5,
        rel: 1e-4,
    }
    .summing(4 * 64 + 77);
    for text in ["a city at night with lit windows", "a photo of a city"] {
        let tokens = tokenizer.tokenize(text).unwrap();
        let prompt = tower.prompt(&ctx, &tokens).unwrap();
        ctx.submit(|rec| tower.forward(rec, &prompt, eb.bind()))
            .unwrap();
        let got: Vec<f32> = ctx.readback(&eb, 0, config.embed).unwrap();
        assert_close(text, &got, &encode_text(&weights, &tokens), tol);
    }
    let mut bad = tokenizer.tokenize("a city").unwrap();
    bad[1] = 49408;
    let err = tower
        .prompt(&ctx, &bad)
        .err()
        .expect("an id past the vocabulary");
    assert!(err.to_string().contains("token id 49408"), "{err}");
}

#[test]
fn embed_tokens_matches_cpu() {
    use stylecity::cpu::embed_tokens::{embed_tokens, EmbedTokens};
    use stylecity::gpu::kernels::{self, embed_tokens as embed};
    let ctx = gpu();
    let pipeline = stylecity::gpu::Pipeline::compute(&ctx, &kernels::EMBED_TOKENS, &[]).unwrap();
    for &(tokens, width, vocab) in &[(7usize, 257usize, 13u32), (1, 1, 1), (77, 64, 300)] {
        let seed = 3000 + width as u64;
        let ids: Vec<u32> = (0..tokens as u32).map(|t| (t * 7 + 3) % vocab).collect();
        let table = random_f32(seed, vocab as usize * width, -1.0, 1.0);
        let positions = random_f32(seed + 1, tokens * width, -1.0, 1.0);
        let buf = |name: &str, v: &[f32]| ctx.buffer_from(name, v).unwrap();
        let (ib, tb, pb) = (
            ctx.buffer_from("ids", &ids).unwrap(),
            buf("table", &table),
            buf("positions", &positions),
        );
        let xb = Buffer::new(&ctx, "x", BufferDesc::storage(4 * (tokens * width) as u64)).unwrap();
        let push = embed::Push {
            tokens: tokens as u32,
            width: width as u32,
        };
        ctx.submit(|rec| {
            let b = embed::Bindings {
                ids: ib.bind(),
                table: tb.bind(),
                positions: pb.bind(),
                x: xb.bind(),
            };
            rec.run_threads(&pipeline, &b, &push, [(tokens * width) as u32, 1, 1])
        })
        .unwrap();
        let mut x = vec![0.0; tokens * width];
        let b = EmbedTokens {
            ids: &ids,
            table: &table,
            positions: &positions,
            x: &mut x,
        };
        embed_tokens(b, &push);
        let got: Vec<f32> = ctx.readback(&xb, 0, tokens * width).unwrap();
        assert_close(
            &format!("embed_tokens {tokens}x{width}"),
            &got,
            &x,
            Tol::F32,
        );
    }
}

/// Shapes that cannot run are refused with the reason, before anything is recorded.
#[test]
fn clip_kernels_refuse_bad_shapes() {
    use stylecity::clip::attention::{Attention, AttentionState, AttentionWeights};
    use stylecity::clip::ops::{LinearBuffers, Softmax};
    use stylecity::gpu::kernels::softmax_fwd;
    let ctx = gpu();
    let err = AttentionState::new(&ctx, 7, 30, 4, false)
        .err()
        .expect("30 is not 4 heads");
    assert!(
        err.to_string().contains("the width in whole heads"),
        "{err}"
    );
    // Projections of width 16 for attention of width 32.
    let kernel = Attention::new(&ctx).unwrap();
    let state = AttentionState::new(&ctx, 7, 32, 4, false).unwrap();
    let (inp, outp) = (
        LinearBuffers::upload(&ctx, "in", &random_linear(1, 16, 48)).unwrap(),
        LinearBuffers::upload(&ctx, "out", &random_linear(2, 16, 16)).unwrap(),
    );
    let w = AttentionWeights {
        in_proj: inp.view(),
        out_proj: outp.view(),
    };
    let x = Buffer::new(&ctx, "x", BufferDesc::storage(4 * 7 * 32)).unwrap();
    let err = ctx
        .submit(|rec| kernel.forward(rec, &w, x.bind(), x.bind(), &state))
        .unwrap_err();
    assert!(err.to_string().contains("in_proj is (48, 16)"), "{err}");
    let softmax = Softmax::new(&ctx).unwrap();
    let push = softmax_fwd::Push {
        rows: 3,
        width: 0,
        scale: 1.0,
        causal: 1,
    };
    let b = softmax_fwd::Bindings {
        x: x.bind(),
        y: x.bind(),
    };
    let err = ctx
        .submit(|rec| softmax.forward(rec, &b, &push))
        .unwrap_err();
    assert!(err.to_string().contains("width 0"), "{err}");
}

/// CLIP's preprocessing on the GPU against `cpu::clip_preprocess`, both ways, on views smaller
/// and larger than the input, landscape and portrait, odd sides; the backward is the forward's
/// adjoint, so it is the gradient of the (affine) forward.
#[test]
fn clip_preprocess_fwd_and_bwd_match_cpu() {
    use stylecity::clip::preprocess::Preprocess;
    use stylecity::cpu::clip_preprocess::clip_preprocess;
    let ctx = gpu();
    for &(w, h, size) in &[
        (96usize, 64usize, 224usize),
        (37, 53, 224),
        (301, 203, 48),
        (7, 7, 7),
    ] {
        let pre = Preprocess::new(&ctx, w, h, size).unwrap();
        let plan = pre.plan().clone();
        let (view, input) = (3 * w * h, 3 * size * size);
        let rgb = random_f32(w as u64, view, 0.0, 1.0);
        let d_input = random_f32(h as u64, input, -1.0, 1.0);
        let (rb, db) = (
            ctx.buffer_from("rgb", &rgb).unwrap(),
            ctx.buffer_from("d input", &d_input).unwrap(),
        );
        let out = |name: &str, n: usize| {
            Buffer::new(&ctx, name, BufferDesc::storage(4 * n as u64)).unwrap()
        };
        let (ib, drb) = (out("input", input), out("d rgb", view));
        ctx.submit(|rec| {
            pre.forward(rec, rb.bind(), ib.bind())?;
            pre.backward(rec, db.bind(), drb.bind())
        })
        .unwrap();
        let reference = |backward: bool, src: &[f32], n: usize| {
            let t = if backward {
                &plan.backward
            } else {
                &plan.forward
            };
            let mut dst = vec![0.0; n];
            let push = plan.push(backward);
            clip_preprocess(backward, src, &t.rows, &t.index, &t.weight, &mut dst, &push);
            dst
        };
        let what = format!("{w}×{h} → {size}²");
        let expected = reference(false, &rgb, input);
        let got: Vec<f32> = ctx.readback(&ib, 0, input).unwrap();
        assert_close(&what, &got, &expected, Tol::F32.summing(64));
        let got_d: Vec<f32> = ctx.readback(&drb, 0, view).unwrap();
        let expected_d = reference(true, &d_input, view);
        assert_close(
            &format!("{what} bwd"),
            &got_d,
            &expected_d,
            Tol::F32.summing(64),
        );
        // <P x, d> = <x, Pᵀ d>, with P the forward less its constant (the forward of black).
        let offset = reference(false, &vec![0.0; view], input);
        let linear: Vec<f32> = expected.iter().zip(&offset).map(|(a, b)| a - b).collect();
        let (lhs, rhs) = (dot(&linear, &d_input), dot(&rgb, &got_d));
        assert!(
            (lhs - rhs).abs() < 1e-4 * (1.0 + lhs.abs()),
            "{what} adjoint: {lhs} against {rhs}"
        );
    }
    let err = Preprocess::new(&ctx, 0, 5, 224)
        .err()
        .expect("an empty view");
    assert!(err.to_string().contains("0×5"), "{err}");
}

/// The image tower fed by the preprocessing: a 61×40 view's embedding and the view's gradient
/// on the GPU, against the references composed and their finite differences.
#[test]
fn preprocessed_vision_tower_grad_matches_finite_differences() {
    use stylecity::clip::preprocess::Preprocess;
    use stylecity::clip::vision::VisionTower;
    use stylecity::clip::weights::ClipWeights;
    use stylecity::cpu::clip::encode_image;
    use stylecity::cpu::clip_preprocess::clip_preprocess;
    let ctx = gpu();
    let config = SMALL_IMAGE_TOWER;
    let weights = ClipWeights::random(config, 9).unwrap();
    let tower = VisionTower::new(&ctx, &weights).unwrap();
    let (w, h, s) = (61, 40, config.image_size);
    let pre = Preprocess::new(&ctx, w, h, s).unwrap();
    let plan = pre.plan().clone();
    let rgb = random_f32(50, 3 * w * h, 0.0, 1.0);
    let d_embedding = random_f32(51, config.embed, -1.0, 1.0);
    let buf =
        |name: &str, n: usize| Buffer::new(&ctx, name, BufferDesc::storage(4 * n as u64)).unwrap();
    let (rb, db) = (
        ctx.buffer_from("rgb", &rgb).unwrap(),
        ctx.buffer_from("d embedding", &d_embedding).unwrap(),
    );
    let (ib, eb, dib, drb) = (
        buf("input", 3 * s * s),
        buf("embedding", config.embed),
        buf("d input", 3 * s * s),
        buf("d rgb", 3 * w * h),
    );
    ctx.submit(|rec| {
        pre.forward(rec, rb.bind(), ib.bind())?;
        tower.forward(rec, ib.bind(), eb.bind())?;
        tower.backward(rec, db.bind(), dib.bind())?;
        pre.backward(rec, dib.bind(), drb.bind())
    })
    .unwrap();
    let embed = |view: &[f32]| {
        let t = &plan.forward;
        let mut input = vec![0.0; 3 * s * s];
        clip_preprocess(
            false,
            view,
            &t.rows,
            &t.index,
            &t.weight,
            &mut input,
            &plan.push(false),
        );
        encode_image(&weights, &input)
    };
    let got: Vec<f32> = ctx.readback(&eb, 0, config.embed).unwrap();
    let tol = Tol {
        abs: 1e-5,
        rel: 1e-4,
    }
    .summing(3 * 16 * 16 + 2 * 64);
    assert_close("view embedding", &got, &embed(&rgb), tol);
    let got_d: Vec<f32> = ctx.readback(&drb, 0, 3 * w * h).unwrap();
    check_directional("d view", |v| dot(&embed(v), &d_embedding), &rgb, &got_d, 52);
}

/// `cosine_loss.comp` against `cpu::cosine_loss` on awkward lengths, added to what the loss and
/// the gradient held and scaled, the reference's gradient by finite differences, and a view
/// equal to its base (a = 0) giving no NaN.
#[test]
fn cosine_loss_matches_cpu_and_finite_differences() {
    use stylecity::cpu::cosine_loss::cosine_loss;
    use stylecity::gpu::kernels::{self, cosine_loss as k};
    let ctx = gpu();
    let pipe = stylecity::gpu::Pipeline::compute(&ctx, &kernels::COSINE_LOSS, &[]).unwrap();
    for &n in &[1usize, 7, 255, 257, 512, 4099] {
        let x = random_f32(n as u64, n, -1.0, 1.0);
        let base = random_f32(n as u64 + 1, n, -0.5, 0.5);
        let target = random_f32(n as u64 + 2, n, -1.0, 1.0);
        // What the outputs held before: the kernel adds to it.
        let (loss0, dx0) = (vec![0.25f32], random_f32(n as u64 + 3, n, -1.0, 1.0));
        for same in [false, true] {
            let base = if same { x.clone() } else { base.clone() };
            let up = |name: &str, v: &[f32]| ctx.buffer_from(name, v).unwrap();
            let (xb, bb, tb) = (up("x", &x), up("base", &base), up("target", &target));
            let (lb, db) = (up("loss", &loss0), up("dx", &dx0));
            let push = k::Push {
                n: n as u32,
                scale: 0.7,
            };
            ctx.submit(|rec| {
                let b = k::Bindings {
                    x: xb.bind(),
                    base: bb.bind(),
                    target: tb.bind(),
                    loss: lb.bind(),
                    dx: db.bind(),
                };
                rec.run(&pipe, &b, &push, [1, 1, 1])
            })
            .unwrap();
            let (mut loss, mut dx) = (loss0.clone(), dx0.clone());
            cosine_loss(&x, &base, &target, &mut loss, &mut dx, &push);
            let got: Vec<f32> = ctx.readback(&lb, 0, 1).unwrap();
            assert_close(&format!("loss {n}"), &got, &loss, Tol::F32.summing(n));
            assert!(got.iter().all(|v| v.is_finite()), "loss {n}: {got:?}");
            let got: Vec<f32> = ctx.readback(&db, 0, n).unwrap();
            assert_close(&format!("dx {n}"), &got, &dx, Tol::F32.summing(n));
            if !same {
                let f = |v: &[f32]| {
                    let mut l = [0.0];
                    cosine_loss(v, &base, &target, &mut l, &mut vec![0.0; n], &push);
                    l[0] as f64
                };
                let (mut l, mut d) = ([0.0], vec![0.0; n]);
                cosine_loss(&x, &base, &target, &mut l, &mut d, &push);
                check_directional(&format!("cosine dx {n}"), f, &x, &d, n as u64);
            }
        }
    }
}

/// L_clip = L_glb + L_dir of a 45×29 view on a small random CLIP, averaged over windows (the
/// whole view; three crops, one of them the whole view's width): the loss against the
/// references composed, and the view's gradient by finite differences.
#[test]
fn clip_losses_grad_matches_finite_differences() {
    use stylecity::clip::loss::{ClipLoss, Guidance};
    use stylecity::clip::preprocess::{PreprocessPlan, Window};
    use stylecity::clip::weights::ClipWeights;
    use stylecity::cpu::clip::{cosine, encode_image};
    use stylecity::cpu::clip_preprocess::clip_preprocess;
    let ctx = gpu();
    let config = SMALL_IMAGE_TOWER;
    let weights = ClipWeights::random(config, 13).unwrap();
    let (w, h) = (45, 29);
    let embed = |view: &[f32], window: Window| {
        let plan = PreprocessPlan::window(w, h, window, 32).unwrap();
        let t = &plan.forward;
        let mut input = vec![0.0; 3 * 32 * 32];
        clip_preprocess(
            false,
            view,
            &t.rows,
            &t.index,
            &t.weight,
            &mut input,
            &plan.push(false),
        );
        encode_image(&weights, &input)
    };
    let whole = Window::whole(w, h);
    let view = random_f32(60, 3 * w * h, 0.0, 1.0);
    let content = random_f32(61, 3 * w * h, 0.0, 1.0);
    let (text, source) = (random_f32(62, 24, -1.0, 1.0), random_f32(63, 24, -1.0, 1.0));
    let content_embedding = embed(&content, whole);
    let direction: Vec<f32> = text.iter().zip(&source).map(|(t, s)| t - s).collect();
    let guidance = Guidance {
        text: text.clone(),
        source: source.clone(),
    };
    let mut loss = ClipLoss::new(&ctx, &weights, w, h, &guidance).unwrap();
    let got = loss.embed(&content).unwrap();
    let tol = Tol {
        abs: 1e-5,
        rel: 1e-4,
    }
    .summing(3 * 16 * 16 + 2 * 64);
    assert_close("content embedding", &got, &content_embedding, tol);
    let crops = [
        Window {
            x: 3,
            y: 2,
            width: 20,
            height: 20,
        },
        Window {
            x: 0,
            y: 5,
            width: 45,
            height: 17,
        },
        Window {
            x: 30,
            y: 10,
            width: 15,
            height: 19,
        },
    ];
    // The same three crops in another order: the taps move over the buffers the first three
    // were uploaded to.
    let moved = [crops[2], crops[0], crops[1]];
    // Last, the whole view again: its taps outgrow the crop's buffers, which are made anew.
    for windows in [&[whole][..], &crops[..], &moved[..], &[whole][..]] {
        loss.set_windows(windows).unwrap();
        let value = loss.eval(&view, &content_embedding).unwrap();
        let reference = |v: &[f32]| {
            let terms = windows.iter().map(|&win| {
                let e = embed(v, win);
                let a: Vec<f32> = e
                    .iter()
                    .zip(&content_embedding)
                    .map(|(a, b)| a - b)
                    .collect();
                (1.0 - cosine(&e, &text) as f64) + (1.0 - cosine(&a, &direction) as f64)
            });
            terms.sum::<f64>() / windows.len() as f64
        };
        let what = format!("{} windows", windows.len());
        assert!(
            (value.loss as f64 - reference(&view)).abs() < 1e-4,
            "{what}: loss {} against {}",
            value.loss,
            reference(&view)
        );
        let d = &value.grad;
        // Large enough (about 0.4 here) that the differences' tolerance is a real test.
        assert!(dot(d, d).sqrt() > 0.05, "{what}: a vanishing gradient");
        check_directional(&what, reference, &view, d, 64);
        if windows.len() > 1 {
            // Pixels no window covers get no gradient: column 21..30 of rows 0..2.
            let outside = (0..2).flat_map(|y| (21..30).map(move |x| (y * w + x) * 3));
            assert!(outside.into_iter().all(|i| d[i..i + 3] == [0.0; 3]));
        }
    }
    let bad = Guidance {
        text: vec![0.0; 5],
        source,
    };
    let e = ClipLoss::new(&ctx, &weights, w, h, &bad)
        .err()
        .expect("wrong length");
    assert!(e.to_string().contains("5 values"), "{e}");
    // A bad window among good ones changes nothing: the loss is still the whole view's.
    let before = loss.eval(&view, &content_embedding).unwrap().loss;
    let e = loss
        .set_windows(&[crops[0], Window { x: 40, ..whole }])
        .unwrap_err();
    assert!(e.to_string().contains("inside the 45×29 view"), "{e}");
    assert_eq!(loss.eval(&view, &content_embedding).unwrap().loss, before);
    assert!(loss.set_windows(&[]).is_err());
}
