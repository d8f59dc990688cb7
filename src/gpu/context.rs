//! The wgpu adapter, device and queue shared by the GPU stages, and small buffer helpers.

use crate::error::{Error, Result};
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll, Wake, Waker};

/// Runs a future to completion on this thread (wgpu's few async calls resolve after a
/// device poll; this avoids an executor dependency).
pub(super) fn block_on<F: std::future::Future>(fut: F) -> F::Output {
    struct Unpark(std::thread::Thread);
    impl Wake for Unpark {
        fn wake(self: Arc<Self>) {
            self.0.unpark()
        }
    }
    let waker = Waker::from(Arc::new(Unpark(std::thread::current())));
    let mut cx = Context::from_waker(&waker);
    let mut fut = std::pin::pin!(fut);
    loop {
        if let Poll::Ready(v) = fut.as_mut().poll(&mut cx) {
            return v;
        }
        std::thread::park();
    }
}

fn gpu_error(what: &str, message: impl std::fmt::Display) -> Error {
    Error::Gpu(format!("{what}: {message}"))
}

/// The instance: Vulkan, Metal, DX12 unless `WGPU_BACKEND` names others (OpenGL only
/// on request: probing Mesa's EGL without a display prints errors and adds nothing).
fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if std::env::var_os("WGPU_BACKEND").is_none() {
        desc.backends = wgpu::Backends::PRIMARY;
    }
    wgpu::Instance::new(desc)
}

/// The adapters wgpu sees, one line each (`name (type, backend)`); honours
/// `WGPU_BACKEND` and `WGPU_ADAPTER_NAME`.
pub fn adapters() -> Vec<String> {
    let instance = instance();
    block_on(instance.enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .map(|a| {
            let i = a.get_info();
            format!("{} ({:?}, {:?})", i.name, i.device_type, i.backend)
        })
        .collect()
}

/// A wgpu device and queue with the adapter's own limits (large storage buffers).
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    /// The adapter in use.
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuContext({})", self.describe())
    }
}

