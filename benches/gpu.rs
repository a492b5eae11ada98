//! Engine-level GPU figures: dispatch round trip, copy bandwidth, matmul throughput.
//! `cargo bench --bench gpu` prints one `key=value` line; `STYLECITY_PROFILE=1` adds the
//! per-kernel table.

use std::time::Instant;

use stylecity::gpu::kernels::matmul_tiled;
use stylecity::gpu::ops::{Copy, MatmulTiled};
use stylecity::gpu::{Buffer, BufferDesc, Context};

fn main() -> anyhow::Result<()> {
    let ctx = Context::new()?;
    let copy = Copy::new(&ctx)?;

    // Dispatch round trip: record, submit and wait for one tiny dispatch.
    let tiny_a = ctx.buffer_from("tiny a", &[1.0f32; 4])?;
    let tiny_b = Buffer::new(&ctx, "tiny b", BufferDesc::storage(16))?;
    for _ in 0..10 {
        ctx.submit(|rec| copy.record(rec, &tiny_a, &tiny_b, 16))?;
    }
    let reps = 200;
    let t = Instant::now();
    for _ in 0..reps {
        ctx.submit(|rec| copy.record(rec, &tiny_a, &tiny_b, 16))?;
    }
    let dispatch_us = t.elapsed().as_secs_f64() * 1e6 / reps as f64;
    let check: Vec<f32> = ctx.readback(&tiny_b, 0, 4)?;
    assert_eq!(check, [1.0; 4]);

    // Copy bandwidth: bytes read plus bytes written per second, ten copies per submit.
    let bytes = 64u64 << 20;
    let src = ctx.buffer_from("copy src", &vec![0.5f32; (bytes / 4) as usize])?;
    let dst = Buffer::new(&ctx, "copy dst", BufferDesc::storage(bytes))?;
    ctx.submit(|rec| copy.record(rec, &src, &dst, bytes))?;
    let copies = 10;
    let t = Instant::now();
    ctx.submit(|rec| {
        for _ in 0..copies {
            copy.record(rec, &src, &dst, bytes)?;
        }
        Ok(())
    })?;
    let copy_gbps = (2 * bytes * copies) as f64 / t.elapsed().as_secs_f64() / 1e9;
    let last: Vec<f32> = ctx.readback(&dst, bytes - 16, 4)?;
    assert_eq!(last, [0.5; 4]);

    // Matmul throughput.
    let n = 1024u32;
    let mm = MatmulTiled::new(&ctx, false, false)?;
    let elems = (n * n) as usize;
    let a = ctx.buffer_from("mm a", &vec![0.25f32; elems])?;
    let b = ctx.buffer_from("mm b", &vec![0.5f32; elems])?;
    let c = Buffer::new(&ctx, "mm c", BufferDesc::storage(elems as u64 * 4))?;
    let bindings = matmul_tiled::Bindings {
        a: a.bind(),
        b: b.bind(),
        c: c.bind(),
    };
    let push = matmul_tiled::Push {
        m: n,
        n,
        k: n,
        accumulate: 0,
    };
    ctx.submit(|rec| mm.run(rec, &bindings, &push))?;
    let reps = 3;
    let t = Instant::now();
    for _ in 0..reps {
        ctx.submit(|rec| mm.run(rec, &bindings, &push))?;
    }
    let secs = t.elapsed().as_secs_f64() / reps as f64;
    let matmul_gflops = 2.0 * (n as f64).powi(3) / secs / 1e9;
    let corner: Vec<f32> = ctx.readback(&c, 0, 1)?;
    assert_eq!(corner[0], 0.125 * n as f32);

    println!(
        "device={} dispatch_us={dispatch_us:.1} copy_gbps={copy_gbps:.2} matmul_n={n} matmul_gflops={matmul_gflops:.2}",
        ctx.info().name.replace(' ', "_")
    );
    Ok(())
}
