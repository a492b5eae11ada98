use stylecity::bake::bake_image;
use stylecity::bake::source::{BakeSource, Detail};
use stylecity::cpu::{adam::adam, field_fwd::field_fwd, field_train};
use stylecity::field::distill::psnr_db;
use stylecity::field::{
    distill, psnr, AdamConfig, AdamKernel, Batch, DistillConfig, DistillSource, Evaluator, Field,
    FieldConfig, ImageTexels, OptimizerState, Paging, RegionGrid, Trainer,
};
use stylecity::render::sampler::Texels;
use stylecity::scene::Wrap;

use crate::common::{assert_close, check_gradient, gpu, random_f32, Tol, AWKWARD};

/// Small enough for CPU references, with dense and hashed levels and two regions whose grids
/// differ in finest resolution and table size.
fn small(mlp_per_region: bool) -> FieldConfig {
    FieldConfig {
        levels: 4,
        features: 2,
        log2_table: 8,
        base_resolution: 4,
        finest_resolution: 40,
        width: 16,
        hidden_layers: 2,
        regions: 2,
        mlp_per_region,
        region_grids: vec![
            RegionGrid {
                finest: [40, 40],
                log2_table: 8,
            },
            // A non-square texture's grid: its axes' resolutions differ at every level.
            RegionGrid {
                finest: [23, 9],
                log2_table: 6,
            },
        ],
    }
}

/// The kernel-matching configurations: `small` with a shared and with per-region MLPs, one
/// whose encoding (3 levels × 1 feature) is not a whole number of the MLP's four-term steps, and
/// a wide one whose rows (16 and 9 vec4s) take the shared fetch a second round, the last one
/// partial. The shared MLPs with encodings a multiple of four wide run the SHARED_MLP variants
/// on lavapipe, the others the plain builds (`field_train_matches_cpu` checks which).
fn kernel_configs() -> Vec<FieldConfig> {
    vec![
        small(false),
        small(true),
        FieldConfig {
            levels: 3,
            features: 1,
            ..small(false)
        },
        FieldConfig {
            width: 64,
            levels: 18,
            ..small(false)
        },
    ]
}

/// A field whose grid features are large enough to matter (trained fields are, init ones not).
fn field(config: FieldConfig, seed: u64) -> Field {
    let mut f = Field::init(config, seed).unwrap();
    let grid = f.config.layout().mlp_offset as usize;
    let big = random_f32(seed + 100, grid, -0.5, 0.5);
    f.params[..grid].copy_from_slice(&big);
    f
}

struct Samples {
    uv: Vec<[f32; 2]>,
    region: Vec<u32>,
    target: Vec<[f32; 3]>,
    ranges: Vec<(u32, u32, u32)>,
}

/// `n` samples, region 0 first then region 1 (the split a multiple of 4), uv including the edges.
fn samples(n: usize, seed: u64) -> Samples {
    let raw = random_f32(seed, n * 5, 0.0, 1.0);
    let split = (n / 2) / 4 * 4;
    let mut uv: Vec<[f32; 2]> = raw.chunks(5).map(|c| [c[0], c[1]]).collect();
    if n > 3 {
        uv[0] = [0.0, 0.0];
        uv[1] = [1.0, 1.0];
        uv[2] = [1.0, 0.0];
    }
    Samples {
        target: raw.chunks(5).map(|c| [c[2], c[3], c[4]]).collect(),
        region: (0..n).map(|i| (i >= split) as u32).collect(),
        uv,
        ranges: vec![(0, 0, split as u32), (1, split as u32, (n - split) as u32)],
    }
}

fn batch(s: &Samples) -> Batch<'_> {
    Batch {
        uv: &s.uv,
        region: &s.region,
        target: &s.target,
        ranges: &s.ranges,
    }
}

#[test]
fn field_fwd_matches_cpu() {
    let ctx = gpu();
    for config in kernel_configs() {
        let (per_region, levels) = (config.mlp_per_region, config.levels);
        let f = field(config, 1);
        let layout = f.config.layout();
        let mut eval = Evaluator::new(&ctx, &f, 1000).unwrap();
        for &n in AWKWARD {
            let s = samples(n, n as u64);
            let got = eval.eval(&s.uv, &s.region).unwrap();
            let want = field_fwd(&f.config, &layout, &f.params, &s.uv, &s.region);
            assert_close(
                &format!("field_fwd n={n} per_region={per_region} levels={levels}"),
                bytemuck::cast_slice(&got),
                bytemuck::cast_slice(&want),
                Tol::F32.summing(64),
            );
        }
    }
}

