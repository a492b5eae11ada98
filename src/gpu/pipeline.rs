//! Compute pipelines built from the reflected kernel table, with checked specialization.

use std::sync::Arc;

use ash::vk;

use crate::error::{Error, Result, VkResultExt};
use crate::gpu::kernel::{BindingKind, KernelInfo, Stage};
use crate::gpu::Context;

/// A specialization constant value, given by the name the shader declares it with.
#[derive(Clone, Copy, Debug)]
pub struct Spec {
    /// Constant name as declared in GLSL (`local_size_x`/`_y`/`_z` set the workgroup size).
    pub name: &'static str,
    /// Raw 32 bits of the value: a u32, a bool as 0 or 1, or an f32's bit pattern.
    pub bits: u32,
}

impl Spec {
    /// An unsigned integer constant (workgroup sizes, tile sizes, item counts).
    pub fn u32(name: &'static str, value: u32) -> Spec {
        Spec { name, bits: value }
    }

    /// A boolean constant, passed as 0 or 1.
    pub fn bool(name: &'static str, value: bool) -> Spec {
        Spec {
            name,
            bits: value as u32,
        }
    }

    /// A float constant, passed by its bit pattern.
    pub fn f32(name: &'static str, value: f32) -> Spec {
        Spec {
            name,
            bits: value.to_bits(),
        }
    }
}

/// The Vulkan pipeline and its layouts, shared between the `Pipeline` and the submissions that
/// bind it (see `BufferMemory`), so that they are destroyed only after the last fence.
pub(crate) struct PipelineObjects {
    ctx: Arc<Context>,
    set_layout: vk::DescriptorSetLayout,
    layout: vk::PipelineLayout,
    raw: vk::Pipeline,
}

/// A compute or graphics pipeline with its descriptor-set and push-constant layouts, freed on
/// drop once no pending submission binds it.
pub struct Pipeline {
    objects: Arc<PipelineObjects>,
    /// The compute kernel, or the vertex shader of a graphics pipeline.
    info: &'static KernelInfo,
    /// Stages the push-constant block is visible to.
    push_stages: vk::ShaderStageFlags,
    push_size: usize,
    graphics: Option<GraphicsTargets>,
    workgroup_size: [u32; 3],
    /// [`Pipeline::build_sum`].
    build_sum: u32,
}

fn descriptor_type(kind: BindingKind) -> vk::DescriptorType {
    match kind {
        BindingKind::StorageBuffer => vk::DescriptorType::STORAGE_BUFFER,
        BindingKind::UniformBuffer => vk::DescriptorType::UNIFORM_BUFFER,
        BindingKind::StorageImage => vk::DescriptorType::STORAGE_IMAGE,
        BindingKind::SampledImage => vk::DescriptorType::SAMPLED_IMAGE,
        BindingKind::CombinedImageSampler => vk::DescriptorType::COMBINED_IMAGE_SAMPLER,
    }
}

