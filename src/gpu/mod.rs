//! Adapter choice, the device, and the helpers every kernel's GPU dispatch uses.
//!
//! # How a backend is chosen
//!
//! vm-engine runs each kernel either as a WGSL compute shader through wgpu (the *GPU backend*) or
//! as its native CPU twin (the *CPU backend*). [`Backend::from_env`] reads `VM_BACKEND`:
//!
//! | `VM_BACKEND` | what happens |
//! | --- | --- |
//! | `auto` (default) | a hardware GPU if Vulkan reports one; else a software Vulkan adapter (Mesa's lavapipe), which is slow but runs the real shaders; else the CPU backend |
//! | `gpu` | the best Vulkan adapter, hardware or software; an error if there is none |
//! | `cpu` | the CPU twins, no instance is created |
//!
//! Only the Vulkan backend of wgpu is compiled in. That is deliberate: with its default backends
//! wgpu silently falls through to OpenGL on EGL's llvmpipe when no Vulkan driver exists, which
//! would make the choice of device accidental. `WGPU_ADAPTER_NAME=substring` narrows the adapters
//! considered, as in wgpu's own tools. The choice is logged in one line saying which and why.
//!
//! # Limits
//!
//! `wgpu::Limits::default()` is the WebGPU baseline, which is lower than what desktop adapters
//! give (and than what our kernels want for large batches). [`GpuContext`] asks for explicit
//! limits: the compute limits the kernels need (checked against the adapter, with an
//! [`Error::AdapterLimit`] naming the missing one) plus the adapter's own storage-binding and
//! buffer sizes, up to [`MAX_BINDING_BYTES`]. Work larger than one binding is split by
//! [`chunks`] into pieces that fit; lavapipe's binding limit is 128 MiB.
//!
//! # Errors from the driver
//!
//! wgpu reports validation errors through an *uncaptured error handler* that panics by default.
//! The context installs one that logs, and every pipeline creation and dispatch runs inside an
//! error scope ([`GpuContext::scoped`]), so a bad binding becomes an [`Error::Gpu`] instead of an
//! abort.

pub mod buffers;
pub mod chunks;
pub mod dispatch;
pub mod timing;
pub mod transfers;

use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};

/// The largest storage binding and buffer vm-engine asks for, in bytes (1 GiB).
///
/// Kernels index their bindings with `u32` element indices; keeping bindings at or below 1 GiB
/// keeps every index of 4-byte elements far from overflow while giving real GPUs large chunks.
pub const MAX_BINDING_BYTES: u64 = 1 << 30;

/// Which backend the user asked for (`VM_BACKEND`, `--backend`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum BackendChoice {
    /// Hardware GPU, else software Vulkan, else CPU.
    #[default]
    Auto,
    /// Any Vulkan adapter (hardware or software); an error if none.
    Gpu,
    /// The CPU twins.
    Cpu,
}

impl FromStr for BackendChoice {
    type Err = Error;
    fn from_str(value: &str) -> Result<Self> {
        match value.trim().to_ascii_lowercase().as_str() {
            "" | "auto" => Ok(BackendChoice::Auto),
            "gpu" => Ok(BackendChoice::Gpu),
            "cpu" => Ok(BackendChoice::Cpu),
            _ => Err(Error::InvalidSetting {
                name: "VM_BACKEND".into(),
                value: value.into(),
                expected: "one of auto, gpu, cpu".into(),
            }),
        }
    }
}

impl fmt::Display for BackendChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            BackendChoice::Auto => "auto",
            BackendChoice::Gpu => "gpu",
            BackendChoice::Cpu => "cpu",
        })
    }
}

/// Where kernels run. Cheap to clone: the GPU variant shares one [`GpuContext`].
#[derive(Clone)]
pub enum Backend {
    /// The native CPU twins, parallel over the machine's cores with rayon.
    Cpu,
    /// WGSL compute shaders on a wgpu adapter.
    Gpu(Arc<GpuContext>),
}

impl fmt::Debug for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Backend::Cpu => f.write_str("Backend::Cpu"),
            Backend::Gpu(ctx) => write!(f, "Backend::Gpu({:?})", ctx.info.name),
        }
    }
}

