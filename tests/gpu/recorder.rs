use ash::vk;
use stylecity::error::Error;
use stylecity::gpu::kernels::{self, copy, matmul_tiled, reduce_moments};
use stylecity::gpu::ops::{self, MatmulTiled};
use stylecity::gpu::{
    Attachment, Buffer, BufferDesc, Context, DrawCall, Image, ImageDesc, Pipeline, Spec,
};

use crate::common::{assert_close, gpu, gpu_profiled, random_f32, Tol};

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

/// A `// variant:` build is a kernel of its own, named after its macro, dispatched with its base
/// kernel's generated bindings and refused with any other kernel's.
#[test]
fn a_variant_takes_its_base_kernels_bindings_only() {
    let v = &kernels::CONV3X3_SHARED_WEIGHTS;
    assert_eq!(
        (v.name, v.interface, v.short_name()),
        (
            "vgg/conv3x3.shared_weights",
            "vgg/conv3x3",
            "conv3x3.shared_weights"
        )
    );
    assert_eq!(kernels::CONV3X3.interface, kernels::CONV3X3.name);
    assert!(v.capabilities.contains(&"GroupNonUniformBallot"));
    assert!(!kernels::CONV3X3
        .capabilities
        .contains(&"GroupNonUniformBallot"));
    let ctx = gpu();
    let pipe = Pipeline::compute(&ctx, &kernels::FIELD_FWD_SHARED_MLP, &[]).unwrap();
    let a = Buffer::new(&ctx, "a", BufferDesc::storage(64)).unwrap();
    let err = ctx
        .submit(|rec| {
            rec.run(
                &pipe,
                &copy::Bindings {
                    src: a.bind(),
                    dst: a.bind(),
                },
                &copy::Push { n4: 4 },
                [1, 1, 1],
            )
        })
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("field/field_fwd.shared_mlp: dispatched with the bindings of util/copy"),
        "{err}"
    );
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
        )?;
        rec.copy_buffer_to_image(&src, &image)?;
        rec.transition(
            &image,
            vk::ImageLayout::TRANSFER_DST_OPTIMAL,
            vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
        )?;
        rec.copy_image_to_buffer(&image, &dst)
    })
    .unwrap();
    assert_eq!(ctx.readback::<u32>(&dst, 0, texels.len()).unwrap(), texels);
}

#[test]
fn profiler_times_each_kernel() {
    let ctx = gpu_profiled();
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
}

/// Asserts that `result` refused `kind` `name` of context `owner` on context `user`.
fn assert_foreign<T>(
    result: stylecity::error::Result<T>,
    kind: &str,
    name: &str,
    owner: &Context,
    user: &Context,
) {
    match result {
        Err(Error::ForeignResource {
            kind: k,
            name: n,
            owner: o,
            context: c,
        }) => {
            assert_eq!((k, n.as_str(), o, c), (kind, name, owner.id(), user.id()));
        }
        Err(e) => panic!("{kind} {name}: expected a foreign-resource error, got {e}"),
        Ok(_) => panic!(
            "{kind} {name} of context #{} was accepted by #{}",
            owner.id(),
            user.id()
        ),
    }
}

/// A resource of one context is refused by every entry point of another, before any command
/// is recorded (its handles would name objects of a different `VkDevice`).
#[test]
fn resources_of_another_context_are_refused() {
    let ctx = gpu();
    let other = gpu();
    assert_ne!(ctx.id(), other.id());
    let mine = Buffer::new(&ctx, "mine", BufferDesc::storage(64)).unwrap();
    let theirs = Buffer::new(&other, "theirs", BufferDesc::storage(64)).unwrap();
    assert_foreign(
        ctx.upload(&theirs, 0, &[1u32; 4]),
        "buffer",
        "theirs",
        &other,
        &ctx,
    );
    assert_foreign(
        ctx.readback::<u32>(&theirs, 0, 4),
        "buffer",
        "theirs",
        &other,
        &ctx,
    );
    assert_foreign(
        ctx.submit(|rec| rec.fill_buffer(&theirs, 0, 64, 0)),
        "buffer",
        "theirs",
        &other,
        &ctx,
    );
    assert_foreign(
        ctx.submit(|rec| rec.copy_buffer(&mine, 0, &theirs, 0, 64)),
        "buffer",
        "theirs",
        &other,
        &ctx,
    );

    let pipe = Pipeline::compute(&ctx, &kernels::COPY, &[]).unwrap();
    let their_pipe = Pipeline::compute(&other, &kernels::COPY, &[]).unwrap();
    assert_foreign(
        ctx.submit(|rec| rec.dispatch(&pipe, &[mine.bind(), theirs.bind()], &4u32, [1, 1, 1])),
        "buffer",
        "theirs",
        &other,
        &ctx,
    );
    assert_foreign(
        ctx.submit(|rec| rec.dispatch(&their_pipe, &[mine.bind(), mine.bind()], &4u32, [1, 1, 1])),
        "pipeline",
        kernels::COPY.name,
        &other,
        &ctx,
    );

    let image = Image::new(
        &other,
        "their image",
        ImageDesc::sampled(4, 4, vk::Format::R32_UINT),
    )
    .unwrap();
    assert_foreign(
        ctx.submit(|rec| {
            rec.transition(
                &image,
                vk::ImageLayout::UNDEFINED,
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
            )
        }),
        "image",
        "their image",
        &other,
        &ctx,
    );
    assert_foreign(
        ctx.submit(|rec| rec.copy_image_to_buffer(&image, &mine)),
        "image",
        "their image",
        &other,
        &ctx,
    );
    let target = Attachment {
        image: &image,
        clear: vk::ClearValue::default(),
    };
    assert_foreign(
        ctx.submit(|rec| rec.draw(&pipe, &[target], None, &[])),
        "image",
        "their image",
        &other,
        &ctx,
    );
    let geometry = DrawCall {
        vertices: &theirs,
        indices: &theirs,
        first_index: 0,
        index_count: 3,
        push: &[],
    };
    assert_foreign(
        ctx.submit(|rec| rec.draw(&pipe, &[], None, &[geometry])),
        "buffer",
        "theirs",
        &other,
        &ctx,
    );
    let message = ctx.upload(&theirs, 0, &[0u32]).unwrap_err().to_string();
    assert!(
        message.contains(&format!("context #{}", other.id()))
            && message.contains(&format!("context #{}", ctx.id())),
        "{message}"
    );
}

