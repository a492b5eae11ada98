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
    /// Device address of a storage buffer on a device with buffer device addresses.
    address: Option<u64>,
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
        // Every storage buffer gets an address where the device has them, so that any can be
        // handed to a kernel that reads through pointers (`Binding::address`).
        let addressed = ctx.features().buffer_device_address
            && desc.usage.contains(vk::BufferUsageFlags::STORAGE_BUFFER);
        let usage = if addressed {
            desc.usage | vk::BufferUsageFlags::SHADER_DEVICE_ADDRESS
        } else {
            desc.usage
        };
        let info = vk::BufferCreateInfo::default()
            .size(desc.size)
            .usage(usage)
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
        let address = addressed.then(|| {
            // SAFETY: the buffer has SHADER_DEVICE_ADDRESS usage and bound memory, allocated with
            // the device-address flag (the allocator is made with buffer_device_address on).
            unsafe {
                device
                    .get_buffer_device_address(&vk::BufferDeviceAddressInfo::default().buffer(raw))
            }
        });
        Ok(Buffer {
            memory: Arc::new(BufferMemory {
                ctx: ctx.clone(),
                raw,
                allocation: Some(allocation),
                name: name.to_string(),
                address,
            }),
            desc,
        })
    }

    /// Device address of the buffer's first byte: storage buffers on a device with
    /// [`Features::buffer_device_address`](crate::gpu::Features), else `None`.
    pub fn device_address(&self) -> Option<u64> {
        self.memory.address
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

/// One piece of a part in a staging batch: which part, where in it (bytes), where it is
/// staged, and how long it is.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Piece {
    part: usize,
    within: u64,
    staged: u64,
    len: u64,
}

/// Cuts parts of `lens` bytes, in order, into batches that each fill one staging buffer of
/// `chunk` bytes at most: one submission a batch, however many parts it holds.
fn staging_batches(lens: &[u64], chunk: u64) -> Vec<Vec<Piece>> {
    let mut batches = vec![Vec::new()];
    let mut used = 0;
    for (part, &len) in lens.iter().enumerate() {
        let mut within = 0;
        while within < len {
            if used == chunk {
                batches.push(Vec::new());
                used = 0;
            }
            let n = (len - within).min(chunk - used);
            let piece = Piece {
                part,
                within,
                staged: used,
                len: n,
            };
            batches.last_mut().expect("one batch at least").push(piece);
            used += n;
            within += n;
        }
    }
    batches.retain(|b| !b.is_empty());
    batches
}

/// A staging buffer, its host mapping, and the batches of pieces that go through it.
struct Staging {
    buffer: Buffer,
    ptr: *mut u8,
    batches: Vec<Vec<Piece>>,
}

impl Context {
    /// Copies `data` into `buffer` at byte `offset`: directly where the memory is mapped, else
    /// through a bounded staging buffer and a queue copy.
    pub fn upload<T: bytemuck::NoUninit>(
        self: &Arc<Self>,
        buffer: &Buffer,
        offset: u64,
        data: &[T],
    ) -> Result<()> {
        self.upload_parts(buffer, &[(offset, data)])
    }

    /// Copies each `(offset, data)` part into `buffer`: directly where the memory is mapped,
    /// else packed into as few staging submissions as the bounded staging buffer allows (a
    /// paged field's regions move in one submission a step, not one each, and every
    /// submission waits on a fence).
    pub fn upload_parts<T: bytemuck::NoUninit>(
        self: &Arc<Self>,
        buffer: &Buffer,
        parts: &[(u64, &[T])],
    ) -> Result<()> {
        let spans: Vec<(u64, u64)> = (parts.iter())
            .map(|&(offset, data)| (offset, std::mem::size_of_val(data) as u64))
            .collect();
        self.upload_with(buffer, &spans, |part, within, out| {
            let bytes: &[u8] = bytemuck::cast_slice(parts[part].1);
            out.copy_from_slice(&bytes[within as usize..within as usize + out.len()]);
            Ok(())
        })
    }

    /// Fills each `(offset, bytes)` span of `buffer` through `fill(span, within, out)`, which
    /// writes `out`, the bytes from `within` on of that span: straight into the buffer's
    /// mapping where it is host-visible (a span in one piece), else into staging pieces that
    /// as few submissions as the bounded staging buffer allows then copy over. A caller that
    /// reads its data from a file reads it straight into the device's memory.
    pub fn upload_with(
        self: &Arc<Self>,
        buffer: &Buffer,
        spans: &[(u64, u64)],
        mut fill: impl FnMut(usize, u64, &mut [u8]) -> Result<()>,
    ) -> Result<()> {
        buffer.check_context(self)?;
        for &(offset, len) in spans {
            buffer.check_range(offset, len)?;
        }
        if let Some(ptr) = buffer.mapped() {
            for (i, &(offset, len)) in spans.iter().enumerate() {
                // SAFETY: the range was checked and no submission is in flight (submit waits).
                let out = unsafe {
                    std::slice::from_raw_parts_mut(ptr.add(offset as usize), len as usize)
                };
                fill(i, 0, out)?;
            }
            return Ok(());
        }
        let lens: Vec<u64> = spans.iter().map(|&(_, len)| len).collect();
        let Some(st) = self.staging(&lens, "upload staging", BufferDesc::staging)? else {
            return Ok(());
        };
        for batch in &st.batches {
            for p in batch {
                // SAFETY: the piece fits the staging buffer, which is idle between submissions.
                let out = unsafe {
                    std::slice::from_raw_parts_mut(st.ptr.add(p.staged as usize), p.len as usize)
                };
                fill(p.part, p.within, out)?;
            }
            self.submit(|rec| {
                for p in batch {
                    let at = spans[p.part].0 + p.within;
                    rec.copy_buffer(&st.buffer, p.staged, buffer, at, p.len)?;
                }
                Ok(())
            })?;
        }
        Ok(())
    }