#[test]
fn field_train_matches_cpu() {
    let ctx = gpu();
    for config in kernel_configs() {
        let (per_region, levels) = (config.mlp_per_region, config.levels);
        let f = field(config, 2);
        let layout = f.config.layout();
        let mut trainer = Trainer::new(&ctx, &f, 260, AdamConfig::default()).unwrap();
        let shared =
            ctx.prefers_shared_loads() && !per_region && f.config.input_dim().is_multiple_of(4);
        assert_eq!(
            trainer.train_kernel(),
            if shared {
                "field/field_train.shared_mlp"
            } else {
                "field/field_train"
            }
        );
        for n in [4usize, 28, 260] {
            let s = samples(n, 10 + n as u64);
            let got = trainer.gradients(&batch(&s)).unwrap();
            let want = field_train::field_train(
                &f.config, &layout, &f.params, &s.uv, &s.region, &s.target,
            );
            let scale = want.iter().fold(0f32, |m, g| m.max(g.abs())) as f64;
            assert_close(
                &format!("field_train n={n} per_region={per_region} levels={levels}"),
                &got,
                &want,
                Tol {
                    abs: 1e-5 * scale,
                    rel: 1e-3,
                },
            );
        }
    }
}

/// Per-region MLPs run the plain field_train, one shared MLP its SHARED_MLP variant (on
/// lavapipe): both against finite differences.
#[test]
fn field_train_backward_matches_finite_differences() {
    let ctx = gpu();
    for mlp_per_region in [true, false] {
        let config = FieldConfig {
            levels: 2,
            log2_table: 6,
            base_resolution: 3,
            finest_resolution: 9,
            width: 16,
            hidden_layers: 2,
            regions: 2,
            mlp_per_region,
            ..FieldConfig::default()
        };
        let f = field(config, 3);
        let layout = f.config.layout();
        let s = samples(8, 33);
        let mut trainer = Trainer::new(&ctx, &f, 8, AdamConfig::default()).unwrap();
        let grads = trainer.gradients(&batch(&s)).unwrap();
        assert!(grads.iter().any(|&g| g != 0.0));
        let loss =
            |p: &[f32]| field_train::loss(&f.config, &layout, p, &s.uv, &s.region, &s.target);
        check_gradient(
            &format!("dL/dparams mlp_per_region={mlp_per_region}"),
            loss,
            &f.params,
            &grads,
            2e-3,
            Tol {
                abs: 3e-5,
                rel: 3e-2,
            },
        );
    }
}

/// Deferred back-propagation: colour gradients pulled back through the field match the CPU
/// reference, and finite differences of Σ g·y.
#[test]
fn field_output_grad_matches_cpu_and_finite_differences() {
    let ctx = gpu();
    let f = field(small(false), 4);
    let layout = f.config.layout();
    let mut trainer = Trainer::new(&ctx, &f, 260, AdamConfig::default()).unwrap();
    for n in [4usize, 260] {
        let mut s = samples(n, 40 + n as u64);
        // Gradients of either sign, as an image-space loss gives.
        for g in &mut s.target {
            *g = g.map(|v| 2.0 * v - 1.0);
        }
        let got = trainer.output_grad_gradients(&batch(&s)).unwrap();
        let want = field_train::field_train_output_grad(
            &f.config, &layout, &f.params, &s.uv, &s.region, &s.target,
        );
        let scale = want.iter().fold(0f32, |m, g| m.max(g.abs())) as f64;
        assert!(scale > 0.0);
        assert_close(
            &format!("field_train OUTPUT_GRAD n={n}"),
            &got,
            &want,
            Tol {
                abs: 1e-5 * scale,
                rel: 1e-3,
            },
        );
        if n == 4 {
            let loss = |p: &[f32]| {
                field_train::linear_loss(&f.config, &layout, p, &s.uv, &s.region, &s.target)
            };
            check_gradient(
                "d(g.y)/dparams",
                loss,
                &f.params,
                &got,
                2e-3,
                Tol {
                    abs: 3e-5,
                    rel: 3e-2,
                },
            );
        }
    }
    // The trainer's own forward sees its current parameters, as the evaluator of a copy does.
    let s = samples(37, 5);
    let got = trainer.forward(&s.uv, &s.region).unwrap();
    let want = field_fwd(&f.config, &layout, &f.params, &s.uv, &s.region);
    assert_close(
        "trainer forward",
        got.as_flattened(),
        want.as_flattened(),
        Tol::F32.summing(64),
    );
    assert!(trainer.forward(&s.uv, &[7; 37]).is_err());
}

