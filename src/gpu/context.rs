//! The one Vulkan context: instance, physical device choice, device, queue and allocator.

use std::ffi::{c_void, CStr, CString};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use ash::vk;
use gpu_allocator::vulkan::{Allocator, AllocatorCreateDesc};
use serde::Serialize;

use crate::error::{Error, Result, VkResultExt};
use crate::gpu::profiler::Profiler;
use crate::gpu::recorder::FramePool;
use crate::gpu::tuning::Tuning;

/// How to open the context. `from_env` reads `STYLECITY_VALIDATION`, `STYLECITY_DEVICE` and
/// `STYLECITY_PROFILE`.
#[derive(Clone, Debug, Default)]
pub struct ContextOptions {
    /// Load the Khronos validation layer (with synchronization validation) and count its errors.
    pub validation: bool,
    /// A device index, or a case-insensitive substring of the device name.
    pub device: Option<String>,
    /// Time every recorded kernel with timestamp queries and print a table at exit.
    pub profile: bool,
    /// A folder where kernel choices measured on this device are cached ([`Tuning`]); `None`
    /// (`from_env`'s) chooses them by rule, without measuring. The CLI sets it
    /// (`STYLECITY_TUNING`).
    pub tuning: Option<PathBuf>,
}

impl ContextOptions {
    /// Options from the environment: `STYLECITY_VALIDATION` and `STYLECITY_PROFILE` are on when
    /// set to anything but empty or `0`; a non-empty `STYLECITY_DEVICE` picks the device.
    pub fn from_env() -> Self {
        let on = |name| {
            std::env::var(name)
                .map(|v| !v.is_empty() && v != "0")
                .unwrap_or(false)
        };
        ContextOptions {
            validation: on("STYLECITY_VALIDATION"),
            device: std::env::var("STYLECITY_DEVICE")
                .ok()
                .filter(|v| !v.is_empty()),
            profile: on("STYLECITY_PROFILE"),
            tuning: None,
        }
    }
}

/// Optional device features that kernels may need; each is enabled when the device has it.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Features {
    /// 16-bit float arithmetic in shaders (SPIR-V `Float16`).
    pub shader_float16: bool,
    /// 8-bit integer arithmetic in shaders (SPIR-V `Int8`).
    pub shader_int8: bool,
    /// 16-bit loads and stores in storage buffers (`StorageBuffer16BitAccess`).
    pub storage_buffer_16bit: bool,
    /// 8-bit loads and stores in storage buffers (`StorageBuffer8BitAccess`).
    pub storage_buffer_8bit: bool,
    /// `atomicAdd` on f32 in storage buffers (`VK_EXT_shader_atomic_float`).
    pub float32_atomic_add: bool,
    /// Timestamp queries on the chosen queue, which the profiler needs.
    pub timestamps: bool,
    /// Vulkan 1.3 dynamic rendering, which the graphics pipelines draw with.
    pub dynamic_rendering: bool,
    /// Needed by fragment shaders that read `gl_PrimitiveID` (the G-buffer's triangle ids).
    pub geometry_shader: bool,
    /// `subgroupBroadcast` with a lane chosen at run time (ballot operations in compute shaders
    /// and Vulkan 1.2's `subgroupBroadcastDynamicId`), on subgroups of a multiple of 8
    /// invocations: what the kernels' `SHARED_*` variants hand loads round with.
    pub subgroup_broadcast: bool,
    /// Buffer device addresses with 64-bit integers in shaders (Vulkan 1.2's
    /// `bufferDeviceAddress` and `shaderInt64`): kernels that read through a pointer in their
    /// push constants, as the Winograd convolutions do (`vgg::ops`).
    pub buffer_device_address: bool,
}

