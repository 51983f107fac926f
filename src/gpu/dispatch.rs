//! Recording and running compute dispatches, optionally timed.

use super::GpuContext;
use super::timing::PassTimer;
use crate::error::Result;

/// One compute dispatch ready to record: a pipeline, its bind group and its workgroup grid.
pub struct Dispatch {
    /// The entry point's name, shown by GPU debuggers and profilers.
    pub label: &'static str,
    /// The pipeline (from [`GpuContext::pipeline`]).
    pub pipeline: wgpu::ComputePipeline,
    /// Group 0's bind group.
    pub bind_group: wgpu::BindGroup,
    /// Workgroups in x, y, z (see [`super::buffers::workgroup_grid`]).
    pub grid: [u32; 3],
}

impl Dispatch {
    /// Records this dispatch in its own compute pass, timed by `timer` if given.
    pub fn record(&self, encoder: &mut wgpu::CommandEncoder, timer: Option<&mut PassTimer>) {
        let timestamp_writes = timer.and_then(|t| t.next_pass());
        let mut pass =
            encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(self.label), timestamp_writes });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.grid[0], self.grid[1], self.grid[2]);
    }
}

/// Records `dispatches` in order (one pass each), submits them, and waits for the GPU.
///
/// With a `timer`, returns the GPU time of the passes in milliseconds from timestamps; without,
/// `None`. Errors wgpu reports while recording or submitting become [`crate::Error::Gpu`].
pub fn run(
    ctx: &GpuContext,
    kernel: &'static str,
    dispatches: &[&Dispatch],
    mut timer: Option<&mut PassTimer>,
) -> Result<Option<f64>> {
    ctx.scoped(kernel, || {
        if let Some(t) = timer.as_deref_mut() {
            t.reset();
        }
        let mut encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(kernel) });
        for dispatch in dispatches {
            dispatch.record(&mut encoder, timer.as_deref_mut());
        }
        if let Some(t) = timer.as_deref() {
            t.resolve(&mut encoder);
        }
        let _ = ctx.queue.submit([encoder.finish()]);
        ctx.wait_idle(kernel)?;
        match timer.as_deref() {
            Some(t) => Ok(Some(t.elapsed_ns(ctx)? * 1e-6)),
            None => Ok(None),
        }
    })
}

/// Records `dispatches` and a copy of `out.len()` elements of `buffer` into a staging buffer in
/// one submission, and reads them into `out`: one host wait for the work and its results, where
/// [`run`] followed by [`super::buffers::read_back_into`] waits twice.
pub fn run_and_read_back<T: bytemuck::Pod>(
    ctx: &GpuContext,
    kernel: &'static str,
    dispatches: &[&Dispatch],
    buffer: &wgpu::Buffer,
    out: &mut [T],
) -> Result<()> {
    use super::buffers::{read_staging_into, round_up, staging};
    let len_bytes = std::mem::size_of_val(out) as u64;
    let staging_buffer = staging(ctx, "read-back", len_bytes);
    ctx.scoped(kernel, || {
        let mut encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(kernel) });
        for dispatch in dispatches {
            dispatch.record(&mut encoder, None);
        }
        encoder.copy_buffer_to_buffer(buffer, 0, &staging_buffer, 0, round_up(len_bytes.max(4), 4));
        let _ = ctx.queue.submit([encoder.finish()]);
        Ok(())
    })?;
    read_staging_into(ctx, kernel, &staging_buffer, out)
}
