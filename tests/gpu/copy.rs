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