/// The facts about a device that decide what kernels can do, as `stylecity info` prints them.
#[derive(Clone, Debug, Serialize)]
pub struct DeviceInfo {
    /// Position of the device in the loader's enumeration; `STYLECITY_DEVICE` can name it by this.
    pub index: usize,
    /// Device name as the driver reports it.
    pub name: String,
    /// Device type: `discrete`, `integrated`, `virtual`, `cpu` or `other`.
    pub device_type: String,
    /// PCI vendor id (0x10de NVIDIA, 0x1002 AMD, 0x8086 Intel, 0x10005 Mesa for lavapipe).
    pub vendor_id: u32,
    /// Vendor-specific device id.
    pub device_id: u32,
    /// Highest Vulkan version the device supports, as `major.minor.patch`.
    pub api_version: String,
    /// Driver name (Vulkan 1.2 driver properties), e.g. `llvmpipe` or `NVIDIA`.
    pub driver_name: String,
    /// Driver version and build text, free-form as the driver gives it.
    pub driver_info: String,
    /// Invocations per subgroup (warp or wavefront width).
    pub subgroup_size: u32,
    /// Largest workgroup-shared memory a compute kernel may declare, in bytes.
    pub max_shared_memory_bytes: u32,
    /// Largest storage-buffer range one descriptor may bind, in bytes; larger tensors are bound
    /// in windows.
    pub max_storage_buffer_range: u64,
    /// Largest uniform-buffer range one descriptor may bind, in bytes.
    pub max_uniform_buffer_range: u64,
    /// Alignment in bytes that a storage-buffer binding's offset must have.
    pub min_storage_buffer_offset_alignment: u64,
    /// Largest push-constant block, in bytes.
    pub max_push_constants_bytes: u32,
    /// Most invocations one compute workgroup may have.
    pub max_workgroup_invocations: u32,
    /// Most invocations per workgroup along x, y and z.
    pub max_workgroup_size: [u32; 3],
    /// Most workgroups one dispatch may launch along x, y and z.
    pub max_workgroup_count: [u32; 3],
    /// Size of each memory heap, in bytes, in the device's heap order.
    pub heap_sizes_bytes: Vec<u64>,
    /// Nanoseconds per timestamp tick.
    pub timestamp_period_ns: f32,
    /// Optional features found on the device and enabled.
    pub features: Features,
}

/// What the debug messenger collects; boxed so its address stays fixed for the callback.
pub(crate) struct DebugState {
    errors: AtomicU64,
    messages: Mutex<Vec<String>>,
}

/// Synchronization2 is core in Vulkan 1.3 and an extension on 1.2 devices.
enum Sync2 {
    Core,
    Khr(ash::khr::synchronization2::Device),
}

/// Numbers contexts in the order they are opened, so that a resource can name the one it belongs to.
static NEXT_CONTEXT_ID: AtomicU64 = AtomicU64::new(1);

/// The Vulkan instance, device, its one graphics+compute queue and the memory allocator.
/// Every resource holds an `Arc<Context>`, so the device outlives everything made on it.
pub struct Context {
    id: u64,
    _entry: ash::Entry,
    instance: ash::Instance,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    debug_state: Box<DebugState>,
    physical_device: vk::PhysicalDevice,
    device: ash::Device,
    sync2: Sync2,
    queue: Mutex<vk::Queue>,
    queue_family: u32,
    allocator: Mutex<Option<Allocator>>,
    info: DeviceInfo,
    pub(crate) frames: FramePool,
    pub(crate) profiler: Profiler,
    tuning: Option<Tuning>,
}

unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    _types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    // SAFETY: the layer passes a valid callback-data pointer, and `user` is the boxed DebugState
    // that outlives the messenger (it is destroyed in `Context::drop` before the box).
    let (state, message) = unsafe {
        let state = &*(user as *const DebugState);
        let message = (*data)
            .message_as_c_str()
            .map(|m| m.to_string_lossy().into_owned())
            .unwrap_or_default();
        (state, message)
    };
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        state.errors.fetch_add(1, Ordering::SeqCst);
        log::error!("validation: {message}");
        if let Ok(mut m) = state.messages.lock() {
            if m.len() < 256 {
                m.push(message);
            }
        }
    } else if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::WARNING) {
        log::warn!("validation: {message}");
    }
    vk::FALSE
}

const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";

fn version_string(v: u32) -> String {
    format!(
        "{}.{}.{}",
        vk::api_version_major(v),
        vk::api_version_minor(v),
        vk::api_version_patch(v)
    )
}

