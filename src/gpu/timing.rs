//! Kernel timing with timestamp queries.
//!
//! A compute pass can ask the GPU to write a timestamp when it begins and when it ends
//! (`ComputePassDescriptor::timestamp_writes`, feature `TIMESTAMP_QUERY`). The timestamps land in
//! a query set, are *resolved* into a buffer on the GPU, copied to a mappable buffer (a resolve
//! target cannot itself be `MAP_READ`), and read back; `Queue::get_timestamp_period` converts
//! ticks to nanoseconds. This measures only the GPU's execution of the passes, not uploads,
//! read-backs or the driver's submit overhead, which wall-clock time includes.
//!
//! Where the adapter lacks timestamps, callers fall back to wall-clock time around a submit and a
//! wait, which is what [`PassTimer::new`] returning `None` tells them.

use super::GpuContext;
use crate::error::{Error, Result};

/// Timestamp pairs for up to `capacity` compute passes.
pub struct PassTimer {
    query_set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    capacity: u32,
    used: u32,
}

impl PassTimer {
    /// A timer for up to `capacity` passes, or `None` if the device has no timestamp queries.
    pub fn new(ctx: &GpuContext, capacity: u32) -> Option<Self> {
        if !ctx.has_timestamps() || capacity == 0 {
            return None;
        }
        // WebGPU caps a query set at 4096 queries: two per pass.
        let capacity = capacity.min(2048);
        let bytes = u64::from(capacity) * 2 * 8;
        Some(PassTimer {
            query_set: ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("pass timer"),
                ty: wgpu::QueryType::Timestamp,
                count: capacity * 2,
            }),
            resolve: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamp resolve"),
                size: bytes,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            }),
            readback: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamp read-back"),
                size: bytes,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
            capacity,
            used: 0,
        })
    }

    /// Forgets earlier passes so the timer can measure a new run.
    pub fn reset(&mut self) {
        self.used = 0;
    }

    /// Timestamp writes for the next pass, or `None` once `capacity` passes are recorded (those
    /// further passes still run, untimed, and [`PassTimer::elapsed_ns`] reports the timed ones).
    pub fn next_pass(&mut self) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        if self.used >= self.capacity {
            return None;
        }
        let first = self.used * 2;
        self.used += 1;
        Some(wgpu::ComputePassTimestampWrites {
            query_set: &self.query_set,
            beginning_of_pass_write_index: Some(first),
            end_of_pass_write_index: Some(first + 1),
        })
    }

    /// Records the resolve and copy of the used timestamps into `encoder` (call before finish).
    pub fn resolve(&self, encoder: &mut wgpu::CommandEncoder) {
        if self.used == 0 {
            return;
        }
        encoder.resolve_query_set(&self.query_set, 0..self.used * 2, &self.resolve, 0);
        encoder.copy_buffer_to_buffer(&self.resolve, 0, &self.readback, 0, u64::from(self.used) * 16);
    }

    /// Total GPU time of the recorded passes in nanoseconds, after their submission.
    pub fn elapsed_ns(&self, ctx: &GpuContext) -> Result<f64> {
        if self.used == 0 {
            return Ok(0.0);
        }
        let mut ticks = vec![0u64; self.used as usize * 2];
        super::buffers::read_staging_into(ctx, "timestamps", &self.readback, &mut ticks)?;
        let period_ns = f64::from(ctx.queue.get_timestamp_period());
        let mut total = 0.0;
        for pair in ticks.chunks_exact(2) {
            if pair[1] < pair[0] {
                return Err(Error::Gpu {
                    kernel: "timestamps",
                    message: format!("end timestamp {} before begin {}", pair[1], pair[0]),
                });
            }
            total += (pair[1] - pair[0]) as f64 * period_ns;
        }
        Ok(total)
    }
}
