//! The Vulkan layer: context, resources, pipelines, the command recorder and the profiler.

mod buffer;
mod context;
mod image;
pub mod kernel;
pub mod ops;
mod pipeline;
pub mod profiler;
mod recorder;
pub mod tuning;

pub use buffer::{Buffer, BufferDesc};
pub use context::{Context, ContextOptions, DeviceInfo, Features};
pub use image::{Image, ImageDesc};
pub use kernel::kernels;
pub use pipeline::{GraphicsDesc, GraphicsTargets, Pipeline, Spec, VertexAttribute};
pub use recorder::{Attachment, Binding, DrawCall, Recorder};
