//! Recording and submitting work: `ctx.submit(|rec| { rec.dispatch(...) })`.
//!
//! The recorder inserts the barriers itself. Every dispatch declares, through the reflected
//! `readonly`/`writeonly` qualifiers of its bindings, which buffer ranges it reads and writes; a
//! command that touches bytes written since the last barrier (or writes bytes read since then)
//! gets a memory barrier first, so writes to disjoint windows of one buffer run unordered.
//! Synchronization validation checks this in every GPU test.
//!
//! Everything a command records (buffers, images, pipelines) is held by the recorder until the
//! submission's fence, so dropping a resource inside the closure cannot free it early.

use std::collections::HashMap;
use std::ops::Range;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use ash::vk;

use crate::error::{Error, Result, VkResultExt};
use crate::gpu::image::Image;
use crate::gpu::kernel::BindingKind;
use crate::gpu::{Buffer, Context, Pipeline};

/// A buffer range bound to one kernel binding.
#[derive(Clone, Copy)]
pub struct Binding<'a> {
    buffer: &'a Buffer,
    offset: u64,
    range: u64,
}

impl Buffer {
    /// The whole buffer. Buffers larger than the device's `maxStorageBufferRange` must be bound in
    /// windows with [`Buffer::bind_range`].
    pub fn bind(&self) -> Binding<'_> {
        Binding {
            buffer: self,
            offset: 0,
            range: self.size(),
        }
    }

    /// `range` bytes from byte `offset`, which must be aligned to the device's
    /// `minStorageBufferOffsetAlignment`.
    pub fn bind_range(&self, offset: u64, range: u64) -> Binding<'_> {
        Binding {
            buffer: self,
            offset,
            range,
        }
    }
}

impl<'a> Binding<'a> {
    /// Start of the bound window, in bytes from the start of the buffer.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// Length of the bound window, in bytes.
    pub fn range(&self) -> u64 {
        self.range
    }

    /// The first `range` bytes of this window, for a kernel that fills less of a buffer than
    /// was bound (a chunk of scratch). Errors if the window is shorter.
    pub fn prefix(&self, range: u64) -> Result<Binding<'a>> {
        if range > self.range {
            return Err(Error::InvalidInput(format!(
                "buffer {}: {range} bytes asked of a {}-byte window",
                self.buffer.name(),
                self.range
            )));
        }
        Ok(Binding { range, ..*self })
    }

    /// Device address of the window's first byte, as the two 32-bit halves (low first) that a
    /// push-constant `uvec2` takes (`GL_EXT_buffer_reference_uvec2`). A kernel that reads or
    /// writes through it still declares the binding, so that the recorder orders its accesses
    /// and holds the buffer; its shader keeps to the bound window. Errors on a buffer without
    /// an address (see [`Buffer::device_address`]).
    pub fn address(&self) -> Result<[u32; 2]> {
        let base = self.buffer.device_address().ok_or_else(|| {
            Error::Unsupported(format!(
                "buffer {} has no device address: the device lacks bufferDeviceAddress or \
                 shaderInt64, or the buffer is not a storage buffer",
                self.buffer.name()
            ))
        })?;
        let a = base + self.offset;
        Ok([a as u32, (a >> 32) as u32])
    }
}

const QUERIES_PER_POOL: u32 = 256;
const SETS_PER_POOL: u32 = 256;

/// What one submission needs, kept for reuse: recording from one command pool on several threads
/// at once is not allowed, so each submission takes a frame of its own.
pub(crate) struct Frame {
    cmd_pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    desc_pools: Vec<vk::DescriptorPool>,
    query_pools: Vec<vk::QueryPool>,
}

#[derive(Default)]
pub(crate) struct FramePool {
    free: Mutex<Vec<Frame>>,
}

impl FramePool {
    fn take(&self, ctx: &Context) -> Result<Frame> {
        if let Some(f) = self.free.lock().unwrap_or_else(|p| p.into_inner()).pop() {
            return Ok(f);
        }
        let d = ctx.device();
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(ctx.queue_family())
            .flags(vk::CommandPoolCreateFlags::TRANSIENT);
        // SAFETY: valid create infos; the objects are destroyed in `destroy`.
        unsafe {
            let cmd_pool = d
                .create_command_pool(&pool_info, None)
                .vk("vkCreateCommandPool")?;
            let alloc = vk::CommandBufferAllocateInfo::default()
                .command_pool(cmd_pool)
                .level(vk::CommandBufferLevel::PRIMARY)
                .command_buffer_count(1);
            let cmd = match d.allocate_command_buffers(&alloc) {
                Ok(c) => c[0],
                Err(e) => {
                    d.destroy_command_pool(cmd_pool, None);
                    return Err(Error::Vulkan {
                        call: "vkAllocateCommandBuffers",
                        result: e,
                    });
                }
            };
            let fence = match d.create_fence(&vk::FenceCreateInfo::default(), None) {
                Ok(f) => f,
                Err(e) => {
                    d.destroy_command_pool(cmd_pool, None);
                    return Err(Error::Vulkan {
                        call: "vkCreateFence",
                        result: e,
                    });
                }
            };
            Ok(Frame {
                cmd_pool,
                cmd,
                fence,
                desc_pools: Vec::new(),
                query_pools: Vec::new(),
            })
        }
    }

