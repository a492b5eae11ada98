//! Compute pipelines built from the reflected kernel table, with checked specialization.

use std::sync::Arc;

use ash::vk;

use crate::error::{Error, Result, VkResultExt};
use crate::gpu::kernel::{BindingKind, KernelInfo, Stage};
use crate::gpu::Context;

/// A specialization constant value, given by the name the shader declares it with.
#[derive(Clone, Copy, Debug)]
pub struct Spec {
    pub name: &'static str,
    pub bits: u32,
}

impl Spec {
    pub fn u32(name: &'static str, value: u32) -> Spec {
        Spec { name, bits: value }
    }

    pub fn bool(name: &'static str, value: bool) -> Spec {
        Spec {
            name,
            bits: value as u32,
        }
    }

    pub fn f32(name: &'static str, value: f32) -> Spec {
        Spec {
            name,
            bits: value.to_bits(),
        }
    }
}

pub struct Pipeline {
    ctx: Arc<Context>,
    info: &'static KernelInfo,
    workgroup_size: [u32; 3],
    set_layout: vk::DescriptorSetLayout,
    layout: vk::PipelineLayout,
    raw: vk::Pipeline,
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
            ctx: ctx.clone(),
            info,
            workgroup_size,
            set_layout,
            layout,
            raw,
        })
    }

    pub fn info(&self) -> &'static KernelInfo {
        self.info
    }

    /// The workgroup size after specialization.
    pub fn workgroup_size(&self) -> [u32; 3] {
        self.workgroup_size
    }

    pub fn raw(&self) -> vk::Pipeline {
        self.raw
    }

    pub fn layout(&self) -> vk::PipelineLayout {
        self.layout
    }

    pub(crate) fn set_layout(&self) -> vk::DescriptorSetLayout {
        self.set_layout
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        // SAFETY: submissions complete before they return, so the pipeline is idle.
        unsafe {
            let d = self.ctx.device();
            d.destroy_pipeline(self.raw, None);
            d.destroy_pipeline_layout(self.layout, None);
            d.destroy_descriptor_set_layout(self.set_layout, None);
        }
    }
}