/// Scratch buffers and a pipeline dropped inside the closure, right after the commands that use
/// them are recorded: the submission holds them until its fence. Were they freed at the drop,
/// the validation layer would report the destroyed objects at submit and the harness would fail.
#[test]
fn resources_dropped_while_recording_live_until_the_fence() {
    let ctx = gpu();
    let n = 4099;
    let bytes = n as u64 * 4;
    let out = Buffer::new(&ctx, "out", BufferDesc::storage(bytes)).unwrap();
    let copied = Buffer::new(&ctx, "copied", BufferDesc::storage(bytes)).unwrap();
    ctx.submit(|rec| {
        let scratch = Buffer::new(rec.context(), "scratch", BufferDesc::storage(bytes))?;
        rec.fill_buffer(&scratch, 0, bytes, 1.5f32.to_bits())?;
        rec.copy_buffer(&scratch, 0, &out, 0, bytes)?;
        drop(scratch);
        let copy = ops::Copy::new(rec.context())?;
        copy.record(rec, &out, &copied, bytes / 16 * 16)?;
        drop(copy);
        Ok(())
    })
    .unwrap();
    let got: Vec<f32> = ctx.readback(&out, 0, n).unwrap();
    assert!(got.iter().all(|&v| v == 1.5), "{:?}", &got[..8]);
    let got: Vec<f32> = ctx.readback(&copied, 0, n / 4 * 4).unwrap();
    assert!(got.iter().all(|&v| v == 1.5), "{:?}", &got[..8]);
}

/// Barriers follow byte ranges: writes to disjoint windows of one buffer (the pattern of the
/// field trainer's weight-gradient GEMMs) are left unordered, and overlapping ones still get a
/// barrier. Synchronization validation would report a missing one.
#[test]
fn disjoint_windows_of_one_buffer_need_no_barrier() {
    let ctx = gpu();
    let mm = MatmulTiled::new(&ctx, false, false).unwrap();
    let (m, n, k, parts) = (7usize, 5usize, 33usize, 3usize);
    let align = (ctx.info().min_storage_buffer_offset_alignment.max(4) / 4) as usize;
    let a_stride = (m * k).div_ceil(align) * align;
    let c_stride = (m * n).div_ceil(align) * align;
    let a = random_f32(21, parts * a_stride, -1.0, 1.0);
    let b = random_f32(22, k * n, -1.0, 1.0);
    let a_buf = ctx.buffer_from("a", &a).unwrap();
    let b_buf = ctx.buffer_from("b", &b).unwrap();
    let c_buf = Buffer::new(
        &ctx,
        "c",
        BufferDesc::storage((parts * c_stride * 4) as u64),
    )
    .unwrap();
    let last = Buffer::new(&ctx, "last", BufferDesc::storage((m * n * 4) as u64)).unwrap();
    let push = matmul_tiled::Push {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        accumulate: 1,
    };
    let counts = ctx
        .submit(|rec| {
            let mut counts = Vec::new();
            rec.fill_buffer(&c_buf, 0, c_buf.size(), 0)?;
            for p in 0..parts {
                mm.run(
                    rec,
                    &matmul_tiled::Bindings {
                        a: a_buf.bind_range((p * a_stride * 4) as u64, (m * k * 4) as u64),
                        b: b_buf.bind(),
                        c: c_buf.bind_range((p * c_stride * 4) as u64, (m * n * 4) as u64),
                    },
                    &push,
                )?;
                counts.push(rec.barriers());
            }
            rec.copy_buffer(
                &c_buf,
                ((parts - 1) * c_stride * 4) as u64,
                &last,
                0,
                last.size(),
            )?;
            counts.push(rec.barriers());
            Ok(counts)
        })
        .unwrap();
    // The fill is ordered before the first GEMM; the others write disjoint windows of C and read
    // nothing written since; the copy reads the last window.
    assert_eq!(counts, [1, 1, 1, 2]);
    let c: Vec<f32> = ctx.readback(&c_buf, 0, parts * c_stride).unwrap();
    for p in 0..parts {
        let mut want = vec![0.0; m * n];
        stylecity::cpu::matmul_tiled::matmul_tiled(
            &a[p * a_stride..][..m * k],
            &b,
            &mut want,
            &push,
            false,
            false,
        );
        let at = p * c_stride;
        assert_close(
            &format!("window {p}"),
            &c[at..at + m * n],
            &want,
            Tol::F32.summing(k),
        );
    }
    let tail: Vec<f32> = ctx.readback(&last, 0, m * n).unwrap();
    let at = (parts - 1) * c_stride;
    assert_eq!(tail, &c[at..at + m * n]);

    let counts = ctx
        .submit(|rec| {
            rec.fill_buffer(&last, 0, 64, 0)?;
            rec.fill_buffer(&last, 64, 64, 0)?;
            let disjoint = rec.barriers();
            rec.fill_buffer(&last, 32, 64, 0)?;
            Ok([disjoint, rec.barriers()])
        })
        .unwrap();
    assert_eq!(counts, [0, 1]);
}