/// The `adam` kernel against `cpu::adam` on awkward sizes and one past a full grid of
/// workgroups (the kernel strides over the rest), on windows that start inside their buffers
/// and end past the parameters, with a third of the gradients zero and a weight decay: every
/// buffer, the untouched entries and the cleared gradients included; step 0 is refused.
#[test]
fn adam_kernel_matches_cpu() {
    let ctx = gpu();
    let kernel = AdamKernel::new(&ctx).unwrap();
    let cfg = AdamConfig {
        weight_decay: 1e-3,
        ..AdamConfig::default()
    };
    // 64 floats ahead of each window: 256 bytes, any device's storage-offset alignment.
    let skip = 64usize;
    for n in AWKWARD.iter().copied().chain([1024 * 256 * 2 + 3]) {
        let seed = n as u64 * 4;
        let mut params = random_f32(seed, n, -1.0, 1.0);
        let mut grads = random_f32(seed + 1, n, -0.1, 0.1);
        grads.iter_mut().skip(1).step_by(3).for_each(|g| *g = 0.0);
        let mut m = random_f32(seed + 2, n, -0.01, 0.01);
        let mut v = random_f32(seed + 3, n, 0.0, 1e-3);
        // 5 floats after too, which the windows cover but the kernel must leave alone.
        let upload = |name: &str, x: &[f32]| {
            let padded = [vec![7.0; skip], x.to_vec(), vec![7.0; 5]].concat();
            ctx.buffer_from(name, &padded).unwrap()
        };
        let bufs = [
            upload("params", &params),
            upload("grads", &grads),
            upload("m", &m),
            upload("v", &v),
        ];
        let (at, bytes) = (skip as u64 * 4, (n as u64 + 5) * 4);
        let bindings = stylecity::gpu::kernels::adam::Bindings {
            params: bufs[0].bind_range(at, bytes),
            grads: bufs[1].bind_range(at, bytes),
            m: bufs[2].bind_range(at, bytes),
            v: bufs[3].bind_range(at, bytes),
        };
        ctx.submit(|rec| kernel.record(rec, &cfg, &bindings, n as u32, 3))
            .unwrap();
        adam(
            &mut params,
            &mut grads,
            &mut m,
            &mut v,
            &cfg.push(n as u32, 3),
        );
        for (b, want) in bufs.iter().zip([&params, &grads, &m, &v]) {
            let got: Vec<f32> = ctx.readback(b, 0, skip + n + 5).unwrap();
            let outside = got[..skip].iter().chain(&got[skip + n..]);
            assert!(
                outside.into_iter().all(|&x| x == 7.0),
                "outside the parameters"
            );
            let got = &got[..skip + n];
            let name = format!("{} n={n}", b.name());
            assert_close(&name, &got[skip..], want, Tol::F32);
        }
    }
    // A window shorter than the parameters asked for is refused.
    let small = ctx.buffer_from("small", &[0.0f32; 4]).unwrap();
    let b = stylecity::gpu::kernels::adam::Bindings {
        params: small.bind(),
        grads: small.bind(),
        m: small.bind(),
        v: small.bind(),
    };
    let err = ctx
        .submit(|rec| kernel.record(rec, &cfg, &b, 5, 1))
        .unwrap_err();
    assert!(err.to_string().contains("fewer"), "{err}");
    let err = ctx
        .submit(|rec| kernel.record(rec, &cfg, &b, 4, 0))
        .unwrap_err();
    assert!(err.to_string().contains("from 1"), "{err}");
}

/// A whole step (gradients, GEMMs, Adam with zero-gradient skipping) equals the CPU's.
#[test]
fn field_step_matches_cpu() {
    let ctx = gpu();
    let f = field(small(false), 4);
    let layout = f.config.layout();
    let s = samples(64, 44);
    let cfg = AdamConfig::default();
    let mut trainer = Trainer::new(&ctx, &f, 64, cfg).unwrap();
    trainer.step(&batch(&s)).unwrap();
    let got = trainer.download().unwrap();

    let mut grads =
        field_train::field_train(&f.config, &layout, &f.params, &s.uv, &s.region, &s.target);
    let n = f.params.len();
    let (mut params, mut m, mut v) = (f.params.clone(), vec![0.0; n], vec![0.0; n]);
    let untouched = grads.iter().filter(|&&g| g == 0.0).count();
    adam(
        &mut params,
        &mut grads,
        &mut m,
        &mut v,
        &cfg.push(n as u32, 1),
    );
    assert!(
        untouched > 0 && untouched < n,
        "the batch touches some but not all cells"
    );
    assert_close(
        "params after one step",
        &got.params,
        &params,
        Tol {
            abs: 2e-5,
            rel: 1e-4,
        },
    );
    assert_eq!(got.optimizer.unwrap().step, 1);
}

#[test]
fn field_distillation_loss_falls() {
    let ctx = gpu();
    let config = FieldConfig {
        levels: 6,
        log2_table: 10,
        base_resolution: 4,
        finest_resolution: 32,
        width: 16,
        hidden_layers: 1,
        ..FieldConfig::default()
    };
    let f = Field::init(config, 5).unwrap();
    let mut trainer = Trainer::new(&ctx, &f, 512, AdamConfig::default()).unwrap();
    // A smooth colour ramp with a hard edge: what a texture has.
    let colour = |u: f32, v: f32| [u, v, if u + v > 1.0 { 0.9 } else { 0.1 }];
    let mut first = None;
    let mut last = 0.0;
    for step in 0..60u64 {
        let uv: Vec<[f32; 2]> = random_f32(step, 1024, 0.0, 1.0)
            .chunks(2)
            .map(|c| [c[0], c[1]])
            .collect();
        let target: Vec<[f32; 3]> = uv.iter().map(|p| colour(p[0], p[1])).collect();
        let region = vec![0; uv.len()];
        trainer
            .step(&Batch {
                uv: &uv,
                region: &region,
                target: &target,
                ranges: &[],
            })
            .unwrap();
        last = trainer.last_loss(uv.len()).unwrap();
        first.get_or_insert(last);
    }
    let first = first.unwrap();
    assert!(
        last.is_finite() && last < first / 5.0,
        "loss {first} -> {last}"
    );
}