impl Pipeline {
    /// Builds the compute pipeline of `info`, specialised with `specs`. Unknown constant names,
    /// workgroups over the device limits and missing device features are refused here, before
    /// anything reaches the driver.
    pub fn compute(
        ctx: &Arc<Context>,
        info: &'static KernelInfo,
        specs: &[Spec],
    ) -> Result<Pipeline> {
        let err = |msg: String| Error::Kernel {
            kernel: info.name,
            msg,
        };
        if info.stage != Stage::Compute {
            return Err(err("not a compute shader".into()));
        }
        ctx.check_capabilities(info.name, info.capabilities)?;
        let limits = ctx.info();
        if info.push_constant_size as u32 > limits.max_push_constants_bytes {
            return Err(err(format!(
                "{} bytes of push constants exceed the device's {}",
                info.push_constant_size, limits.max_push_constants_bytes
            )));
        }

        let mut workgroup_size = info.workgroup_size;
        let mut entries = Vec::new();
        let mut data = Vec::new();
        for spec in specs {
            let decl = info
                .spec_constants
                .iter()
                .find(|s| s.name == spec.name)
                .ok_or_else(|| {
                    let known: Vec<_> = info.spec_constants.iter().map(|s| s.name).collect();
                    err(format!(
                        "no specialization constant {}; it has {}",
                        spec.name,
                        known.join(", ")
                    ))
                })?;
            if let Some(axis) = ["local_size_x", "local_size_y", "local_size_z"]
                .iter()
                .position(|n| *n == spec.name)
            {
                workgroup_size[axis] = spec.bits;
            }
            entries.push(
                vk::SpecializationMapEntry::default()
                    .constant_id(decl.id)
                    .offset((data.len() * 4) as u32)
                    .size(4),
            );
            data.push(spec.bits);
        }
        let mut sum = crc32fast::Hasher::new();
        sum.update(bytemuck::cast_slice(info.spirv));
        for (entry, bits) in entries.iter().zip(&data) {
            sum.update(bytemuck::cast_slice(&[entry.constant_id, *bits]));
        }
        let build_sum = sum.finalize();
        let invocations: u64 = workgroup_size.iter().map(|&v| v as u64).product();
        if workgroup_size.contains(&0)
            || invocations > limits.max_workgroup_invocations as u64
            || workgroup_size
                .iter()
                .zip(limits.max_workgroup_size)
                .any(|(&w, max)| w > max)
        {
            return Err(err(format!(
                "workgroup size {workgroup_size:?} is outside the device limits ({:?}, {} invocations)",
                limits.max_workgroup_size, limits.max_workgroup_invocations
            )));
        }

        let device = ctx.device();
        let bindings: Vec<_> = info
            .bindings
            .iter()
            .map(|b| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(b.binding)
                    .descriptor_type(descriptor_type(b.kind))
                    .descriptor_count(1)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        let set_info = vk::DescriptorSetLayoutCreateInfo::default().bindings(&bindings);
        // SAFETY: valid create infos throughout; each object is destroyed in Drop or on the
        // error path below.
        let set_layout = unsafe { device.create_descriptor_set_layout(&set_info, None) }
            .vk("vkCreateDescriptorSetLayout")?;
        let ranges = [vk::PushConstantRange::default()
            .stage_flags(vk::ShaderStageFlags::COMPUTE)
            .size(info.push_constant_size as u32)];
        let set_layouts = [set_layout];
        let mut layout_info = vk::PipelineLayoutCreateInfo::default().set_layouts(&set_layouts);
        if info.push_constant_size > 0 {
            layout_info = layout_info.push_constant_ranges(&ranges);
        }
        let cleanup = |layout: Option<vk::PipelineLayout>, module: Option<vk::ShaderModule>| {
            // SAFETY: these objects were created above and are not in use.
            unsafe {
                if let Some(m) = module {
                    device.destroy_shader_module(m, None);
                }
                if let Some(l) = layout {
                    device.destroy_pipeline_layout(l, None);
                }
                device.destroy_descriptor_set_layout(set_layout, None);
            }
        };
        // SAFETY: the layout info refers to the set layout created above.
        let layout = match unsafe { device.create_pipeline_layout(&layout_info, None) } {
            Ok(l) => l,
            Err(e) => {
                cleanup(None, None);
                return Err(Error::Vulkan {
                    call: "vkCreatePipelineLayout",
                    result: e,
                });
            }
        };
        let module_info = vk::ShaderModuleCreateInfo::default().code(info.spirv);
        // SAFETY: the code is the SPIR-V that build.rs compiled and reflected.
        let module = match unsafe { device.create_shader_module(&module_info, None) } {
            Ok(m) => m,
            Err(e) => {
                cleanup(Some(layout), None);
                return Err(Error::Vulkan {
                    call: "vkCreateShaderModule",
                    result: e,
                });
            }
        };
        let data_bytes: &[u8] = bytemuck::cast_slice(&data);
        let spec_info = vk::SpecializationInfo::default()
            .map_entries(&entries)
            .data(data_bytes);
        let stage = vk::PipelineShaderStageCreateInfo::default()
            .stage(vk::ShaderStageFlags::COMPUTE)
            .module(module)
            .name(c"main")
            .specialization_info(&spec_info);
        let create = [vk::ComputePipelineCreateInfo::default()
            .stage(stage)
            .layout(layout)];
        // SAFETY: the create info refers to the module, layout and specialization data above,
        // which outlive the call; the constant ids come from the kernel's reflection.
        let result =
            unsafe { device.create_compute_pipelines(vk::PipelineCache::null(), &create, None) };
        // SAFETY: the module is no longer needed once the pipeline exists (or failed).
        unsafe { device.destroy_shader_module(module, None) };
        let raw = match result {
            Ok(p) => p[0],
            Err((_, e)) => {
                cleanup(Some(layout), None);
                return Err(Error::Vulkan {
                    call: "vkCreateComputePipelines",
                    result: e,
                });
            }
        };
        Ok(Pipeline {
            objects: Arc::new(PipelineObjects {
                ctx: ctx.clone(),
                set_layout,
                layout,
                raw,
            }),
            info,
            push_stages: vk::ShaderStageFlags::COMPUTE,
            push_size: info.push_constant_size,
            graphics: None,
            workgroup_size,
            build_sum,
        })
    }

    /// A checksum of the SPIR-V and specialisation constants the pipeline was built from (of
    /// both shaders for a graphics pipeline): a kernel's measured speed holds for its build.
    pub fn build_sum(&self) -> u32 {
        self.build_sum
    }

    /// Reflected kernel it was built from (the vertex shader for a graphics pipeline).
    pub fn info(&self) -> &'static KernelInfo {
        self.info
    }

