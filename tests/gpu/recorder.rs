use ash::vk;
use stylecity::gpu::kernels::{self, copy, matmul_tiled, reduce_moments};
use stylecity::gpu::ops::MatmulTiled;
use stylecity::gpu::{Buffer, BufferDesc, Image, ImageDesc, Pipeline, Spec};

use crate::common::{gpu, random_f32};

#[test]
fn dispatch_checks_bindings_push_constants_and_specs() {
    let ctx = gpu();
    let err = Pipeline::compute(&ctx, &kernels::MATMUL_TILED, &[Spec::u32("TILE", 8)])
        .err()
        .expect("unknown constant refused");
    assert!(
        err.to_string().contains("no specialization constant TILE"),
        "{err}"
    );
    let err = Pipeline::compute(&ctx, &kernels::COPY, &[Spec::u32("local_size_x", 4096)])
        .err()
        .expect("oversized workgroup refused");
    assert!(
        err.to_string().contains("outside the device limits"),
        "{err}"
    );

    let pipe = Pipeline::compute(&ctx, &kernels::COPY, &[]).unwrap();
    let a = Buffer::new(&ctx, "a", BufferDesc::storage(64)).unwrap();
    let err = ctx
        .submit(|rec| rec.dispatch(&pipe, &[a.bind()], &16u32, [1, 1, 1]))
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("1 bindings given, the kernel declares 2"),
        "{err}"
    );
    let err = ctx
        .submit(|rec| rec.dispatch(&pipe, &[a.bind(), a.bind()], &[0u32; 2], [1, 1, 1]))
        .unwrap_err();
    assert!(
        err.to_string().contains("push constants are 8 bytes"),
        "{err}"
    );
    let err = ctx
        .submit(|rec| rec.dispatch(&pipe, &[a.bind_range(4, 16), a.bind()], &1u32, [1, 1, 1]))
        .unwrap_err();
    assert!(err.to_string().contains("not a multiple of"), "{err}");
}

/// The typed entry point refuses a pipeline built from another kernel than its bindings'; the
/// matching pair runs.
#[test]
fn run_checks_the_pipeline_kernel() {
    let ctx = gpu();
    let pipe = Pipeline::compute(&ctx, &kernels::COPY, &[]).unwrap();
    let a = Buffer::new(&ctx, "a", BufferDesc::storage(64)).unwrap();
    let b = Buffer::new(&ctx, "b", BufferDesc::storage(64)).unwrap();
    let err = ctx
        .submit(|rec| {
            rec.run(
                &pipe,
                &reduce_moments::Bindings {
                    src: a.bind(),
                    dst: b.bind(),
                },
                &reduce_moments::Push {
                    n: 1,
                    src_first: 0,
                    src_row_stride: 1,
                    dst_first: 0,
                    dst_row_stride: 1,
                },
                [1, 1, 1],
            )
        })
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("dispatched with the bindings of reduce/reduce_moments"),
        "{err}"
    );
    let src: Vec<f32> = (0..16).map(|i| i as f32).collect();
    ctx.upload(&a, 0, &src).unwrap();
    ctx.submit(|rec| {
        rec.run(
            &pipe,
            &copy::Bindings {
                src: a.bind(),
                dst: b.bind(),
            },
            &copy::Push { n4: 4 },
            [1, 1, 1],
        )
    })
    .unwrap();
    assert_eq!(ctx.readback::<f32>(&b, 0, 16).unwrap(), src);
}