/// The backend that was chosen and the one-line reason, as logged.
#[derive(Clone, Debug)]
pub struct Selection {
    /// The backend.
    pub backend: Backend,
    /// Why this one, e.g. `"auto: no Vulkan adapter found (no driver installed?); using CPU"`.
    pub reason: String,
}

impl Backend {
    /// Short name used in tables and JSON: `"cpu"` or `"gpu"`.
    pub fn kind(&self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::Gpu(_) => "gpu",
        }
    }

    /// The adapter's name, or a description of the CPU (`"cpu: 2 threads"`).
    pub fn adapter_name(&self) -> String {
        match self {
            Backend::Cpu => format!("cpu: {} threads", rayon::current_num_threads()),
            Backend::Gpu(ctx) => ctx.info.name.clone(),
        }
    }

    /// The GPU context, if this is the GPU backend.
    pub fn gpu(&self) -> Option<&Arc<GpuContext>> {
        match self {
            Backend::Cpu => None,
            Backend::Gpu(ctx) => Some(ctx),
        }
    }

    /// Reads `VM_BACKEND` (default `auto`) and selects; logs the one-line reason.
    pub fn from_env() -> Result<Selection> {
        let choice = match std::env::var("VM_BACKEND") {
            Ok(value) => value.parse()?,
            Err(_) => BackendChoice::Auto,
        };
        Backend::select(choice)
    }

    /// The backend for the lockstep batch paths (the simulator, ContactOpt over a trajectory, DRO),
    /// and why. They pay a dispatch per step, which on a software adapter (lavapipe) is slower
    /// than the CPU twin, so `auto` keeps them on the CPU unless the adapter is a hardware GPU;
    /// `gpu` forces the adapter, whatever it is.
    pub fn select_for_lockstep(choice: BackendChoice) -> Result<(Backend, String)> {
        let selection = Backend::select(choice)?;
        Ok(match selection.backend.gpu() {
            Some(ctx) if ctx.is_software() && choice == BackendChoice::Auto => (Backend::Cpu, "cpu".to_string()),
            Some(_) => (selection.backend.clone(), selection.reason),
            None => (Backend::Cpu, "cpu".to_string()),
        })
    }

    /// Selects a backend for `choice` and logs which one and why, in one line.
    pub fn select(choice: BackendChoice) -> Result<Selection> {
        let selection = match choice {
            BackendChoice::Cpu => {
                Selection { backend: Backend::Cpu, reason: "cpu: requested; kernels run as native CPU twins".into() }
            }
            BackendChoice::Gpu | BackendChoice::Auto => match GpuContext::new() {
                Ok(ctx) => {
                    let kind = if ctx.is_software() {
                        "software Vulkan adapter (correct but slow; no hardware GPU found)"
                    } else {
                        "hardware GPU"
                    };
                    Selection {
                        reason: format!(
                            "{choice}: {kind} {:?} ({:?}, driver {} {})",
                            ctx.info.name, ctx.info.device_type, ctx.info.driver, ctx.info.driver_info
                        ),
                        backend: Backend::Gpu(Arc::new(ctx)),
                    }
                }
                Err(err) if choice == BackendChoice::Auto => {
                    Selection { backend: Backend::Cpu, reason: format!("auto: {err}; using the CPU backend") }
                }
                Err(err) => return Err(err),
            },
        };
        tracing::info!("backend {}", selection.reason);
        Ok(selection)
    }
}

/// A WGSL shader compiled into the binary: its file name in `shaders/` and its source.
#[derive(Clone, Copy, Debug)]
pub struct ShaderSource {
    /// File name in `shaders/`, e.g. `"distances.wgsl"`; names errors and cache entries.
    pub name: &'static str,
    /// The WGSL text.
    pub wgsl: &'static str,
}

/// One wgpu device with everything the kernels need: the adapter, its limits, a pipeline cache.
///
/// Create one per process (it is `Send + Sync`; share it through [`Backend::Gpu`]). Creating a
/// device costs 50–160 ms on lavapipe and the first dispatch of every pipeline compiles it (another
/// 100–250 ms there), which is why pipelines are cached here by shader and entry point.
pub struct GpuContext {
    /// The wgpu instance (Vulkan only).
    pub instance: wgpu::Instance,
    /// The adapter in use.
    pub adapter: wgpu::Adapter,
    /// The logical device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// The limits granted to `device` (what kernels may rely on).
    pub limits: wgpu::Limits,
    /// The features enabled on `device`.
    pub features: wgpu::Features,
    /// The adapter's name, type, driver and backend.
    pub info: wgpu::AdapterInfo,
    /// Host waits and bytes moved between host and device so far (see [`transfers`]).
    pub transfers: transfers::TransferCounter,
    pipelines: Mutex<HashMap<(&'static str, &'static str), wgpu::ComputePipeline>>,
}