fn type_rank(t: vk::PhysicalDeviceType) -> u32 {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => 0,
        vk::PhysicalDeviceType::INTEGRATED_GPU => 1,
        vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
        vk::PhysicalDeviceType::CPU => 3,
        _ => 4,
    }
}

fn type_name(t: vk::PhysicalDeviceType) -> &'static str {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => "discrete",
        vk::PhysicalDeviceType::INTEGRATED_GPU => "integrated",
        vk::PhysicalDeviceType::VIRTUAL_GPU => "virtual",
        vk::PhysicalDeviceType::CPU => "cpu",
        _ => "other",
    }
}

struct Candidate {
    index: usize,
    pd: vk::PhysicalDevice,
    name: String,
    props: vk::PhysicalDeviceProperties,
    family: u32,
}

impl Context {
    /// Opens the context with options from the environment.
    pub fn new() -> Result<Arc<Context>> {
        Self::with_options(ContextOptions::from_env())
    }

    /// Opens the context with the given options: loads the Vulkan loader (1.2 or newer), picks a
    /// device (the named one, else the first discrete GPU, then integrated, virtual, CPU) and
    /// creates the device with every optional feature it has.
    pub fn with_options(options: ContextOptions) -> Result<Arc<Context>> {
        // SAFETY: loading the system Vulkan loader; the Entry lives as long as the Context.
        let entry = unsafe { ash::Entry::load() }.map_err(|e| Error::Loader(e.to_string()))?;
        let debug_state = Box::new(DebugState {
            errors: AtomicU64::new(0),
            messages: Mutex::new(Vec::new()),
        });
        let instance = create_instance(&entry, options.validation, &debug_state)?;
        // A clone shares the loaded library: this one keeps it loaded until the instance is
        // destroyed below if opening the device fails (dropping the last Entry unloads the
        // loader, and destroy_instance would then call into unmapped code).
        match Self::open_device(entry.clone(), instance, options, debug_state) {
            Ok(ctx) => Ok(Arc::new(ctx)),
            Err(failed) => {
                let (instance, e) = *failed;
                // SAFETY: nothing else was created from the instance when open_device failed,
                // and `entry` still holds the loader.
                unsafe { instance.destroy_instance(None) };
                drop(entry);
                Err(e)
            }
        }
    }

    fn open_device(
        entry: ash::Entry,
        instance: ash::Instance,
        options: ContextOptions,
        debug_state: Box<DebugState>,
    ) -> std::result::Result<Context, Box<(ash::Instance, Error)>> {
        let debug = if options.validation {
            let loader = ash::ext::debug_utils::Instance::new(&entry, &instance);
            let info = messenger_info(&debug_state);
            // SAFETY: the instance was created with VK_EXT_debug_utils when validation is on.
            match unsafe { loader.create_debug_utils_messenger(&info, None) } {
                Ok(m) => Some((loader, m)),
                Err(e) => {
                    return Err(Box::new((
                        instance,
                        Error::Vulkan {
                            call: "vkCreateDebugUtilsMessengerEXT",
                            result: e,
                        },
                    )))
                }
            }
        } else {
            None
        };
        let destroy_debug = |debug: &Option<(ash::ext::debug_utils::Instance, _)>| {
            if let Some((loader, m)) = debug {
                // SAFETY: the messenger belongs to this instance and is destroyed once.
                unsafe { loader.destroy_debug_utils_messenger(*m, None) };
            }
        };
        let candidate = match choose_device(&instance, options.device.as_deref()) {
            Ok(c) => c,
            Err(e) => {
                destroy_debug(&debug);
                return Err(Box::new((instance, e)));
            }
        };
        match build_device(&instance, &candidate) {
            Ok((device, sync2, info)) => {
                // SAFETY: the queue family and index were requested at device creation.
                let queue = unsafe { device.get_device_queue(candidate.family, 0) };
                let allocator = Allocator::new(&AllocatorCreateDesc {
                    instance: instance.clone(),
                    device: device.clone(),
                    physical_device: candidate.pd,
                    debug_settings: Default::default(),
                    buffer_device_address: info.features.buffer_device_address,
                    allocation_sizes: Default::default(),
                });
                let allocator = match allocator {
                    Ok(a) => a,
                    Err(e) => {
                        // SAFETY: the device has no child objects yet.
                        unsafe { device.destroy_device(None) };
                        destroy_debug(&debug);
                        return Err(Box::new((instance, e.into())));
                    }
                };
                let profiler = Profiler::new(
                    options.profile && info.features.timestamps,
                    info.timestamp_period_ns,
                );
                if options.profile && !info.features.timestamps {
                    log::warn!("profiling requested but this queue has no timestamp support");
                }
                let tuning = options
                    .tuning
                    .as_deref()
                    .map(|dir| Tuning::open(dir, &info));
                Ok(Context {
                    id: NEXT_CONTEXT_ID.fetch_add(1, Ordering::Relaxed),
                    _entry: entry,
                    instance,
                    debug,
                    debug_state,
                    physical_device: candidate.pd,
                    device,
                    sync2,
                    queue: Mutex::new(queue),
                    queue_family: candidate.family,
                    allocator: Mutex::new(Some(allocator)),
                    info,
                    frames: FramePool::default(),
                    profiler,
                    tuning,
                })
            }
            Err(e) => {
                destroy_debug(&debug);
                Err(Box::new((instance, e)))
            }
        }
    }

