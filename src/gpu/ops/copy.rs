use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, copy};
use crate::gpu::{Buffer, Context, Pipeline, Recorder, Spec};

/// `glsl/util/copy.comp`: a vec4 copy inside the compute stream.
pub struct Copy {
    pipeline: Pipeline,
}

/// Grid-stride loops let a bounded grid cover any length.
const MAX_GROUPS: u32 = 4096;

impl Copy {
    /// Builds the copy pipeline (256 invocations per workgroup).
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(Copy {
            pipeline: Pipeline::compute(ctx, &kernels::COPY, &[Spec::u32("local_size_x", 256)])?,
        })
    }

    /// Copies the first `bytes` (a multiple of 16) of `src` into `dst`.
    pub fn record(
        &self,
        rec: &mut Recorder<'_>,
        src: &Buffer,
        dst: &Buffer,
        bytes: u64,
    ) -> Result<()> {
        if !bytes.is_multiple_of(16) || bytes == 0 {
            return Err(Error::InvalidInput(format!(
                "copy kernel moves whole vec4s; {bytes} bytes is not a positive multiple of 16"
            )));
        }
        let n4 = u32::try_from(bytes / 16)
            .map_err(|_| Error::InvalidInput(format!("copy of {bytes} bytes is too large")))?;
        let groups = n4.div_ceil(256).min(MAX_GROUPS);
        rec.run(
            &self.pipeline,
            &copy::Bindings {
                src: src.bind_range(0, bytes),
                dst: dst.bind_range(0, bytes),
            },
            &copy::Push { n4 },
            [groups, 1, 1],
        )
    }
}
