//! The device and the plumbing every kernel uses: opening an adapter
//! (Vulkan, Metal or DX12; lavapipe where there is no GPU), storage
//! buffers filled from `f32`/`u32` slices and read back, and [`Kernel`], a
//! compute pipeline built from one WGSL file whose bindings follow one
//! convention: binding 0 is a small uniform block of 32-bit parameters
//! (a [`KernelParams`] struct, `params.rs`), bindings 1.. are storage buffers in the order the caller
//! passes them. Validation errors are captured, never panics: shader
//! creation runs in an error scope, and errors raised later (bad bindings,
//! out-of-memory) are collected by a handler and returned by the next
//! [`Gpu::submit`] or read-back.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};

use wgpu::util::DeviceExt;

use crate::params::KernelParams;
use crate::GpuError;

/// Workgroup size of the elementwise kernels (the prelude's `WG`).
pub const WG: u32 = 64;
/// Workgroups per dimension a dispatch may use (WebGPU's limit).
const MAX_GROUPS: u64 = 65_535;

/// An open device and its queue. Cloning shares the device (wgpu's
/// handles are reference-counted) and its compiled pipelines, so several
/// fields can use one.
#[derive(Clone)]
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// Errors raised outside an error scope, oldest first.
    errors: Arc<Mutex<Vec<String>>>,
    pipelines: Arc<Mutex<PipelineCache>>,
    counters: Arc<Counters>,
    /// The read-back buffer, kept between reads (grown as needed).
    staging: Arc<Mutex<Option<wgpu::Buffer>>>,
}

/// What a device created, and its submissions so far.
#[derive(Default)]
struct Counters {
    buffers: AtomicUsize,
    bind_groups: AtomicUsize,
    /// Submissions: a kernel's parameter slots are reused from one to the
    /// next ([`Kernel::record_groups`]).
    submits: AtomicU64,
}

/// The compute pipelines compiled on one device, by WGSL source and entry
/// point: every field on the device shares them (a model's kernels differ
/// only in the buffers they are given), so a stage with many models
/// compiles each kernel once.
#[derive(Default)]
struct PipelineCache {
    built: HashMap<(String, String), (wgpu::ComputePipeline, wgpu::BindGroupLayout)>,
    reused: usize,
}

/// What a device has created so far: pipelines compiled (and reuses of
/// one), buffers and bind groups. Once warm, a training step or render of
/// the same shapes creates none.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceStats {
    pub pipelines_compiled: usize,
    pub pipelines_reused: usize,
    pub buffers_created: usize,
    pub bind_groups_created: usize,
}

impl Gpu {
    /// Opens the first high-performance adapter of the native backends,
    /// with the adapter's own limits (the WebGPU defaults cap storage
    /// buffers at 128 MiB and 8 per stage). `NEWTON_WGPU_ADAPTER`, if set,
    /// picks the adapter whose name contains it.
    pub fn new() -> Result<Gpu, GpuError> {
        pollster::block_on(Self::open())
    }

