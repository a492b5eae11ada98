use stylecity::cpu::matmul_tiled::matmul_tiled;
use stylecity::gpu::kernels::matmul_tiled;
use stylecity::gpu::ops::MatmulTiled;
use stylecity::gpu::{Buffer, BufferDesc};

use crate::common::{assert_close, check_gradient, gpu, random_f32, Tol, AWKWARD};

fn push((m, n, k): (usize, usize, usize), accumulate: bool) -> matmul_tiled::Push {
    matmul_tiled::Push {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        accumulate: accumulate as u32,
    }
}

fn run(
    ctx: &crate::common::Gpu,
    kernel: &MatmulTiled,
    a: &[f32],
    b: &[f32],
    c0: &[f32],
    shape: (usize, usize, usize),
    accumulate: bool,
) -> Vec<f32> {
    run_batched(ctx, kernel, [a, b, c0], &push(shape, accumulate), 1)
}

/// `batch` products of `p` in one dispatch, of the operands A, B and C's start; returns C.
fn run_batched(
    ctx: &crate::common::Gpu,
    kernel: &MatmulTiled,
    [a, b, c0]: [&[f32]; 3],
    p: &matmul_tiled::Push,
    batch: usize,
) -> Vec<f32> {
    let ab = ctx.buffer_from("a", a).unwrap();
    let bb = ctx.buffer_from("b", b).unwrap();
    let cb = ctx.buffer_from("c", c0).unwrap();
    ctx.submit(|rec| {
        let bindings = matmul_tiled::Bindings {
            a: ab.bind(),
            b: bb.bind(),
            c: cb.bind(),
        };
        kernel.run_batched(rec, &bindings, p, batch as u32)
    })
    .unwrap();
    ctx.readback(&cb, 0, batch * (p.m * p.n) as usize).unwrap()
}

#[test]
fn matmul_tiled_matches_cpu() {
    let ctx = gpu();
    let plain = MatmulTiled::new(&ctx, false, false).unwrap();
    // Every awkward size on each axis, the others kept small so the CPU reference stays quick.
    let mut shapes = Vec::new();
    for &s in AWKWARD {
        shapes.push((s, 9, 13));
        shapes.push((5, s, 17));
        shapes.push((7, 3, s));
    }
    shapes.push((257, 255, 65));
    for (i, &(m, n, k)) in shapes.iter().enumerate() {
        let a = random_f32(i as u64 * 3, m * k, -1.0, 1.0);
        let b = random_f32(i as u64 * 3 + 1, k * n, -1.0, 1.0);
        let c0 = vec![0.0; m * n];
        let got = run(&ctx, &plain, &a, &b, &c0, (m, n, k), false);
        let mut want = vec![0.0; m * n];
        matmul_tiled(&a, &b, &mut want, &push((m, n, k), false), false, false);
        assert_close(
            &format!("matmul {m}x{n}x{k}"),
            &got,
            &want,
            Tol::F32.summing(k),
        );
    }
}

#[test]
fn matmul_tiled_transposed_and_accumulating_match_cpu() {
    let ctx = gpu();
    let (m, n, k) = (67, 130, 257);
    for (ta, tb) in [(true, false), (false, true), (true, true)] {
        let kernel = MatmulTiled::new(&ctx, ta, tb).unwrap();
        let a = random_f32(11, m * k, -1.0, 1.0);
        let b = random_f32(12, k * n, -1.0, 1.0);
        let c0 = random_f32(13, m * n, -1.0, 1.0);
        let got = run(&ctx, &kernel, &a, &b, &c0, (m, n, k), true);
        let mut want = c0.clone();
        matmul_tiled(&a, &b, &mut want, &push((m, n, k), true), ta, tb);
        assert_close(
            &format!("matmul ta={ta} tb={tb}"),
            &got,
            &want,
            Tol::F32.summing(k),
        );
    }
}

/// The gradients of L = Σ G⊙(A·B) are dA = G·Bᵀ and dB = Aᵀ·G: the transposed kernels are the
/// backward pass of the plain one, checked here against finite differences of the CPU forward.
#[test]
fn matmul_tiled_backward_matches_finite_differences() {
    let ctx = gpu();
    let (m, n, k) = (7, 5, 9);
    let a = random_f32(21, m * k, -1.0, 1.0);
    let b = random_f32(22, k * n, -1.0, 1.0);
    let g = random_f32(23, m * n, -1.0, 1.0);
    let loss = |a: &[f32], b: &[f32]| {
        let mut c = vec![0.0; m * n];
        matmul_tiled(a, b, &mut c, &push((m, n, k), false), false, false);
        c.iter()
            .zip(&g)
            .map(|(&c, &g)| c as f64 * g as f64)
            .sum::<f64>()
    };
    let grad_a = {
        let kernel = MatmulTiled::new(&ctx, false, true).unwrap();
        run(&ctx, &kernel, &g, &b, &vec![0.0; m * k], (m, k, n), false)
    };
    let grad_b = {
        let kernel = MatmulTiled::new(&ctx, true, false).unwrap();
        run(&ctx, &kernel, &a, &g, &vec![0.0; k * n], (k, n, m), false)
    };
    let tol = Tol {
        abs: 1e-3,
        rel: 1e-3,
    };
    check_gradient("dL/dA", |x| loss(x, &b), &a, &grad_a, 1e-2, tol);
    check_gradient("dL/dB", |x| loss(&a, x), &b, &grad_b, 1e-2, tol);
}

