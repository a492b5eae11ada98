use stylecity::cpu;
use stylecity::gpu::ops::Copy;
use stylecity::gpu::{Buffer, BufferDesc};

use crate::common::{assert_close, gpu, random_f32, Tol, AWKWARD};

#[test]
fn copy_matches_cpu() {
    let ctx = gpu();
    let kernel = Copy::new(&ctx).unwrap();
    for &n4 in AWKWARD {
        let src = random_f32(n4 as u64, n4 * 4, -10.0, 10.0);
        let a = ctx.buffer_from("src", &src).unwrap();
        let b = Buffer::new(&ctx, "dst", BufferDesc::storage(n4 as u64 * 16)).unwrap();
        ctx.submit(|rec| kernel.record(rec, &a, &b, n4 as u64 * 16))
            .unwrap();
        let got: Vec<f32> = ctx.readback(&b, 0, n4 * 4).unwrap();
        let src4: Vec<[f32; 4]> = bytemuck::cast_slice(&src).to_vec();
        let mut want = vec![[0.0f32; 4]; n4];
        cpu::copy::copy(&src4, &mut want, n4);
        assert_close(
            "copy",
            &got,
            bytemuck::cast_slice(&want),
            Tol { abs: 0.0, rel: 0.0 },
        );
    }
}

/// Scattered uploads and readbacks: many parts at awkward offsets in one call, and a part
/// longer than the 32 MiB staging chunk. What comes back is what went in, and bytes between
/// parts are untouched. Where device memory is not host-mapped (a discrete GPU) this goes
/// through the staging batches, cut across submissions; lavapipe maps every buffer, so here
/// it takes the direct path, and the packing is unit-tested on its own (`gpu::buffer`).
#[test]
fn scattered_parts_round_trip() {
    let ctx = gpu();
    let floats = (40 << 20) / 4 + 7;
    let background = random_f32(3, floats, -1.0, 1.0);
    let buffer = ctx.buffer_from("scattered", &background).unwrap();
    // (first float, floats): small parts with gaps, a long one across the chunk, the tail.
    let spans = [
        (0usize, 1usize),
        (3, 5),
        (17, 1021),
        (2000, (36 << 20) / 4),
        (floats - 9, 9),
    ];
    let values: Vec<Vec<f32>> = (spans.iter().enumerate())
        .map(|(i, &(_, n))| random_f32(10 + i as u64, n, -5.0, 5.0))
        .collect();
    let parts: Vec<(u64, &[f32])> = (spans.iter().zip(&values))
        .map(|(&(at, _), v)| (at as u64 * 4, &v[..]))
        .collect();
    ctx.upload_parts(&buffer, &parts).unwrap();
    let mut want = background.clone();
    for (&(at, n), v) in spans.iter().zip(&values) {
        want[at..at + n].copy_from_slice(v);
    }
    let whole: Vec<f32> = ctx.readback(&buffer, 0, floats).unwrap();
    assert_close("upload_parts", &whole, &want, Tol { abs: 0.0, rel: 0.0 });
    // The same spans read back in one batch, out of order.
    let mut outs: Vec<Vec<f32>> = spans.iter().map(|&(_, n)| vec![0.0; n]).collect();
    let mut order: Vec<(u64, &mut [f32])> = (spans.iter().zip(outs.iter_mut()))
        .map(|(&(at, _), o)| (at as u64 * 4, &mut o[..]))
        .collect();
    order.reverse();
    ctx.readback_parts(&buffer, &mut order).unwrap();
    for (o, v) in outs.iter().zip(&values) {
        assert_close("readback_parts", o, v, Tol { abs: 0.0, rel: 0.0 });
    }
    // A part past the end is refused before anything is copied.
    let past = [
        (floats as u64 * 4 - 4, &values[0][..]),
        (floats as u64 * 4, &values[0][..]),
    ];
    assert!(ctx.upload_parts(&buffer, &past).is_err());
    let still: Vec<f32> = ctx.readback(&buffer, (floats as u64 - 1) * 4, 1).unwrap();
    assert_eq!(still[0], want[floats - 1]);
}
