//! The trainer: batches, the fused train kernel, the MLP's weight-gradient GEMMs and the
//! optimizer step, one submission per step.

use std::sync::Arc;

use super::network::{field_specs, fwd_kernel, fwd_push, mlp_binding, train_kernel, Evaluator};
use super::optimizer::{AdamConfig, AdamKernel};
use super::resident::{Moments, Paging, Resident};
use super::{Field, FieldConfig};
use crate::error::{Error, Result};
use crate::gpu::kernels::{adam, field_fwd, field_train, matmul_tiled};
use crate::gpu::ops::MatmulTiled;
use crate::gpu::{Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};

/// Refuses region ids the field does not have.
pub fn check_regions(region: &[u32], regions: u32) -> Result<()> {
    match region.iter().find(|&&r| r >= regions) {
        Some(r) => Err(Error::InvalidInput(format!(
            "region {r} but the field has {regions} regions"
        ))),
        None => Ok(()),
    }
}

/// Floats of GPU memory per arena float when training: a parameter, a gradient and two
/// moments.
const PER_FLOAT: u64 = 4;

fn check_batch(batch: u32) -> Result<()> {
    if batch == 0 || !batch.is_multiple_of(4) {
        return Err(Error::InvalidInput(format!(
            "--batch {batch}: use a positive multiple of 4"
        )));
    }
    Ok(())
}

/// Trains a field: one fused kernel per sample, GEMMs for the MLP's weight gradients, Adam.
/// The regions a batch sees are made resident first ([`Paging`]); the kernels see slots.
pub struct Trainer {
    ctx: Arc<Context>,
    config: FieldConfig,
    field: Resident,
    adam_config: AdamConfig,
    train: Pipeline,
    /// The `OUTPUT_GRAD` form of `train` and the forward, built on first use: distillation
    /// alone never needs them, and each costs a shader compile.
    train_output_grad: Option<Pipeline>,
    fwd: Option<(Pipeline, Buffer)>,
    adam: AdamKernel,
    weight_grad: MatmulTiled,
    /// Over the arena, like the parameters.
    grads: Buffer,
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
    /// Texture coordinates in `[0, 1]²` (clamped beyond): u along a texture's columns, v along
    /// its rows, v = 0 at row 0.
    pub uv: &'a [[f32; 2]],
    /// Region index of each sample, below the field's region count.
    pub region: &'a [u32],
    /// Target colours; dL/dcolour for [`Trainer::step_output_grad`].
    pub target: &'a [[f32; 3]],
    /// One range per group; ignored when the MLP is shared.
    pub ranges: &'a [RegionRange],
}

impl Trainer {
    /// A trainer that pages only when the device cannot bind the whole field.
    pub fn new(ctx: &Arc<Context>, field: &Field, batch: u32, adam: AdamConfig) -> Result<Self> {
        Trainer::paged(ctx, field, batch, adam, &Paging::default())
    }

    /// A trainer whose resident regions, moments and gradients stay within `paging`.
    pub fn paged(
        ctx: &Arc<Context>,
        field: &Field,
        batch: u32,
        adam: AdamConfig,
        paging: &Paging,
    ) -> Result<Self> {
        field.config.validate()?;
        check_batch(batch)?;
        let n = field.config.layout().total as usize;
        let step = match &field.optimizer {
            Some(o) if o.m.len() == n && o.v.len() == n => o.step,
            Some(_) => {
                return Err(Error::InvalidInput(
                    "optimizer state does not match the field's parameters".into(),
                ))
            }
            None => 0,
        };
        let resident = Resident::new(ctx, field, true, PER_FLOAT, paging)?;
        Trainer::over(ctx, resident, step, batch, adam)
    }

    /// A trainer of a new field ([`Field::init`]'s), initialised straight into its store so
    /// that the host never holds the whole field.
    pub fn init(
        ctx: &Arc<Context>,
        config: FieldConfig,
        seed: u64,
        batch: u32,
        adam: AdamConfig,
        paging: &Paging,
    ) -> Result<Self> {
        check_batch(batch)?;
        let resident = Resident::init(ctx, config, seed, true, PER_FLOAT, paging)?;
        Trainer::over(ctx, resident, 0, batch, adam)
    }

