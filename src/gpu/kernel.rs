//! What `build.rs` knows about each compiled shader, reflected from its SPIR-V, and the typed
//! dispatch that its generated interfaces feed.

use crate::error::{Error, Result};
use crate::gpu::{Binding, Pipeline, Recorder};

/// The pipeline stage a shader runs in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// A compute shader (`.comp`), run by dispatches.
    Compute,
    /// A vertex shader (`.vert`) of a graphics pipeline.
    Vertex,
    /// A fragment shader (`.frag`) of a graphics pipeline.
    Fragment,
}

/// The kind of resource a binding expects.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BindingKind {
    /// A storage buffer (`buffer` block), read and/or written.
    StorageBuffer,
    /// A uniform buffer (`uniform` block), read only.
    UniformBuffer,
    /// A storage image (`image2D` and kin), loaded and/or stored.
    StorageImage,
    /// A sampled image without a sampler (`texture2D`).
    SampledImage,
    /// A combined image sampler (`sampler2D`).
    CombinedImageSampler,
}

/// How the shader touches a binding; the recorder derives its barriers from this.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Declared `readonly`: the dispatch only reads it.
    ReadOnly,
    /// Declared `writeonly`: the dispatch only writes it.
    WriteOnly,
    /// Neither qualifier: the dispatch may read and write it.
    ReadWrite,
}

impl Access {
    /// Whether the shader may read the binding (anything but `WriteOnly`).
    pub fn reads(self) -> bool {
        self != Access::WriteOnly
    }

    /// Whether the shader may write the binding (anything but `ReadOnly`).
    pub fn writes(self) -> bool {
        self != Access::ReadOnly
    }
}

/// One descriptor binding in set 0.
#[derive(Clone, Copy, Debug)]
pub struct BindingInfo {
    /// Binding number in descriptor set 0 (`layout(binding = N)`).
    pub binding: u32,
    /// The GLSL block name, used in error messages.
    pub name: &'static str,
    /// Kind of descriptor the shader declares there.
    pub kind: BindingKind,
    /// How the shader touches it, from its `readonly` / `writeonly` qualifiers.
    pub access: Access,
}

/// A specialization constant the shader declares.
#[derive(Clone, Copy, Debug)]
pub struct SpecConstantInfo {
    /// Specialization constant id (`layout(constant_id = N)`).
    pub id: u32,
    /// GLSL name of the constant, or `local_size_x`/`_y`/`_z` for a workgroup-size constant.
    pub name: &'static str,
}

/// A compiled shader and its reflected interface.
#[derive(Debug)]
pub struct KernelInfo {
    /// Path under `glsl/` without the extension, e.g. `linalg/matmul_tiled`; a variant (a
    /// `// variant: MACRO` line of the shader, built with MACRO defined) adds `.macro`, e.g.
    /// `vgg/conv3x3.shared_weights`.
    pub name: &'static str,
    /// The kernel whose generated interface (`kernels::<kernel>::Bindings` and `Push`) this one
    /// is dispatched with: its own name, or for a variant the base kernel's.
    pub interface: &'static str,
    /// Stage the shader runs in.
    pub stage: Stage,
    /// Bindings sorted by binding number.
    pub bindings: &'static [BindingInfo],
    /// Size of the push-constant block in bytes; 0 when the shader declares none.
    pub push_constant_size: usize,
    /// The workgroup size the shader declares; specialization may override it.
    pub workgroup_size: [u32; 3],
    /// Specialization constants sorted by id.
    pub spec_constants: &'static [SpecConstantInfo],
    /// Optional SPIR-V capabilities the device must support.
    pub capabilities: &'static [&'static str],
    /// SPIR-V module as 32-bit words, embedded at build time.
    pub spirv: &'static [u32],
}

impl KernelInfo {
    /// The kernel's file name without the folder, as the profiler shows it.
    pub fn short_name(&self) -> &'static str {
        self.name.rsplit('/').next().unwrap_or(self.name)
    }
}