    /// The workgroup size after specialization.
    pub fn workgroup_size(&self) -> [u32; 3] {
        self.workgroup_size
    }

    /// Raw Vulkan pipeline handle.
    pub fn raw(&self) -> vk::Pipeline {
        self.objects.raw
    }

    /// Pipeline layout: descriptor set 0 and the push-constant range.
    pub fn layout(&self) -> vk::PipelineLayout {
        self.objects.layout
    }

    pub(crate) fn set_layout(&self) -> vk::DescriptorSetLayout {
        self.objects.set_layout
    }

    /// Context whose device owns the pipeline.
    pub fn context(&self) -> &Arc<Context> {
        &self.objects.ctx
    }

    /// What a submission holds on to until its fence.
    pub(crate) fn objects(&self) -> &Arc<PipelineObjects> {
        &self.objects
    }

    /// Refuses a pipeline built on another context, whose handles mean nothing to `ctx`'s device.
    pub(crate) fn check_context(&self, ctx: &Context) -> Result<()> {
        ctx.check_owner("pipeline", self.info.name, self.context())
    }

    pub(crate) fn push_stages(&self) -> vk::ShaderStageFlags {
        self.push_stages
    }

    /// The size of the push-constant block the layout declares.
    pub(crate) fn layout_push_size(&self) -> usize {
        self.push_size
    }

    /// The attachment formats of a graphics pipeline; `None` for compute.
    pub fn graphics_targets(&self) -> Option<&GraphicsTargets> {
        self.graphics.as_ref()
    }
}

/// One vertex attribute of the single interleaved vertex buffer a graphics pipeline reads.
#[derive(Clone, Copy, Debug)]
pub struct VertexAttribute {
    /// Shader input location (`layout(location = N) in`).
    pub location: u32,
    /// Attribute format, e.g. `R32G32B32_SFLOAT` for a vec3.
    pub format: vk::Format,
    /// Byte offset of the attribute inside one vertex.
    pub offset: u32,
}

/// What a graphics pipeline draws from and into. Triangles are drawn without culling (scenes mix
/// windings and open surfaces) with a less-than depth test that writes depth.
#[derive(Clone, Copy, Debug)]
pub struct GraphicsDesc<'a> {
    /// Bytes from one vertex to the next in the vertex buffer.
    pub vertex_stride: u32,
    /// Attributes read from each vertex; together they must feed every vertex-shader input.
    pub attributes: &'a [VertexAttribute],
    /// Formats of the colour attachments, in fragment-output location order.
    pub color_formats: &'a [vk::Format],
    /// Depth attachment format; `None` draws without a depth test.
    pub depth_format: Option<vk::Format>,
}

/// The attachment formats a graphics pipeline was built for; draws are checked against them.
#[derive(Clone, Debug)]
pub struct GraphicsTargets {
    /// Formats of the colour attachments, in fragment-output location order.
    pub color_formats: Vec<vk::Format>,
    /// Depth attachment format; `None` when the pipeline has no depth test.
    pub depth_format: Option<vk::Format>,
}