/// The library's distillation loop stops at its PSNR target, reports every step, and its PSNR
/// agrees with one computed here from the evaluator.
#[test]
fn distill_stops_at_its_psnr_target() {
    let ctx = gpu();
    let config = FieldConfig {
        levels: 6,
        log2_table: 10,
        base_resolution: 4,
        finest_resolution: 16,
        width: 16,
        hidden_layers: 1,
        ..FieldConfig::default()
    };
    let f = Field::init(config, 3).unwrap();
    let (w, h) = (16, 8);
    let rgb = (0..w * h)
        .map(|i| {
            let (u, v) = ((i % w) as f32 / w as f32, (i / w) as f32 / h as f32);
            [u, v, 0.5 * (u + v)]
        })
        .collect();
    // A smooth ramp, sampled as `field fit` samples an image.
    let mut source = ImageTexels {
        texels: Texels {
            width: w,
            height: h,
            rgb,
        },
        wrap: [Wrap::ClampToEdge; 2],
    };
    let mut trainer = Trainer::new(&ctx, &f, 256, AdamConfig::default()).unwrap();
    let cfg = DistillConfig {
        steps: 300,
        psnr_target: Some(22.0),
        check_every: 10,
        check_texels: 1 << 10,
        seed: 1,
    };
    let mut seen = Vec::new();
    let done = distill(&mut trainer, &mut source, &cfg, 0, &mut |_, s| {
        seen.push(s);
        Ok(())
    })
    .unwrap();
    assert!(done < cfg.steps, "no early stop in {done} steps");
    assert_eq!(seen.len() as u32, done);
    assert!(seen.iter().enumerate().all(|(i, s)| s.step == i as u32 + 1));
    let last = seen
        .last()
        .unwrap()
        .psnr_db
        .expect("measured where it stopped");
    assert!(last >= 22.0, "{last}");
    assert!(seen.iter().filter(|s| s.psnr_db.is_some()).count() as u32 == done / 10);

    let p = psnr(&mut trainer, &mut source, 1 << 10, 0).unwrap();
    assert_eq!(p.texels, (w * h) as usize);
    let centres: Vec<[f32; 2]> = (0..w * h)
        .map(|k| source.texel(k as u64).centre())
        .collect();
    let field = trainer.download().unwrap();
    let got = Evaluator::new(&ctx, &field, 128)
        .unwrap()
        .eval(&centres, &vec![0; centres.len()])
        .unwrap();
    let se: f64 = got
        .iter()
        .zip(&source.texels.rgb)
        .flat_map(|(g, want)| (0..3).map(move |c| (g[c] as f64 - want[c] as f64).powi(2)))
        .sum();
    let want = psnr_db(se / (3 * got.len()) as f64);
    assert!((p.db - want).abs() < 1e-3, "{} vs {want}", p.db);
}

/// Six regions of one grid, and a binding limit that holds the MLPs and three of the grids.
fn paged_setup(mlp_per_region: bool, seed: u64) -> (Field, Paging) {
    let config = FieldConfig {
        regions: 6,
        region_grids: Vec::new(),
        ..small(mlp_per_region)
    };
    let f = field(config, seed);
    let layout = f.config.layout();
    let grid = f.config.grid_floats(f.config.region_grid(0));
    let mlps = if mlp_per_region { 6 } else { 1 } * layout.mlp_size as u64;
    let max_binding = (3 * grid + mlps + 128) * 4;
    assert!(
        layout.total as u64 * 4 > max_binding,
        "the field must not fit"
    );
    let paging = Paging {
        max_binding: Some(max_binding),
        ..Paging::default()
    };
    (f, paging)
}

/// `samples` moved onto regions `a` (first half) and `b`.
fn samples_on(n: usize, seed: u64, a: u32, b: u32) -> Samples {
    let mut s = samples(n, seed);
    for r in &mut s.region {
        *r = if *r == 0 { a } else { b };
    }
    s.ranges[0].0 = a;
    s.ranges[1].0 = b;
    s
}

