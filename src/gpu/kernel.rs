//! What `build.rs` knows about each compiled shader, reflected from its SPIR-V.

/// The pipeline stage a shader runs in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Compute,
    Vertex,
    Fragment,
}

/// The kind of resource a binding expects.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BindingKind {
    StorageBuffer,
    UniformBuffer,
    StorageImage,
    SampledImage,
    CombinedImageSampler,
}

/// How the shader touches a binding; the recorder derives its barriers from this.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    ReadOnly,
    WriteOnly,
    ReadWrite,
}

impl Access {
    pub fn reads(self) -> bool {
        self != Access::WriteOnly
    }

    pub fn writes(self) -> bool {
        self != Access::ReadOnly
    }
}

/// One descriptor binding in set 0.
#[derive(Clone, Copy, Debug)]
pub struct BindingInfo {
    pub binding: u32,
    /// The GLSL block name, used in error messages.
    pub name: &'static str,
    pub kind: BindingKind,
    pub access: Access,
}

/// A specialization constant the shader declares.
#[derive(Clone, Copy, Debug)]
pub struct SpecConstantInfo {
    pub id: u32,
    pub name: &'static str,
}

/// A compiled shader and its reflected interface.
#[derive(Debug)]
pub struct KernelInfo {
    /// Path under `glsl/` without the extension, e.g. `linalg/matmul_tiled`.
    pub name: &'static str,
    pub stage: Stage,
    /// Bindings sorted by binding number.
    pub bindings: &'static [BindingInfo],
    pub push_constant_size: usize,
    /// The workgroup size the shader declares; specialization may override it.
    pub workgroup_size: [u32; 3],
    pub spec_constants: &'static [SpecConstantInfo],
    /// Optional SPIR-V capabilities the device must support.
    pub capabilities: &'static [&'static str],
    pub spirv: &'static [u32],
}

impl KernelInfo {
    /// The kernel's file name without the folder, as the profiler shows it.
    pub fn short_name(&self) -> &'static str {
        self.name.rsplit('/').next().unwrap_or(self.name)
    }
}

/// One constant per shader under `glsl/`, named after its file (`MATMUL_TILED`, `GBUFFER_VERT`).
pub mod kernels {
    use super::*;
    include!(concat!(env!("OUT_DIR"), "/kernels.rs"));
}
