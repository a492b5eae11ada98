//! The trainer: batches, the fused train kernel, the MLP's weight-gradient GEMMs and the
//! optimizer step, one submission per step.

use std::sync::Arc;

use super::encoding::levels_buffer;
use super::network::{field_specs, fwd_push, mlp_binding, mlp_floats, params_buffer};
use super::optimizer::{record_adam, AdamConfig};
use super::{Field, FieldConfig, Layout, OptimizerState};
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, adam, field_fwd, field_train, matmul_tiled};
use crate::gpu::ops::MatmulTiled;
use crate::gpu::{Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};

/// Refuses a layout the device cannot bind: the MLPs as one uniform block, all parameters as
/// one storage buffer.
pub(super) fn check_fits(ctx: &Context, layout: &Layout) -> Result<()> {
    let mlp = mlp_floats(layout) as u64 * 4;
    let max_uniform = ctx.info().max_uniform_buffer_range;
    if mlp > max_uniform {
        return Err(Error::Unsupported(format!(
            "the MLPs take {} KiB but {} holds at most {} KiB in a uniform block; use a shared \
             MLP, fewer --layers or a smaller --width",
            mlp.div_ceil(1024),
            ctx.info().name,
            max_uniform / 1024
        )));
    }
    let bytes = layout.total as u64 * 4;
    let max = ctx.info().max_storage_buffer_range;
    if bytes > max {
        return Err(Error::Unsupported(format!(
            "the field has {} MiB of parameters but {} binds at most {} MiB per buffer; \
             lower --log2-table or --grid-levels (or stylize's --field-budget)",
            bytes >> 20,
            ctx.info().name,
            max >> 20
        )));
    }
    Ok(())
}

/// Refuses region ids the field does not have.
pub fn check_regions(region: &[u32], regions: u32) -> Result<()> {
    match region.iter().find(|&&r| r >= regions) {
        Some(r) => Err(Error::InvalidInput(format!(
            "region {r} but the field has {regions} regions"
        ))),
        None => Ok(()),
    }
}

/// Trains a field: one fused kernel per sample, GEMMs for the MLP's weight gradients, Adam.
pub struct Trainer {
    ctx: Arc<Context>,
    config: FieldConfig,
    layout: Layout,
    adam_config: AdamConfig,
    train: Pipeline,
    /// The `OUTPUT_GRAD` form of `train` and the forward, built on first use: distillation
    /// alone never needs them, and each costs a shader compile.
    train_output_grad: Option<Pipeline>,
    fwd: Option<(Pipeline, Buffer)>,
    adam: Pipeline,
    weight_grad: MatmulTiled,
    levels: Buffer,
    params: Buffer,
    grads: Buffer,
    m: Buffer,
    v: Buffer,
    batch: u32,
    uv: Buffer,
    region: Buffer,
    target: Buffer,
    acts: Buffer,
    deltas: Buffer,
    loss: Buffer,
    step: u64,
}

/// (region, first sample, sample count) of one group of a batch.
pub type RegionRange = (u32, u32, u32);

/// A batch of distillation samples. With per-region MLPs, samples must be grouped by region,
/// each group starting at a multiple of 4 (so that its GEMM can bind it), as `ranges` says.
pub struct Batch<'a> {
    pub uv: &'a [[f32; 2]],
    pub region: &'a [u32],
    /// Target colours; dL/dcolour for [`Trainer::step_output_grad`].
    pub target: &'a [[f32; 3]],
    /// One range per group; ignored when the MLP is shared.
    pub ranges: &'a [RegionRange],
}