    async fn open() -> Result<Gpu, GpuError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
        let instance = wgpu::Instance::new(desc);
        let adapter = match std::env::var("NEWTON_WGPU_ADAPTER") {
            Ok(want) => {
                let all = instance.enumerate_adapters(wgpu::Backends::all()).await;
                let names: Vec<String> = all.iter().map(|a| a.get_info().name).collect();
                all.into_iter().find(|a| a.get_info().name.contains(&want)).ok_or_else(|| {
                    GpuError::NoAdapter(format!("none named like NEWTON_WGPU_ADAPTER={want:?} among {names:?}"))
                })?
            }
            Err(_) => instance
                .request_adapter(&wgpu::RequestAdapterOptions {
                    power_preference: wgpu::PowerPreference::HighPerformance,
                    ..Default::default()
                })
                .await
                .map_err(|e| GpuError::NoAdapter(e.to_string()))?,
        };
        let info = adapter.get_info();
        let limits = adapter.limits();
        let name = format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type);
        // The render backward binds 9 storage buffers.
        if limits.max_storage_buffers_per_shader_stage < 10 {
            return Err(GpuError::Limit {
                adapter: name,
                what: "storage buffers per stage",
                have: limits.max_storage_buffers_per_shader_stage as u64,
                need: 10,
            });
        }
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("newton-field-wgpu"),
                required_features: wgpu::Features::empty(),
                required_limits: limits.clone(),
                ..Default::default()
            })
            .await
            .map_err(|e| GpuError::Device { adapter: name.clone(), message: e.to_string() })?;
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        Ok(Gpu {
            device,
            queue,
            info,
            limits,
            errors,
            pipelines: Arc::default(),
            counters: Arc::default(),
            staging: Arc::default(),
        })
    }

    /// The adapter in words, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)`.
    pub fn describe(&self) -> String {
        format!("{} ({:?}, {:?})", self.info.name, self.info.backend, self.info.device_type)
    }

    /// What this device has created so far.
    pub fn stats(&self) -> DeviceStats {
        let cache = self.pipelines.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        DeviceStats {
            pipelines_compiled: cache.built.len(),
            pipelines_reused: cache.reused,
            buffers_created: self.counters.buffers.load(Ordering::Relaxed),
            bind_groups_created: self.counters.bind_groups.load(Ordering::Relaxed),
        }
    }

    fn created_buffer(&self) {
        self.counters.buffers.fetch_add(1, Ordering::Relaxed);
    }

    /// Whether this is a CPU implementation (lavapipe, WARP, ...).
    pub fn is_cpu(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    fn usage() -> wgpu::BufferUsages {
        wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST
    }

    /// A storage buffer holding `data` (at least one element: empty
    /// bindings are invalid).
    pub fn upload_f32(&self, label: &str, data: &[f32]) -> wgpu::Buffer {
        self.created_buffer();
        let bytes: &[u8] = if data.is_empty() { &[0; 4] } else { bytemuck::cast_slice(data) };
        self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytes,
            usage: Self::usage(),
        })
    }

    /// A storage buffer holding `data` (at least one element).
    pub fn upload_u32(&self, label: &str, data: &[u32]) -> wgpu::Buffer {
        self.created_buffer();
        let bytes: &[u8] = if data.is_empty() { &[0; 4] } else { bytemuck::cast_slice(data) };
        self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytes,
            usage: Self::usage(),
        })
    }

    /// A zeroed storage buffer of `n` 32-bit values (at least one).
    pub fn zeros(&self, label: &str, n: usize) -> wgpu::Buffer {
        self.created_buffer();
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: 4 * n.max(1) as u64,
            usage: Self::usage(),
            mapped_at_creation: false,
        })
    }

    /// Writes `data` at element `offset` of `buffer` (ordered before the
    /// next submission).
    pub fn write_f32(&self, buffer: &wgpu::Buffer, offset: usize, data: &[f32]) {
        if !data.is_empty() {
            self.queue.write_buffer(buffer, 4 * offset as u64, bytemuck::cast_slice(data));
        }
    }

    /// Writes `data` at element `offset` of `buffer`.
    pub fn write_u32(&self, buffer: &wgpu::Buffer, offset: usize, data: &[u32]) {
        if !data.is_empty() {
            self.queue.write_buffer(buffer, 4 * offset as u64, bytemuck::cast_slice(data));
        }
    }

    pub fn encoder(&self) -> wgpu::CommandEncoder {
        self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
    }

    /// Submits the recorded work; returns any error raised so far.
    pub fn submit(&self, encoder: wgpu::CommandEncoder) -> Result<(), GpuError> {
        self.queue.submit([encoder.finish()]);
        self.counters.submits.fetch_add(1, Ordering::Relaxed);
        self.take_errors()
    }

    /// Blocks until all submitted work has finished.
    pub fn wait(&self) -> Result<(), GpuError> {
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| GpuError::Wgpu(e.to_string()))?;
        self.take_errors()
    }

    fn take_errors(&self) -> Result<(), GpuError> {
        let mut v = self.errors.lock().map_err(|_| GpuError::Wgpu("error list poisoned".into()))?;
        if v.is_empty() {
            Ok(())
        } else {
            let all = v.join("; ");
            v.clear();
            Err(GpuError::Wgpu(all))
        }
    }

    /// Reads the first `n` 32-bit values of `buffer` (waits for the queue).
    fn read_words(&self, buffer: &wgpu::Buffer, n: usize) -> Result<Vec<u32>, GpuError> {
        let mut all = self.read_many(&[(buffer, n)])?;
        Ok(all.pop().unwrap_or_default())
    }

    /// Reads the first `n` 32-bit values of each buffer through one staging
    /// buffer and one wait (a read-back costs a round trip to the device).
    pub fn read_many(&self, reads: &[(&wgpu::Buffer, usize)]) -> Result<Vec<Vec<u32>>, GpuError> {
        let total: usize = reads.iter().map(|r| r.1).sum();
        if total == 0 {
            return Ok(reads.iter().map(|_| Vec::new()).collect());
        }
        let size = 4 * total as u64;
        let mut kept = self.staging.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if kept.as_ref().is_none_or(|b| b.size() < size) {
            self.created_buffer();
            *kept = Some(self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("read-back"),
                size: size.next_power_of_two(),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        let staging = kept.as_ref().ok_or_else(|| GpuError::Wgpu("read-back: no staging buffer".into()))?;
        let mut enc = self.encoder();
        let mut at = 0u64;
        for &(buffer, n) in reads {
            if n > 0 {
                enc.copy_buffer_to_buffer(buffer, 0, staging, at, 4 * n as u64);
                at += 4 * n as u64;
            }
        }
        self.submit(enc)?;
        let (tx, rx) = mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, ..size, move |r| {
            // The receiver only goes away if this function returned early.
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|e| GpuError::Wgpu(format!("read-back: {e}")))?
            .map_err(|e| GpuError::Wgpu(format!("read-back: {e}")))?;
        let out = {
            let view = staging.get_mapped_range(..size).map_err(|e| GpuError::Wgpu(format!("read-back: {e}")))?;
            let words = bytemuck::cast_slice::<u8, u32>(&view);
            let mut out = Vec::with_capacity(reads.len());
            let mut at = 0;
            for &(_, n) in reads {
                out.push(words[at..at + n].to_vec());
                at += n;
            }
            out
        };
        staging.unmap();
        Ok(out)
    }

    /// Reads the first `n` values of `buffer` as `f32`.
    pub fn read_f32(&self, buffer: &wgpu::Buffer, n: usize) -> Result<Vec<f32>, GpuError> {
        Ok(self.read_words(buffer, n)?.into_iter().map(f32::from_bits).collect())
    }

    /// Reads the first `n` values of `buffer` as `u32`.
    pub fn read_u32(&self, buffer: &wgpu::Buffer, n: usize) -> Result<Vec<u32>, GpuError> {
        self.read_words(buffer, n)
    }
}

/// Bytes a dispatch's uniform block may take (16-byte padded).
const MAX_PARAMS_BYTES: usize = 256;

/// `params` as the uniform block's bytes, padded to 16 (on the stack: a
/// dispatch allocates nothing).
fn params_bytes<P: KernelParams>(params: &P, name: &str) -> Result<([u8; MAX_PARAMS_BYTES], usize), GpuError> {
    let raw = bytemuck::bytes_of(params);
    let len = raw.len().div_ceil(16).max(1) * 16;
    if len > MAX_PARAMS_BYTES {
        return Err(GpuError::InvalidInput(format!(
            "{name}: {} bytes of parameters, at most {MAX_PARAMS_BYTES}",
            raw.len()
        )));
    }
    let mut out = [0u8; MAX_PARAMS_BYTES];
    out[..raw.len()].copy_from_slice(raw);
    Ok((out, len))
}

/// A user's handle on one compute pipeline (a WGSL file after the prelude,
/// and an entry point). The pipeline and its bind-group layout are the
/// device's: compiled once and shared, immutable, by every model on it
/// ([`Gpu::stats`]). What a handle adds is its user's dispatch state, the
/// parameter slots and the bind groups over that user's buffers, which no
/// two models can share (a bind group names its buffers).
pub struct Kernel {
    pub name: &'static str,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    /// Invocations per workgroup (the shader's `@workgroup_size`).
    pub workgroup: u32,
    slots: Mutex<Slots>,
}