    /// A host-visible staging buffer for parts of `lens` bytes (the bounded chunk at most),
    /// its mapping, and the batches that fill it; `None` when there is nothing to copy.
    fn staging(
        self: &Arc<Self>,
        lens: &[u64],
        name: &str,
        desc: fn(u64) -> BufferDesc,
    ) -> Result<Option<Staging>> {
        let total: u64 = lens.iter().sum();
        if total == 0 {
            return Ok(None);
        }
        let chunk = STAGING_CHUNK.min(total);
        let staging = Buffer::new(self, name, desc(chunk))?;
        let ptr = staging
            .mapped()
            .ok_or_else(|| Error::Unsupported(format!("{name} memory is not host-visible")))?;
        Ok(Some(Staging {
            batches: staging_batches(lens, chunk),
            buffer: staging,
            ptr,
        }))
    }

    /// Reads `count` elements of `T` from `buffer` at byte `offset`.
    pub fn readback<T: bytemuck::AnyBitPattern + bytemuck::NoUninit>(
        self: &Arc<Self>,
        buffer: &Buffer,
        offset: u64,
        count: usize,
    ) -> Result<Vec<T>> {
        let mut out = vec![T::zeroed(); count];
        self.readback_parts(buffer, &mut [(offset, &mut out[..])])?;
        Ok(out)
    }

    /// Fills each `(offset, out)` part from `buffer` at its byte offset, in as few staging
    /// submissions as [`Context::upload_parts`] makes.
    pub fn readback_parts<T: bytemuck::AnyBitPattern + bytemuck::NoUninit>(
        self: &Arc<Self>,
        buffer: &Buffer,
        parts: &mut [(u64, &mut [T])],
    ) -> Result<()> {
        let spans: Vec<(u64, u64)> = (parts.iter())
            .map(|(offset, out)| (*offset, std::mem::size_of_val(*out) as u64))
            .collect();
        self.readback_with(buffer, &spans, |part, within, bytes| {
            let out: &mut [u8] = bytemuck::cast_slice_mut(&mut *parts[part].1);
            out[within as usize..within as usize + bytes.len()].copy_from_slice(bytes);
            Ok(())
        })
    }

    /// Hands each `(offset, bytes)` span of `buffer` to `take(span, within, bytes)`, the bytes
    /// from `within` on of that span: straight from the buffer's mapping where it is
    /// host-visible, else from staging pieces, as [`Context::upload_with`] fills them.
    pub fn readback_with(
        self: &Arc<Self>,
        buffer: &Buffer,
        spans: &[(u64, u64)],
        mut take: impl FnMut(usize, u64, &[u8]) -> Result<()>,
    ) -> Result<()> {
        buffer.check_context(self)?;
        for &(offset, len) in spans {
            buffer.check_range(offset, len)?;
        }
        if let Some(ptr) = buffer.mapped() {
            for (i, &(offset, len)) in spans.iter().enumerate() {
                // SAFETY: the range was checked; submissions end with a host-read barrier and
                // wait.
                let bytes =
                    unsafe { std::slice::from_raw_parts(ptr.add(offset as usize), len as usize) };
                take(i, 0, bytes)?;
            }
            return Ok(());
        }
        let lens: Vec<u64> = spans.iter().map(|&(_, len)| len).collect();
        let Some(st) = self.staging(&lens, "readback staging", BufferDesc::readback)? else {
            return Ok(());
        };
        for batch in &st.batches {
            self.submit(|rec| {
                for p in batch {
                    let at = spans[p.part].0 + p.within;
                    rec.copy_buffer(buffer, at, &st.buffer, p.staged, p.len)?;
                }
                Ok(())
            })?;
            for p in batch {
                // SAFETY: the copy into the staging buffer completed; the piece fits it.
                let bytes = unsafe {
                    std::slice::from_raw_parts(st.ptr.add(p.staged as usize), p.len as usize)
                };
                take(p.part, p.within, bytes)?;
            }
        }
        Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Every part is covered once, in order, by its pieces; each batch's pieces sit side by
    /// side in the staging buffer from its start and never past `chunk`.
    fn check(lens: &[u64], chunk: u64) {
        let batches = staging_batches(lens, chunk);
        let mut covered = vec![0u64; lens.len()];
        for batch in &batches {
            assert!(!batch.is_empty());
            let mut staged = 0;
            for p in batch {
                assert!(p.len > 0, "an empty piece in {batches:?}");
                assert_eq!(p.staged, staged, "pieces must pack the staging buffer");
                assert_eq!(p.within, covered[p.part], "part {} out of order", p.part);
                staged += p.len;
                covered[p.part] += p.len;
            }
            assert!(staged <= chunk);
        }
        assert_eq!(covered, lens, "parts {lens:?} at chunk {chunk}");
        // Only the last batch may leave room: the others are full.
        for batch in batches.iter().rev().skip(1) {
            assert_eq!(batch.iter().map(|p| p.len).sum::<u64>(), chunk);
        }
    }

    #[test]
    fn staging_batches_cover_every_part_in_full_batches() {
        check(&[], 7);
        check(&[0, 0], 7);
        check(&[1], 7);
        check(&[7], 7);
        check(&[8], 7);
        check(&[3, 0, 4, 1, 20, 6, 7, 13], 7);
        check(&[5; 9], 4);
        check(&[1, 2, 3, 4, 5, 6, 7, 8, 9], 1);
        assert_eq!(staging_batches(&[3, 0, 4], 7).len(), 1);
        assert_eq!(staging_batches(&[3, 0, 5], 7).len(), 2);
    }
}
