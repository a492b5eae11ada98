//! GPU buffers that free themselves, and the explicit host transfers into and out of them.

use std::sync::Arc;

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use crate::error::{Error, Result, VkResultExt};
use crate::gpu::Context;

/// What a buffer is for; the named constructors cover the uses the engine has.
#[derive(Clone, Copy, Debug)]
pub struct BufferDesc {
    /// Size in bytes; `Buffer::new` refuses 0.
    pub size: u64,
    /// Vulkan usages the buffer is created with (storage, transfer source or destination, uniform).
    pub usage: vk::BufferUsageFlags,
    /// Where the memory lives: device-local, host-to-device (staging, uniform) or device-to-host
    /// (readback).
    pub location: MemoryLocation,
}

impl BufferDesc {
    /// Device memory that kernels read and write, and that copies can fill or drain.
    pub fn storage(size: u64) -> Self {
        BufferDesc {
            size,
            usage: vk::BufferUsageFlags::STORAGE_BUFFER
                | vk::BufferUsageFlags::TRANSFER_SRC
                | vk::BufferUsageFlags::TRANSFER_DST,
            location: MemoryLocation::GpuOnly,
        }
    }

    /// Host-visible memory the host writes and the device copies from.
    pub fn staging(size: u64) -> Self {
        BufferDesc {
            size,
            usage: vk::BufferUsageFlags::TRANSFER_SRC,
            location: MemoryLocation::CpuToGpu,
        }
    }

    /// Host-visible memory the device copies into and the host reads.
    pub fn readback(size: u64) -> Self {
        BufferDesc {
            size,
            usage: vk::BufferUsageFlags::TRANSFER_DST,
            location: MemoryLocation::GpuToCpu,
        }
    }

    /// The same description with more usages (a storage buffer also bound as a uniform block).
    pub fn with_usage(mut self, usage: vk::BufferUsageFlags) -> Self {
        self.usage |= usage;
        self
    }

    /// A small host-written constant block (weights read at constant offsets are fastest here).
    pub fn uniform(size: u64) -> Self {
        BufferDesc {
            size,
            usage: vk::BufferUsageFlags::UNIFORM_BUFFER | vk::BufferUsageFlags::TRANSFER_DST,
            location: MemoryLocation::CpuToGpu,
        }
    }
}

/// The Vulkan buffer and its memory. A `Buffer` and every submission that records it share this
/// object, so the memory is freed only when the last of them lets go: a `Buffer` dropped while
/// a command buffer still refers to it lives on until that submission's fence.
pub(crate) struct BufferMemory {
    ctx: Arc<Context>,
    raw: vk::Buffer,
    allocation: Option<Allocation>,
    name: String,
}

/// A Vulkan buffer with its own memory, freed on drop once no pending submission records it.
/// Buffers made on one [`Context`] can be used only with that context.
pub struct Buffer {
    memory: Arc<BufferMemory>,
    desc: BufferDesc,
}

impl Buffer {
    /// Creates a buffer of `desc.size` bytes (not zeroed) and binds freshly allocated memory to it;
    /// `name` labels allocator reports and error messages.
    pub fn new(ctx: &Arc<Context>, name: &str, desc: BufferDesc) -> Result<Buffer> {
        if desc.size == 0 {
            return Err(Error::InvalidInput(format!("buffer {name}: size 0")));
        }
        let info = vk::BufferCreateInfo::default()
            .size(desc.size)
            .usage(desc.usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        let device = ctx.device();
        // SAFETY: valid create info; the buffer is destroyed in Drop.
        let raw = unsafe { device.create_buffer(&info, None) }.vk("vkCreateBuffer")?;
        // SAFETY: `raw` was just created on this device.
        let requirements = unsafe { device.get_buffer_memory_requirements(raw) };
        let allocation = ctx.with_allocator(|a| {
            a.allocate(&AllocationCreateDesc {
                name,
                requirements,
                location: desc.location,
                linear: true,
                allocation_scheme: AllocationScheme::GpuAllocatorManaged,
            })
        });
        let allocation = match allocation {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: the buffer has no memory bound and is not in use.
                unsafe { device.destroy_buffer(raw, None) };
                return Err(e.into());
            }
        };
        // SAFETY: the allocation satisfies the buffer's requirements.
        let bound =
            unsafe { device.bind_buffer_memory(raw, allocation.memory(), allocation.offset()) };
        if let Err(e) = bound {
            ctx.with_allocator(|a| a.free(allocation)).ok();
            // SAFETY: as above.
            unsafe { device.destroy_buffer(raw, None) };
            return Err(Error::Vulkan {
                call: "vkBindBufferMemory",
                result: e,
            });
        }
        Ok(Buffer {
            memory: Arc::new(BufferMemory {
                ctx: ctx.clone(),
                raw,
                allocation: Some(allocation),
                name: name.to_string(),
            }),
            desc,
        })
    }

    /// Raw Vulkan handle, valid while this buffer or a submission recording it is alive.
    pub fn raw(&self) -> vk::Buffer {
        self.memory.raw
    }

    /// Size in bytes, as asked for in the description.
    pub fn size(&self) -> u64 {
        self.desc.size
    }

    /// Description the buffer was created from.
    pub fn desc(&self) -> &BufferDesc {
        &self.desc
    }

    /// Name given at creation, used in allocator reports and error messages.
    pub fn name(&self) -> &str {
        &self.memory.name
    }

    /// Context whose device owns the buffer.
    pub fn context(&self) -> &Arc<Context> {
        &self.memory.ctx
    }

