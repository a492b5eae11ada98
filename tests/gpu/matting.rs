//! The matting Laplacian kernels against their `src/cpu/matting.rs` references on awkward sizes,
//! and the whole term against Levin et al.'s L written out densely in f64: its value, central
//! differences of its gradient, and its null space (images locally affine in the content).

use stylecity::cpu::matting as cpu;
use stylecity::gpu::{Buffer, BufferDesc};
use stylecity::loss::matting::{MattingLoss, MATTING_EPS};

use crate::common::{assert_close, check_gradient, gpu, random_f32, Tol};

/// Sizes with no window (1×1, 2×7), one row or column of windows (257×3, 3×257) and odd ones.
const SIZES: &[(usize, usize)] = &[(1, 1), (2, 7), (7, 5), (13, 9), (257, 3), (3, 257)];

/// Content like a rendered city's: blocks of three flat colours, one of them grey, so that
/// windows are flat (Σ = 0) or two-coloured (rank 1), where f32 rounding is at its worst.
fn blocky(w: usize, h: usize) -> Vec<f32> {
    let palette = [[0.5, 0.5, 0.5], [0.2, 0.4, 0.9], [0.8, 0.1, 0.1]];
    (0..w * h)
        .flat_map(|p| palette[(p % w / 3 + p / w / 2) % 3])
        .collect()
}

/// The random content of `seed`, or [`blocky`] content for odd seeds.
fn content(seed: u64, w: usize, h: usize) -> Vec<f32> {
    match seed % 2 {
        0 => random_f32(seed, w * h * 3, 0.0, 1.0),
        _ => blocky(w, h),
    }
}

#[test]
fn matting_stats_matches_cpu() {
    let ctx = gpu();
    for (k, &(w, h)) in SIZES.iter().chain(&[(13, 9), (40, 31)]).enumerate() {
        let content = content(k as u64 / SIZES.len() as u64, w, h);
        let loss = MattingLoss::new(&ctx, w as u32, h as u32, 1.0).unwrap();
        let cb = ctx.buffer_from("content", &content).unwrap();
        let sb = Buffer::new(&ctx, "stats", BufferDesc::storage((w * h * 36) as u64)).unwrap();
        ctx.submit(|rec| loss.record_stats(rec, &cb, &sb)).unwrap();
        let got: Vec<f32> = ctx.readback(&sb, 0, w * h * 9).unwrap();
        let want = cpu::matting_stats(&content, w, h, MATTING_EPS);
        // Whitening entries reach 1/sqrt(ε/9) ≈ 1e4 in flat windows: relative tolerance.
        let tol = Tol {
            abs: 1e-5,
            rel: 2e-3,
        };
        assert_close(&format!("matting_stats {w}x{h}"), &got, &want, tol);
    }
}

#[test]
fn matting_lz_matches_cpu() {
    let ctx = gpu();
    for (k, &(w, h)) in SIZES.iter().chain(&[(13, 9), (40, 31)]).enumerate() {
        let n = w * h * 3;
        let seed = 800 + 10 * k as u64;
        let content = content(k as u64 / SIZES.len() as u64, w, h);
        let z = random_f32(seed + 1, n, -0.5, 1.5);
        let grad0 = random_f32(seed + 2, n, -1.0, 1.0);
        let loss = MattingLoss::new(&ctx, w as u32, h as u32, 1.0).unwrap();
        let stats = cpu::matting_stats(&content, w, h, MATTING_EPS);
        let (cb, sb, zb) = (
            ctx.buffer_from("content", &content).unwrap(),
            ctx.buffer_from("stats", &stats).unwrap(),
            ctx.buffer_from("z", &z).unwrap(),
        );
        for accumulate in [false, true] {
            let write = cpu::LzWrite {
                scale: 0.7,
                accumulate,
            };
            let gb = ctx.buffer_from("grad", &grad0).unwrap();
            let tb = Buffer::new(&ctx, "terms", BufferDesc::storage(n as u64 * 4)).unwrap();
            ctx.submit(|rec| loss.record_lz(rec, (&cb, &sb, &zb), (&gb, &tb), write))
                .unwrap();
            let (mut grad, mut terms) = (grad0.clone(), vec![0.0; n]);
            let images = (&content[..], &stats[..], &z[..]);
            cpu::matting_lz(images, &mut grad, &mut terms, [w, h], write);
            let what = format!("matting_lz {w}x{h} accumulate={accumulate}");
            // L z sums 81 products of whitened colours per pixel, most of them cancelling.
            let tol = Tol {
                abs: 2e-4,
                rel: 1e-3,
            };
            let got: Vec<f32> = ctx.readback(&gb, 0, n).unwrap();
            assert_close(&format!("{what} grad"), &got, &grad, tol);
            let got: Vec<f32> = ctx.readback(&tb, 0, n).unwrap();
            assert_close(&format!("{what} terms"), &got, &terms, tol);
        }
    }
}

