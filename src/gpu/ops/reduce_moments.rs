//! Per-row count, mean and variance on the GPU: each pass folds [`PER_GROUP`] items per
//! workgroup into one (count, mean, M2) partial, and passes repeat until one partial per row
//! is left.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, reduce_moments};
use crate::gpu::{Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};

/// `glsl/reduce/reduce_moments.comp`: per-row count, mean and variance of a `[rows][n]` f32 array,
/// in as many passes as it takes, over buffers of any size (bound in windows when they exceed
/// the device's storage range).
pub struct ReduceMoments {
    values: Pipeline,
    partials: Pipeline,
}

/// Invocations per workgroup (`local_size_x`).
pub const WORKGROUP: u32 = 256;
/// Values each invocation folds before the workgroup combines them (`ITEMS`).
pub const ITEMS: u32 = 4;
/// Items one workgroup reduces to one partial.
pub const PER_GROUP: u32 = WORKGROUP * ITEMS;

/// The moments of one row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Moments {
    /// Number of values reduced in the row.
    pub count: f64,
    /// Arithmetic mean of the row's values.
    pub mean: f64,
    /// Population variance (M2 / count).
    pub variance: f64,
}

impl Moments {
    /// Reads the (count, mean, M2) triplets the reduction leaves, one per row.
    pub fn from_partials(partials: &[f32]) -> Vec<Moments> {
        partials
            .chunks_exact(3)
            .map(|p| Moments {
                count: p[0] as f64,
                mean: p[1] as f64,
                variance: if p[0] > 0.0 {
                    (p[2] / p[0]) as f64
                } else {
                    0.0
                },
            })
            .collect()
    }

    /// Sum of the row's values, recovered as mean × count.
    pub fn sum(&self) -> f64 {
        self.mean * self.count
    }
}

impl ReduceMoments {
    /// Builds the two pipelines: one that reads raw f32 values and one that merges
    /// (count, mean, M2) partials.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        let make = |partials| {
            Pipeline::compute(
                ctx,
                &kernels::REDUCE_MOMENTS,
                &[
                    Spec::u32("local_size_x", WORKGROUP),
                    Spec::u32("ITEMS", ITEMS),
                    Spec::bool("INPUT_PARTIALS", partials),
                ],
            )
        };
        Ok(ReduceMoments {
            values: make(false)?,
            partials: make(true)?,
        })
    }

    /// Records the reduction of `rows` rows of `n` floats starting at byte `offset` of `src`
    /// (a multiple of 4). Returns a buffer of `rows` (count, mean, M2) triplets.
    pub fn record(
        &self,
        rec: &mut Recorder<'_>,
        src: &Buffer,
        offset: u64,
        rows: u32,
        n: u32,
    ) -> Result<Buffer> {
        if rows == 0 || n == 0 || !offset.is_multiple_of(4) {
            return Err(Error::InvalidInput(format!(
                "moments of {rows}x{n} floats at byte {offset}: need rows, n >= 1 and a 4-byte aligned offset"
            )));
        }
        src.check_range(offset, rows as u64 * n as u64 * 4)?;
        let ctx = rec.context().clone();
        let info = ctx.info();
        let align = info.min_storage_buffer_offset_alignment.max(4);
        let max_groups = info.max_workgroup_count;
        // Leave room for the alignment slack in front of every window.
        let max_floats = (info.max_storage_buffer_range - align) / 4;

        let chunks = n.div_ceil(PER_GROUP);
        let mut cur = Buffer::new(
            &ctx,
            "moments partials",
            BufferDesc::storage(rows as u64 * chunks as u64 * 12),
        )?;
        let window = |start_byte: u64| {
            let aligned = start_byte / align * align;
            (aligned, ((start_byte - aligned) / 4) as u32)
        };

        if n as u64 <= max_floats && chunks <= max_groups[0] {
            // Whole rows per window.
            let rows_per = (max_floats / n as u64).min(max_groups[1] as u64) as u32;
            for r0 in (0..rows).step_by(rows_per as usize) {
                let count = rows_per.min(rows - r0);
                let (aligned, first) = window(offset + r0 as u64 * n as u64 * 4);
                let range = first as u64 * 4 + count as u64 * n as u64 * 4;
                rec.run(
                    &self.values,
                    &reduce_moments::Bindings {
                        src: src.bind_range(aligned, range),
                        dst: cur.bind(),
                    },
                    &reduce_moments::Push {
                        n,
                        src_first: first,
                        src_row_stride: n,
                        dst_first: r0 * chunks,
                        dst_row_stride: chunks,
                    },
                    [chunks, count, 1],
                )?;
            }
        } else {
            // Rows longer than a binding: whole-workgroup segments of each row.
            let seg_groups = ((max_floats / PER_GROUP as u64) as u32).min(max_groups[0]);
            let seg = seg_groups * PER_GROUP;
            for r in 0..rows {
                for s0 in (0..n).step_by(seg as usize) {
                    let len = seg.min(n - s0);
                    let (aligned, first) = window(offset + (r as u64 * n as u64 + s0 as u64) * 4);
                    rec.run(
                        &self.values,
                        &reduce_moments::Bindings {
                            src: src.bind_range(aligned, first as u64 * 4 + len as u64 * 4),
                            dst: cur.bind(),
                        },
                        &reduce_moments::Push {
                            n: len,
                            src_first: first,
                            src_row_stride: 0,
                            dst_first: r * chunks + s0 / PER_GROUP,
                            dst_row_stride: 0,
                        },
                        [len.div_ceil(PER_GROUP), 1, 1],
                    )?;
                }
            }
        }

        let mut count = chunks;
        while count > 1 {
            let next_count = count.div_ceil(PER_GROUP);
            let next = Buffer::new(
                &ctx,
                "moments partials",
                BufferDesc::storage(rows as u64 * next_count as u64 * 12),
            )?;
            for r0 in (0..rows).step_by(max_groups[1] as usize) {
                let block = max_groups[1].min(rows - r0);
                rec.run(
                    &self.partials,
                    &reduce_moments::Bindings {
                        src: cur.bind(),
                        dst: next.bind(),
                    },
                    &reduce_moments::Push {
                        n: count,
                        src_first: r0 * count * 3,
                        src_row_stride: count,
                        dst_first: r0 * next_count,
                        dst_row_stride: next_count,
                    },
                    [next_count, block, 1],
                )?;
            }
            cur = next;
            count = next_count;
        }
        Ok(cur)
    }
}