    /// What a submission holds on to until its fence.
    pub(crate) fn memory(&self) -> &Arc<BufferMemory> {
        &self.memory
    }

    /// Refuses a buffer made on another context, whose handle means nothing to `ctx`'s device.
    pub(crate) fn check_context(&self, ctx: &Context) -> Result<()> {
        ctx.check_owner("buffer", self.name(), self.context())
    }

    /// The host mapping, where the memory is host-visible (always on lavapipe and other
    /// unified-memory devices; never for device-local memory on a discrete GPU).
    pub(crate) fn mapped(&self) -> Option<*mut u8> {
        self.memory
            .allocation
            .as_ref()
            .and_then(|a| a.mapped_ptr())
            .map(|p| p.as_ptr().cast::<u8>())
    }

    pub(crate) fn check_range(&self, offset: u64, len: u64) -> Result<()> {
        if offset
            .checked_add(len)
            .is_none_or(|end| end > self.desc.size)
        {
            return Err(Error::InvalidInput(format!(
                "buffer {}: range {offset}+{len} is outside its {} bytes",
                self.name(),
                self.desc.size
            )));
        }
        Ok(())
    }
}

impl Drop for BufferMemory {
    fn drop(&mut self) {
        if let Some(a) = self.allocation.take() {
            if let Err(e) = self.ctx.with_allocator(|al| al.free(a)) {
                log::error!("freeing buffer {}: {e}", self.name);
            }
        }
        // SAFETY: every submission that recorded the buffer holds this object until its fence
        // has signalled, so the last reference goes only when no command can touch the buffer.
        unsafe { self.ctx.device().destroy_buffer(self.raw, None) };
    }
}

/// The most a single staging transfer moves, so that uploads of any size use bounded memory.
const STAGING_CHUNK: u64 = 32 << 20;

impl Context {
    /// Copies `data` into `buffer` at byte `offset`: directly where the memory is mapped, else
    /// through a bounded staging buffer and a queue copy.
    pub fn upload<T: bytemuck::NoUninit>(
        self: &Arc<Self>,
        buffer: &Buffer,
        offset: u64,
        data: &[T],
    ) -> Result<()> {
        buffer.check_context(self)?;
        let bytes: &[u8] = bytemuck::cast_slice(data);
        buffer.check_range(offset, bytes.len() as u64)?;
        if let Some(ptr) = buffer.mapped() {
            // SAFETY: the range was checked and no submission is in flight (submit waits).
            unsafe {
                std::ptr::copy_nonoverlapping(bytes.as_ptr(), ptr.add(offset as usize), bytes.len())
            };
            return Ok(());
        }
        let chunk = STAGING_CHUNK.min(bytes.len().max(1) as u64);
        let staging = Buffer::new(self, "upload staging", BufferDesc::staging(chunk))?;
        let sptr = staging
            .mapped()
            .ok_or_else(|| Error::Unsupported("staging memory is not host-visible".into()))?;
        for (i, part) in bytes.chunks(chunk as usize).enumerate() {
            // SAFETY: `part` fits the staging buffer, which is idle between submissions.
            unsafe { std::ptr::copy_nonoverlapping(part.as_ptr(), sptr, part.len()) };
            let dst = offset + i as u64 * chunk;
            self.submit(|rec| rec.copy_buffer(&staging, 0, buffer, dst, part.len() as u64))?;
        }
        Ok(())
    }

    /// Reads `count` elements of `T` from `buffer` at byte `offset`.
    pub fn readback<T: bytemuck::AnyBitPattern + bytemuck::NoUninit>(
        self: &Arc<Self>,
        buffer: &Buffer,
        offset: u64,
        count: usize,
    ) -> Result<Vec<T>> {
        buffer.check_context(self)?;
        let len = (count * std::mem::size_of::<T>()) as u64;
        buffer.check_range(offset, len)?;
        let mut out = vec![T::zeroed(); count];
        let out_bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut out);
        if let Some(ptr) = buffer.mapped() {
            // SAFETY: the range was checked; submissions end with a host-read barrier and wait.
            unsafe {
                std::ptr::copy_nonoverlapping(
                    ptr.add(offset as usize),
                    out_bytes.as_mut_ptr(),
                    out_bytes.len(),
                )
            };
            return Ok(out);
        }
        let chunk = STAGING_CHUNK.min(len.max(1));
        let staging = Buffer::new(self, "readback staging", BufferDesc::readback(chunk))?;
        let sptr = staging
            .mapped()
            .ok_or_else(|| Error::Unsupported("readback memory is not host-visible".into()))?;
        for (i, part) in out_bytes.chunks_mut(chunk as usize).enumerate() {
            let src = offset + i as u64 * chunk;
            self.submit(|rec| rec.copy_buffer(buffer, src, &staging, 0, part.len() as u64))?;
            // SAFETY: the copy completed; `part` fits the staging buffer.
            unsafe { std::ptr::copy_nonoverlapping(sptr, part.as_mut_ptr(), part.len()) };
        }
        Ok(out)
    }

    /// A new storage buffer holding `data`.
    pub fn buffer_from<T: bytemuck::NoUninit>(
        self: &Arc<Self>,
        name: &str,
        data: &[T],
    ) -> Result<Buffer> {
        let bytes = std::mem::size_of_val(data) as u64;
        let buffer = Buffer::new(self, name, BufferDesc::storage(bytes.max(4)))?;
        self.upload(&buffer, 0, data)?;
        Ok(buffer)
    }
}
