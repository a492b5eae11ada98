//! Host sides of the general-purpose kernels: each owns its pipelines and records its dispatches.

mod copy;
mod matmul_tiled;
pub mod reduce_moments;

pub use copy::Copy;
pub use matmul_tiled::MatmulTiled;
pub use reduce_moments::{Moments, ReduceMoments};