    fn give_back(&self, frame: Frame) {
        self.free
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(frame);
    }

    /// # Safety
    /// The device must be idle.
    pub(crate) unsafe fn destroy(&self, d: &ash::Device) {
        for f in self
            .free
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .drain(..)
        {
            // SAFETY: the caller guarantees the device is idle, and a frame in the free list
            // belongs to no recorder.
            unsafe {
                for p in f.desc_pools {
                    d.destroy_descriptor_pool(p, None);
                }
                for q in f.query_pools {
                    d.destroy_query_pool(q, None);
                }
                d.destroy_fence(f.fence, None);
                d.destroy_command_pool(f.cmd_pool, None);
            }
        }
    }
}

/// A render target of [`Recorder::draw`] and the value it is cleared to.
#[derive(Clone, Copy)]
pub struct Attachment<'a> {
    /// Image drawn into; its format must match the pipeline's target at this position.
    pub image: &'a Image,
    /// Value the attachment is cleared to before drawing (colour, or depth for the depth target).
    pub clear: vk::ClearValue,
}

/// One indexed draw: `index_count` indices from `first_index` of `indices` (u32), into
/// `vertices`, with the push constants `push` (the pipeline's block size exactly).
#[derive(Clone, Copy)]
pub struct DrawCall<'a> {
    /// Vertex buffer, bound whole at offset 0; it needs `VERTEX_BUFFER` usage.
    pub vertices: &'a Buffer,
    /// Index buffer of u32 indices; it needs `INDEX_BUFFER` usage.
    pub indices: &'a Buffer,
    /// First index to read, counted in indices (not bytes).
    pub first_index: u32,
    /// Number of indices to draw (three per triangle).
    pub index_count: u32,
    /// Push-constant bytes, exactly the size of the pipeline's block.
    pub push: &'a [u8],
}

/// Byte ranges of buffers, keyed by handle, touched since the last barrier. A submission holds
/// every buffer it records, so a handle cannot be reused for another buffer while it is listed.
#[derive(Default)]
struct Touched {
    ranges: HashMap<u64, Vec<Range<u64>>>,
}

impl Touched {
    fn overlaps(&self, buffer: u64, bytes: &Range<u64>) -> bool {
        self.ranges.get(&buffer).is_some_and(|rs| {
            rs.iter()
                .any(|r| r.start < bytes.end && bytes.start < r.end)
        })
    }

    fn add(&mut self, buffer: u64, bytes: Range<u64>) {
        let ranges = self.ranges.entry(buffer).or_default();
        // Kernels that read one whole buffer again and again would otherwise grow the list that
        // every later write is checked against.
        if !ranges
            .iter()
            .any(|r| r.start <= bytes.start && bytes.end <= r.end)
        {
            ranges.push(bytes);
        }
    }

    fn clear(&mut self) {
        self.ranges.clear();
    }
}

/// One buffer range a command reads or writes.
struct Access {
    buffer: u64,
    bytes: Range<u64>,
}

impl Access {
    fn of(buffer: &Buffer, offset: u64, size: u64) -> Access {
        Access {
            buffer: vk::Handle::as_raw(buffer.raw()),
            bytes: offset..offset + size,
        }
    }
}

/// Records commands into one command buffer; created by [`Context::submit`].
pub struct Recorder<'a> {
    ctx: &'a Arc<Context>,
    frame: &'a mut Frame,
    desc_pool_in_use: usize,
    written: Touched,
    read: Touched,
    barriers: u32,
    /// Whether this submission is profiled: decided once, when it starts, so that a pause
    /// ([`crate::gpu::profiler`]) begun or ended meanwhile leaves it whole.
    profiled: bool,
    timed: Vec<&'static str>,
    /// The resources recorded so far, released after the fence; only their drop matters.
    held: Vec<Arc<dyn Send + Sync>>,
}

