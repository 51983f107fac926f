//! Buffer helpers: storage and uniform buffers from host data, read-back, dispatch grids.
//!
//! All helpers check sizes against the device's granted limits first, so a too-large upload is an
//! [`Error::LimitExceeded`] naming the limit instead of a wgpu validation error later.

use bytemuck::Pod;
use wgpu::util::DeviceExt;

use super::GpuContext;
use crate::error::{Error, Result};

/// Smallest buffer we create: wgpu rejects zero-sized bindings, and WGSL runtime arrays need at
/// least one element.
const MIN_BUFFER_BYTES: u64 = 16;

/// Checks that a binding of `bytes` fits the device's storage-binding limit.
pub fn check_binding(ctx: &GpuContext, what: &str, bytes: u64) -> Result<()> {
    let max = ctx.max_binding_bytes();
    if bytes > max {
        return Err(Error::LimitExceeded {
            what: what.to_string(),
            limit: "max_storage_buffer_binding_size",
            requested: bytes,
            max,
        });
    }
    Ok(())
}

/// A read-only storage buffer holding `data` (`STORAGE | COPY_DST`).
pub fn storage_from_slice<T: Pod>(ctx: &GpuContext, label: &str, data: &[T]) -> Result<wgpu::Buffer> {
    let bytes: &[u8] = bytemuck::cast_slice(data);
    check_binding(ctx, label, bytes.len() as u64)?;
    ctx.transfers.record_upload(bytes.len() as u64);
    let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
    if (bytes.len() as u64) < MIN_BUFFER_BYTES {
        let mut padded = bytes.to_vec();
        padded.resize(MIN_BUFFER_BYTES as usize, 0);
        return Ok(ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: &padded,
            usage,
        }));
    }
    Ok(ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents: bytes, usage }))
}

/// An uninitialised storage buffer of `bytes` that kernels write (`STORAGE | COPY_SRC | COPY_DST`).
pub fn storage_output(ctx: &GpuContext, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
    check_binding(ctx, label, bytes)?;
    Ok(ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: round_up(bytes.max(MIN_BUFFER_BYTES), wgpu::COPY_BUFFER_ALIGNMENT),
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    }))
}

/// A uniform buffer holding one parameter block. `T` must be padded to a multiple of 16 bytes.
pub fn uniform<T: Pod>(ctx: &GpuContext, label: &str, value: &T) -> wgpu::Buffer {
    ctx.transfers.record_upload(std::mem::size_of::<T>() as u64);
    ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::bytes_of(value),
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    })
}

/// A bind group for `pipeline`'s group 0 with each `(binding, buffer)` bound whole.
pub fn bind_buffers(
    ctx: &GpuContext,
    pipeline: &wgpu::ComputePipeline,
    label: &str,
    buffers: &[(u32, &wgpu::Buffer)],
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry<'_>> = buffers
        .iter()
        .map(|&(binding, buffer)| wgpu::BindGroupEntry { binding, resource: buffer.as_entire_binding() })
        .collect();
    ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(label),
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    })
}

/// A staging buffer that `len_bytes` can be copied into and mapped for reading.
pub fn staging(ctx: &GpuContext, label: &str, len_bytes: u64) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: round_up(len_bytes.max(MIN_BUFFER_BYTES), wgpu::COPY_BUFFER_ALIGNMENT),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// Maps `staging` (already filled by a submitted copy), copies its first `out.len()` elements
/// into `out`, and unmaps it. Blocks until the GPU is done.
pub fn read_staging_into<T: Pod>(
    ctx: &GpuContext,
    kernel: &'static str,
    staging: &wgpu::Buffer,
    out: &mut [T],
) -> Result<()> {
    let len_bytes = std::mem::size_of_val(out) as u64;
    if len_bytes == 0 {
        return Ok(());
    }
    let mapped_len = round_up(len_bytes, wgpu::COPY_BUFFER_ALIGNMENT);
    ctx.transfers.record_download(len_bytes);
    let (sender, receiver) = std::sync::mpsc::channel();
    staging.map_async(wgpu::MapMode::Read, 0..mapped_len, move |result| {
        // The receiver lives until after poll(); a failed send only means we already bailed out.
        let _ = sender.send(result);
    });
    ctx.wait_idle(kernel)?;
    match receiver.recv() {
        Ok(Ok(())) => {}
        Ok(Err(err)) => return Err(Error::Gpu { kernel, message: format!("map for read-back: {err}") }),
        Err(_) => return Err(Error::Gpu { kernel, message: "read-back callback never ran".into() }),
    }
    {
        let view = staging
            .get_mapped_range(0..mapped_len)
            .map_err(|err| Error::Gpu { kernel, message: format!("mapped range: {err}") })?;
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(out);
        bytes.copy_from_slice(&view[..len_bytes as usize]);
    }
    staging.unmap();
    Ok(())
}

/// Copies `len_bytes` from `buffer` to a new staging buffer and reads them back as `T`s.
pub fn read_back<T: Pod>(ctx: &GpuContext, kernel: &'static str, buffer: &wgpu::Buffer, len: usize) -> Result<Vec<T>> {
    let mut out = vec![T::zeroed(); len];
    read_back_into(ctx, kernel, buffer, &mut out)?;
    Ok(out)
}

/// Copies `out.len()` elements from the start of `buffer` into `out` (one submission, one wait).
pub fn read_back_into<T: Pod>(
    ctx: &GpuContext,
    kernel: &'static str,
    buffer: &wgpu::Buffer,
    out: &mut [T],
) -> Result<()> {
    super::dispatch::run_and_read_back(ctx, kernel, &[], buffer, out)
}

/// Workgroup grid for `count` workgroups, linearised as `x + y * grid_x` in the shader.
///
/// A dispatch may have at most 65 535 workgroups per dimension; larger counts use a second
/// dimension, and the shader skips the ids past `count` in the last row.
pub fn workgroup_grid(count: u32) -> [u32; 3] {
    const MAX_PER_DIM: u32 = 65535;
    if count <= MAX_PER_DIM { [count.max(1), 1, 1] } else { [MAX_PER_DIM, count.div_ceil(MAX_PER_DIM), 1] }
}

/// `value` rounded up to a multiple of `align`.
pub fn round_up(value: u64, align: u64) -> u64 {
    value.div_ceil(align) * align
}