    /// A trainer of the field in a `.field` file, read straight into its store (paging's
    /// `store`) so that the host never holds the whole field; with the file's moments, or
    /// fresh ones if it has none (a field saved for a stage with another loss).
    pub fn read(
        ctx: &Arc<Context>,
        path: &std::path::Path,
        batch: u32,
        adam: AdamConfig,
        paging: &Paging,
    ) -> Result<Self> {
        check_batch(batch)?;
        let (resident, step) = Resident::read(ctx, path, Moments::FromFile, PER_FLOAT, paging)?;
        Trainer::over(ctx, resident, step, batch, adam)
    }

    fn over(
        ctx: &Arc<Context>,
        resident: Resident,
        step: u64,
        batch: u32,
        adam: AdamConfig,
    ) -> Result<Self> {
        let config = resident.config.clone();
        let arena = resident.arena;
        let train = Pipeline::compute(
            ctx,
            train_kernel(ctx, &config),
            &field_specs(&config, &arena),
        )?;
        let adam_kernel = AdamKernel::new(ctx)?;
        let weight_grad = MatmulTiled::long_k(ctx, true, false, 8)?;
        let b = batch as u64;
        let in_dim = config.input_dim() as u64;
        let wh = config.width as u64 * config.hidden_layers as u64;
        let storage =
            |name: &str, floats: u64| Buffer::new(ctx, name, BufferDesc::storage(floats * 4));
        Ok(Trainer {
            grads: ctx.buffer_from("field grads", &vec![0.0f32; arena.total as usize])?,
            field: resident,
            uv: storage("batch uv", b * 2)?,
            region: storage("batch region", b)?,
            target: storage("batch target", b * 3)?,
            acts: storage("batch activations", b * (in_dim + wh))?,
            deltas: storage("batch deltas", b * (wh + 3))?,
            loss: storage("batch loss", b)?,
            ctx: ctx.clone(),
            config,
            adam_config: adam,
            train,
            train_output_grad: None,
            fwd: None,
            adam: adam_kernel,
            weight_grad,
            batch,
            step,
        })
    }

    /// Bytes of GPU memory the field takes: the arena's parameters, gradients and moments.
    pub fn gpu_bytes(&self) -> u64 {
        self.field.arena.total as u64 * 4 * 4
    }

    /// Whether the whole field fits on the GPU at once (no paging).
    pub fn holds_all(&self) -> bool {
        self.field.holds_all()
    }

    /// The regions of a batch (one entry per sample) a step trains when the GPU cannot hold the
    /// whole field and they do not fit on it together, or would load more than a sixteenth of
    /// its budget; `None` when they fit within that, or when not even the most-sampled fits (for
    /// [`Trainer::forward`] to refuse with the flags to change). Chosen most-sampled first,
    /// returned in region order. Stylizing leaves the rest of a wide view out of the step, so
    /// that its time does not grow with the scene.
    pub fn step_regions(&self, region: &[u32]) -> Option<Vec<u32>> {
        self.field.choose(region)
    }

    /// Runs of consecutive regions that fit on the GPU together: a sampler that draws each
    /// batch from one of them never thrashes.
    pub fn region_groups(&self) -> Vec<std::ops::Range<u32>> {
        self.field.groups()
    }

    /// Adam steps taken so far, those of a resumed field's file included.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The most samples a step or a forward call takes.
    pub fn batch_size(&self) -> u32 {
        self.batch
    }

    /// Checks a batch, makes its regions resident and uploads it with regions as slots;
    /// returns its size and GEMM groups (by slot).
    fn prepare(&mut self, batch: &Batch<'_>) -> Result<(u32, Vec<RegionRange>)> {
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
        let slots = self.field.admit(batch.region, true)?;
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
            batch
                .ranges
                .iter()
                .filter(|g| g.2 > 0)
                .map(|&(_, first, count)| (slots[first as usize], first, count))
                .collect()
        } else {
            vec![(0, 0, n as u32)]
        };
        self.ctx.upload(&self.uv, 0, batch.uv)?;
        self.ctx.upload(&self.region, 0, &slots)?;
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

    /// Records the optimizer's step `step` over the arena. Only the batch's regions have
    /// gradients, and Adam leaves zero-gradient entries alone, so a resident region outside
    /// the batch is untouched exactly as it would be off the GPU.
    fn record_adam(&self, rec: &mut Recorder<'_>, step: u64) -> Result<()> {
        self.record_adam_range(rec, step, 0, self.field.arena.total)
    }

