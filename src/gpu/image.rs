//! 2D images (render targets, sampled textures) that free themselves.

use std::sync::Arc;

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use crate::error::{Error, Result, VkResultExt};
use crate::gpu::Context;

/// Size, format and usages of a 2D image with one mip level and one layer.
#[derive(Clone, Copy, Debug)]
pub struct ImageDesc {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// Texel format; `Image::new` accepts only those the engine uses (R8, RGBA8, R32, RG32F,
    /// RGBA16F, RGBA32F and D32 depth).
    pub format: vk::Format,
    /// Vulkan usages (colour attachment, sampled, transfer source or destination).
    pub usage: vk::ImageUsageFlags,
}

impl ImageDesc {
    /// A colour attachment that can be copied out (G-buffer targets).
    pub fn render_target(width: u32, height: u32, format: vk::Format) -> Self {
        ImageDesc {
            width,
            height,
            format,
            usage: vk::ImageUsageFlags::COLOR_ATTACHMENT
                | vk::ImageUsageFlags::TRANSFER_SRC
                | vk::ImageUsageFlags::TRANSFER_DST,
        }
    }

    /// A texture filled by copies and read by shaders.
    pub fn sampled(width: u32, height: u32, format: vk::Format) -> Self {
        ImageDesc {
            width,
            height,
            format,
            usage: vk::ImageUsageFlags::SAMPLED
                | vk::ImageUsageFlags::TRANSFER_DST
                | vk::ImageUsageFlags::TRANSFER_SRC,
        }
    }
}

/// Bytes per texel of the formats the engine uses; others are refused with a clear error.
fn texel_bytes(format: vk::Format) -> Option<u64> {
    Some(match format {
        vk::Format::R8_UINT | vk::Format::R8_UNORM => 1,
        vk::Format::R8G8B8A8_UNORM | vk::Format::R8G8B8A8_SRGB | vk::Format::R32_UINT => 4,
        vk::Format::R32_SFLOAT | vk::Format::D32_SFLOAT => 4,
        vk::Format::R16G16B16A16_SFLOAT | vk::Format::R32G32_SFLOAT => 8,
        vk::Format::R32G32B32A32_SFLOAT => 16,
        _ => return None,
    })
}

fn aspect_of(format: vk::Format) -> vk::ImageAspectFlags {
    if format == vk::Format::D32_SFLOAT {
        vk::ImageAspectFlags::DEPTH
    } else {
        vk::ImageAspectFlags::COLOR
    }
}

/// The Vulkan image, its view and its memory, shared between the `Image` and the submissions
/// that record it (see `BufferMemory`), so that they are destroyed only after the last fence.
pub(crate) struct ImageMemory {
    ctx: Arc<Context>,
    raw: vk::Image,
    view: vk::ImageView,
    allocation: Option<Allocation>,
    name: String,
}

/// A 2D device-local image with its view, freed on drop once no pending submission records it.
pub struct Image {
    memory: Arc<ImageMemory>,
    desc: ImageDesc,
    texel_bytes: u64,
}