/// Levin et al.'s matting Laplacian of `content` as a dense [N][N] matrix in f64, from its
/// definition: L_ij = Σ_{k ∋ i,j} δ_ij − (1 + (c_i − μ_k)ᵀ (Σ_k + ε/9·I)⁻¹ (c_j − μ_k)) / 9.
fn dense_laplacian(content: &[f32], w: usize, h: usize) -> Vec<Vec<f64>> {
    let n = w * h;
    let mut l = vec![vec![0.0; n]; n];
    let c = |p: usize| -> [f64; 3] { std::array::from_fn(|k| content[p * 3 + k] as f64) };
    for cy in 1..h.saturating_sub(1) {
        for cx in 1..w.saturating_sub(1) {
            let window: Vec<usize> = (0..9)
                .map(|j| (cy + j / 3 - 1) * w + cx + j % 3 - 1)
                .collect();
            let mean: [f64; 3] =
                std::array::from_fn(|k| window.iter().map(|&p| c(p)[k]).sum::<f64>() / 9.0);
            let d = |p: usize| -> [f64; 3] { std::array::from_fn(|k| c(p)[k] - mean[k]) };
            let mut s = [[0.0; 3]; 3];
            for &p in &window {
                for (r, row) in s.iter_mut().enumerate() {
                    for (q, v) in row.iter_mut().enumerate() {
                        *v += d(p)[r] * d(p)[q] / 9.0;
                    }
                }
            }
            (0..3).for_each(|r| s[r][r] += MATTING_EPS as f64 / 9.0);
            let a = inverse3(s);
            for &i in &window {
                for &j in &window {
                    let (di, dj) = (d(i), d(j));
                    let quad: f64 = (0..3)
                        .map(|r| (0..3).map(|q| di[r] * a[r][q] * dj[q]).sum::<f64>())
                        .sum();
                    l[i][j] += (i == j) as u8 as f64 - (1.0 + quad) / 9.0;
                }
            }
        }
    }
    l
}

fn inverse3(m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let cof = |r: usize, q: usize| {
        let (r0, r1) = ((r + 1) % 3, (r + 2) % 3);
        let (q0, q1) = ((q + 1) % 3, (q + 2) % 3);
        m[r0][q0] * m[r1][q1] - m[r0][q1] * m[r1][q0]
    };
    let det: f64 = (0..3).map(|q| m[0][q] * cof(0, q)).sum();
    std::array::from_fn(|r| std::array::from_fn(|q| cof(q, r) / det))
}

/// weight · Σ_ch z_chᵀ L z_ch in f64.
fn quadratic(l: &[Vec<f64>], z: &[f32], weight: f64) -> f64 {
    let n = l.len();
    let mut sum = 0.0;
    for ch in 0..3 {
        for i in 0..n {
            let li: f64 = (0..n).map(|j| l[i][j] * z[j * 3 + ch] as f64).sum();
            sum += z[i * 3 + ch] as f64 * li;
        }
    }
    weight * sum
}

#[test]
fn matting_loss_matches_dense_laplacian_and_finite_differences() {
    let ctx = gpu();
    let weight = 0.3;
    for (k, &(w, h)) in [(7usize, 5usize), (13, 9), (4, 3), (13, 9), (8, 8)]
        .iter()
        .enumerate()
    {
        let n = w * h * 3;
        let seed = 900 + 10 * k as u64 + (k >= 3) as u64;
        let content = content(seed, w, h);
        let z = random_f32(seed + 1, n, 0.0, 1.0);
        let loss = MattingLoss::new(&ctx, w as u32, h as u32, weight).unwrap();
        let stats = loss.stats(&content).unwrap();
        let value = loss.eval(&z, &stats).unwrap();
        let l = dense_laplacian(&content, w, h);
        let f = |x: &[f32]| quadratic(&l, x, weight as f64);
        let what = format!("matting loss {w}x{h}");
        let want = f(&z);
        assert!(
            want > 0.0 && (value.loss as f64 - want).abs() <= 1e-3 * want,
            "{what}: {} against the dense Laplacian's {want}",
            value.loss
        );
        let tol = Tol {
            abs: 2e-4,
            rel: 1e-3,
        };
        check_gradient(&what, f, &z, &value.grad, 1e-2, tol);

        // Per channel an affine function of the content's colours costs nothing.
        let affine: Vec<f32> = content
            .chunks_exact(3)
            .flat_map(|c| {
                let luma = 0.3 * c[0] + 0.6 * c[1] + 0.1 * c[2];
                [0.5 * c[0] + 0.2, luma, 0.8 - c[2]]
            })
            .collect();
        let free = loss.eval(&affine, &stats).unwrap().loss;
        assert!(
            free.abs() <= 1e-4 * value.loss,
            "{what}: a locally affine recolouring costs {free}, a random image {}",
            value.loss
        );
    }
}