    /// Records the optimizer's step `step` over `len` arena floats from `first`.
    fn record_adam_range(
        &self,
        rec: &mut Recorder<'_>,
        step: u64,
        first: u32,
        len: u32,
    ) -> Result<()> {
        if len == 0 {
            return Ok(());
        }
        let (m, v) = self
            .field
            .moments
            .as_ref()
            .expect("a trainer keeps moments");
        let (at, bytes) = (first as u64 * 4, len as u64 * 4);
        let bindings = adam::Bindings {
            params: self.field.params.bind_range(at, bytes),
            grads: self.grads.bind_range(at, bytes),
            m: m.bind_range(at, bytes),
            v: v.bind_range(at, bytes),
        };
        self.adam
            .record(rec, &self.adam_config, &bindings, len, step)
    }

    /// One Adam step on a loss known only through its gradient at each sample's colour:
    /// `batch.target` holds dL/dcolour (deferred back-propagation of image-space losses).
    ///
    /// A batch whose regions do not fit on the GPU together (a wide view of a large scene) is
    /// taken in parts that do, as one step: each part's grids get their Adam update before
    /// they may be evicted (regions' grids are disjoint, so that is the update of the whole
    /// batch), and the shared MLP's gradient, summed over the parts, gets one. Per-region MLPs
    /// need the batch's regions resident at once.
    pub fn step_output_grad(&mut self, batch: &Batch<'_>) -> Result<()> {
        self.ensure_output_grad()?;
        let n = batch.uv.len();
        if batch.region.len() != n || batch.target.len() != n {
            return Err(Error::InvalidInput("batch arrays differ in length".into()));
        }
        check_regions(batch.region, self.config.regions)?;
        let parts = self.field.split(batch.region);
        let ctx = self.ctx.clone();
        if parts.len() == 1 || self.config.mlp_per_region {
            let (n, groups) = self.prepare(batch)?;
            self.step += 1;
            let step = self.step;
            let pipe = self.train_output_grad.as_ref().expect("built above");
            return ctx.submit(|rec| {
                self.record_gradients(rec, pipe, 1.0, n, &groups)?;
                self.record_adam(rec, step)
            });
        }
        self.step += 1;
        let step = self.step;
        let arena = self.field.arena;
        for part in parts {
            let mut uv: Vec<[f32; 2]> = part.iter().map(|&i| batch.uv[i]).collect();
            let mut region: Vec<u32> = part.iter().map(|&i| batch.region[i]).collect();
            let mut target: Vec<[f32; 3]> = part.iter().map(|&i| batch.target[i]).collect();
            // Padded to a multiple of 4 with samples of zero colour gradient: they add nothing.
            while !uv.len().is_multiple_of(4) {
                uv.push(uv[0]);
                region.push(region[0]);
                target.push([0.0; 3]);
            }
            let part = Batch {
                uv: &uv,
                region: &region,
                target: &target,
                ranges: &[],
            };
            let (n, groups) = self.prepare(&part)?;
            let pipe = self.train_output_grad.as_ref().expect("built above");
            ctx.submit(|rec| {
                self.record_gradients(rec, pipe, 1.0, n, &groups)?;
                self.record_adam_range(rec, step, 0, arena.mlp_offset)
            })?;
        }
        let mlp = arena.total - arena.mlp_offset;
        ctx.submit(|rec| self.record_adam_range(rec, step, arena.mlp_offset, mlp))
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
            let mut specs = field_specs(&self.config, &self.field.arena).to_vec();
            specs.push(Spec::bool("OUTPUT_GRAD", true));
            let kernel = train_kernel(&self.ctx, &self.config);
            self.train_output_grad = Some(Pipeline::compute(&self.ctx, kernel, &specs)?);
        }
        Ok(())
    }

    /// RGB in `[0, 1]` at each (uv, region) under the current parameters; at most a batch at once.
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
        let parts = self.field.split(region);
        if parts.len() > 1 {
            // Regions that do not fit together are evaluated a part at a time.
            let mut out = vec![[0.0; 3]; n];
            for part in parts {
                let uv: Vec<[f32; 2]> = part.iter().map(|&i| uv[i]).collect();
                let region: Vec<u32> = part.iter().map(|&i| region[i]).collect();
                for (&i, rgb) in part.iter().zip(self.forward(&uv, &region)?) {
                    out[i] = rgb;
                }
            }
            return Ok(out);
        }
        if self.fwd.is_none() {
            let pipe = Pipeline::compute(
                &self.ctx,
                fwd_kernel(&self.ctx, &self.config),
                &field_specs(&self.config, &self.field.arena),
            )?;
            let rgb = Buffer::new(
                &self.ctx,
                "forward rgb",
                BufferDesc::storage(self.batch as u64 * 12),
            )?;
            self.fwd = Some((pipe, rgb));
        }
        let slots = self.field.admit(region, false)?;
        let (pipe, rgb) = self.fwd.as_ref().expect("built above");
        self.ctx.upload(&self.uv, 0, uv)?;
        self.ctx.upload(&self.region, 0, &slots)?;
        let arena = &self.field.arena;
        let push = fwd_push(n as u32, arena);
        self.ctx.submit(|rec| {
            rec.run_threads(
                pipe,
                &field_fwd::Bindings {
                    levels: self.field.levels.bind(),
                    params: self.field.params.bind(),
                    uv: self.uv.bind(),
                    region: self.region.bind(),
                    rgb: rgb.bind(),
                    mlp: mlp_binding(&self.field.params, arena),
                },
                &push,
                [n as u32, 1, 1],
            )
        })?;
        self.ctx.readback::<[f32; 3]>(rgb, 0, n)
    }

    /// The full parameter gradient of the mean squared error on `batch`, without an update.
    /// This is what the backward-pass tests compare with finite differences.
    pub fn gradients(&mut self, batch: &Batch<'_>) -> Result<Vec<f32>> {
        let (n, groups) = self.prepare(batch)?;
        let scale = 1.0 / (3.0 * n as f32);
        self.ctx
            .submit(|rec| self.record_gradients(rec, &self.train, scale, n, &groups))?;
        self.take_gradients()
    }

    /// Reads the gradient buffer back, in the field's layout, and clears it.
    fn take_gradients(&self) -> Result<Vec<f32>> {
        let grads = self
            .ctx
            .readback(&self.grads, 0, self.field.arena.total as usize)?;
        // Steps accumulate into a zeroed buffer (Adam clears what it uses).
        self.ctx
            .submit(|rec| rec.fill_buffer(&self.grads, 0, self.grads.size(), 0))?;
        Ok(self.field.to_field_layout(&grads))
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
        let l = &self.field.arena;
        rec.run_threads(
            train,
            &field_train::Bindings {
                levels: self.field.levels.bind(),
                params: self.field.params.bind(),
                uv: self.uv.bind(),
                region: self.region.bind(),
                target: self.target.bind(),
                grads: self.grads.bind(),
                acts: self.acts.bind(),
                deltas: self.deltas.bind(),
                loss: self.loss.bind(),
                mlp: mlp_binding(&self.field.params, l),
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

    /// The build of `field_train` this trainer runs, as profiles name it: its `SHARED_MLP`
    /// variant where that is valid and faster (`network::train_kernel`), else the plain one.
    pub fn train_kernel(&self) -> &'static str {
        self.train.info().name
    }

    /// Mean squared error (per channel) of the last step's batch, before its update.
    pub fn last_loss(&self, n: usize) -> Result<f64> {
        let loss: Vec<f32> = self.ctx.readback(&self.loss, 0, n)?;
        Ok(loss.iter().map(|&l| l as f64).sum::<f64>() / (3 * n) as f64)
    }

    /// Writes the resident regions back and returns the whole field with its optimizer state.
    pub fn download(&mut self) -> Result<Field> {
        self.field.download(self.step)
    }

    /// The trained field as an [`Evaluator`] of `chunk` samples over the trainer's own store:
    /// the training buffers are freed first, and the parameters never leave the store.
    pub fn into_evaluator(self, chunk: u32, paging: &Paging) -> Result<Evaluator> {
        let (ctx, field) = {
            // Destructured in a block of its own so that the kernels, gradients and batch
            // buffers are dropped here, before the evaluator's arena is allocated.
            let trainer = self;
            let Trainer { ctx, field, .. } = trainer;
            (ctx, field)
        };
        Evaluator::over(&ctx, field.into_inference(paging)?, chunk)
    }

    /// Writes the whole field with its optimizer state to a `.field` file, straight from the
    /// paged store (see [`super::save`] for the format): a checkpoint of a field that does not
    /// fit in memory.
    pub fn save(&mut self, path: &std::path::Path) -> Result<()> {
        self.field.save(self.step, true, path)
    }

    /// Like [`Trainer::save`], the parameters alone: a field whose next stage starts its own
    /// moments.
    pub fn save_params(&mut self, path: &std::path::Path) -> Result<()> {
        self.field.save(self.step, false, path)
    }
}