impl Trainer {
    pub fn new(ctx: &Arc<Context>, field: &Field, batch: u32, adam: AdamConfig) -> Result<Self> {
        let config = field.config.clone();
        config.validate()?;
        let layout = config.layout();
        check_fits(ctx, &layout)?;
        if batch == 0 || !batch.is_multiple_of(4) {
            return Err(Error::InvalidInput(format!(
                "--batch {batch}: use a positive multiple of 4"
            )));
        }
        let train = Pipeline::compute(ctx, &kernels::FIELD_TRAIN, &field_specs(&config, &layout))?;
        let adam_pipe = Pipeline::compute(ctx, &kernels::ADAM, &[])?;
        let weight_grad = MatmulTiled::with_tiles(ctx, true, false, 8)?;
        let n = layout.total as usize;
        let zeros = vec![0.0f32; n];
        let (m0, v0, step) = match &field.optimizer {
            Some(o) if o.m.len() == n && o.v.len() == n => (&o.m[..], &o.v[..], o.step),
            Some(_) => {
                return Err(Error::InvalidInput(
                    "optimizer state does not match the field's parameters".into(),
                ))
            }
            None => (&zeros[..], &zeros[..], 0),
        };
        let b = batch as u64;
        let in_dim = config.input_dim() as u64;
        let wh = config.width as u64 * config.hidden_layers as u64;
        let storage =
            |name: &str, floats: u64| Buffer::new(ctx, name, BufferDesc::storage(floats * 4));
        Ok(Trainer {
            levels: levels_buffer(ctx, &config)?,
            params: params_buffer(ctx, &field.params)?,
            grads: ctx.buffer_from("field grads", &zeros)?,
            m: ctx.buffer_from("adam m", m0)?,
            v: ctx.buffer_from("adam v", v0)?,
            uv: storage("batch uv", b * 2)?,
            region: storage("batch region", b)?,
            target: storage("batch target", b * 3)?,
            acts: storage("batch activations", b * (in_dim + wh))?,
            deltas: storage("batch deltas", b * (wh + 3))?,
            loss: storage("batch loss", b)?,
            ctx: ctx.clone(),
            config,
            layout,
            adam_config: adam,
            train,
            train_output_grad: None,
            fwd: None,
            adam: adam_pipe,
            weight_grad,
            batch,
            step,
        })
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The most samples a step or a forward call takes.
    pub fn batch_size(&self) -> u32 {
        self.batch
    }

    /// Checks a batch and uploads it; returns its size and GEMM groups.
    fn prepare(&self, batch: &Batch<'_>) -> Result<(u32, Vec<RegionRange>)> {
        let n = batch.uv.len();
        if n == 0 || n > self.batch as usize || !n.is_multiple_of(4) {
            return Err(Error::InvalidInput(format!(
                "batch of {n} samples: use 4..={} in multiples of 4",
                self.batch
            )));
        }
        if batch.region.len() != n || batch.target.len() != n {
            return Err(Error::InvalidInput("batch arrays differ in length".into()));
        }
        if let Some(r) = batch.region.iter().find(|&&r| r >= self.config.regions) {
            return Err(Error::InvalidInput(format!(
                "sample region {r} but the field has {} regions",
                self.config.regions
            )));
        }
        if batch.target.iter().flatten().any(|t| !t.is_finite()) {
            return Err(Error::InvalidInput(
                "target colours (or colour gradients) contain NaN or infinity".into(),
            ));
        }
        let groups = if self.config.mlp_per_region {
            let mut covered = 0usize;
            for &(r, first, count) in batch.ranges {
                let end = first as usize + count as usize;
                if first % 4 != 0 || end > n || r >= self.config.regions {
                    return Err(Error::InvalidInput(format!(
                        "region range ({r}, {first}, {count}) is out of the batch or unaligned"
                    )));
                }
                if batch.region[first as usize..end].iter().any(|&s| s != r) {
                    return Err(Error::InvalidInput(format!(
                        "samples of range ({r}, {first}, {count}) belong to other regions"
                    )));
                }
                covered += count as usize;
            }
            if covered != n {
                return Err(Error::InvalidInput(
                    "per-region MLPs need every sample in exactly one region range".into(),
                ));
            }
            batch.ranges.iter().copied().filter(|g| g.2 > 0).collect()
        } else {
            vec![(0, 0, n as u32)]
        };
        self.ctx.upload(&self.uv, 0, batch.uv)?;
        self.ctx.upload(&self.region, 0, batch.region)?;
        self.ctx.upload(&self.target, 0, batch.target)?;
        Ok((n as u32, groups))
    }

    /// One optimisation step on `batch` (at most the trainer's batch size, a multiple of 4).
    pub fn step(&mut self, batch: &Batch<'_>) -> Result<()> {
        let (n, groups) = self.prepare(batch)?;
        self.step += 1;
        let step = self.step;
        let ctx = self.ctx.clone();
        let scale = 1.0 / (3.0 * n as f32);
        ctx.submit(|rec| {
            self.record_gradients(rec, &self.train, scale, n, &groups)?;
            self.record_adam(rec, step)
        })
    }

    /// Records the optimizer's step `step` over all of this trainer's parameters.
    fn record_adam(&self, rec: &mut Recorder<'_>, step: u64) -> Result<()> {
        record_adam(
            rec,
            &self.adam,
            &self.adam_config,
            &adam::Bindings {
                params: self.params.bind(),
                grads: self.grads.bind(),
                m: self.m.bind(),
                v: self.v.bind(),
            },
            self.layout.total,
            step,
        )
    }

    /// One Adam step on a loss known only through its gradient at each sample's colour:
    /// `batch.target` holds dL/dcolour (deferred back-propagation of image-space losses).
    pub fn step_output_grad(&mut self, batch: &Batch<'_>) -> Result<()> {
        let (n, groups) = self.prepare(batch)?;
        self.ensure_output_grad()?;
        self.step += 1;
        let step = self.step;
        let ctx = self.ctx.clone();
        let pipe = self.train_output_grad.as_ref().expect("built above");
        ctx.submit(|rec| {
            self.record_gradients(rec, pipe, 1.0, n, &groups)?;
            self.record_adam(rec, step)
        })
    }

    /// The parameter gradient [`Trainer::step_output_grad`] would apply, without an update.
    pub fn output_grad_gradients(&mut self, batch: &Batch<'_>) -> Result<Vec<f32>> {
        let (n, groups) = self.prepare(batch)?;
        self.ensure_output_grad()?;
        let pipe = self.train_output_grad.as_ref().expect("built above");
        self.ctx
            .submit(|rec| self.record_gradients(rec, pipe, 1.0, n, &groups))?;
        self.take_gradients()
    }

    fn ensure_output_grad(&mut self) -> Result<()> {
        if self.train_output_grad.is_none() {
            let mut specs = field_specs(&self.config, &self.layout).to_vec();
            specs.push(Spec::bool("OUTPUT_GRAD", true));
            self.train_output_grad =
                Some(Pipeline::compute(&self.ctx, &kernels::FIELD_TRAIN, &specs)?);
        }
        Ok(())
    }

    /// RGB in [0,1] at each (uv, region) under the current parameters; at most a batch at once.
    pub fn forward(&mut self, uv: &[[f32; 2]], region: &[u32]) -> Result<Vec<[f32; 3]>> {
        let n = uv.len();
        if region.len() != n || n > self.batch as usize {
            return Err(Error::InvalidInput(format!(
                "forward of {n} UVs and {} regions: give equal counts of at most {}",
                region.len(),
                self.batch
            )));
        }
        check_regions(region, self.config.regions)?;
        if n == 0 {
            return Ok(Vec::new());
        }
        if self.fwd.is_none() {
            let pipe = Pipeline::compute(
                &self.ctx,
                &kernels::FIELD_FWD,
                &field_specs(&self.config, &self.layout),
            )?;
            let rgb = Buffer::new(
                &self.ctx,
                "forward rgb",
                BufferDesc::storage(self.batch as u64 * 12),
            )?;
            self.fwd = Some((pipe, rgb));
        }
        let (pipe, rgb) = self.fwd.as_ref().expect("built above");
        self.ctx.upload(&self.uv, 0, uv)?;
        self.ctx.upload(&self.region, 0, region)?;
        let push = fwd_push(n as u32, &self.layout);
        self.ctx.submit(|rec| {
            rec.run_threads(
                pipe,
                &field_fwd::Bindings {
                    levels: self.levels.bind(),
                    params: self.params.bind(),
                    uv: self.uv.bind(),
                    region: self.region.bind(),
                    rgb: rgb.bind(),
                    mlp: mlp_binding(&self.params, &self.layout),
                },
                &push,
                [n as u32, 1, 1],
            )
        })?;
        self.ctx.readback::<[f32; 3]>(rgb, 0, n)
    }

    /// The full parameter gradient of the mean squared error on `batch`, without an update.
    /// This is what the backward-pass tests compare with finite differences.
    pub fn gradients(&self, batch: &Batch<'_>) -> Result<Vec<f32>> {
        let (n, groups) = self.prepare(batch)?;
        let scale = 1.0 / (3.0 * n as f32);
        self.ctx
            .submit(|rec| self.record_gradients(rec, &self.train, scale, n, &groups))?;
        self.take_gradients()
    }

    /// Reads the gradient buffer back and clears it.
    fn take_gradients(&self) -> Result<Vec<f32>> {
        let grads = self
            .ctx
            .readback(&self.grads, 0, self.layout.total as usize)?;
        // Steps accumulate into a zeroed buffer (Adam clears what it uses).
        self.ctx
            .submit(|rec| rec.fill_buffer(&self.grads, 0, self.grads.size(), 0))?;
        Ok(grads)
    }

    fn record_gradients(
        &self,
        rec: &mut Recorder<'_>,
        train: &Pipeline,
        loss_scale: f32,
        n: u32,
        groups: &[RegionRange],
    ) -> Result<()> {
        let c = &self.config;
        let l = &self.layout;
        rec.run_threads(
            train,
            &field_train::Bindings {
                levels: self.levels.bind(),
                params: self.params.bind(),
                uv: self.uv.bind(),
                region: self.region.bind(),
                target: self.target.bind(),
                grads: self.grads.bind(),
                acts: self.acts.bind(),
                deltas: self.deltas.bind(),
                loss: self.loss.bind(),
                mlp: mlp_binding(&self.params, l),
            },
            &field_train::Push {
                n,
                mlp_offset: l.mlp_offset,
                mlp_stride: l.mlp_stride,
                loss_scale,
            },
            [n, 1, 1],
        )?;

        // dM = Dᵀ·A over each group's samples. Deltas and activations are packed per layer, in
        // matrix order, so each matrix's blocks follow from the shapes before it.
        let n64 = n as u64;
        let mut blocks = Vec::new();
        let (mut d_at, mut a_at) = (0u64, 0u64);
        for (out, inp) in c.mlp_shapes() {
            let (out, inp) = (out as u64, inp as u64);
            blocks.push((d_at, out, a_at, inp));
            d_at += n64 * out;
            a_at += n64 * inp;
        }
        for &(region, first, count) in groups {
            let first = first as u64;
            let rows_n = count as u64;
            let mut matrix = l.mlp_offset as u64 + region as u64 * l.mlp_stride as u64;
            for &(d_at, d_row, a_at, a_row) in &blocks {
                self.weight_grad.run(
                    rec,
                    &matmul_tiled::Bindings {
                        a: self
                            .deltas
                            .bind_range((d_at + first * d_row) * 4, rows_n * d_row * 4),
                        b: self
                            .acts
                            .bind_range((a_at + first * a_row) * 4, rows_n * a_row * 4),
                        c: self.grads.bind_range(matrix * 4, d_row * a_row * 4),
                    },
                    &matmul_tiled::Push {
                        m: d_row as u32,
                        n: a_row as u32,
                        k: count,
                        accumulate: 1,
                    },
                )?;
                matrix += d_row * a_row;
            }
        }
        Ok(())
    }

    /// Mean squared error (per channel) of the last step's batch, before its update.
    pub fn last_loss(&self, n: usize) -> Result<f64> {
        let loss: Vec<f32> = self.ctx.readback(&self.loss, 0, n)?;
        Ok(loss.iter().map(|&l| l as f64).sum::<f64>() / (3 * n) as f64)
    }

    /// Copies the parameters and optimizer state back to the host.
    pub fn download(&self) -> Result<Field> {
        let n = self.layout.total as usize;
        Ok(Field {
            config: self.config.clone(),
            params: self.ctx.readback(&self.params, 0, n)?,
            optimizer: Some(OptimizerState {
                step: self.step,
                m: self.ctx.readback(&self.m, 0, n)?,
                v: self.ctx.readback(&self.v, 0, n)?,
            }),
        })
    }
}
