//! The seam term's kernel against its reference on awkward sizes, and its gradient against
//! finite differences of the reference's value.

use stylecity::cpu::seam_l2::{seam_l2, SeamL2};
use stylecity::gpu::kernels::seam_l2::Push;
use stylecity::loss::seam::SeamLoss;

use crate::common::{assert_close, check_gradient, gpu, random_f32, Tol, AWKWARD};

/// The reference's value w·mean‖a − b‖² and gradient at 2n colours.
fn reference(rgb: &[f32], weight: f32) -> (f64, Vec<f32>) {
    let n = rgb.len() / 6;
    let (mut grad, mut sq) = (vec![0.0; rgb.len()], vec![0.0; n]);
    let push = Push {
        n: n as u32,
        scale: 2.0 * weight / n as f32,
    };
    seam_l2(
        SeamL2 {
            rgb,
            grad: &mut grad,
            sq: &mut sq,
        },
        &push,
    );
    let sum: f64 = sq.iter().map(|&s| s as f64).sum();
    (weight as f64 * sum / n as f64, grad)
}

#[test]
fn seam_l2_matches_cpu() {
    let ctx = gpu();
    let weight = 0.7;
    let loss = SeamLoss::new(&ctx, weight).unwrap();
    for &n in AWKWARD {
        let rgb = random_f32(n as u64 + 40, 6 * n, -0.2, 1.2);
        let colours: Vec<[f32; 3]> = bytemuck::cast_slice(&rgb).to_vec();
        let got = loss.eval(&ctx, &colours).unwrap();
        let (value, grad) = reference(&rgb, weight);
        let what = format!("seam_l2 n={n}");
        assert_close(
            &format!("{what} grad"),
            bytemuck::cast_slice(&got.grad),
            &grad,
            Tol::F32,
        );
        assert_close(
            &format!("{what} loss"),
            &[got.loss],
            &[value as f32],
            Tol::F32.summing(n),
        );
        if n <= 257 {
            // The term's value in f64, so that rounding stays out of the differences.
            let f = |x: &[f32]| {
                let d = |i: usize| x[i] as f64 - x[3 * n + i] as f64;
                weight as f64 * (0..3 * n).map(|i| d(i) * d(i)).sum::<f64>() / n as f64
            };
            let g: &[f32] = bytemuck::cast_slice(&got.grad);
            check_gradient(
                &what,
                f,
                &rgb,
                g,
                1e-3,
                Tol {
                    abs: 1e-4,
                    rel: 1e-3,
                },
            );
        }
    }
    // Pairs need both sides.
    assert!(loss.eval(&ctx, &[[0.0; 3]; 3]).is_err());
}