/// The generated interface of one compute kernel: `kernels::<kernel>::Bindings`, whose named fields
/// list the kernel's buffers in binding order, with its `Push` block.
///
/// Buffers and push values are given by name, and the push block is the kernel's own type:
///
/// ```no_run
/// use stylecity::gpu::kernels::matmul_tiled;
/// use stylecity::gpu::{Buffer, Pipeline, Recorder};
///
/// fn square(rec: &mut Recorder<'_>, pipe: &Pipeline, x: &Buffer, y: &Buffer) -> stylecity::Result<()> {
///     let bindings = matmul_tiled::Bindings { a: x.bind(), b: x.bind(), c: y.bind() };
///     let push = matmul_tiled::Push { m: 4, n: 4, k: 4, accumulate: 0 };
///     rec.run(pipe, &bindings, &push, [1, 1, 1])
/// }
/// ```
///
/// The same dispatch with another kernel's push block does not build:
///
/// ```compile_fail
/// use stylecity::gpu::kernels::{copy, matmul_tiled};
/// use stylecity::gpu::{Buffer, Pipeline, Recorder};
///
/// fn square(rec: &mut Recorder<'_>, pipe: &Pipeline, x: &Buffer, y: &Buffer) -> stylecity::Result<()> {
///     let bindings = matmul_tiled::Bindings { a: x.bind(), b: x.bind(), c: y.bind() };
///     let push = copy::Push { n4: 4 };
///     rec.run(pipe, &bindings, &push, [1, 1, 1])
/// }
/// ```
pub trait KernelBindings<'a> {
    /// Kernel the bindings belong to; [`Recorder::run`] refuses a pipeline built from another
    /// (a variant of this kernel is accepted).
    const KERNEL: &'static KernelInfo;
    /// Kernel's push-constant block (`()` when it has none), laid out at the SPIR-V offsets.
    type Push: bytemuck::NoUninit;
    /// The bindings in binding order, as [`Recorder::dispatch`] takes them.
    type Slots: AsRef<[Binding<'a>]>;
    /// Gathers the named fields into [`Self::Slots`], the form [`Recorder::dispatch`] takes.
    fn slots(&self) -> Self::Slots;
}

impl Recorder<'_> {
    /// Runs `pipeline` over `groups` workgroups with the generated bindings and push constants of
    /// its kernel, so that neither the binding order nor the push layout can be mixed up. The
    /// checks of [`Recorder::dispatch`] apply, and `pipeline` must be built from `B::KERNEL`.
    pub fn run<'b, B: KernelBindings<'b>>(
        &mut self,
        pipeline: &Pipeline,
        bindings: &B,
        push: &B::Push,
        groups: [u32; 3],
    ) -> Result<()> {
        same_kernel::<B>(pipeline)?;
        self.dispatch(pipeline, bindings.slots().as_ref(), push, groups)
    }

    /// Like [`Recorder::run`], sized in invocations as [`Recorder::dispatch_threads`] is.
    pub fn run_threads<'b, B: KernelBindings<'b>>(
        &mut self,
        pipeline: &Pipeline,
        bindings: &B,
        push: &B::Push,
        threads: [u32; 3],
    ) -> Result<()> {
        same_kernel::<B>(pipeline)?;
        self.dispatch_threads(pipeline, bindings.slots().as_ref(), push, threads)
    }
}

/// Kernel names are their unique paths under `glsl/`; the constants' addresses are not
/// guaranteed unique, so the names are compared. A variant takes its base kernel's bindings.
fn same_kernel<'b, B: KernelBindings<'b>>(pipeline: &Pipeline) -> Result<()> {
    let built = pipeline.info();
    if built.interface != B::KERNEL.name {
        return Err(Error::Kernel {
            kernel: built.name,
            msg: format!("dispatched with the bindings of {}", B::KERNEL.name),
        });
    }
    Ok(())
}

/// One constant per shader under `glsl/`, named after its file (`MATMUL_TILED`, `GBUFFER_VERT`),
/// and per variant (`CONV3X3_SHARED_WEIGHTS`), and one module per shader with its generated
/// interface (`matmul_tiled::Push`, `matmul_tiled::Bindings`), which its variants share.
pub mod kernels {
    use super::*;
    include!(concat!(env!("OUT_DIR"), "/kernels.rs"));
}