/// Back-to-back dependent dispatches on the same buffers: the recorder's barriers make the chain
/// correct, and synchronization validation (on in every test) would report a missing one.
#[test]
fn recorder_orders_dependent_dispatches() {
    let ctx = gpu();
    let mm = MatmulTiled::new(&ctx, false, false).unwrap();
    let n = 33;
    let x = random_f32(5, n * n, -0.5, 0.5);
    let a = ctx.buffer_from("a", &x).unwrap();
    let id: Vec<f32> = (0..n * n)
        .map(|i| (i % (n + 1) == 0) as u32 as f32)
        .collect();
    let eye = ctx.buffer_from("eye", &id).unwrap();
    let c = Buffer::new(&ctx, "c", BufferDesc::storage((n * n * 4) as u64)).unwrap();
    let n32 = n as u32;
    let push = |accumulate| matmul_tiled::Push {
        m: n32,
        n: n32,
        k: n32,
        accumulate,
    };
    ctx.submit(|rec| {
        // c = a·I; a = c·I (+a) ; c = a·I: each reads what the previous wrote.
        mm.run(
            rec,
            &matmul_tiled::Bindings {
                a: a.bind(),
                b: eye.bind(),
                c: c.bind(),
            },
            &push(0),
        )?;
        mm.run(
            rec,
            &matmul_tiled::Bindings {
                a: c.bind(),
                b: eye.bind(),
                c: a.bind(),
            },
            &push(1),
        )?;
        mm.run(
            rec,
            &matmul_tiled::Bindings {
                a: a.bind(),
                b: eye.bind(),
                c: c.bind(),
            },
            &push(0),
        )
    })
    .unwrap();
    let got: Vec<f32> = ctx.readback(&c, 0, n * n).unwrap();
    for (g, x) in got.iter().zip(&x) {
        assert_eq!(*g, 2.0 * x);
    }
}

#[test]
fn image_round_trip_through_copies() {
    let ctx = gpu();
    let (w, h) = (37u32, 5u32);
    let texels: Vec<u32> = (0..w * h).map(|i| i.wrapping_mul(2654435761)).collect();
    let src = ctx.buffer_from("texels", &texels).unwrap();
    let dst = Buffer::new(&ctx, "back", BufferDesc::storage((w * h * 4) as u64)).unwrap();
    let image = Image::new(&ctx, "img", ImageDesc::sampled(w, h, vk::Format::R32_UINT)).unwrap();
    ctx.submit(|rec| {
        rec.transition(
            &image,
            vk::ImageLayout::UNDEFINED,
            vk::ImageLayout::TRANSFER_DST_OPTIMAL,
        );
        rec.copy_buffer_to_image(&src, &image)?;
        rec.transition(
            &image,
            vk::ImageLayout::TRANSFER_DST_OPTIMAL,
            vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
        );
        rec.copy_image_to_buffer(&image, &dst)
    })
    .unwrap();
    assert_eq!(ctx.readback::<u32>(&dst, 0, texels.len()).unwrap(), texels);
}

#[test]
fn profiler_times_each_kernel() {
    let options = stylecity::gpu::ContextOptions {
        validation: true,
        profile: true,
        device: None,
    };
    let ctx = stylecity::gpu::Context::with_options(options).unwrap();
    let mm = MatmulTiled::new(&ctx, false, false).unwrap();
    let a = ctx
        .buffer_from("a", &random_f32(1, 64 * 64, -1.0, 1.0))
        .unwrap();
    let c = Buffer::new(&ctx, "c", BufferDesc::storage(64 * 64 * 4)).unwrap();
    for _ in 0..3 {
        ctx.submit(|rec| {
            let bindings = matmul_tiled::Bindings {
                a: a.bind(),
                b: a.bind(),
                c: c.bind(),
            };
            let push = matmul_tiled::Push {
                m: 64,
                n: 64,
                k: 64,
                accumulate: 0,
            };
            mm.run(rec, &bindings, &push)?;
            rec.fill_buffer(&c, 0, 64, 0)
        })
        .unwrap();
    }
    let stats = ctx.profiler().stats();
    let mm_stat = stats
        .iter()
        .find(|(n, _)| *n == "matmul_tiled")
        .expect("timed")
        .1;
    assert_eq!(mm_stat.calls, 3);
    assert!(mm_stat.total_ns > 0.0 && mm_stat.min_ns <= mm_stat.max_ns);
    assert_eq!(
        stats
            .iter()
            .find(|(n, _)| *n == "fill_buffer")
            .unwrap()
            .1
            .calls,
        3
    );
    let table = ctx.profiler().table("test");
    assert!(
        table.contains("matmul_tiled") && table.contains("mean us"),
        "{table}"
    );
    assert_eq!(
        ctx.validation_errors(),
        0,
        "{:?}",
        ctx.validation_messages()
    );
}
