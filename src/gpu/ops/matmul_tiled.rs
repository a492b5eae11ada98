use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, matmul_tiled};
use crate::gpu::{Context, Pipeline, Recorder, Spec};

/// `glsl/linalg/matmul_tiled.comp`: C (+)= op(A)·op(B) for packed row-major f32 matrices.
pub struct MatmulTiled {
    pipeline: Pipeline,
    blocking: Blocking,
    /// Made by [`MatmulTiled::long_k`], whose `LONG_K` build can only add into C: a product
    /// that would overwrite C is refused on every device, not only where that build runs.
    accumulates_only: bool,
}

/// How a build divides C among workgroups.
enum Blocking {
    /// `block`×`block` outputs a workgroup, through shared tiles.
    Tiled { block: u32 },
    /// The `LONG_K` build: a workgroup is one subgroup of `lanes`, owning [`LONG_K_ROWS`] rows by
    /// 4 columns a lane over [`LONG_K_CHUNK`] of K.
    LongK { lanes: u32 },
}

/// Rows of C a `LONG_K` workgroup owns: each k's A values come from one scalar fetch by each of
/// this many lanes.
const LONG_K_ROWS: u32 = 8;
/// The stretch of K one `LONG_K` workgroup sums: long enough that the float atomics adding the
/// chunks into C cost little beside the sums, short enough that a 16k-sample batch spreads
/// over 16 chunks a block of C.
const LONG_K_CHUNK: u32 = 1024;

impl MatmulTiled {
    /// 16×16 threads with 4×4 outputs each: a 64×64 block of C per workgroup, 8 KiB of shared
    /// tiles. `trans_a`: A is stored as `[K, M]`; `trans_b`: B is stored as `[N, K]`.
    pub fn new(ctx: &Arc<Context>, trans_a: bool, trans_b: bool) -> Result<Self> {
        Self::with_tiles(ctx, trans_a, trans_b, 16)
    }

    /// `threads`² invocations per workgroup, each computing 4×4 outputs. Small blocks keep more
    /// workgroups busy on products with few outputs (where [`MatmulTiled::long_k`] falls back
    /// to this build).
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
            blocking: Blocking::Tiled { block: threads * 4 },
            accumulates_only: false,
        })
    }

    /// For products with few outputs and a long K that always accumulate, such as weight
    /// gradients summed over a batch: the `LONG_K` build where the device prefers shared loads
    /// ([`Context::prefers_shared_loads`]) and has float atomics, else [`MatmulTiled::with_tiles`]
    /// with `threads`.
    pub fn long_k(ctx: &Arc<Context>, trans_a: bool, trans_b: bool, threads: u32) -> Result<Self> {
        // Shared loads need subgroups of a multiple of 8 (`subgroup_broadcast`), so a
        // workgroup of one subgroup has the LONG_K_ROWS lanes that fetch the rows.
        let lanes = ctx.info().subgroup_size;
        if !(ctx.prefers_shared_loads() && ctx.info().features.float32_atomic_add) {
            return Ok(MatmulTiled {
                accumulates_only: true,
                ..Self::with_tiles(ctx, trans_a, trans_b, threads)?
            });
        }
        let pipeline = Pipeline::compute(
            ctx,
            &kernels::MATMUL_TILED_LONG_K,
            &[
                Spec::u32("local_size_x", lanes),
                Spec::u32("local_size_y", 1),
                Spec::bool("TRANS_A", trans_a),
                Spec::bool("TRANS_B", trans_b),
                Spec::u32("ROWS", LONG_K_ROWS),
                Spec::u32("KCHUNK", LONG_K_CHUNK),
            ],
        )?;
        Ok(MatmulTiled {
            pipeline,
            blocking: Blocking::LongK { lanes },
            accumulates_only: true,
        })
    }

    /// The build this product runs (`linalg/matmul_tiled` or `linalg/matmul_tiled.long_k`; a
    /// profile shows the part after the folder).
    pub fn kernel(&self) -> &'static str {
        self.pipeline.info().name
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
        if self.accumulates_only && push.accumulate == 0 {
            return Err(Error::InvalidInput(
                "the long-K matmul adds its chunks into C, so it only accumulates".into(),
            ));
        }
        let groups = match self.blocking {
            Blocking::Tiled { block } => [n.div_ceil(block), m.div_ceil(block), batch],
            Blocking::LongK { lanes } => [
                n.div_ceil(4 * lanes),
                m.div_ceil(LONG_K_ROWS),
                batch * k.div_ceil(LONG_K_CHUNK),
            ],
        };
        rec.run(&self.pipeline, bindings, push, groups)
    }
}
