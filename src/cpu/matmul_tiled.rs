//! Reference of `glsl/linalg/matmul_tiled.comp`.

use crate::gpu::kernels::matmul_tiled::Push;

/// `C[m,n] (+)= op(A)[m,k]·op(B)[k,n]` for the kernel's `push` block, with its `TRANS_A` and
/// `TRANS_B` specialization constants. Each output sums over k in ascending order, the order the
/// shader's tiles visit k, so float results agree to rounding; the `LONG_K` build sums chunks of
/// k in this order and adds the chunks in any order, which agrees within the same tolerance.
pub fn matmul_tiled(
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    push: &Push,
    trans_a: bool,
    trans_b: bool,
) {
    matmul_tiled_batched(a, b, c, push, 1, trans_a, trans_b);
}

/// `batch` products as one dispatch of the kernel runs them (its z workgroups): each operand holds
/// its `batch` matrices packed one after another.
pub fn matmul_tiled_batched(
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    push: &Push,
    batch: usize,
    trans_a: bool,
    trans_b: bool,
) {
    let (m, n, k) = (push.m as usize, push.n as usize, push.k as usize);
    for z in 0..batch {
        let a = &a[z * m * k..][..m * k];
        let b = &b[z * k * n..][..k * n];
        one_product(a, b, &mut c[z * m * n..][..m * n], push, trans_a, trans_b);
    }
}

fn one_product(a: &[f32], b: &[f32], c: &mut [f32], push: &Push, trans_a: bool, trans_b: bool) {
    let (m, n, k) = (push.m as usize, push.n as usize, push.k as usize);
    let accumulate = push.accumulate != 0;
    for row in 0..m {
        for col in 0..n {
            let mut acc = 0.0f32;
            for kk in 0..k {
                let av = if trans_a {
                    a[kk * m + row]
                } else {
                    a[row * k + kk]
                };
                let bv = if trans_b {
                    b[col * k + kk]
                } else {
                    b[kk * n + col]
                };
                acc += av * bv;
            }
            let at = row * n + col;
            c[at] = if accumulate { c[at] + acc } else { acc };
        }
    }
}
