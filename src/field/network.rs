//! The network: the MLP that decodes grid features to RGB, the field kernels' shared settings,
//! and inference.

use std::sync::Arc;

use super::resident::{Moments, Paging, Resident};
use super::trainer::check_regions;
use super::{Field, FieldConfig, Layout};
use crate::error::{Error, Result};
use crate::gpu::kernel::KernelInfo;
use crate::gpu::kernels::{self, field_fwd};
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Spec};

impl FieldConfig {
    /// (out, in) of each MLP matrix in storage order: input→hidden, hidden→hidden…, hidden→RGB.
    pub fn mlp_shapes(&self) -> Vec<(u32, u32)> {
        let w = self.width;
        let mut shapes = vec![(w, self.input_dim())];
        shapes.extend((1..self.hidden_layers).map(|_| (w, w)));
        shapes.push((3, w));
        shapes
    }
}

/// The push constants of `field_fwd` for `n` samples.
pub(super) fn fwd_push(n: u32, layout: &Layout) -> field_fwd::Push {
    field_fwd::Push {
        n,
        mlp_offset: layout.mlp_offset,
        mlp_stride: layout.mlp_stride,
    }
}

/// The specialization constants the field kernels (forward and train) share.
pub(super) fn field_specs(c: &FieldConfig, layout: &Layout) -> [Spec; 6] {
    [
        Spec::u32("local_size_x", 64),
        Spec::u32("LEVELS", c.levels),
        Spec::u32("FEATURES", c.features),
        Spec::u32("WIDTH", c.width),
        Spec::u32("HIDDEN", c.hidden_layers),
        Spec::u32("MLP_VEC4", mlp_floats(layout).div_ceil(4)),
    ]
}

/// Whether the field kernels run their `SHARED_MLP` variants, which is valid and faster where
/// every sample reads the one MLP (not per region), its rows start at multiples of four weights,
/// and the device prefers shared loads ([`Context::prefers_shared_loads`]; see
/// `glsl/include/field_mlp.glsl`).
fn shares_mlp(ctx: &Context, c: &FieldConfig) -> bool {
    ctx.prefers_shared_loads() && !c.mlp_per_region && c.input_dim().is_multiple_of(4)
}

/// The build of `field_fwd` to run for `c` on `ctx` (see [`shares_mlp`]).
pub(super) fn fwd_kernel(ctx: &Context, c: &FieldConfig) -> &'static KernelInfo {
    if shares_mlp(ctx, c) {
        &kernels::FIELD_FWD_SHARED_MLP
    } else {
        &kernels::FIELD_FWD
    }
}

/// The build of `field_train` to run for `c` on `ctx` (see [`shares_mlp`]).
pub(super) fn train_kernel(ctx: &Context, c: &FieldConfig) -> &'static KernelInfo {
    if shares_mlp(ctx, c) {
        &kernels::FIELD_TRAIN_SHARED_MLP
    } else {
        &kernels::FIELD_TRAIN
    }
}

/// Floats of the MLP block, which the kernels read as a uniform block.
pub(super) fn mlp_floats(layout: &Layout) -> u32 {
    layout.total - layout.mlp_offset
}

/// The MLP block of the parameters, as the kernels' uniform binding.
pub(super) fn mlp_binding<'a>(params: &'a Buffer, layout: &Layout) -> Binding<'a> {
    params.bind_range(layout.mlp_offset as u64 * 4, mlp_floats(layout) as u64 * 4)
}

/// Evaluates a field at UVs in chunks of bounded size (baking, PSNR), paging its regions in as
/// the chunks see them.
pub struct Evaluator {
    ctx: Arc<Context>,
    field: Resident,
    fwd: Pipeline,
    uv: Buffer,
    region: Buffer,
    rgb: Buffer,
    chunk: u32,
}

impl Evaluator {
    /// An evaluator of `field` under the default [`Paging`] (no GPU budget: it pages only when
    /// one binding cannot hold the field), taking at most `chunk` UVs per submission.
    pub fn new(ctx: &Arc<Context>, field: &Field, chunk: u32) -> Result<Self> {
        Evaluator::paged(ctx, field, chunk, &Paging::default())
    }

