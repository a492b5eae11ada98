//! The G-buffer rasteriser, view planning and preview renders.
//!
//! - [`camera`]: Vulkan-convention cameras and frustum tests.
//! - [`gbuffer`]: the graphics pipeline that renders UV/region/triangle/semantic/depth targets,
//!   streaming chunks under a GPU memory budget.
//! - [`mod@plan`]: pivot views, Bezier novel views and progressive levels (paper §3.1, §3.3).
//! - [`sampler`]: the one bilinear texture sampler (wrap modes, colour space).
//! - [`preview`]: texture shading of a G-buffer and contact sheets.

pub mod camera;
pub mod gbuffer;
pub mod plan;
pub mod preview;
pub mod sampler;

pub use camera::Camera;
pub use gbuffer::{GBuffer, GBufferRenderer, ViewStats, BACKGROUND};
pub use plan::{plan, PlanConfig, View, ViewPlan};