    /// This context's number, unique in the process; errors about foreign resources name it.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Refuses a resource of another context: its handles belong to another `VkDevice`, and
    /// recording them here would be undefined behaviour rather than an error.
    pub(crate) fn check_owner(
        &self,
        kind: &'static str,
        name: &str,
        owner: &Context,
    ) -> Result<()> {
        if owner.id == self.id {
            return Ok(());
        }
        Err(Error::ForeignResource {
            kind,
            name: name.to_string(),
            owner: owner.id,
            context: self.id,
        })
    }

    /// Logical device, for raw Vulkan calls.
    pub fn device(&self) -> &ash::Device {
        &self.device
    }

    /// Vulkan instance the device was created from.
    pub fn instance(&self) -> &ash::Instance {
        &self.instance
    }

    /// Physical device chosen at open.
    pub fn physical_device(&self) -> vk::PhysicalDevice {
        self.physical_device
    }

    /// Queue family of the one queue all work is submitted to (graphics and compute).
    pub fn queue_family(&self) -> u32 {
        self.queue_family
    }

    /// Facts about the chosen device, as `stylecity info` prints them.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// Optional features enabled on the device.
    pub fn features(&self) -> &Features {
        &self.info.features
    }

    /// Errors the validation layer reported so far (always 0 without validation).
    pub fn validation_errors(&self) -> u64 {
        self.debug_state.errors.load(Ordering::SeqCst)
    }

    /// The validation error messages seen so far (the first 256).
    pub fn validation_messages(&self) -> Vec<String> {
        self.debug_state
            .messages
            .lock()
            .map(|m| m.clone())
            .unwrap_or_default()
    }

    /// Whether the Khronos validation layer is loaded and its errors are being counted.
    pub fn validation_enabled(&self) -> bool {
        self.debug.is_some()
    }

    /// Kernel timing profiler; it records only when `STYLECITY_PROFILE` was set and the queue
    /// has timestamps.
    pub fn profiler(&self) -> &Profiler {
        &self.profiler
    }

    /// The measured kernel choices of this device, when the context was opened with a tuning
    /// folder.
    pub fn tuning(&self) -> Option<&Tuning> {
        self.tuning.as_ref()
    }

    /// Whether kernels with a `SHARED_*` variant should run it: on CPU devices with subgroup
    /// broadcast. lavapipe (Mesa 25.0) proves a load uniform only when its address is built from
    /// constants and push constants, so a weight every lane reads inside a loop is loaded once
    /// per lane; the variants load it once per subgroup octet and broadcast it, 2-3× faster
    /// convolutions there (README, "The VGG-19 loss network"). A GPU serves such loads from a
    /// broadcast cache, and the variants are unmeasured on one, so GPUs run the plain builds.
    pub fn prefers_shared_loads(&self) -> bool {
        self.info.features.subgroup_broadcast && self.info.device_type == "cpu"
    }