    /// An evaluator whose resident regions stay within `paging`.
    pub fn paged(ctx: &Arc<Context>, field: &Field, chunk: u32, paging: &Paging) -> Result<Self> {
        Evaluator::over(ctx, Resident::new(ctx, field, false, 1, paging)?, chunk)
    }

    /// An evaluator of the field in a `.field` file, read straight into its store (paging's
    /// `store`), so that the host never holds the whole field.
    pub fn read(
        ctx: &Arc<Context>,
        path: &std::path::Path,
        chunk: u32,
        paging: &Paging,
    ) -> Result<Self> {
        let (resident, _) = Resident::read(ctx, path, Moments::None, 1, paging)?;
        Evaluator::over(ctx, resident, chunk)
    }

    pub(super) fn over(ctx: &Arc<Context>, resident: Resident, chunk: u32) -> Result<Self> {
        let c = chunk.max(1) as u64;
        Ok(Evaluator {
            fwd: Pipeline::compute(
                ctx,
                fwd_kernel(ctx, &resident.config),
                &field_specs(&resident.config, &resident.arena),
            )?,
            field: resident,
            uv: Buffer::new(ctx, "eval uv", BufferDesc::storage(c * 8))?,
            region: Buffer::new(ctx, "eval region", BufferDesc::storage(c * 4))?,
            rgb: Buffer::new(ctx, "eval rgb", BufferDesc::storage(c * 12))?,
            ctx: ctx.clone(),
            chunk: chunk.max(1),
        })
    }

    /// How many regions the field has.
    pub fn regions(&self) -> u32 {
        self.field.config.regions
    }

    /// Writes the field's parameters to a `.field` file straight from the store (see
    /// [`super::save`]).
    pub fn save(&mut self, path: &std::path::Path) -> Result<()> {
        self.field.save(0, false, path)
    }

    /// RGB in `[0, 1]` (the MLP's sigmoid) at each (uv, region).
    pub fn eval(&mut self, uv: &[[f32; 2]], region: &[u32]) -> Result<Vec<[f32; 3]>> {
        if uv.len() != region.len() {
            return Err(Error::InvalidInput("uv and region counts differ".into()));
        }
        check_regions(region, self.field.config.regions)?;
        let mut out = Vec::with_capacity(uv.len());
        for (uvs, regs) in uv
            .chunks(self.chunk as usize)
            .zip(region.chunks(self.chunk as usize))
        {
            // A chunk whose regions do not fit on the GPU together goes a part at a time.
            let mut rgb = vec![[0.0; 3]; uvs.len()];
            for part in self.field.split(regs) {
                let uvs: Vec<[f32; 2]> = part.iter().map(|&i| uvs[i]).collect();
                let regs: Vec<u32> = part.iter().map(|&i| regs[i]).collect();
                let slots = self.field.admit(&regs, false)?;
                self.ctx.upload(&self.uv, 0, &uvs)?;
                self.ctx.upload(&self.region, 0, &slots)?;
                let arena = &self.field.arena;
                let push = fwd_push(uvs.len() as u32, arena);
                self.ctx.submit(|rec| {
                    rec.run_threads(
                        &self.fwd,
                        &field_fwd::Bindings {
                            levels: self.field.levels.bind(),
                            params: self.field.params.bind(),
                            uv: self.uv.bind(),
                            region: self.region.bind(),
                            rgb: self.rgb.bind(),
                            mlp: mlp_binding(&self.field.params, arena),
                        },
                        &push,
                        [uvs.len() as u32, 1, 1],
                    )
                })?;
                let got = self.ctx.readback::<[f32; 3]>(&self.rgb, 0, uvs.len())?;
                for (&i, c) in part.iter().zip(got) {
                    rgb[i] = c;
                }
            }
            out.extend(rgb);
        }
        Ok(out)
    }
}