#[test]
fn matmul_tiled_refuses_short_buffers() {
    let ctx = gpu();
    let kernel = MatmulTiled::new(&ctx, false, false).unwrap();
    let small = Buffer::new(&ctx, "small", BufferDesc::storage(16)).unwrap();
    let err = ctx
        .submit(|rec| {
            kernel.run(
                rec,
                &matmul_tiled::Bindings {
                    a: small.bind(),
                    b: small.bind(),
                    c: small.bind(),
                },
                &matmul_tiled::Push {
                    m: 8,
                    n: 8,
                    k: 8,
                    accumulate: 0,
                },
            )
        })
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("A is bound to 16 bytes, needs 256"),
        "{err}"
    );
}

/// A batch (attention's heads) runs as the dispatch's z: each product must match its own
/// reference, so a wrong batch offset in any operand fails.
#[test]
fn matmul_tiled_batched_matches_cpu() {
    use stylecity::cpu::matmul_tiled::matmul_tiled_batched;
    let ctx = gpu();
    let (batch, m, n, k) = (3, 50, 7, 13);
    for (ta, tb) in [(false, false), (false, true), (true, false)] {
        let kernel = MatmulTiled::new(&ctx, ta, tb).unwrap();
        let a = random_f32(31, batch * m * k, -1.0, 1.0);
        let b = random_f32(32, batch * k * n, -1.0, 1.0);
        // C starts as garbage: the product overwrites it.
        let c0 = vec![7.0; batch * m * n];
        let p = push((m, n, k), false);
        let got = run_batched(&ctx, &kernel, [&a, &b, &c0], &p, batch);
        let mut want = vec![0.0; batch * m * n];
        matmul_tiled_batched(&a, &b, &mut want, &p, batch, ta, tb);
        assert_close(
            &format!("batched matmul ta={ta} tb={tb}"),
            &got,
            &want,
            Tol::F32.summing(k),
        );
    }
}

/// The long-K build (the field's weight gradients) on every awkward size of each axis, K over
/// several chunks, each transpose, batched: chunks meet in C by atomics, so a wrong chunk or
/// batch offset, or a lost chunk, fails. On a device without it, `long_k` is the tiled build.
#[test]
fn matmul_long_k_matches_cpu() {
    use stylecity::cpu::matmul_tiled::matmul_tiled_batched;
    let ctx = gpu();
    let long_k = ctx.prefers_shared_loads() && ctx.info().features.float32_atomic_add;
    let mut shapes = vec![(1, (64, 64, 4099)), (2, (3, 64, 2050)), (3, (13, 33, 1025))];
    for &s in AWKWARD {
        shapes.push((1, (s, 9, 1100)));
        shapes.push((1, (5, s, 1030)));
        shapes.push((1, (7, 3, s)));
    }
    for (ta, tb) in [(true, false), (false, false), (false, true), (true, true)] {
        let kernel = MatmulTiled::long_k(&ctx, ta, tb, 8).unwrap();
        let want_kernel = if long_k {
            "linalg/matmul_tiled.long_k"
        } else {
            "linalg/matmul_tiled"
        };
        assert_eq!(kernel.kernel(), want_kernel);
        for (i, &(batch, (m, n, k))) in shapes.iter().enumerate() {
            let seed = i as u64 * 3 + 100;
            let a = random_f32(seed, batch * m * k, -1.0, 1.0);
            let b = random_f32(seed + 1, batch * k * n, -1.0, 1.0);
            let c0 = random_f32(seed + 2, batch * m * n, -1.0, 1.0);
            let p = push((m, n, k), true);
            let got = run_batched(&ctx, &kernel, [&a, &b, &c0], &p, batch);
            let mut want = c0.clone();
            matmul_tiled_batched(&a, &b, &mut want, &p, batch, ta, tb);
            assert_close(
                &format!("long-K matmul {batch} × {m}x{n}x{k} ta={ta} tb={tb}"),
                &got,
                &want,
                Tol::F32.summing(k),
            );
        }
    }
    {
        // It adds its chunks into C, so a product that overwrites C is refused, on every
        // device alike.
        let kernel = MatmulTiled::long_k(&ctx, true, false, 8).unwrap();
        let buf = ctx.buffer_from("m", &[0.0f32; 64]).unwrap();
        let err = ctx
            .submit(|rec| {
                let bindings = matmul_tiled::Bindings {
                    a: buf.bind(),
                    b: buf.bind(),
                    c: buf.bind(),
                };
                kernel.run(rec, &bindings, &push((4, 4, 4), false))
            })
            .unwrap_err();
        assert!(err.to_string().contains("only accumulates"), "{err}");
    }
}