    /// Checks that the device supports every optional capability a kernel's SPIR-V declares.
    pub(crate) fn check_capabilities(
        &self,
        kernel: &'static str,
        caps: &[&'static str],
    ) -> Result<()> {
        let f = &self.info.features;
        for cap in caps {
            let ok = match *cap {
                "Float16" => f.shader_float16,
                "Int8" => f.shader_int8,
                "StorageBuffer16BitAccess" => f.storage_buffer_16bit,
                "StorageBuffer8BitAccess" => f.storage_buffer_8bit,
                "AtomicFloat32AddEXT" => f.float32_atomic_add,
                "Geometry" => f.geometry_shader,
                "GroupNonUniformBallot" => f.subgroup_broadcast,
                "Int64" | "PhysicalStorageBufferAddresses" => f.buffer_device_address,
                _ => false,
            };
            if !ok {
                let why = if *cap == "GroupNonUniformBallot" {
                    " (with subgroupBroadcastDynamicId, on subgroups of a multiple of 8)"
                } else {
                    ""
                };
                return Err(Error::Unsupported(format!(
                    "kernel {kernel} needs the SPIR-V capability {cap}{why}, which {} does not \
                     offer",
                    self.info.name
                )));
            }
        }
        Ok(())
    }

    pub(crate) fn with_allocator<T>(&self, f: impl FnOnce(&mut Allocator) -> T) -> T {
        let mut guard = self.allocator.lock().unwrap_or_else(|p| p.into_inner());
        f(guard.as_mut().expect("allocator lives until Context::drop"))
    }

    pub(crate) fn queue(&self) -> std::sync::MutexGuard<'_, vk::Queue> {
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(crate) fn pipeline_barrier2(&self, cmd: vk::CommandBuffer, dep: &vk::DependencyInfo<'_>) {
        // SAFETY: `cmd` is in the recording state and the dependency info is well formed.
        unsafe {
            match &self.sync2 {
                Sync2::Core => self.device.cmd_pipeline_barrier2(cmd, dep),
                Sync2::Khr(ext) => ext.cmd_pipeline_barrier2(cmd, dep),
            }
        }
    }

    pub(crate) fn write_timestamp2(&self, cmd: vk::CommandBuffer, pool: vk::QueryPool, query: u32) {
        let stage = vk::PipelineStageFlags2::ALL_COMMANDS;
        // SAFETY: `cmd` is recording, the query was reset in this command buffer.
        unsafe {
            match &self.sync2 {
                Sync2::Core => self.device.cmd_write_timestamp2(cmd, stage, pool, query),
                Sync2::Khr(ext) => ext.cmd_write_timestamp2(cmd, stage, pool, query),
            }
        }
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        // SAFETY: every resource holds an Arc<Context>, so none is alive here; waiting for idle
        // makes the teardown order below safe.
        unsafe {
            let _ = self.device.device_wait_idle();
            self.frames.destroy(&self.device);
            if let Ok(mut a) = self.allocator.lock() {
                a.take();
            }
            self.device.destroy_device(None);
            if let Some((loader, m)) = self.debug.take() {
                loader.destroy_debug_utils_messenger(m, None);
            }
            self.instance.destroy_instance(None);
        }
        self.profiler.print_at_exit(&self.info.name);
    }
}

fn messenger_info(state: &DebugState) -> vk::DebugUtilsMessengerCreateInfoEXT<'static> {
    vk::DebugUtilsMessengerCreateInfoEXT::default()
        .message_severity(
            vk::DebugUtilsMessageSeverityFlagsEXT::ERROR
                | vk::DebugUtilsMessageSeverityFlagsEXT::WARNING,
        )
        .message_type(
            vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                | vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
        )
        .pfn_user_callback(Some(debug_callback))
        .user_data(state as *const DebugState as *mut c_void)
}

