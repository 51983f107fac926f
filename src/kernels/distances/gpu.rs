//! GPU dispatch of `shaders/distances.wgsl`.
//!
//! Each [`Chunk`] of the plan becomes one [`PreparedChunk`]: its points, items and parameters
//! uploaded, its output buffer allocated, its bind group made. [`distance_matrix`] and
//! [`nearest_neighbors`] prepare, run and read back one chunk at a time, so device memory holds one
//! chunk's buffers at once however large the batch; benchmarks keep prepared chunks resident and
//! re-run them to time the kernel alone.

use bytemuck::Pod;

use super::{Chunk, MatrixItem, Nearest, NearestItem, NearestPlan, Params, PointPairs};
use crate::error::Result;
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, storage_output, uniform};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::timing::PassTimer;
use crate::gpu::{GpuContext, ShaderSource};

/// `shaders/distances.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource =
    ShaderSource { name: "distances.wgsl", wgsl: include_str!("../../../shaders/distances.wgsl") };

const MATRIX_KERNEL: &str = "distances::distance_matrix";
const NEAREST_KERNEL: &str = "distances::nearest_neighbors";

/// One chunk's buffers and dispatch, ready to run any number of times.
pub struct PreparedChunk {
    /// The dispatch (one workgroup per item).
    pub dispatch: Dispatch,
    output: wgpu::Buffer,
    output_bytes: u64,
    /// Kept alive for the bind group.
    _inputs: [Option<wgpu::Buffer>; 4],
}

impl PreparedChunk {
    /// Uploads `chunk` for `entry` (`"distance_matrix"` or `"nearest_neighbors"`) reading
    /// `points`: items go to binding `items_binding`, the output to `items_binding + 1`, and tile
    /// boxes, if any, to binding 6.
    fn new<Item: Pod>(
        ctx: &GpuContext,
        points: &[[f32; 4]],
        chunk: &Chunk<Item>,
        tile_bounds: Option<&[[f32; 4]]>,
        entry: &'static str,
        items_binding: u32,
        output_element_bytes: u64,
    ) -> Result<Self> {
        let pipeline = ctx.pipeline(SHADER, entry)?;
        let params = uniform(ctx, "distances params", &Params::new(chunk.items.len() as u32));
        let points = storage_from_slice(ctx, "distances points", &points[chunk.points.clone()])?;
        let items = storage_from_slice(ctx, "distances items", &chunk.items)?;
        let tiles = match tile_bounds {
            Some(bounds) => Some(storage_from_slice(ctx, "distances tile boxes", bounds)?),
            None => None,
        };
        let output_bytes = chunk.output.len() as u64 * output_element_bytes;
        let output = storage_output(ctx, "distances output", output_bytes)?;
        let bind_group = ctx.scoped(SHADER.name, || {
            let mut bindings = vec![(0, &params), (1, &points), (items_binding, &items), (items_binding + 1, &output)];
            if let Some(tiles) = &tiles {
                bindings.push((6, tiles));
            }
            Ok(bind_buffers(ctx, &pipeline, entry, &bindings))
        })?;
        Ok(PreparedChunk {
            dispatch: Dispatch {
                label: entry,
                pipeline,
                bind_group,
                grid: buffers::workgroup_grid(chunk.items.len() as u32),
            },
            output,
            output_bytes,
            _inputs: [Some(params), Some(points), Some(items), tiles],
        })
    }

    /// Matrix chunk.
    pub fn matrix(ctx: &GpuContext, pairs: &PointPairs, chunk: &Chunk<MatrixItem>) -> Result<Self> {
        Self::new(ctx, pairs.points(), chunk, None, "distance_matrix", 2, 4)
    }

    /// Nearest-neighbour chunk of `plan`.
    pub fn nearest(ctx: &GpuContext, plan: &NearestPlan, chunk: &Chunk<NearestItem>) -> Result<Self> {
        let tiles = &plan.tile_bounds[2 * chunk.tiles.start..2 * chunk.tiles.end];
        Self::new(ctx, &plan.points, chunk, Some(tiles), "nearest_neighbors", 4, 8)
    }

    /// Bytes the chunk writes.
    pub fn output_bytes(&self) -> u64 {
        self.output_bytes
    }

    /// Copies the chunk's output into `out` (its length must match the chunk's output).
    pub fn read_into<T: Pod>(&self, ctx: &GpuContext, kernel: &'static str, out: &mut [T]) -> Result<()> {
        debug_assert_eq!(std::mem::size_of_val(out) as u64, self.output_bytes);
        let staging = buffers::staging(ctx, "distances read-back", self.output_bytes);
        ctx.scoped(kernel, || {
            let mut encoder =
                ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(kernel) });
            encoder.copy_buffer_to_buffer(&self.output, 0, &staging, 0, buffers::round_up(self.output_bytes, 4));
            let _ = ctx.queue.submit([encoder.finish()]);
            Ok(())
        })?;
        buffers::read_staging_into(ctx, kernel, &staging, out)
    }

    /// Runs the chunk once and waits; returns the GPU time in ms when `timer` is given.
    pub fn run(&self, ctx: &GpuContext, kernel: &'static str, timer: Option<&mut PassTimer>) -> Result<Option<f64>> {
        dispatch::run(ctx, kernel, &[&self.dispatch], timer)
    }
}

/// Runs every matrix chunk of `plan` in turn, writing `out` (`pairs.matrix_len()` values).
pub fn distance_matrix(
    ctx: &GpuContext,
    pairs: &PointPairs,
    plan: &[Chunk<MatrixItem>],
    out: &mut [f32],
) -> Result<()> {
    for chunk in plan {
        let prepared = PreparedChunk::matrix(ctx, pairs, chunk)?;
        let _ = prepared.run(ctx, MATRIX_KERNEL, None)?;
        prepared.read_into(ctx, MATRIX_KERNEL, &mut out[chunk.output.clone()])?;
    }
    Ok(())
}

/// Runs every nearest-neighbour chunk of `plan` in turn, writing `out` (indexed like
/// `plan.points`, sorted order).
pub fn nearest_neighbors(ctx: &GpuContext, plan: &NearestPlan, out: &mut [Nearest]) -> Result<()> {
    for chunk in &plan.chunks {
        let prepared = PreparedChunk::nearest(ctx, plan, chunk)?;
        let _ = prepared.run(ctx, NEAREST_KERNEL, None)?;
        prepared.read_into(ctx, NEAREST_KERNEL, &mut out[chunk.output.clone()])?;
    }
    Ok(())
}
