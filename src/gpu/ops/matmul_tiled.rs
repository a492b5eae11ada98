use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{kernels, Buffer, Context, Pipeline, Recorder, Spec};

/// `glsl/linalg/matmul_tiled.comp`: C (+)= op(A)·op(B) for packed row-major f32 matrices.
pub struct MatmulTiled {
    pipeline: Pipeline,
    block: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Push {
    m: u32,
    n: u32,
    k: u32,
    accumulate: u32,
}

/// 16×16 threads with 4×4 outputs each: a 64×64 block of C per workgroup, 8 KiB of shared tiles.
const THREADS: u32 = 16;
const PER_THREAD: u32 = 4;
const DEPTH: u32 = 16;

impl MatmulTiled {
    /// `trans_a`: A is stored as [K,M]; `trans_b`: B is stored as [N,K].
    pub fn new(ctx: &Arc<Context>, trans_a: bool, trans_b: bool) -> Result<Self> {
        let pipeline = Pipeline::compute(
            ctx,
            &kernels::MATMUL_TILED,
            &[
                Spec::u32("local_size_x", THREADS),
                Spec::u32("local_size_y", THREADS),
                Spec::u32("TM", PER_THREAD),
                Spec::u32("TN", PER_THREAD),
                Spec::u32("TK", DEPTH),
                Spec::bool("TRANS_A", trans_a),
                Spec::bool("TRANS_B", trans_b),
            ],
        )?;
        Ok(MatmulTiled {
            pipeline,
            block: [THREADS * PER_THREAD, THREADS * PER_THREAD],
        })
    }

    /// Records C[m,n] = op(A)[m,k]·op(B)[k,n], or C += … when `accumulate`.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        rec: &mut Recorder<'_>,
        a: &Buffer,
        b: &Buffer,
        c: &Buffer,
        m: u32,
        n: u32,
        k: u32,
        accumulate: bool,
    ) -> Result<()> {
        if m == 0 || n == 0 || k == 0 {
            return Err(Error::InvalidInput(format!(
                "matmul of {m}x{k} by {k}x{n}: every dimension must be at least 1"
            )));
        }
        let bytes = |r: u32, s: u32| r as u64 * s as u64 * 4;
        rec.dispatch(
            &self.pipeline,
            &[
                a.bind_range(0, bytes(m, k)),
                b.bind_range(0, bytes(k, n)),
                c.bind_range(0, bytes(m, n)),
            ],
            &Push {
                m,
                n,
                k,
                accumulate: accumulate as u32,
            },
            [n.div_ceil(self.block[1]), m.div_ceil(self.block[0]), 1],
        )
    }
}