fn create_instance(
    entry: &ash::Entry,
    validation: bool,
    debug_state: &DebugState,
) -> Result<ash::Instance> {
    // SAFETY: plain queries of the loader.
    let loader_version = unsafe { entry.try_enumerate_instance_version() }
        .vk("vkEnumerateInstanceVersion")?
        .unwrap_or(vk::API_VERSION_1_0);
    if loader_version < vk::API_VERSION_1_2 {
        return Err(Error::NoDevice(format!(
            "the Vulkan loader is version {}; stylecity needs Vulkan 1.2 or newer",
            version_string(loader_version)
        )));
    }
    let app_name = CString::new("stylecity").expect("no NUL");
    let app = vk::ApplicationInfo::default()
        .application_name(&app_name)
        .engine_name(&app_name)
        .api_version(loader_version.min(vk::API_VERSION_1_3));

    let mut layers = Vec::new();
    let mut extensions = Vec::new();
    if validation {
        // SAFETY: plain query of the loader.
        let available = unsafe { entry.enumerate_instance_layer_properties() }
            .vk("vkEnumerateInstanceLayerProperties")?;
        if !available
            .iter()
            .any(|l| l.layer_name_as_c_str() == Ok(VALIDATION_LAYER))
        {
            return Err(Error::Unsupported(
                "validation was requested but VK_LAYER_KHRONOS_validation is not installed \
                 (apt-get install vulkan-validationlayers, or unset STYLECITY_VALIDATION)"
                    .into(),
            ));
        }
        layers.push(VALIDATION_LAYER.as_ptr());
        extensions.push(ash::ext::debug_utils::NAME.as_ptr());
        extensions.push(ash::ext::validation_features::NAME.as_ptr());
    }
    // Synchronization validation checks the recorder's automatic barriers in every GPU test.
    let enables = [vk::ValidationFeatureEnableEXT::SYNCHRONIZATION_VALIDATION];
    let mut features = vk::ValidationFeaturesEXT::default().enabled_validation_features(&enables);
    let mut messenger = messenger_info(debug_state);
    let mut info = vk::InstanceCreateInfo::default()
        .application_info(&app)
        .enabled_layer_names(&layers)
        .enabled_extension_names(&extensions);
    if validation {
        info = info.push_next(&mut features).push_next(&mut messenger);
    }
    // SAFETY: every pointer in `info` refers to locals that outlive the call.
    unsafe { entry.create_instance(&info, None) }.vk("vkCreateInstance")
}

fn choose_device(instance: &ash::Instance, wanted: Option<&str>) -> Result<Candidate> {
    // SAFETY: plain queries of the instance.
    let devices =
        unsafe { instance.enumerate_physical_devices() }.vk("vkEnumeratePhysicalDevices")?;
    let mut candidates = Vec::new();
    let mut rejected = Vec::new();
    for (index, pd) in devices.into_iter().enumerate() {
        // SAFETY: `pd` comes from this instance.
        let props = unsafe { instance.get_physical_device_properties(pd) };
        let name = props
            .device_name_as_c_str()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if props.api_version < vk::API_VERSION_1_2 {
            rejected.push(format!(
                "{index}: {name} (Vulkan {} < 1.2)",
                version_string(props.api_version)
            ));
            continue;
        }
        // SAFETY: `pd` comes from this instance.
        let families = unsafe { instance.get_physical_device_queue_family_properties(pd) };
        let want = vk::QueueFlags::COMPUTE | vk::QueueFlags::GRAPHICS;
        let Some(family) = families.iter().position(|f| f.queue_flags.contains(want)) else {
            rejected.push(format!("{index}: {name} (no graphics+compute queue)"));
            continue;
        };
        candidates.push(Candidate {
            index,
            pd,
            name,
            props,
            family: family as u32,
        });
    }
    let listing = || {
        let mut all: Vec<String> = candidates
            .iter()
            .map(|c| format!("{}: {}", c.index, c.name))
            .collect();
        all.extend(rejected.iter().cloned());
        if all.is_empty() {
            "none (install a Vulkan driver, e.g. apt-get install mesa-vulkan-drivers)".to_string()
        } else {
            all.join(", ")
        }
    };
    let chosen = match wanted {
        Some(w) => {
            let lower = w.to_lowercase();
            let pos = match w.parse::<usize>() {
                Ok(i) => candidates.iter().position(|c| c.index == i),
                Err(_) => candidates
                    .iter()
                    .position(|c| c.name.to_lowercase().contains(&lower)),
            };
            pos.ok_or_else(|| {
                Error::NoDevice(format!(
                    "STYLECITY_DEVICE={w} matches no usable device; devices: {}",
                    listing()
                ))
            })?
        }
        None => candidates
            .iter()
            .enumerate()
            .min_by_key(|(_, c)| (type_rank(c.props.device_type), c.index))
            .map(|(i, _)| i)
            .ok_or_else(|| Error::NoDevice(format!("devices: {}", listing())))?,
    };
    Ok(candidates.swap_remove(chosen))
}