/// A field larger than its binding limit trains through evictions and reloads (of regions
/// evaluated first, without their moments, and trained after) and ends where an unpaged
/// trainer does on the same batches, with shared and with per-region MLPs.
#[test]
fn paged_field_trains_like_an_unpaged_one() {
    let ctx = gpu();
    for mlp_per_region in [false, true] {
        let (f, paging) = paged_setup(mlp_per_region, 21);
        // In a file, as stylize keeps it, so that written-back pages leave the process.
        let dir = tempfile::tempdir().unwrap();
        let paging = Paging {
            store: Some(dir.path().join("field.pages")),
            ..paging
        };
        let cfg = AdamConfig::default();
        let mut paged = Trainer::paged(&ctx, &f, 64, cfg, &paging).unwrap();
        let mut whole = Trainer::new(&ctx, &f, 64, cfg).unwrap();
        assert!(!paged.holds_all() && whole.holds_all());
        // Two regions a batch, in an order that makes every region leave and come back.
        for (step, (a, b)) in [(0, 1), (2, 3), (4, 5), (1, 0), (3, 5), (2, 4), (0, 5)]
            .into_iter()
            .enumerate()
        {
            let s = samples_on(64, 60 + step as u64, a, b);
            paged.step(&batch(&s)).unwrap();
            whole.step(&batch(&s)).unwrap();
            // An evaluation between steps brings other regions in without their moments and
            // pushes trained ones out; later steps train some of those.
            let e = samples_on(64, 80 + step as u64, (a + 2) % 6, (b + 3) % 6);
            paged.forward(&e.uv, &e.region).unwrap();
        }
        // A checkpoint written straight from the store (no download) holds the same field.
        let checkpoint = dir.path().join("checkpoint.field");
        paged.save(&checkpoint).unwrap();
        let params_path = dir.path().join("params.field");
        paged.save_params(&params_path).unwrap();
        let params_only = stylecity::field::load(&params_path).unwrap();
        assert!(params_only.optimizer.is_none());
        let s = samples_on(64, 99, 3, 1);
        let tol = Tol {
            abs: 1e-6,
            rel: 1e-5,
        };
        let got = paged.forward(&s.uv, &s.region).unwrap();
        let want = whole.forward(&s.uv, &s.region).unwrap();
        assert_close(
            "paged forward",
            got.as_flattened(),
            want.as_flattened(),
            tol,
        );
        let (got, want) = (paged.download().unwrap(), whole.download().unwrap());
        assert_eq!(stylecity::field::load(&checkpoint).unwrap(), got);
        assert_eq!(params_only.params, got.params);
        assert_close("paged params", &got.params, &want.params, tol);
        let (go, wo) = (got.optimizer.unwrap(), want.optimizer.unwrap());
        assert_eq!(go.step, 7);
        assert_close("paged m", &go.m, &wo.m, tol);
        assert_close("paged v", &go.v, &wo.v, tol);
        assert_ne!(got.params, f.params, "the steps changed the field");
        // Baking takes the trainer's store as it is (no host copy of the field): it evaluates
        // and saves what the trainer trained.
        let mut eval = paged.into_evaluator(16, &paging).unwrap();
        let baked = eval.eval(&s.uv, &s.region).unwrap();
        let want = whole.forward(&s.uv, &s.region).unwrap();
        assert_close("evaluator", baked.as_flattened(), want.as_flattened(), tol);
        let saved = dir.path().join("baked.field");
        eval.save(&saved).unwrap();
        assert_eq!(stylecity::field::load(&saved).unwrap(), params_only);
    }
}

/// A new field made straight into a trainer's paged store is the one `Field::init` makes, with
/// zero moments.
#[test]
fn a_field_initialised_in_its_store_is_field_init() {
    let ctx = gpu();
    for mlp_per_region in [false, true] {
        let (f, paging) = paged_setup(mlp_per_region, 5);
        let dir = tempfile::tempdir().unwrap();
        let paging = Paging {
            store: Some(dir.path().join("field.pages")),
            ..paging
        };
        let cfg = AdamConfig::default();
        let mut t = Trainer::init(&ctx, f.config.clone(), 77, 64, cfg, &paging).unwrap();
        assert!(!t.holds_all());
        let got = t.download().unwrap();
        assert_eq!(
            got.params,
            Field::init(f.config.clone(), 77).unwrap().params
        );
        let o = got.optimizer.unwrap();
        assert!(o.step == 0 && o.m.iter().chain(&o.v).all(|&x| x == 0.0));
    }
}

