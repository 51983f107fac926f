//! A plain copy of `[u32; 4]` elements: the memory-bandwidth floor of each backend.
//!
//! `vm-engine bench` reports each kernel's time as a ratio to the time this copy takes for the
//! same number of output bytes on the same backend, measured in the same run: a ratio near 1 means
//! the kernel runs at the speed of writing its output. Shader: `shaders/memcopy.wgsl`; the CPU
//! twin copies the same blocks, one rayon task per workgroup.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, storage_output, uniform};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::timing::PassTimer;
use crate::gpu::{Backend, GpuContext, ShaderSource};

/// `shaders/memcopy.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource =
    ShaderSource { name: "memcopy.wgsl", wgsl: include_str!("../../shaders/memcopy.wgsl") };

/// Mirrors `WORKGROUP_SIZE` in the shader.
pub const WORKGROUP_SIZE: u32 = 256;
/// Mirrors `VECTORS_PER_INVOCATION` in the shader.
pub const VECTORS_PER_INVOCATION: u32 = 16;
/// Elements per workgroup (and per CPU task): 4096 × 16 bytes = 64 KiB.
pub const BLOCK_LEN: usize = (WORKGROUP_SIZE * VECTORS_PER_INVOCATION) as usize;

const KERNEL: &str = "memcopy::copy";

/// Mirrors WGSL `Params`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    len: u32,
    _pad: [u32; 3],
}

/// Copies `source` on `backend` and returns the copy.
///
/// Limits: on the GPU the source must fit one storage binding (128 MiB on lavapipe).
pub fn copy(backend: &Backend, source: &[[u32; 4]]) -> Result<Vec<[u32; 4]>> {
    let mut destination = vec![[0u32; 4]; source.len()];
    match backend {
        Backend::Cpu => copy_cpu(source, &mut destination),
        Backend::Gpu(ctx) => {
            let job = GpuCopy::new(ctx, source)?;
            let _ = job.run(ctx, None)?;
            let read = buffers::read_back::<[u32; 4]>(ctx, KERNEL, &job.destination, source.len())?;
            destination.copy_from_slice(&read);
        }
    }
    Ok(destination)
}

/// The CPU twin: block `b` of the shader's grid is one rayon task.
pub fn copy_cpu(source: &[[u32; 4]], destination: &mut [[u32; 4]]) {
    assert_eq!(source.len(), destination.len(), "copy_cpu needs equal lengths");
    destination
        .par_chunks_mut(BLOCK_LEN)
        .zip(source.par_chunks(BLOCK_LEN))
        .for_each(|(dst, src)| dst.copy_from_slice(src));
}

/// A resident GPU copy job: source and destination buffers stay on the device between runs.
pub struct GpuCopy {
    dispatch: Dispatch,
    destination: wgpu::Buffer,
    _inputs: [wgpu::Buffer; 2],
}

impl GpuCopy {
    /// Uploads `source` and allocates the destination.
    pub fn new(ctx: &GpuContext, source: &[[u32; 4]]) -> Result<Self> {
        let len = u32::try_from(source.len()).map_err(|_| Error::LimitExceeded {
            what: "memcopy elements".into(),
            limit: "u32 element index",
            requested: source.len() as u64,
            max: u64::from(u32::MAX),
        })?;
        let pipeline = ctx.pipeline(SHADER, "copy")?;
        let params = uniform(ctx, "memcopy params", &Params { len, _pad: [0; 3] });
        let source_buffer = storage_from_slice(ctx, "memcopy source", source)?;
        let destination = storage_output(ctx, "memcopy destination", source.len() as u64 * 16)?;
        let bind_group = ctx.scoped(KERNEL, || {
            Ok(bind_buffers(ctx, &pipeline, "copy", &[(0, &params), (1, &source_buffer), (2, &destination)]))
        })?;
        let blocks = source.len().div_ceil(BLOCK_LEN) as u32;
        Ok(GpuCopy {
            dispatch: Dispatch { label: "copy", pipeline, bind_group, grid: buffers::workgroup_grid(blocks) },
            destination,
            _inputs: [params, source_buffer],
        })
    }

    /// Runs the copy once and waits; returns the GPU time in ms when `timer` is given.
    pub fn run(&self, ctx: &GpuContext, timer: Option<&mut PassTimer>) -> Result<Option<f64>> {
        dispatch::run(ctx, KERNEL, &[&self.dispatch], timer)
    }
}