impl Image {
    /// Creates the image in optimal tiling and `UNDEFINED` layout, with device-local memory and a
    /// full-range view; refuses an empty extent and unsupported formats.
    pub fn new(ctx: &Arc<Context>, name: &str, desc: ImageDesc) -> Result<Image> {
        let texel = texel_bytes(desc.format).ok_or_else(|| {
            Error::Unsupported(format!(
                "image {name}: format {:?} is not supported",
                desc.format
            ))
        })?;
        if desc.width == 0 || desc.height == 0 {
            return Err(Error::InvalidInput(format!("image {name}: empty extent")));
        }
        let d = ctx.device();
        let aspect = aspect_of(desc.format);
        let info = vk::ImageCreateInfo::default()
            .image_type(vk::ImageType::TYPE_2D)
            .format(desc.format)
            .extent(vk::Extent3D {
                width: desc.width,
                height: desc.height,
                depth: 1,
            })
            .mip_levels(1)
            .array_layers(1)
            .samples(vk::SampleCountFlags::TYPE_1)
            .tiling(vk::ImageTiling::OPTIMAL)
            .usage(desc.usage)
            .initial_layout(vk::ImageLayout::UNDEFINED);
        // SAFETY: valid create info; destroyed in Drop or on the error paths.
        let raw = unsafe { d.create_image(&info, None) }.vk("vkCreateImage")?;
        // SAFETY: `raw` was just created on this device.
        let requirements = unsafe { d.get_image_memory_requirements(raw) };
        let allocation = ctx.with_allocator(|a| {
            a.allocate(&AllocationCreateDesc {
                name,
                requirements,
                location: MemoryLocation::GpuOnly,
                linear: false,
                allocation_scheme: AllocationScheme::GpuAllocatorManaged,
            })
        });
        let allocation = match allocation {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: the image has no memory bound and is not in use.
                unsafe { d.destroy_image(raw, None) };
                return Err(e.into());
            }
        };
        let fail = |allocation: Allocation, call, result| {
            ctx.with_allocator(|a| a.free(allocation)).ok();
            // SAFETY: the image was never used; its view, if any, failed to be created.
            unsafe { d.destroy_image(raw, None) };
            Error::Vulkan { call, result }
        };
        // SAFETY: the allocation satisfies the image's requirements.
        let bound = unsafe { d.bind_image_memory(raw, allocation.memory(), allocation.offset()) };
        if let Err(e) = bound {
            return Err(fail(allocation, "vkBindImageMemory", e));
        }
        let range = vk::ImageSubresourceRange::default()
            .aspect_mask(aspect)
            .level_count(1)
            .layer_count(1);
        let view_info = vk::ImageViewCreateInfo::default()
            .image(raw)
            .view_type(vk::ImageViewType::TYPE_2D)
            .format(desc.format)
            .subresource_range(range);
        // SAFETY: the view info names this image with its own format and full range.
        let view = match unsafe { d.create_image_view(&view_info, None) } {
            Ok(v) => v,
            Err(e) => return Err(fail(allocation, "vkCreateImageView", e)),
        };
        Ok(Image {
            memory: Arc::new(ImageMemory {
                ctx: ctx.clone(),
                raw,
                view,
                allocation: Some(allocation),
                name: name.to_string(),
            }),
            desc,
            texel_bytes: texel,
        })
    }

    /// Raw Vulkan image handle.
    pub fn raw(&self) -> vk::Image {
        self.memory.raw
    }

    /// View over the whole image (colour, or depth for `D32_SFLOAT`).
    pub fn view(&self) -> vk::ImageView {
        self.memory.view
    }

    /// Name given at creation, used in allocator reports and error messages.
    pub fn name(&self) -> &str {
        &self.memory.name
    }

    /// Context whose device owns the image.
    pub fn context(&self) -> &Arc<Context> {
        &self.memory.ctx
    }

    /// What a submission holds on to until its fence.
    pub(crate) fn memory(&self) -> &Arc<ImageMemory> {
        &self.memory
    }

    /// Refuses an image made on another context, whose handle means nothing to `ctx`'s device.
    pub(crate) fn check_context(&self, ctx: &Context) -> Result<()> {
        ctx.check_owner("image", self.name(), self.context())
    }

    /// Description the image was created from.
    pub fn desc(&self) -> &ImageDesc {
        &self.desc
    }

    /// Bytes of the tightly packed mip 0.
    pub fn byte_size(&self) -> u64 {
        self.desc.width as u64 * self.desc.height as u64 * self.texel_bytes
    }

    fn aspect(&self) -> vk::ImageAspectFlags {
        aspect_of(self.desc.format)
    }

    pub(crate) fn full_range(&self) -> vk::ImageSubresourceRange {
        vk::ImageSubresourceRange::default()
            .aspect_mask(self.aspect())
            .level_count(1)
            .layer_count(1)
    }

    pub(crate) fn copy_region(&self) -> vk::BufferImageCopy {
        vk::BufferImageCopy::default()
            .image_subresource(
                vk::ImageSubresourceLayers::default()
                    .aspect_mask(self.aspect())
                    .layer_count(1),
            )
            .image_extent(vk::Extent3D {
                width: self.desc.width,
                height: self.desc.height,
                depth: 1,
            })
    }
}

impl Drop for ImageMemory {
    fn drop(&mut self) {
        // SAFETY: every submission that recorded the image holds this object until its fence
        // has signalled, so no command can use the view or the image any more.
        unsafe {
            self.ctx.device().destroy_image_view(self.view, None);
        }
        if let Some(a) = self.allocation.take() {
            if let Err(e) = self.ctx.with_allocator(|al| al.free(a)) {
                log::error!("freeing image {}: {e}", self.name);
            }
        }
        // SAFETY: as above; the memory was freed after the view that used it.
        unsafe { self.ctx.device().destroy_image(self.raw, None) };
    }
}