/// A view-sized batch over more regions than the GPU holds at once is taken in parts as one
/// step, and lands where an unpaged step does; its forward pass agrees too.
#[test]
fn paged_view_step_takes_its_regions_in_parts() {
    let ctx = gpu();
    let (f, paging) = paged_setup(false, 24);
    let cfg = AdamConfig::default();
    let mut paged = Trainer::paged(&ctx, &f, 64, cfg, &paging).unwrap();
    let mut whole = Trainer::new(&ctx, &f, 64, cfg).unwrap();
    let mut eval = Evaluator::paged(&ctx, &f, 64, &paging).unwrap();
    // 62 samples (not a multiple of 4) over all six regions, in no order.
    let mut s = samples(62, 80);
    s.region = (0..62).map(|i| (i * 5 % 6) as u32).collect();
    let tol = Tol {
        abs: 1e-6,
        rel: 1e-5,
    };
    let want = whole.forward(&s.uv, &s.region).unwrap();
    let got = paged.forward(&s.uv, &s.region).unwrap();
    assert_close(
        "paged forward",
        got.as_flattened(),
        want.as_flattened(),
        tol,
    );
    let got = eval.eval(&s.uv, &s.region).unwrap();
    assert_close("paged eval", got.as_flattened(), want.as_flattened(), tol);
    let mut four = samples(64, 81);
    four.region = (0..64).map(|i| (i * 5 % 6) as u32).collect();
    let b = Batch {
        uv: &four.uv,
        region: &four.region,
        target: &four.target,
        ranges: &[],
    };
    for _ in 0..2 {
        paged.step_output_grad(&b).unwrap();
        whole.step_output_grad(&b).unwrap();
    }
    let (got, want) = (paged.download().unwrap(), whole.download().unwrap());
    assert_eq!(got.optimizer.as_ref().unwrap().step, 2);
    assert_close("paged view params", &got.params, &want.params, tol);
    let (go, wo) = (got.optimizer.unwrap(), want.optimizer.unwrap());
    assert_close("paged view m", &go.m, &wo.m, tol);
    assert_close("paged view v", &go.v, &wo.v, tol);
    assert_ne!(got.params, f.params, "the steps changed the field");
}

/// Regions evicted and reloaded come back bit for bit, parameters and moments, and a paged
/// evaluator reads exactly what an unpaged one does.
#[test]
fn paged_field_round_trips_through_eviction() {
    let ctx = gpu();
    let (mut f, paging) = paged_setup(true, 22);
    let n = f.params.len();
    f.optimizer = Some(OptimizerState {
        step: 3,
        m: random_f32(5, n, -1.0, 1.0),
        v: random_f32(6, n, 0.0, 1.0),
    });
    // The trainer's store is a file whose pages leave memory between copies; the evaluator's
    // is anonymous.
    let dir = tempfile::tempdir().unwrap();
    let filed = Paging {
        store: Some(dir.path().join("field.pages")),
        ..paging.clone()
    };
    let mut trainer = Trainer::paged(&ctx, &f, 64, AdamConfig::default(), &filed).unwrap();
    let mut eval = Evaluator::paged(&ctx, &f, 64, &paging).unwrap();
    let mut whole = Evaluator::new(&ctx, &f, 64).unwrap();
    let s: Vec<Samples> = (0..6)
        .map(|r| samples_on(64, 70 + r, r as u32, r as u32))
        .collect();
    let first: Vec<_> = s
        .iter()
        .map(|s| trainer.forward(&s.uv, &s.region).unwrap())
        .collect();
    for (s, want) in s.iter().zip(&first).rev() {
        assert_eq!(&trainer.forward(&s.uv, &s.region).unwrap(), want);
        assert_eq!(&eval.eval(&s.uv, &s.region).unwrap(), want);
        assert_eq!(&whole.eval(&s.uv, &s.region).unwrap(), want);
    }
    assert_eq!(trainer.download().unwrap(), f);
}

/// Six 8×8 regions of one flat colour each, numbered region after region.
struct Flat;

impl Flat {
    fn colour(region: u32) -> [f32; 3] {
        [region as f32 / 5.0, 1.0 - region as f32 / 5.0, 0.5]
    }
}

impl DistillSource for Flat {
    fn texel_count(&self) -> u64 {
        6 * 64
    }
    fn texel(&self, k: u64) -> stylecity::field::Texel {
        let mut t = stylecity::field::Texel::row_major(k % 64, 8, 8);
        t.region = (k / 64) as u32;
        t
    }
    fn targets(
        &mut self,
        _: &[[f32; 2]],
        region: &[u32],
        out: &mut [[f32; 3]],
    ) -> Result<(), stylecity::error::Error> {
        for (o, &r) in out.iter_mut().zip(region) {
            *o = Flat::colour(r);
        }
        Ok(())
    }
    fn stored(&mut self, ks: &[u64]) -> Result<Vec<[f32; 3]>, stylecity::error::Error> {
        Ok(ks.iter().map(|&k| Flat::colour((k / 64) as u32)).collect())
    }
}

/// A field that does not fit is distilled one group of regions a step: every batch stays
/// within the arena, and every region still learns.
#[test]
fn paged_distillation_takes_one_group_a_step() {
    let ctx = gpu();
    let (f, paging) = paged_setup(false, 23);
    let adam = AdamConfig {
        lr: 3e-2,
        ..AdamConfig::default()
    };
    let mut trainer = Trainer::paged(&ctx, &f, 64, adam, &paging).unwrap();
    let groups = trainer.region_groups();
    assert!(
        groups.len() > 1 && groups.iter().all(|g| g.len() <= 3),
        "{groups:?}"
    );
    let before = psnr(&mut trainer, &mut Flat, 1 << 10, 0).unwrap().db;
    let cfg = DistillConfig {
        steps: 120,
        psnr_target: None,
        check_every: 10,
        check_texels: 1 << 10,
        seed: 2,
    };
    let done = distill(&mut trainer, &mut Flat, &cfg, 0, &mut |_, _| Ok(())).unwrap();
    assert_eq!(done, 120);
    let after = psnr(&mut trainer, &mut Flat, 1 << 10, 0).unwrap().db;
    assert!(after > before + 6.0, "PSNR {before} -> {after}");
    // Every region moved towards its colour.
    for r in 0..6u32 {
        let got = trainer.forward(&[[0.5, 0.5]; 4], &[r; 4]).unwrap()[0];
        let want = Flat::colour(r);
        let err: f32 = (0..3).map(|c| (got[c] - want[c]).abs()).sum();
        assert!(err < 0.6, "region {r}: {got:?} against {want:?}");
    }
}