impl fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GpuContext").field("adapter", &self.info.name).finish_non_exhaustive()
    }
}

/// The compute limits vm-engine's kernels need, from [`wgpu::Limits::defaults`] upwards.
///
/// Every kernel uses workgroups of at most 256 invocations, at most 16 KiB of workgroup memory
/// and at most 8 storage buffers; these are the WebGPU baseline and every Vulkan adapter has them,
/// but they are stated here so a shader that grows past them fails at device creation with a named
/// limit, not at dispatch. Binding and buffer sizes are raised to the adapter's (see
/// [`MAX_BINDING_BYTES`]).
pub fn required_limits(adapter: &wgpu::Limits) -> wgpu::Limits {
    let binding = adapter.max_storage_buffer_binding_size.min(MAX_BINDING_BYTES);
    wgpu::Limits {
        max_compute_invocations_per_workgroup: 256,
        max_compute_workgroup_size_x: 256,
        max_compute_workgroup_storage_size: 16384,
        max_storage_buffers_per_shader_stage: 8,
        max_compute_workgroups_per_dimension: 65535,
        max_storage_buffer_binding_size: binding,
        max_buffer_size: adapter.max_buffer_size.min(MAX_BINDING_BYTES).max(binding),
        ..wgpu::Limits::defaults()
    }
}

/// [`required_limits`] for an adapter, or an [`Error::AdapterLimit`] naming the first limit the
/// adapter cannot meet.
pub fn checked_limits(adapter_name: &str, adapter: &wgpu::Limits) -> Result<wgpu::Limits> {
    let limits = required_limits(adapter);
    let mut missing = None;
    limits.check_limits_with_fail_fn(adapter, true, |limit, required, available| {
        missing = Some(Error::AdapterLimit { adapter: adapter_name.to_string(), limit, required, available });
    });
    match missing {
        Some(err) => Err(err),
        None => Ok(limits),
    }
}