impl GpuContext {
    /// Opens the adapter wgpu prefers (high performance; `WGPU_ADAPTER_NAME` /
    /// `WGPU_BACKEND` override). The error names every adapter found and how to get one.
    pub fn new() -> Result<Self> {
        let instance = instance();
        let options = wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::from_env().unwrap_or(wgpu::PowerPreference::HighPerformance),
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        };
        let found = || {
            let found = adapters();
            if found.is_empty() { "none".to_string() } else { found.join(", ") }
        };
        let hint = "install a Vulkan/Metal/DX12 driver, or on Linux without a GPU Debian's mesa-vulkan-drivers for the llvmpipe CPU adapter";
        let adapter = match std::env::var("WGPU_ADAPTER_NAME") {
            Ok(want) => {
                let all = block_on(instance.enumerate_adapters(wgpu::Backends::all()));
                all.into_iter().find(|a| a.get_info().name.to_lowercase().contains(&want.to_lowercase())).ok_or_else(|| {
                    gpu_error("no usable wgpu adapter", format!("none is named like WGPU_ADAPTER_NAME='{want}' (adapters found: {})", found()))
                })?
            }
            Err(_) => block_on(instance.request_adapter(&options))
                .map_err(|e| gpu_error("no usable wgpu adapter", format!("{e} (adapters found: {}; {hint})", found())))?,
        };
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("anygs2mesh"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| gpu_error(&format!("opening {}", info.name), e))?;
        Ok(GpuContext { device, queue, info, limits })
    }

    /// One context per process, opened on first use (tests and sessions share it; a
    /// device per session costs a driver start-up each).
    pub fn shared() -> Result<Arc<Self>> {
        static SHARED: OnceLock<std::result::Result<Arc<GpuContext>, String>> = OnceLock::new();
        SHARED
            .get_or_init(|| {
                GpuContext::new().map(Arc::new).map_err(|e| match e {
                    Error::Gpu(m) => m,
                    other => other.to_string(),
                })
            })
            .clone()
            .map_err(Error::Gpu)
    }

    /// Runs `f` with the device's validation and out-of-memory errors captured: an
    /// error raised inside becomes `Err` (naming `what`) instead of wgpu's default panic.
    pub(super) fn scoped<T>(&self, what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = block_on(validation.pop());
        let o = block_on(oom.pop());
        if let Some(e) = v.or(o) {
            return Err(gpu_error(what, e));
        }
        out
    }

    /// `name (type, backend)` of the adapter in use.
    pub fn describe(&self) -> String {
        format!("{} ({:?}, {:?})", self.info.name, self.info.device_type, self.info.backend)
    }

    /// Compiles `source` (WGSL) and makes a compute pipeline for `entry` with layout
    /// inferred from the shader.
    pub(super) fn pipeline(&self, label: &str, source: &str, entry: &str) -> wgpu::ComputePipeline {
        let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(label), source: wgpu::ShaderSource::Wgsl(source.into()) });
        self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(label),
            layout: None,
            module: &module,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        })
    }

    /// Like [`GpuContext::pipeline`] with an explicit group-0 layout of one uniform buffer
    /// at binding 0 and `storage` read-write storage buffers after it (for files whose
    /// entry points use different subsets of the bindings).
    pub(super) fn pipeline_all_bindings(&self, label: &str, source: &str, entry: &str, storage: u32) -> wgpu::ComputePipeline {
        let entry_of = |binding: u32, ty: wgpu::BufferBindingType| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        };
        let mut entries = vec![entry_of(0, wgpu::BufferBindingType::Uniform)];
        entries.extend((1..=storage).map(|b| entry_of(b, wgpu::BufferBindingType::Storage { read_only: false })));
        let bgl = self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(label), entries: &entries });
        let layout =
            self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor { label: Some(label), bind_group_layouts: &[Some(&bgl)], immediate_size: 0 });
        let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(label), source: wgpu::ShaderSource::Wgsl(source.into()) });
        self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(label),
            layout: Some(&layout),
            module: &module,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        })
    }

    /// A storage buffer of `size` bytes (at least 4), copyable both ways.
    pub(super) fn storage(&self, label: &str, size: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: size.max(4).next_multiple_of(4),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    }

    /// A storage buffer holding `data` (padded to 4 bytes; an empty slice gets 4 zero bytes).
    pub(super) fn storage_with(&self, label: &str, data: &[u8]) -> wgpu::Buffer {
        let b = self.storage(label, data.len() as u64);
        if !data.is_empty() {
            let mut padded = data.to_vec();
            padded.resize(data.len().next_multiple_of(4), 0);
            self.queue.write_buffer(&b, 0, &padded);
        }
        b
    }

    /// A uniform buffer holding `data`.
    pub(super) fn uniform_with(&self, label: &str, data: &[u8]) -> wgpu::Buffer {
        let b = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: (data.len() as u64).next_multiple_of(16),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut padded = data.to_vec();
        padded.resize(data.len().next_multiple_of(16), 0);
        self.queue.write_buffer(&b, 0, &padded);
        b
    }

    /// A bind group for group 0 of `pipeline` with `buffers` at bindings 0, 1, ...
    pub(super) fn bind(&self, pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> =
            buffers.iter().enumerate().map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() }).collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &pipeline.get_bind_group_layout(0), entries: &entries })
    }

    /// Records into `enc` one compute pass of `groups` workgroups of `pipeline`
    /// ([`grid`] layout), with `buffers` bound at bindings 0, 1, ... of group 0.
    pub(super) fn record(&self, enc: &mut wgpu::CommandEncoder, pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer], groups: u32) {
        let bind = self.bind(pipeline, buffers);
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &bind, &[]);
        let (gx, gy) = grid(groups.max(1));
        pass.dispatch_workgroups(gx, gy, 1);
    }

    /// [`GpuContext::record`] in a command buffer of its own, submitted.
    pub(super) fn submit_pass(&self, pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer], groups: u32) {
        let mut enc = self.device.create_command_encoder(&Default::default());
        self.record(&mut enc, pipeline, buffers, groups);
        self.queue.submit([enc.finish()]);
    }

    /// Reads `size` bytes from the start of `buffer` back to the CPU (submits a copy and
    /// waits for it).
    pub(super) fn read(&self, buffer: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
        self.read_range(buffer, 0, size)
    }

    /// Reads `size` bytes from byte `offset` (a multiple of 4) of `buffer`.
    pub(super) fn read_range(&self, buffer: &wgpu::Buffer, offset: u64, size: u64) -> Result<Vec<u8>> {
        if size == 0 {
            return Ok(vec![]);
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: size.next_multiple_of(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buffer, offset, &staging, 0, size.next_multiple_of(4));
        self.queue.submit([enc.finish()]);
        self.map_staging(&staging, size)
    }

    /// Copies the byte ranges `(offset, size)` (multiples of 4) of `buffer` back to the
    /// CPU, concatenated in the order given (one staging buffer, one wait).
    pub(super) fn gather(&self, buffer: &wgpu::Buffer, ranges: impl Iterator<Item = (u64, u64)>) -> Result<Vec<u8>> {
        let ranges: Vec<(u64, u64)> = ranges.collect();
        let total: u64 = ranges.iter().map(|r| r.1).sum();
        if total == 0 {
            return Ok(vec![]);
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gather"),
            size: total,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        let mut at = 0;
        for (offset, size) in ranges {
            enc.copy_buffer_to_buffer(buffer, offset, &staging, at, size);
            at += size;
        }
        self.queue.submit([enc.finish()]);
        self.map_staging(&staging, total)
    }

    /// Maps a filled MAP_READ buffer and copies its first `size` bytes out.
    fn map_staging(&self, staging: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| gpu_error("waiting for the GPU", e))?;
        rx.recv().map_err(|e| gpu_error("reading back", e))?.map_err(|e| gpu_error("mapping a readback buffer", e))?;
        let view = slice.get_mapped_range().map_err(|e| gpu_error("mapping a readback buffer", e))?;
        let out = view[..size as usize].to_vec();
        drop(view);
        staging.unmap();
        Ok(out)
    }

    /// The largest storage buffer binding the device allows, bytes.
    pub(super) fn max_binding(&self) -> u64 {
        self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size)
    }
}

/// Workgroup grid for `n` workgroups: `(x, y)` with `x <= 65535`, `x * y >= n`.
pub(super) fn grid(n: u32) -> (u32, u32) {
    if n <= 65535 { (n.max(1), 1) } else { (65535, n.div_ceil(65535)) }
}

/// A camera as the first five `vec4`s of the shaders' uniforms: the world-to-camera
/// rotation's columns, the translation (its `w` word is `extra`), then `fx, fy, cx, cy`.
pub(super) fn camera_words(cam: &crate::camera::Camera, extra: u32) -> [u32; 20] {
    let f = |v: f32| v.to_bits();
    let (r, t) = (cam.rotation, cam.translation);
    [
        f(r.x_axis.x),
        f(r.x_axis.y),
        f(r.x_axis.z),
        0,
        f(r.y_axis.x),
        f(r.y_axis.y),
        f(r.y_axis.z),
        0,
        f(r.z_axis.x),
        f(r.z_axis.y),
        f(r.z_axis.z),
        0,
        f(t.x),
        f(t.y),
        f(t.z),
        extra,
        f(cam.fx),
        f(cam.fy),
        f(cam.cx),
        f(cam.cy),
    ]
}