#[test]
fn trainer_refuses_bad_batches() {
    let ctx = gpu();
    let f = field(small(true), 6);
    let mut trainer = Trainer::new(&ctx, &f, 16, AdamConfig::default()).unwrap();
    let mut s = samples(8, 1);
    s.target[3][1] = f32::NAN;
    let err = trainer.gradients(&batch(&s)).unwrap_err().to_string();
    assert!(err.contains("NaN"), "{err}");
    let mut s = samples(8, 1);
    s.ranges = vec![(0, 0, 8)];
    let err = trainer.gradients(&batch(&s)).unwrap_err().to_string();
    assert!(err.contains("belong to other regions"), "{err}");
    let s = samples(12, 1);
    let err = Trainer::new(&ctx, &f, 6, AdamConfig::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("multiple of 4"), "{err}");
    assert!(trainer.gradients(&batch(&s)).is_ok());
}

#[test]
fn field_bake_png_and_exr_match_the_evaluator() {
    let ctx = gpu();
    let f = field(small(false), 7);
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (37u32, 23u32);
    let centres: Vec<[f32; 2]> = (0..h)
        .flat_map(|y| {
            (0..w).map(move |x| [(x as f32 + 0.5) / w as f32, (y as f32 + 0.5) / h as f32])
        })
        .collect();
    let want = Evaluator::new(&ctx, &f, 4096)
        .unwrap()
        .eval(&centres, &vec![1; centres.len()])
        .unwrap();
    let want: Vec<f32> = want.iter().flatten().copied().collect();

    let png = dir.path().join("out.png");
    bake_image(&ctx, &f, 1, w, h, &png, &|_| {}).unwrap();
    let img = image::open(&png).unwrap().to_rgb32f();
    assert_eq!((img.width(), img.height()), (w, h));
    let got: Vec<f32> = img.pixels().flat_map(|p| p.0).collect();
    assert_close(
        "png bake",
        &got,
        &want,
        Tol {
            abs: 0.5 / 255.0 + 1e-6,
            rel: 0.0,
        },
    );

    let exr_path = dir.path().join("out.exr");
    bake_image(&ctx, &f, 1, w, h, &exr_path, &|_| {}).unwrap();
    let img = exr::prelude::read_first_rgba_layer_from_file(
        &exr_path,
        |res, _| vec![[0f32; 3]; res.width() * res.height()],
        move |px: &mut Vec<[f32; 3]>, pos, (r, g, b, _a): (f32, f32, f32, f32)| {
            px[pos.y() * w as usize + pos.x()] = [r, g, b];
        },
    )
    .unwrap();
    let got: Vec<f32> = img
        .layer_data
        .channel_data
        .pixels
        .iter()
        .flatten()
        .copied()
        .collect();
    assert_close(
        "exr bake",
        &got,
        &want,
        Tol {
            abs: 1e-3,
            rel: 1e-3,
        },
    );

    let store = dir.path().join("out.atlas");
    bake_image(&ctx, &f, 1, w, h, &store, &|_| {}).unwrap();
    let atlas = stylecity::atlas::Atlas::open(&store).unwrap();
    let got: Vec<f32> = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .flat_map(|(x, y)| {
            let v = atlas.format().decode(atlas.texel(0, x, y).unwrap());
            [v[0], v[1], v[2]]
        })
        .collect();
    assert_close(
        "atlas bake",
        &got,
        &want,
        Tol {
            abs: 0.5 / 255.0 + 1e-6,
            rel: 0.0,
        },
    );

    let err = bake_image(&ctx, &f, 0, 0, 5, &png, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("each side"), "{err}");
    let err = bake_image(&ctx, &f, 0, 5, 5, &dir.path().join("x.bmp"), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains(".png, .exr or .atlas"), "{err}");
    let err = bake_image(&ctx, &f, 2, 5, 5, &png, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("2 regions"), "{err}");
}

/// The texels inside `mask` (a `w`×`h` chart mask) and the UVs of their centres.
fn chart_texels(mask: &[bool], w: u32, h: u32) -> (Vec<usize>, Vec<[f32; 2]>) {
    let inside: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
    let uv = (inside.iter())
        .map(|&i| {
            let (x, y) = (i as u32 % w, i as u32 / w);
            [(x as f32 + 0.5) / w as f32, (y as f32 + 0.5) / h as f32]
        })
        .collect();
    (inside, uv)
}