impl Context {
    /// Records work with `f`, submits it, and waits for it to finish. Every resource recorded
    /// inside is held until the fence, even one the closure drops.
    pub fn submit<T>(
        self: &Arc<Self>,
        f: impl FnOnce(&mut Recorder<'_>) -> Result<T>,
    ) -> Result<T> {
        let started = Instant::now();
        let profiled = self.profiler.recording();
        let mut frame = self.frames.take(self)?;
        let result = self.record_and_run(&mut frame, profiled, f);
        let d = self.device();
        // SAFETY: the frame's work is complete (or was never submitted), so its pools can be
        // reset for the next submission.
        let reset = unsafe {
            let mut r = d
                .reset_command_pool(frame.cmd_pool, vk::CommandPoolResetFlags::empty())
                .vk("vkResetCommandPool");
            for p in &frame.desc_pools {
                if r.is_ok() {
                    r = d
                        .reset_descriptor_pool(*p, vk::DescriptorPoolResetFlags::empty())
                        .vk("vkResetDescriptorPool");
                }
            }
            r
        };
        self.frames.give_back(frame);
        if profiled {
            self.profiler.record_submit(started.elapsed());
        }
        reset?;
        result
    }

    fn record_and_run<T>(
        self: &Arc<Self>,
        frame: &mut Frame,
        profiled: bool,
        f: impl FnOnce(&mut Recorder<'_>) -> Result<T>,
    ) -> Result<T> {
        let d = self.device();
        let cmd = frame.cmd;
        let begin = vk::CommandBufferBeginInfo::default()
            .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
        // SAFETY: the command buffer was reset with its pool and is not in use.
        unsafe { d.begin_command_buffer(cmd, &begin) }.vk("vkBeginCommandBuffer")?;
        let mut rec = Recorder {
            ctx: self,
            frame,
            desc_pool_in_use: 0,
            written: Touched::default(),
            read: Touched::default(),
            barriers: 0,
            profiled,
            timed: Vec::new(),
            held: Vec::new(),
        };
        let value = f(&mut rec);
        // Make device writes visible to host reads of mapped memory after the fence.
        let host = [vk::MemoryBarrier2::default()
            .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
            .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
            .dst_stage_mask(vk::PipelineStageFlags2::HOST)
            .dst_access_mask(vk::AccessFlags2::HOST_READ)];
        self.pipeline_barrier2(cmd, &vk::DependencyInfo::default().memory_barriers(&host));
        let Recorder { timed, held, .. } = rec;
        // SAFETY: recording started above.
        unsafe { d.end_command_buffer(cmd) }.vk("vkEndCommandBuffer")?;
        let value = value?;

        let cmds = [cmd];
        let submit = [vk::SubmitInfo::default().command_buffers(&cmds)];
        {
            let queue = self.queue();
            // SAFETY: the queue is locked; the command buffer is fully recorded.
            unsafe { d.queue_submit(*queue, &submit, frame.fence) }.vk("vkQueueSubmit")?;
        }
        // SAFETY: the fence belongs to this device and was just submitted.
        let waited = unsafe { d.wait_for_fences(&[frame.fence], true, u64::MAX) };
        if let Err(e) = waited {
            // The held resources may still be in use: wait for the whole device before they go.
            // It fails only on a lost device, where destroying them is allowed again.
            // SAFETY: waiting for idle has no preconditions beyond a valid device.
            let _ = unsafe { d.device_wait_idle() };
            drop(held);
            return Err(Error::Vulkan {
                call: "vkWaitForFences",
                result: e,
            });
        }
        drop(held);
        // SAFETY: the fence has signalled, so no queue operation refers to it.
        unsafe { d.reset_fences(&[frame.fence]) }.vk("vkResetFences")?;

        for (pool_index, chunk) in timed.chunks(QUERIES_PER_POOL as usize / 2).enumerate() {
            let mut ticks = vec![0u64; chunk.len() * 2];
            // SAFETY: these queries were written by the completed submission.
            unsafe {
                d.get_query_pool_results(
                    frame.query_pools[pool_index],
                    0,
                    &mut ticks,
                    vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                )
            }
            .vk("vkGetQueryPoolResults")?;
            for (label, pair) in chunk.iter().zip(ticks.chunks(2)) {
                self.profiler.record_ticks(label, pair[0], pair[1]);
            }
        }
        Ok(value)
    }
}

impl Recorder<'_> {
    /// Context the recording is for; everything recorded must have been made on it.
    pub fn context(&self) -> &Arc<Context> {
        self.ctx
    }

    /// The raw command buffer, for embedders that record their own commands; they must add
    /// their own barriers around them (see [`Recorder::barrier`]) and keep what those commands
    /// use alive until `submit` returns, since the recorder only holds what it recorded itself.
    pub fn raw(&self) -> vk::CommandBuffer {
        self.frame.cmd
    }

    /// A full memory barrier between everything before and everything after.
    pub fn barrier(&mut self) {
        let b = [vk::MemoryBarrier2::default()
            .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
            .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
            .dst_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
            .dst_access_mask(vk::AccessFlags2::MEMORY_READ | vk::AccessFlags2::MEMORY_WRITE)];
        self.ctx.pipeline_barrier2(
            self.frame.cmd,
            &vk::DependencyInfo::default().memory_barriers(&b),
        );
        self.written.clear();
        self.read.clear();
        self.barriers += 1;
    }

    /// The memory barriers recorded so far, automatic and explicit: what the tests count to
    /// see that independent commands were left to overlap.
    pub fn barriers(&self) -> u32 {
        self.barriers
    }

    /// Declares the accesses of the next command and inserts a barrier if it depends on an
    /// earlier one: it reads bytes written since the last barrier, or writes bytes read or
    /// written since then.
    fn access(&mut self, reads: Vec<Access>, writes: Vec<Access>) {
        let hazard = reads
            .iter()
            .any(|r| self.written.overlaps(r.buffer, &r.bytes))
            || writes.iter().any(|w| {
                self.written.overlaps(w.buffer, &w.bytes) || self.read.overlaps(w.buffer, &w.bytes)
            });
        if hazard {
            self.barrier();
        }
        for r in reads {
            self.read.add(r.buffer, r.bytes);
        }
        for w in writes {
            self.written.add(w.buffer, w.bytes);
        }
    }

    /// Refuses a buffer of another context and holds this one until the fence.
    fn hold_buffer(&mut self, buffer: &Buffer) -> Result<()> {
        buffer.check_context(self.ctx)?;
        self.held.push(buffer.memory().clone());
        Ok(())
    }

    /// Refuses an image of another context and holds this one until the fence.
    fn hold_image(&mut self, image: &Image) -> Result<()> {
        image.check_context(self.ctx)?;
        self.held.push(image.memory().clone());
        Ok(())
    }

    /// Refuses a pipeline of another context and holds this one until the fence.
    fn hold_pipeline(&mut self, pipeline: &Pipeline) -> Result<()> {
        pipeline.check_context(self.ctx)?;
        self.held.push(pipeline.objects().clone());
        Ok(())
    }

    fn begin_timing(&mut self, label: &'static str) -> Result<Option<(vk::QueryPool, u32)>> {
        if !self.profiled {
            return Ok(None);
        }
        let slot = self.timed.len() as u32;
        let pool_index = (slot / (QUERIES_PER_POOL / 2)) as usize;
        let query = (slot % (QUERIES_PER_POOL / 2)) * 2;
        if pool_index == self.frame.query_pools.len() {
            let info = vk::QueryPoolCreateInfo::default()
                .query_type(vk::QueryType::TIMESTAMP)
                .query_count(QUERIES_PER_POOL);
            // SAFETY: valid create info; destroyed with the frame.
            let pool = unsafe { self.ctx.device().create_query_pool(&info, None) }
                .vk("vkCreateQueryPool")?;
            self.frame.query_pools.push(pool);
        }
        let pool = self.frame.query_pools[pool_index];
        if query == 0 {
            // SAFETY: outside any render pass; resets the whole pool before its first use here.
            unsafe {
                self.ctx
                    .device()
                    .cmd_reset_query_pool(self.frame.cmd, pool, 0, QUERIES_PER_POOL)
            };
        }
        self.timed.push(label);
        self.ctx.write_timestamp2(self.frame.cmd, pool, query);
        Ok(Some((pool, query + 1)))
    }

    fn end_timing(&mut self, t: Option<(vk::QueryPool, u32)>) {
        if let Some((pool, query)) = t {
            self.ctx.write_timestamp2(self.frame.cmd, pool, query);
        }
    }

    fn allocate_set(&mut self, layout: vk::DescriptorSetLayout) -> Result<vk::DescriptorSet> {
        let d = self.ctx.device();
        loop {
            if self.desc_pool_in_use == self.frame.desc_pools.len() {
                let sizes = [
                    vk::DescriptorPoolSize::default()
                        .ty(vk::DescriptorType::STORAGE_BUFFER)
                        .descriptor_count(SETS_PER_POOL * 8),
                    vk::DescriptorPoolSize::default()
                        .ty(vk::DescriptorType::UNIFORM_BUFFER)
                        .descriptor_count(SETS_PER_POOL * 2),
                ];
                let info = vk::DescriptorPoolCreateInfo::default()
                    .max_sets(SETS_PER_POOL)
                    .pool_sizes(&sizes);
                // SAFETY: valid create info; destroyed with the frame.
                let pool = unsafe { d.create_descriptor_pool(&info, None) }
                    .vk("vkCreateDescriptorPool")?;
                self.frame.desc_pools.push(pool);
            }
            let layouts = [layout];
            let info = vk::DescriptorSetAllocateInfo::default()
                .descriptor_pool(self.frame.desc_pools[self.desc_pool_in_use])
                .set_layouts(&layouts);
            // SAFETY: the pool is owned by this frame and only used by this recorder.
            match unsafe { d.allocate_descriptor_sets(&info) } {
                Ok(sets) => return Ok(sets[0]),
                Err(vk::Result::ERROR_OUT_OF_POOL_MEMORY | vk::Result::ERROR_FRAGMENTED_POOL) => {
                    self.desc_pool_in_use += 1;
                }
                Err(e) => {
                    return Err(Error::Vulkan {
                        call: "vkAllocateDescriptorSets",
                        result: e,
                    })
                }
            }
        }
    }

    /// Runs `pipeline` over `groups` workgroups. `bindings` are given in binding order and are
    /// checked against the kernel's reflected layout, the device's range limits and alignment;
    /// `push` must have exactly the size of the kernel's push-constant block.
    pub fn dispatch<P: bytemuck::NoUninit>(
        &mut self,
        pipeline: &Pipeline,
        bindings: &[Binding<'_>],
        push: &P,
        groups: [u32; 3],
    ) -> Result<()> {
        let info = pipeline.info();
        let err = |msg: String| Error::Kernel {
            kernel: info.name,
            msg,
        };
        pipeline.check_context(self.ctx)?;
        if pipeline.graphics_targets().is_some() {
            return Err(err("a graphics pipeline is drawn, not dispatched".into()));
        }
        if bindings.len() != info.bindings.len() {
            return Err(err(format!(
                "{} bindings given, the kernel declares {}",
                bindings.len(),
                info.bindings.len()
            )));
        }
        let push_bytes = bytemuck::bytes_of(push);
        if push_bytes.len() != info.push_constant_size {
            return Err(err(format!(
                "push constants are {} bytes, the kernel's block is {}",
                push_bytes.len(),
                info.push_constant_size
            )));
        }
        let limits = self.ctx.info();
        if groups
            .iter()
            .zip(limits.max_workgroup_count)
            .any(|(&g, max)| g > max)
        {
            return Err(err(format!(
                "{groups:?} workgroups exceed the device's {:?}",
                limits.max_workgroup_count
            )));
        }
        if groups.contains(&0) {
            return Ok(());
        }

        let mut reads = Vec::new();
        let mut writes = Vec::new();
        let mut infos = Vec::with_capacity(bindings.len());
        for (b, decl) in bindings.iter().zip(info.bindings) {
            let (usage, max, align) = match decl.kind {
                BindingKind::StorageBuffer => (
                    vk::BufferUsageFlags::STORAGE_BUFFER,
                    limits.max_storage_buffer_range,
                    limits.min_storage_buffer_offset_alignment,
                ),
                BindingKind::UniformBuffer => (
                    vk::BufferUsageFlags::UNIFORM_BUFFER,
                    limits.max_uniform_buffer_range,
                    256,
                ),
                other => {
                    return Err(err(format!(
                        "binding {} ({}) is a {other:?}; only buffer bindings can be dispatched",
                        decl.binding, decl.name
                    )))
                }
            };
            b.buffer.check_context(self.ctx)?;
            let what = format!(
                "binding {} ({}) <- buffer {}",
                decl.binding,
                decl.name,
                b.buffer.name()
            );
            if !b.buffer.desc().usage.contains(usage) {
                return Err(err(format!("{what}: the buffer lacks usage {usage:?}")));
            }
            if b.range == 0 || b.range > max {
                return Err(err(format!(
                    "{what}: {} bytes bound, the device binds 1..={max} bytes per buffer; \
                     bind it in windows with Buffer::bind_range",
                    b.range
                )));
            }
            if b.offset % align != 0 {
                return Err(err(format!(
                    "{what}: offset {} is not a multiple of {align}",
                    b.offset
                )));
            }
            b.buffer.check_range(b.offset, b.range)?;
            if decl.access.reads() {
                reads.push(Access::of(b.buffer, b.offset, b.range));
            }
            if decl.access.writes() {
                writes.push(Access::of(b.buffer, b.offset, b.range));
            }
            infos.push(
                vk::DescriptorBufferInfo::default()
                    .buffer(b.buffer.raw())
                    .offset(b.offset)
                    .range(b.range),
            );
        }

        let set = self.allocate_set(pipeline.set_layout())?;
        let writes_info: Vec<_> = info
            .bindings
            .iter()
            .zip(&infos)
            .map(|(decl, bi)| {
                let ty = if decl.kind == BindingKind::UniformBuffer {
                    vk::DescriptorType::UNIFORM_BUFFER
                } else {
                    vk::DescriptorType::STORAGE_BUFFER
                };
                vk::WriteDescriptorSet::default()
                    .dst_set(set)
                    .dst_binding(decl.binding)
                    .descriptor_type(ty)
                    .buffer_info(std::slice::from_ref(bi))
            })
            .collect();
        self.access(reads, writes);
        self.hold_pipeline(pipeline)?;
        for b in bindings {
            self.hold_buffer(b.buffer)?;
        }
        let d = self.ctx.device();
        let cmd = self.frame.cmd;
        // SAFETY: the set is fresh and matches the pipeline's layout; every binding was checked.
        unsafe {
            d.update_descriptor_sets(&writes_info, &[]);
            d.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::COMPUTE, pipeline.raw());
            d.cmd_bind_descriptor_sets(
                cmd,
                vk::PipelineBindPoint::COMPUTE,
                pipeline.layout(),
                0,
                &[set],
                &[],
            );
            if !push_bytes.is_empty() {
                d.cmd_push_constants(
                    cmd,
                    pipeline.layout(),
                    pipeline.push_stages(),
                    0,
                    push_bytes,
                );
            }
        }
        let t = self.begin_timing(info.short_name())?;
        // SAFETY: pipeline and descriptors are bound above.
        unsafe { d.cmd_dispatch(cmd, groups[0], groups[1], groups[2]) };
        self.end_timing(t);
        Ok(())
    }

    /// Like [`Recorder::dispatch`], sized in invocations: each axis is rounded up to whole
    /// workgroups of the pipeline's (specialised) size.
    pub fn dispatch_threads<P: bytemuck::NoUninit>(
        &mut self,
        pipeline: &Pipeline,
        bindings: &[Binding<'_>],
        push: &P,
        threads: [u32; 3],
    ) -> Result<()> {
        let wg = pipeline.workgroup_size();
        let groups = [0, 1, 2].map(|i| threads[i].div_ceil(wg[i]));
        self.dispatch(pipeline, bindings, push, groups)
    }

    /// Records a copy of `size` bytes from byte `src_offset` of `src` to byte `dst_offset` of
    /// `dst`, with the barriers the ranges need; a size of 0 records nothing.
    pub fn copy_buffer(
        &mut self,
        src: &Buffer,
        src_offset: u64,
        dst: &Buffer,
        dst_offset: u64,
        size: u64,
    ) -> Result<()> {
        self.hold_buffer(src)?;
        self.hold_buffer(dst)?;
        src.check_range(src_offset, size)?;
        dst.check_range(dst_offset, size)?;
        if size == 0 {
            return Ok(());
        }
        self.access(
            vec![Access::of(src, src_offset, size)],
            vec![Access::of(dst, dst_offset, size)],
        );
        let region = [vk::BufferCopy::default()
            .src_offset(src_offset)
            .dst_offset(dst_offset)
            .size(size)];
        let t = self.begin_timing("copy_buffer")?;
        // SAFETY: both ranges were checked against their buffers.
        unsafe {
            self.ctx
                .device()
                .cmd_copy_buffer(self.frame.cmd, src.raw(), dst.raw(), &region)
        };
        self.end_timing(t);
        Ok(())
    }

    /// Fills `size` bytes from `offset` with the 32-bit pattern `value` (zeroing gradients).
    pub fn fill_buffer(
        &mut self,
        buffer: &Buffer,
        offset: u64,
        size: u64,
        value: u32,
    ) -> Result<()> {
        self.hold_buffer(buffer)?;
        buffer.check_range(offset, size)?;
        if !offset.is_multiple_of(4) || !size.is_multiple_of(4) {
            return Err(Error::InvalidInput(format!(
                "fill of buffer {}: offset and size must be multiples of 4",
                buffer.name()
            )));
        }
        if size == 0 {
            return Ok(());
        }
        self.access(Vec::new(), vec![Access::of(buffer, offset, size)]);
        let t = self.begin_timing("fill_buffer")?;
        // SAFETY: the range was checked.
        unsafe {
            self.ctx
                .device()
                .cmd_fill_buffer(self.frame.cmd, buffer.raw(), offset, size, value)
        };
        self.end_timing(t);
        Ok(())
    }

    /// Moves `image` from `from` to `to` layout, ordering it after all earlier work.
    pub fn transition(
        &mut self,
        image: &Image,
        from: vk::ImageLayout,
        to: vk::ImageLayout,
    ) -> Result<()> {
        self.hold_image(image)?;
        let b = [vk::ImageMemoryBarrier2::default()
            .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
            .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
            .dst_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
            .dst_access_mask(vk::AccessFlags2::MEMORY_READ | vk::AccessFlags2::MEMORY_WRITE)
            .old_layout(from)
            .new_layout(to)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .image(image.raw())
            .subresource_range(image.full_range())];
        self.ctx.pipeline_barrier2(
            self.frame.cmd,
            &vk::DependencyInfo::default().image_memory_barriers(&b),
        );
        Ok(())
    }

    /// Copies tightly packed texels from `buffer` into mip 0 of `image`, which must be in
    /// `TRANSFER_DST_OPTIMAL`.
    pub fn copy_buffer_to_image(&mut self, buffer: &Buffer, image: &Image) -> Result<()> {
        self.hold_buffer(buffer)?;
        self.hold_image(image)?;
        buffer.check_range(0, image.byte_size())?;
        self.access(vec![Access::of(buffer, 0, image.byte_size())], Vec::new());
        let region = [image.copy_region()];
        let t = self.begin_timing("copy_buffer_to_image")?;
        // SAFETY: the buffer holds the whole mip level; the layout is the caller's contract,
        // checked by the validation layer in tests.
        unsafe {
            self.ctx.device().cmd_copy_buffer_to_image(
                self.frame.cmd,
                buffer.raw(),
                image.raw(),
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                &region,
            )
        };
        self.end_timing(t);
        Ok(())
    }

    /// Copies mip 0 of `image` (in `TRANSFER_SRC_OPTIMAL`) into `buffer`, tightly packed.
    pub fn copy_image_to_buffer(&mut self, image: &Image, buffer: &Buffer) -> Result<()> {
        self.hold_image(image)?;
        self.hold_buffer(buffer)?;
        buffer.check_range(0, image.byte_size())?;
        self.access(Vec::new(), vec![Access::of(buffer, 0, image.byte_size())]);
        let region = [image.copy_region()];
        let t = self.begin_timing("copy_image_to_buffer")?;
        // SAFETY: as for copy_buffer_to_image.
        unsafe {
            self.ctx.device().cmd_copy_image_to_buffer(
                self.frame.cmd,
                image.raw(),
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                buffer.raw(),
                &region,
            )
        };
        self.end_timing(t);
        Ok(())
    }

    /// Clears the attachments and draws `draws` into them with `pipeline` over their whole
    /// extent. The attachments' earlier contents are discarded (they enter from `UNDEFINED`) and
    /// they are left in `TRANSFER_SRC_OPTIMAL`, ordered before any later command, ready for
    /// [`Recorder::copy_image_to_buffer`].
    pub fn draw(
        &mut self,
        pipeline: &Pipeline,
        colors: &[Attachment<'_>],
        depth: Option<Attachment<'_>>,
        draws: &[DrawCall<'_>],
    ) -> Result<()> {
        let info = pipeline.info();
        let err = |msg: String| Error::Kernel {
            kernel: info.name,
            msg,
        };
        self.hold_pipeline(pipeline)?;
        for a in colors.iter().chain(depth.as_ref()) {
            self.hold_image(a.image)?;
        }
        for dc in draws {
            self.hold_buffer(dc.vertices)?;
            self.hold_buffer(dc.indices)?;
        }
        let targets = pipeline
            .graphics_targets()
            .ok_or_else(|| err("a compute pipeline cannot draw".into()))?;
        let color_formats: Vec<_> = colors.iter().map(|a| a.image.desc().format).collect();
        if color_formats != targets.color_formats
            || depth.map(|d| d.image.desc().format) != targets.depth_format
        {
            return Err(err(format!(
                "attachments {color_formats:?} + {:?} differ from the pipeline's {:?} + {:?}",
                depth.map(|d| d.image.desc().format),
                targets.color_formats,
                targets.depth_format
            )));
        }
        let first = colors
            .first()
            .or(depth.as_ref())
            .ok_or_else(|| err("a draw needs at least one attachment".into()))?;
        let (width, height) = (first.image.desc().width, first.image.desc().height);
        if colors
            .iter()
            .chain(depth.as_ref())
            .any(|a| a.image.desc().width != width || a.image.desc().height != height)
        {
            return Err(err("attachments differ in size".into()));
        }
        let push_size = pipeline.layout_push_size();
        let mut reads = Vec::new();
        for dc in draws {
            if dc.push.len() != push_size {
                return Err(err(format!(
                    "push constants are {} bytes, the pipeline's block is {push_size}",
                    dc.push.len()
                )));
            }
            for (buf, usage) in [
                (dc.vertices, vk::BufferUsageFlags::VERTEX_BUFFER),
                (dc.indices, vk::BufferUsageFlags::INDEX_BUFFER),
            ] {
                if !buf.desc().usage.contains(usage) {
                    return Err(err(format!("buffer {} lacks usage {usage:?}", buf.name())));
                }
            }
            dc.indices
                .check_range(dc.first_index as u64 * 4, dc.index_count as u64 * 4)?;
            reads.push(Access::of(dc.vertices, 0, dc.vertices.size()));
            reads.push(Access::of(
                dc.indices,
                dc.first_index as u64 * 4,
                dc.index_count as u64 * 4,
            ));
        }
        // Geometry is typically uploaded by earlier submissions (staging copies on devices
        // without host-visible device memory), which the in-submission tracking cannot see; a
        // barrier's first scope reaches back over them, so one full barrier per draw orders
        // every upload before vertex input.
        self.barrier();
        self.access(reads, Vec::new());

        let attachment_stages = vk::PipelineStageFlags2::COLOR_ATTACHMENT_OUTPUT
            | vk::PipelineStageFlags2::EARLY_FRAGMENT_TESTS
            | vk::PipelineStageFlags2::LATE_FRAGMENT_TESTS;
        let attachment_access = vk::AccessFlags2::COLOR_ATTACHMENT_WRITE
            | vk::AccessFlags2::DEPTH_STENCIL_ATTACHMENT_READ
            | vk::AccessFlags2::DEPTH_STENCIL_ATTACHMENT_WRITE;
        let layout_of = |a: &Attachment<'_>| {
            if a.image.full_range().aspect_mask == vk::ImageAspectFlags::DEPTH {
                vk::ImageLayout::DEPTH_ATTACHMENT_OPTIMAL
            } else {
                vk::ImageLayout::COLOR_ATTACHMENT_OPTIMAL
            }
        };
        let all: Vec<&Attachment<'_>> = colors.iter().chain(depth.as_ref()).collect();
        let before: Vec<_> = all
            .iter()
            .map(|a| {
                vk::ImageMemoryBarrier2::default()
                    .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
                    .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
                    .dst_stage_mask(attachment_stages)
                    .dst_access_mask(attachment_access)
                    .old_layout(vk::ImageLayout::UNDEFINED)
                    .new_layout(layout_of(a))
                    .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
                    .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
                    .image(a.image.raw())
                    .subresource_range(a.image.full_range())
            })
            .collect();
        self.ctx.pipeline_barrier2(
            self.frame.cmd,
            &vk::DependencyInfo::default().image_memory_barriers(&before),
        );
        let color_infos: Vec<_> = colors
            .iter()
            .map(|a| {
                vk::RenderingAttachmentInfo::default()
                    .image_view(a.image.view())
                    .image_layout(vk::ImageLayout::COLOR_ATTACHMENT_OPTIMAL)
                    .load_op(vk::AttachmentLoadOp::CLEAR)
                    .store_op(vk::AttachmentStoreOp::STORE)
                    .clear_value(a.clear)
            })
            .collect();
        let depth_info = depth.map(|a| {
            vk::RenderingAttachmentInfo::default()
                .image_view(a.image.view())
                .image_layout(vk::ImageLayout::DEPTH_ATTACHMENT_OPTIMAL)
                .load_op(vk::AttachmentLoadOp::CLEAR)
                .store_op(vk::AttachmentStoreOp::STORE)
                .clear_value(a.clear)
        });
        let area = vk::Rect2D {
            offset: vk::Offset2D { x: 0, y: 0 },
            extent: vk::Extent2D { width, height },
        };
        let mut rendering = vk::RenderingInfo::default()
            .render_area(area)
            .layer_count(1)
            .color_attachments(&color_infos);
        if let Some(d) = depth_info.as_ref() {
            rendering = rendering.depth_attachment(d);
        }
        let t = self.begin_timing(info.short_name())?;
        let d = self.ctx.device();
        let cmd = self.frame.cmd;
        // SAFETY: the attachments are in the layouts named above, the pipeline was built for
        // their formats, and every buffer range was checked.
        unsafe {
            d.cmd_begin_rendering(cmd, &rendering);
            d.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::GRAPHICS, pipeline.raw());
            d.cmd_set_viewport(
                cmd,
                0,
                &[vk::Viewport {
                    x: 0.0,
                    y: 0.0,
                    width: width as f32,
                    height: height as f32,
                    min_depth: 0.0,
                    max_depth: 1.0,
                }],
            );
            d.cmd_set_scissor(cmd, 0, &[area]);
            for dc in draws {
                if dc.index_count == 0 {
                    continue;
                }
                d.cmd_bind_vertex_buffers(cmd, 0, &[dc.vertices.raw()], &[0]);
                d.cmd_bind_index_buffer(cmd, dc.indices.raw(), 0, vk::IndexType::UINT32);
                if !dc.push.is_empty() {
                    d.cmd_push_constants(
                        cmd,
                        pipeline.layout(),
                        pipeline.push_stages(),
                        0,
                        dc.push,
                    );
                }
                d.cmd_draw_indexed(cmd, dc.index_count, 1, dc.first_index, 0, 0);
            }
            d.cmd_end_rendering(cmd);
        }
        self.end_timing(t);
        let after: Vec<_> = all
            .iter()
            .map(|a| {
                vk::ImageMemoryBarrier2::default()
                    .src_stage_mask(attachment_stages)
                    .src_access_mask(attachment_access)
                    .dst_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
                    .dst_access_mask(vk::AccessFlags2::MEMORY_READ | vk::AccessFlags2::MEMORY_WRITE)
                    .old_layout(layout_of(a))
                    .new_layout(vk::ImageLayout::TRANSFER_SRC_OPTIMAL)
                    .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
                    .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
                    .image(a.image.raw())
                    .subresource_range(a.image.full_range())
            })
            .collect();
        self.ctx.pipeline_barrier2(
            self.frame.cmd,
            &vk::DependencyInfo::default().image_memory_barriers(&after),
        );
        Ok(())
    }
}
