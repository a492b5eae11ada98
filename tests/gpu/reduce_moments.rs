use stylecity::cpu::reduce_moments::moments;
use stylecity::gpu::ops::reduce_moments::{ITEMS, WORKGROUP};
use stylecity::gpu::ops::{Moments, ReduceMoments};
use stylecity::gpu::{Buffer, BufferDesc};

use crate::common::{assert_close, gpu, random_f32, Tol, AWKWARD};

#[test]
fn reduce_moments_matches_cpu() {
    let ctx = gpu();
    let kernel = ReduceMoments::new(&ctx).unwrap();
    // 300_000 per row needs three passes: values -> 293 partials -> 1.
    let mut shapes: Vec<(usize, usize)> = AWKWARD.iter().map(|&n| (3, n)).collect();
    shapes.extend([(1, 300_000), (257, 7), (2, 1_100_000)]);
    for (i, &(rows, n)) in shapes.iter().enumerate() {
        let data = random_f32(i as u64, rows * n, -3.0, 5.0);
        let src = ctx.buffer_from("src", &data).unwrap();
        let out = ctx
            .submit(|rec| kernel.record(rec, &src, 0, rows as u32, n as u32))
            .unwrap();
        let got: Vec<f32> = ctx.readback(&out, 0, rows * 3).unwrap();
        let want = moments(&data, rows, n, WORKGROUP as usize, ITEMS as usize);
        let want: Vec<f32> = want.iter().flatten().copied().collect();
        assert_close(
            &format!("moments {rows}x{n}"),
            &got,
            &want,
            Tol::F32.summing(n / 1000 + 1),
        );
        for (row, m) in Moments::from_partials(&got).iter().enumerate() {
            let xs = &data[row * n..(row + 1) * n];
            let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
            let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            assert_eq!(m.count, n as f64);
            assert!((m.mean - mean).abs() < 1e-4, "mean {} vs {mean}", m.mean);
            assert!(
                (m.variance - var).abs() < 1e-4 * var.max(1.0),
                "var {} vs {var}",
                m.variance
            );
        }
    }
}

/// A buffer larger than the device's maxStorageBufferRange (128 MiB on lavapipe) is reduced in
/// bound windows, and binding it whole is refused with an error that names the fix.
#[test]
fn reduce_moments_handles_buffers_beyond_the_binding_range() {
    let ctx = gpu();
    let kernel = ReduceMoments::new(&ctx).unwrap();
    let max = ctx.info().max_storage_buffer_range;
    let n = (max / 4 + 3 * 1024 * 1024 + 5) as usize;
    // Values that make the exact moments known: x_i = i mod 10 (mean 4.5, variance 8.25 for
    // whole periods); a prefix starting at an unaligned offset checks the window slack.
    let data: Vec<f32> = (0..n + 1).map(|i| (i % 10) as f32).collect();
    let src = ctx.buffer_from("big", &data).unwrap();
    assert!(src.size() > max);
    let out = ctx
        .submit(|rec| kernel.record(rec, &src, 4, 1, n as u32))
        .unwrap();
    let got = Moments::from_partials(&ctx.readback::<f32>(&out, 0, 3).unwrap())[0];
    let xs = &data[1..];
    let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
    let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
    assert!((got.count - n as f64).abs() <= 8.0, "count {}", got.count);
    assert!(
        (got.mean - mean).abs() < 1e-4,
        "mean {} vs {mean}",
        got.mean
    );
    assert!(
        (got.variance - var).abs() < 1e-3,
        "var {} vs {var}",
        got.variance
    );

    let copy = stylecity::gpu::ops::Copy::new(&ctx).unwrap();
    let dst = Buffer::new(&ctx, "dst", BufferDesc::storage(src.size())).unwrap();
    let err = ctx
        .submit(|rec| copy.record(rec, &src, &dst, src.size() / 16 * 16))
        .unwrap_err();
    assert!(err.to_string().contains("bind_range"), "{err}");
}