/// Chart baking evaluates the field exactly where a chart is, and fills the rest from it.
#[test]
fn bake_charts_matches_the_evaluator_inside_charts() {
    use stylecity::bake::charts::{bake_charts, chart_mask};
    let ctx = gpu();
    let f = field(small(false), 9);
    let layout = f.config.layout();
    let (w, h) = (13u32, 7u32);
    let tri = [[0.05, 0.1], [0.6, 0.2], [0.3, 0.9]];
    let mask = chart_mask(&[tri], w, h);
    let mut eval = BakeSource::new(Evaluator::new(&ctx, &f, 1 << 18).unwrap(), None);
    let rgb = bake_charts(&mut eval, 1, [w, h], &mask, 3, None).unwrap();
    let (inside, uv) = chart_texels(&mask, w, h);
    assert!(inside.len() > 10);
    let want = field_fwd(&f.config, &layout, &f.params, &uv, &vec![1; uv.len()]);
    let got: Vec<[f32; 3]> = inside.iter().map(|&i| rgb[i]).collect();
    assert_close(
        "bake_charts",
        got.as_flattened(),
        want.as_flattened(),
        Tol::F32.summing(64),
    );
    // Every texel has a finite colour in [0,1], gutters included.
    assert!(rgb.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
    assert!(bake_charts(&mut eval, 2, [w, h], &mask, 3, None).is_err());
    assert!(bake_charts(&mut eval, 1, [w, h + 1], &mask, 3, None).is_err());
}

/// A bake with the original's detail writes styled + weight·(original − distilled) at every
/// chart texel, and the original itself where the style changed nothing.
#[test]
fn detail_bake_adds_what_distillation_missed() {
    use stylecity::bake::charts::{bake_charts, chart_mask};
    use stylecity::scene::texture::RegionTexture;
    let ctx = gpu();
    let (styled, distilled) = (field(small(false), 9), field(small(false), 10));
    let (w, h) = (13u32, 7u32);
    let tri = [[0.05, 0.1], [0.6, 0.2], [0.3, 0.9]];
    let mask = chart_mask(&[tri], w, h);
    let noise = random_f32(11, (w * h * 3) as usize, 0.0, 1.0);
    let img = image::RgbaImage::from_fn(w, h, |x, y| {
        let i = 3 * (y * w + x) as usize;
        let c = |k: usize| (noise[i + k] * 255.0).round() as u8;
        image::Rgba([c(0), c(1), c(2), 255])
    });
    let dir = tempfile::tempdir().unwrap();
    let tex = |r: u32| {
        let path = dir.path().join(format!("{r}.tex"));
        RegionTexture::new(&img, [Wrap::Repeat; 2], &[tri], &path).unwrap()
    };
    let textures = [tex(0), tex(1)];
    let (inside, uv) = chart_texels(&mask, w, h);
    let fwd = |f: &Field| {
        field_fwd(
            &f.config,
            &f.config.layout(),
            &f.params,
            &uv,
            &vec![1; uv.len()],
        )
    };
    let (s, d) = (fwd(&styled), fwd(&distilled));
    for (pair, weight) in [
        ((&styled, &distilled), 1.0f32),
        ((&styled, &distilled), 0.5),
        ((&distilled, &distilled), 1.0),
    ] {
        let detail = Detail {
            distilled: Evaluator::new(&ctx, pair.1, 1 << 18).unwrap(),
            textures: &textures,
            weight,
        };
        let mut source =
            BakeSource::new(Evaluator::new(&ctx, pair.0, 1 << 18).unwrap(), Some(detail));
        let rgb = bake_charts(&mut source, 1, [w, h], &mask, 3, None).unwrap();
        let same = std::ptr::eq(pair.0, pair.1);
        let want: Vec<[f32; 3]> = inside
            .iter()
            .enumerate()
            .map(|(j, &i)| {
                let o = img.as_raw()[4 * i..4 * i + 3]
                    .iter()
                    .map(|&v| v as f32 / 255.0);
                let top = if same { d[j] } else { s[j] };
                let mut c = [0.0; 3];
                for (k, o) in o.enumerate() {
                    c[k] = (top[k] + weight * (o - d[j][k])).clamp(0.0, 1.0);
                }
                c
            })
            .collect();
        let got: Vec<[f32; 3]> = inside.iter().map(|&i| rgb[i]).collect();
        assert_close(
            "detail bake",
            got.as_flattened(),
            want.as_flattened(),
            Tol::F32.summing(64),
        );
        if same {
            // Nothing styled: the bake is the original texture.
            let orig: Vec<f32> = inside
                .iter()
                .flat_map(|&i| {
                    img.as_raw()[4 * i..4 * i + 3]
                        .iter()
                        .map(|&v| v as f32 / 255.0)
                })
                .collect();
            assert_close(
                "unstyled detail bake",
                got.as_flattened(),
                &orig,
                Tol::F32.summing(64),
            );
        }
    }
}
