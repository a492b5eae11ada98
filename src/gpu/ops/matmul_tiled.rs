use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, matmul_tiled};
use crate::gpu::{Context, Pipeline, Recorder, Spec};

/// `glsl/linalg/matmul_tiled.comp`: C (+)= op(A)·op(B) for packed row-major f32 matrices.
pub struct MatmulTiled {
    pipeline: Pipeline,
    block: u32,
}

impl MatmulTiled {
    /// 16×16 threads with 4×4 outputs each: a 64×64 block of C per workgroup, 8 KiB of shared
    /// tiles. `trans_a`: A is stored as `[K, M]`; `trans_b`: B is stored as `[N, K]`.
    pub fn new(ctx: &Arc<Context>, trans_a: bool, trans_b: bool) -> Result<Self> {
        Self::with_tiles(ctx, trans_a, trans_b, 16)
    }

    /// `threads`² invocations per workgroup, each computing 4×4 outputs. Small blocks keep both
    /// cores busy on products with few outputs and a long K, such as weight gradients summed over
    /// a batch.
    pub fn with_tiles(
        ctx: &Arc<Context>,
        trans_a: bool,
        trans_b: bool,
        threads: u32,
    ) -> Result<Self> {
        let pipeline = Pipeline::compute(
            ctx,
            &kernels::MATMUL_TILED,
            &[
                Spec::u32("local_size_x", threads),
                Spec::u32("local_size_y", threads),
                Spec::u32("TK", 16),
                Spec::bool("TRANS_A", trans_a),
                Spec::bool("TRANS_B", trans_b),
            ],
        )?;
        Ok(MatmulTiled {
            pipeline,
            block: threads * 4,
        })
    }

    /// Records `C[m,n] = op(A)[m,k]·op(B)[k,n]`, or `C += …` when `push.accumulate` is 1. Each
    /// binding must cover its matrix.
    pub fn run(
        &self,
        rec: &mut Recorder<'_>,
        bindings: &matmul_tiled::Bindings<'_>,
        push: &matmul_tiled::Push,
    ) -> Result<()> {
        self.run_batched(rec, bindings, push, 1)
    }

    /// Records `batch` such products in one dispatch, each operand holding its `batch` matrices
    /// packed one after another (attention's heads).
    pub fn run_batched(
        &self,
        rec: &mut Recorder<'_>,
        bindings: &matmul_tiled::Bindings<'_>,
        push: &matmul_tiled::Push,
        batch: u32,
    ) -> Result<()> {
        let &matmul_tiled::Push { m, n, k, .. } = push;
        if m == 0 || n == 0 || k == 0 || batch == 0 {
            return Err(Error::InvalidInput(format!(
                "matmul of {batch} × {m}x{k} by {k}x{n}: every dimension must be at least 1"
            )));
        }
        for (name, binding, rows, cols) in [
            ("A", bindings.a, m, k),
            ("B", bindings.b, k, n),
            ("C", bindings.c, m, n),
        ] {
            let need = batch as u64 * rows as u64 * cols as u64 * 4;
            if binding.range() < need {
                return Err(Error::InvalidInput(format!(
                    "matmul {m}x{n}x{k}: {name} is bound to {} bytes, needs {need}",
                    binding.range()
                )));
            }
        }
        rec.run(
            &self.pipeline,
            bindings,
            push,
            [n.div_ceil(self.block), m.div_ceil(self.block), batch],
        )
    }
}