impl Pipeline {
    /// Builds a graphics pipeline for dynamic rendering (Vulkan 1.3) from a vertex and a fragment
    /// shader. Both stages see one push-constant block (the larger of the two declared sizes);
    /// descriptor bindings are not supported here, so shaders that declare any are refused.
    /// `desc.attributes` must feed every vertex-shader input and `desc.color_formats` match the
    /// fragment outputs (the reflection does not record stage interfaces; the validation layer
    /// checks both).
    pub fn graphics(
        ctx: &Arc<Context>,
        vert: &'static KernelInfo,
        frag: &'static KernelInfo,
        desc: &GraphicsDesc<'_>,
    ) -> Result<Pipeline> {
        let err = |msg: String| Error::Kernel {
            kernel: vert.name,
            msg,
        };
        if vert.stage != Stage::Vertex || frag.stage != Stage::Fragment {
            return Err(err(format!(
                "needs a vertex and a fragment shader, got {:?} and {:?}",
                vert.stage, frag.stage
            )));
        }
        if !ctx.features().dynamic_rendering {
            return Err(Error::Unsupported(format!(
                "{} lacks Vulkan 1.3 dynamic rendering, which graphics pipelines use",
                ctx.info().name
            )));
        }
        for k in [vert, frag] {
            ctx.check_capabilities(k.name, k.capabilities)?;
            if !k.bindings.is_empty() {
                return Err(Error::Kernel {
                    kernel: k.name,
                    msg: "graphics pipelines take no descriptor bindings; pass data as vertex \
                          attributes or push constants"
                        .into(),
                });
            }
        }
        let push_size = vert.push_constant_size.max(frag.push_constant_size) as u32;
        if push_size > ctx.info().max_push_constants_bytes {
            return Err(err(format!(
                "{push_size} bytes of push constants exceed the device's {}",
                ctx.info().max_push_constants_bytes
            )));
        }
        let push_stages = vk::ShaderStageFlags::VERTEX | vk::ShaderStageFlags::FRAGMENT;
        let device = ctx.device();
        let ranges = [vk::PushConstantRange::default()
            .stage_flags(push_stages)
            .size(push_size)];
        let mut layout_info = vk::PipelineLayoutCreateInfo::default();
        if push_size > 0 {
            layout_info = layout_info.push_constant_ranges(&ranges);
        }
        // SAFETY: valid create infos throughout; every object is destroyed in Drop or on the
        // error paths below.
        let layout = unsafe { device.create_pipeline_layout(&layout_info, None) }
            .vk("vkCreatePipelineLayout")?;
        let mut modules = Vec::new();
        let mut result = Ok(());
        for k in [vert, frag] {
            let info = vk::ShaderModuleCreateInfo::default().code(k.spirv);
            // SAFETY: the code is the SPIR-V that build.rs compiled and reflected.
            match unsafe { device.create_shader_module(&info, None) } {
                Ok(m) => modules.push(m),
                Err(e) => {
                    result = Err(Error::Vulkan {
                        call: "vkCreateShaderModule",
                        result: e,
                    });
                    break;
                }
            }
        }
        let raw = result.and_then(|()| {
            let stages = [
                vk::PipelineShaderStageCreateInfo::default()
                    .stage(vk::ShaderStageFlags::VERTEX)
                    .module(modules[0])
                    .name(c"main"),
                vk::PipelineShaderStageCreateInfo::default()
                    .stage(vk::ShaderStageFlags::FRAGMENT)
                    .module(modules[1])
                    .name(c"main"),
            ];
            let bindings = [vk::VertexInputBindingDescription::default()
                .binding(0)
                .stride(desc.vertex_stride)
                .input_rate(vk::VertexInputRate::VERTEX)];
            let attributes: Vec<_> = desc
                .attributes
                .iter()
                .map(|a| {
                    vk::VertexInputAttributeDescription::default()
                        .location(a.location)
                        .binding(0)
                        .format(a.format)
                        .offset(a.offset)
                })
                .collect();
            let vertex_input = vk::PipelineVertexInputStateCreateInfo::default()
                .vertex_binding_descriptions(&bindings)
                .vertex_attribute_descriptions(&attributes);
            let assembly = vk::PipelineInputAssemblyStateCreateInfo::default()
                .topology(vk::PrimitiveTopology::TRIANGLE_LIST);
            let viewport = vk::PipelineViewportStateCreateInfo::default()
                .viewport_count(1)
                .scissor_count(1);
            let raster = vk::PipelineRasterizationStateCreateInfo::default()
                .polygon_mode(vk::PolygonMode::FILL)
                .cull_mode(vk::CullModeFlags::NONE)
                .front_face(vk::FrontFace::COUNTER_CLOCKWISE)
                .line_width(1.0);
            let multisample = vk::PipelineMultisampleStateCreateInfo::default()
                .rasterization_samples(vk::SampleCountFlags::TYPE_1);
            let depth = vk::PipelineDepthStencilStateCreateInfo::default()
                .depth_test_enable(desc.depth_format.is_some())
                .depth_write_enable(desc.depth_format.is_some())
                .depth_compare_op(vk::CompareOp::LESS);
            // Integer targets cannot blend; every attachment is written whole.
            let blend_attachments: Vec<_> = desc
                .color_formats
                .iter()
                .map(|_| {
                    vk::PipelineColorBlendAttachmentState::default()
                        .color_write_mask(vk::ColorComponentFlags::RGBA)
                })
                .collect();
            let blend =
                vk::PipelineColorBlendStateCreateInfo::default().attachments(&blend_attachments);
            let dynamic_states = [vk::DynamicState::VIEWPORT, vk::DynamicState::SCISSOR];
            let dynamic =
                vk::PipelineDynamicStateCreateInfo::default().dynamic_states(&dynamic_states);
            let mut rendering = vk::PipelineRenderingCreateInfo::default()
                .color_attachment_formats(desc.color_formats)
                .depth_attachment_format(desc.depth_format.unwrap_or(vk::Format::UNDEFINED));
            let create = [vk::GraphicsPipelineCreateInfo::default()
                .push_next(&mut rendering)
                .stages(&stages)
                .vertex_input_state(&vertex_input)
                .input_assembly_state(&assembly)
                .viewport_state(&viewport)
                .rasterization_state(&raster)
                .multisample_state(&multisample)
                .depth_stencil_state(&depth)
                .color_blend_state(&blend)
                .dynamic_state(&dynamic)
                .layout(layout)];
            // SAFETY: every state struct the create info points to lives until the call returns.
            unsafe { device.create_graphics_pipelines(vk::PipelineCache::null(), &create, None) }
                .map(|p| p[0])
                .map_err(|(_, e)| Error::Vulkan {
                    call: "vkCreateGraphicsPipelines",
                    result: e,
                })
        });
        // SAFETY: the modules are no longer needed once the pipeline exists (or failed).
        unsafe {
            for m in modules {
                device.destroy_shader_module(m, None);
            }
        }
        let raw = match raw {
            Ok(p) => p,
            Err(e) => {
                // SAFETY: no pipeline was made with the layout.
                unsafe { device.destroy_pipeline_layout(layout, None) };
                return Err(e);
            }
        };
        Ok(Pipeline {
            objects: Arc::new(PipelineObjects {
                ctx: ctx.clone(),
                // No descriptor sets: destroying a null layout in Drop is a no-op.
                set_layout: vk::DescriptorSetLayout::null(),
                layout,
                raw,
            }),
            info: vert,
            push_stages,
            push_size: push_size as usize,
            graphics: Some(GraphicsTargets {
                color_formats: desc.color_formats.to_vec(),
                depth_format: desc.depth_format,
            }),
            workgroup_size: [1; 3],
            build_sum: crc32fast::hash(bytemuck::cast_slice(&[vert.spirv, frag.spirv].concat())),
        })
    }
}

impl Drop for PipelineObjects {
    fn drop(&mut self) {
        // SAFETY: every submission that bound the pipeline holds this object until its fence
        // has signalled, so no command can use it any more.
        unsafe {
            let d = self.ctx.device();
            d.destroy_pipeline(self.raw, None);
            d.destroy_pipeline_layout(self.layout, None);
            d.destroy_descriptor_set_layout(self.set_layout, None);
        }
    }
}