fn device_type_rank(device_type: wgpu::DeviceType) -> u32 {
    match device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

impl GpuContext {
    /// Opens the best Vulkan adapter (hardware before software), honouring `WGPU_ADAPTER_NAME`.
    ///
    /// Returns [`Error::NoAdapter`] if Vulkan has no adapter at all (no driver installed, or
    /// `VK_ICD_FILENAMES` points nowhere).
    pub fn new() -> Result<Self> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        desc.backends = wgpu::Backends::VULKAN;
        let instance = wgpu::Instance::new(desc);
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
        if let Ok(wanted) = std::env::var("WGPU_ADAPTER_NAME") {
            let wanted = wanted.to_lowercase();
            adapters.retain(|a| a.get_info().name.to_lowercase().contains(&wanted));
            if adapters.is_empty() {
                return Err(Error::NoAdapter {
                    reason: format!("no Vulkan adapter's name contains WGPU_ADAPTER_NAME={wanted:?}"),
                });
            }
        }
        adapters.sort_by_key(|a| device_type_rank(a.get_info().device_type));
        let adapter = adapters.into_iter().next().ok_or_else(|| Error::NoAdapter {
            reason: "no Vulkan adapter found (no Vulkan driver installed? \
                     `apt-get install mesa-vulkan-drivers libvulkan1` gives a software one)"
                .into(),
        })?;
        Self::from_adapter(instance, adapter)
    }

    /// Creates the device on a given adapter, after checking that it meets [`required_limits`]:
    /// with all the adapter's features and limits, as burn's runtime asks for them, so that burn
    /// can run on this same device (`dro::model::wgpu_device`; its kernels rely on
    /// what the adapter offers, and fail to launch on a device granted less). `limits` keeps
    /// what vm-engine's own kernels rely on.
    pub fn from_adapter(instance: wgpu::Instance, adapter: wgpu::Adapter) -> Result<Self> {
        let info = adapter.get_info();
        let limits = checked_limits(&info.name, &adapter.limits())?;
        // Mappable primary buffers are slow on discrete GPUs; burn leaves them out too.
        let features = adapter.features().difference(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("vm-engine"),
            required_features: features,
            required_limits: adapter.limits(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|err| Error::DeviceCreation { adapter: info.name.clone(), message: err.to_string() })?;
        // Errors outside an error scope would otherwise panic inside wgpu; every kernel uses
        // scopes, so anything reaching here is a bug worth a loud log line, not an abort.
        device.on_uncaptured_error(Arc::new(|err| {
            tracing::error!("uncaptured wgpu error: {err}");
        }));
        Ok(GpuContext {
            instance,
            adapter,
            device,
            queue,
            limits,
            features,
            info,
            transfers: transfers::TransferCounter::default(),
            pipelines: Mutex::new(HashMap::new()),
        })
    }

    /// Whether the adapter is a software rasteriser (lavapipe): results are exact, timings are not.
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Whether kernel time can be measured with timestamp queries on this device.
    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// The largest storage binding, in bytes, a kernel may use: chunk anything larger.
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits.max_storage_buffer_binding_size
    }

    /// Runs `f` inside validation and out-of-memory error scopes; any error wgpu reports becomes
    /// an [`Error::Gpu`] naming `kernel`.
    pub fn scoped<T>(&self, kernel: &'static str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let validation_error = pollster::block_on(validation.pop());
        let oom_error = pollster::block_on(oom.pop());
        if let Some(err) = validation_error.or(oom_error) {
            return Err(Error::Gpu { kernel, message: err.to_string() });
        }
        value
    }

    /// The compute pipeline for `entry` in `shader`, compiled once and cached.
    ///
    /// The layout is derived from the shader, so bind groups are made from
    /// `pipeline.get_bind_group_layout(0)`.
    pub fn pipeline(&self, shader: ShaderSource, entry: &'static str) -> Result<wgpu::ComputePipeline> {
        let key = (shader.name, entry);
        if let Some(pipeline) = self.lock_pipelines().get(&key) {
            return Ok(pipeline.clone());
        }
        let pipeline = self
            .scoped(shader.name, || {
                let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(shader.name),
                    source: wgpu::ShaderSource::Wgsl(shader.wgsl.into()),
                });
                Ok(self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: None,
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions::default(),
                    cache: None,
                }))
            })
            .map_err(|err| match err {
                Error::Gpu { message, .. } => Error::Shader { shader: shader.name, message },
                other => other,
            })?;
        self.lock_pipelines().insert(key, pipeline.clone());
        Ok(pipeline)
    }

    fn lock_pipelines(
        &self,
    ) -> std::sync::MutexGuard<'_, HashMap<(&'static str, &'static str), wgpu::ComputePipeline>> {
        // A panic while holding the lock cannot leave the map inconsistent (inserts are atomic),
        // so a poisoned lock is still safe to use.
        self.pipelines.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Blocks until all submitted work has finished.
    pub fn wait_idle(&self, kernel: &'static str) -> Result<()> {
        self.transfers.record_wait();
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|err| Error::Gpu { kernel, message: err.to_string() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_follow_the_adapter_and_name_what_is_missing() {
        let generous = wgpu::Limits {
            max_storage_buffer_binding_size: 4 << 30,
            max_buffer_size: 8 << 30,
            ..wgpu::Limits::defaults()
        };
        let limits = checked_limits("big", &generous).unwrap();
        assert_eq!(limits.max_storage_buffer_binding_size, MAX_BINDING_BYTES);
        assert_eq!(limits.max_buffer_size, MAX_BINDING_BYTES);

        let lavapipe_like = wgpu::Limits { max_storage_buffer_binding_size: 128 << 20, ..wgpu::Limits::defaults() };
        assert_eq!(checked_limits("lvp", &lavapipe_like).unwrap().max_storage_buffer_binding_size, 128 << 20);

        let small = wgpu::Limits { max_compute_workgroup_storage_size: 8192, ..wgpu::Limits::defaults() };
        let err = checked_limits("tiny gpu", &small).unwrap_err();
        assert_eq!(
            err.to_string(),
            "adapter \"tiny gpu\" offers max_compute_workgroup_storage_size = 8192, vm-engine needs 16384"
        );
    }
}