type BuiltDevice = (ash::Device, Sync2, DeviceInfo);

fn build_device(instance: &ash::Instance, c: &Candidate) -> Result<BuiltDevice> {
    // SAFETY: plain queries of a physical device from this instance.
    let ext_props = unsafe { instance.enumerate_device_extension_properties(c.pd) }
        .vk("vkEnumerateDeviceExtensionProperties")?;
    let has_ext = |name: &CStr| {
        ext_props
            .iter()
            .any(|e| e.extension_name_as_c_str() == Ok(name))
    };
    let core13 = c.props.api_version >= vk::API_VERSION_1_3;
    let khr_sync2 = !core13 && has_ext(ash::khr::synchronization2::NAME);
    if !core13 && !khr_sync2 {
        return Err(Error::Unsupported(format!(
            "{} has neither Vulkan 1.3 nor VK_KHR_synchronization2",
            c.name
        )));
    }
    let has_atomic_float = has_ext(ash::ext::shader_atomic_float::NAME);

    // Query what the device offers.
    let base_features: vk::PhysicalDeviceFeatures;
    let mut q11 = vk::PhysicalDeviceVulkan11Features::default();
    let mut q12 = vk::PhysicalDeviceVulkan12Features::default();
    let mut q13 = vk::PhysicalDeviceVulkan13Features::default();
    let mut qaf = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default();
    {
        let mut q = vk::PhysicalDeviceFeatures2::default()
            .push_next(&mut q11)
            .push_next(&mut q12);
        if core13 {
            q = q.push_next(&mut q13);
        }
        if has_atomic_float {
            q = q.push_next(&mut qaf);
        }
        // SAFETY: the chain only holds structs this device's API version knows.
        unsafe { instance.get_physical_device_features2(c.pd, &mut q) };
        base_features = q.features;
    }
    let mut p11 = vk::PhysicalDeviceVulkan11Properties::default();
    let mut p12 = vk::PhysicalDeviceVulkan12Properties::default();
    {
        let mut p = vk::PhysicalDeviceProperties2::default()
            .push_next(&mut p11)
            .push_next(&mut p12);
        // SAFETY: as above.
        unsafe { instance.get_physical_device_properties2(c.pd, &mut p) };
    }
    // SAFETY: as above.
    let families = unsafe { instance.get_physical_device_queue_family_properties(c.pd) };
    // SAFETY: as above.
    let mem = unsafe { instance.get_physical_device_memory_properties(c.pd) };
    let limits = c.props.limits;

    let features = Features {
        shader_float16: q12.shader_float16 == vk::TRUE,
        shader_int8: q12.shader_int8 == vk::TRUE,
        storage_buffer_16bit: q11.storage_buffer16_bit_access == vk::TRUE,
        storage_buffer_8bit: q12.storage_buffer8_bit_access == vk::TRUE,
        float32_atomic_add: has_atomic_float && qaf.shader_buffer_float32_atomic_add == vk::TRUE,
        timestamps: families[c.family as usize].timestamp_valid_bits > 0
            && limits.timestamp_compute_and_graphics == vk::TRUE,
        dynamic_rendering: core13 && q13.dynamic_rendering == vk::TRUE,
        geometry_shader: base_features.geometry_shader == vk::TRUE,
        subgroup_broadcast: p11
            .subgroup_supported_stages
            .contains(vk::ShaderStageFlags::COMPUTE)
            && p11
                .subgroup_supported_operations
                .contains(vk::SubgroupFeatureFlags::BASIC | vk::SubgroupFeatureFlags::BALLOT)
            && p11.subgroup_size.is_multiple_of(8)
            && q12.subgroup_broadcast_dynamic_id == vk::TRUE,
        buffer_device_address: q12.buffer_device_address == vk::TRUE
            && base_features.shader_int64 == vk::TRUE,
    };

    // Enable exactly what was found.
    let mut e11 = vk::PhysicalDeviceVulkan11Features::default()
        .storage_buffer16_bit_access(features.storage_buffer_16bit);
    let mut e12 = vk::PhysicalDeviceVulkan12Features::default()
        .shader_float16(features.shader_float16)
        .shader_int8(features.shader_int8)
        .storage_buffer8_bit_access(features.storage_buffer_8bit)
        .subgroup_broadcast_dynamic_id(features.subgroup_broadcast)
        .buffer_device_address(features.buffer_device_address)
        .host_query_reset(true);
    let mut e13 = vk::PhysicalDeviceVulkan13Features::default()
        .synchronization2(true)
        .dynamic_rendering(features.dynamic_rendering);
    let enabled_base = vk::PhysicalDeviceFeatures::default()
        .geometry_shader(features.geometry_shader)
        .shader_int64(features.buffer_device_address);
    let mut esync = vk::PhysicalDeviceSynchronization2Features::default().synchronization2(true);
    let mut eaf = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default()
        .shader_buffer_float32_atomic_add(features.float32_atomic_add);
    let mut extensions = Vec::new();
    if khr_sync2 {
        extensions.push(ash::khr::synchronization2::NAME.as_ptr());
    }
    if features.float32_atomic_add {
        extensions.push(ash::ext::shader_atomic_float::NAME.as_ptr());
    }
    let priorities = [1.0f32];
    let queues = [vk::DeviceQueueCreateInfo::default()
        .queue_family_index(c.family)
        .queue_priorities(&priorities)];
    let mut info = vk::DeviceCreateInfo::default()
        .queue_create_infos(&queues)
        .enabled_extension_names(&extensions)
        .enabled_features(&enabled_base)
        .push_next(&mut e11)
        .push_next(&mut e12);
    info = if core13 {
        info.push_next(&mut e13)
    } else {
        info.push_next(&mut esync)
    };
    if features.float32_atomic_add {
        info = info.push_next(&mut eaf);
    }
    // SAFETY: every pointer in `info` refers to locals that outlive the call.
    let device = unsafe { instance.create_device(c.pd, &info, None) }.vk("vkCreateDevice")?;
    let sync2 = if core13 {
        Sync2::Core
    } else {
        Sync2::Khr(ash::khr::synchronization2::Device::new(instance, &device))
    };

    let cstr = |s: std::result::Result<&CStr, _>| {
        s.map(|s: &CStr| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let info = DeviceInfo {
        index: c.index,
        name: c.name.clone(),
        device_type: type_name(c.props.device_type).into(),
        vendor_id: c.props.vendor_id,
        device_id: c.props.device_id,
        api_version: version_string(c.props.api_version),
        driver_name: cstr(p12.driver_name_as_c_str()),
        driver_info: cstr(p12.driver_info_as_c_str()),
        subgroup_size: p11.subgroup_size,
        max_shared_memory_bytes: limits.max_compute_shared_memory_size,
        max_storage_buffer_range: limits.max_storage_buffer_range as u64,
        max_uniform_buffer_range: limits.max_uniform_buffer_range as u64,
        min_storage_buffer_offset_alignment: limits.min_storage_buffer_offset_alignment,
        max_push_constants_bytes: limits.max_push_constants_size,
        max_workgroup_invocations: limits.max_compute_work_group_invocations,
        max_workgroup_size: limits.max_compute_work_group_size,
        max_workgroup_count: limits.max_compute_work_group_count,
        heap_sizes_bytes: mem.memory_heaps[..mem.memory_heap_count as usize]
            .iter()
            .map(|h| h.size)
            .collect(),
        timestamp_period_ns: limits.timestamp_period,
        features,
    };
    Ok((device, sync2, info))
}