/// A kernel's dispatches between two submissions of its device: the n-th
/// dispatch takes slot n, whose parameter buffer is rewritten (the write
/// lands before the submission that runs it) and whose bind groups for
/// the last few sets of buffers bound there are kept (a kernel that
/// training and rendering both dispatch sees two). So a warm step creates
/// neither.
#[derive(Default)]
struct Slots {
    /// The device's submission count when `next` was last reset.
    submits: u64,
    next: usize,
    slots: Vec<Slot>,
}

struct Slot {
    params: wgpu::Buffer,
    /// Bind groups by the storage buffers they bind (bindings 1..), the
    /// latest used last; at most [`BINDS_PER_SLOT`].
    binds: Vec<(Vec<wgpu::Buffer>, wgpu::BindGroup)>,
}

/// Bind groups kept per slot (each keeps its buffers alive, so few).
const BINDS_PER_SLOT: usize = 4;

impl Kernel {
    /// Compiles `source` (the prelude is prepended) and builds the pipeline
    /// of `entry`, whose workgroup size must be `workgroup`.
    /// The device compiles it once; later kernels of the same source and
    /// entry share the pipeline ([`Gpu::stats`]).
    pub fn new(gpu: &Gpu, name: &'static str, source: &str, entry: &str, workgroup: u32) -> Result<Kernel, GpuError> {
        let code = format!("{}\n{source}", crate::shaders::PRELUDE);
        let mut cache = gpu.pipelines.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let key = (code, entry.to_string());
        if let Some((pipeline, layout)) = cache.built.get(&key) {
            let (pipeline, layout) = (pipeline.clone(), layout.clone());
            cache.reused += 1;
            return Ok(Kernel { name, pipeline, layout, workgroup, slots: Mutex::default() });
        }
        let code = key.0.clone();
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = gpu.device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(code.into()),
        });
        let pipeline = gpu.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(name),
            layout: None,
            module: &module,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuError::Shader { name, message: e.to_string() });
        }
        let layout = pipeline.get_bind_group_layout(0);
        cache.built.insert(key, (pipeline.clone(), layout.clone()));
        Ok(Kernel { name, pipeline, layout, workgroup, slots: Mutex::default() })
    }

    /// Records a dispatch of at least `threads` invocations (the shader
    /// returns early past its own count), with `params` at binding 0 and
    /// `buffers` at bindings 1...
    pub fn record<P: KernelParams>(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        params: &P,
        buffers: &[&wgpu::Buffer],
        threads: u64,
    ) -> Result<(), GpuError> {
        let groups = threads.div_ceil(self.workgroup as u64).max(1);
        self.record_groups(gpu, encoder, params, buffers, groups)
    }

    /// Records a dispatch of `groups` workgroups (as a 2-D grid when more
    /// than 65535).
    pub fn record_groups<P: KernelParams>(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        params: &P,
        buffers: &[&wgpu::Buffer],
        groups: u64,
    ) -> Result<(), GpuError> {
        let x = groups.min(MAX_GROUPS);
        let y = groups.div_ceil(x);
        if y > MAX_GROUPS {
            return Err(GpuError::InvalidInput(format!(
                "{}: {groups} workgroups is too many for one dispatch",
                self.name
            )));
        }
        let (block, len) = params_bytes(params, self.name)?;
        let bytes = &block[..len];
        let mut slots = self.slots.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let submits = gpu.counters.submits.load(Ordering::Relaxed);
        if slots.submits != submits {
            slots.submits = submits;
            slots.next = 0;
        }
        let k = slots.next;
        slots.next += 1;
        if k == slots.slots.len() || slots.slots[k].params.size() < bytes.len() as u64 {
            gpu.created_buffer();
            let params = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(self.name),
                size: bytes.len() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let slot = Slot { params, binds: Vec::new() };
            if k == slots.slots.len() {
                slots.slots.push(slot);
            } else {
                slots.slots[k] = slot;
            }
        }
        let slot = &mut slots.slots[k];
        gpu.queue.write_buffer(&slot.params, 0, bytes);
        let hit = slot
            .binds
            .iter()
            .position(|(bound, _)| bound.len() == buffers.len() && bound.iter().zip(buffers).all(|(a, b)| a == *b));
        match hit {
            Some(i) => {
                let b = slot.binds.remove(i);
                slot.binds.push(b);
            }
            None => {
                let mut entries = Vec::with_capacity(buffers.len() + 1);
                entries.push(wgpu::BindGroupEntry { binding: 0, resource: slot.params.as_entire_binding() });
                for (i, b) in buffers.iter().enumerate() {
                    entries.push(wgpu::BindGroupEntry { binding: i as u32 + 1, resource: b.as_entire_binding() });
                }
                gpu.counters.bind_groups.fetch_add(1, Ordering::Relaxed);
                let bind = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some(self.name),
                    layout: &self.layout,
                    entries: &entries,
                });
                if slot.binds.len() == BINDS_PER_SLOT {
                    slot.binds.remove(0);
                }
                slot.binds.push((buffers.iter().map(|b| (*b).clone()).collect(), bind));
            }
        }
        let bind = &slot.binds.last().ok_or_else(|| GpuError::Wgpu(format!("{}: no bind group", self.name)))?.1;
        let mut pass =
            encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(self.name), timestamp_writes: None });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, bind, &[]);
        pass.dispatch_workgroups(x as u32, y as u32, 1);
        Ok(())
    }
}
