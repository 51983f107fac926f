//! Signed distance samples of many points against one [`SdfGrid`]: the simulator's contact
//! test for every hand point of every trial of a batch, in one dispatch.
//!
//! The grid is uploaded once ([`GpuSdf::new`]) and stays on the device; each call uploads the
//! points (mesh frame), samples them and reads back `[distance, gradient]` per point. Shader:
//! `shaders/sdf_sample.wgsl`; the CPU twin is [`SdfGrid::sample`] itself, point by point (the
//! shader follows its indexing and formulas line by line), run over rayon blocks here.
//!
//! Limits: the grid's values and the points (16 bytes each) must each fit one storage binding;
//! node counts below 2³² (the grid builder caps them at 2²³).

use glam::Vec3;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geom::sdf::SdfGrid;
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, storage_output, uniform};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::{Backend, GpuContext, ShaderSource};

/// `shaders/sdf_sample.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource =
    ShaderSource { name: "sdf_sample.wgsl", wgsl: include_str!("../../shaders/sdf_sample.wgsl") };

/// Mirrors `WORKGROUP_SIZE` in the shader.
pub const WORKGROUP_SIZE: u32 = 64;
/// Mirrors `OUTSIDE` in the shader: the distance written for points outside the grid.
const OUTSIDE: f32 = 1.0e30;
/// Points per CPU task.
const CPU_BLOCK: usize = 4096;
const KERNEL: &str = "sdf::sample";

/// Mirrors WGSL `Params`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    origin: [f32; 3],
    cell: f32,
    dims: [u32; 3],
    count: u32,
}

/// One sample: the signed distance (m) and its gradient, or `None` outside the grid.
pub type Sample = Option<(f32, Vec3)>;

/// Samples `grid` at `points` (mesh frame) on `backend`: one [`Sample`] per point.
///
/// On the CPU this is [`SdfGrid::sample`] over rayon blocks; on the GPU it uploads the grid for
/// this call (use [`GpuSdf`] to keep it resident).
pub fn sample(backend: &Backend, grid: &SdfGrid, points: &[Vec3]) -> Result<Vec<Sample>> {
    match backend {
        Backend::Cpu => Ok(sample_cpu(grid, points)),
        Backend::Gpu(ctx) => GpuSdf::new(ctx, grid)?.sample(ctx, points),
    }
}

/// The CPU twin: [`SdfGrid::sample`] per point, one rayon task per block of points.
pub fn sample_cpu(grid: &SdfGrid, points: &[Vec3]) -> Vec<Sample> {
    let mut out = vec![None; points.len()];
    out.par_chunks_mut(CPU_BLOCK).zip(points.par_chunks(CPU_BLOCK)).for_each(|(out, points)| {
        for (o, p) in out.iter_mut().zip(points) {
            *o = grid.sample(*p);
        }
    });
    out
}

/// A grid resident on the GPU, sampled at fresh points on each call.
pub struct GpuSdf {
    pipeline: wgpu::ComputePipeline,
    values: wgpu::Buffer,
    origin: [f32; 3],
    cell: f32,
    dims: [u32; 3],
}

impl GpuSdf {
    /// Uploads `grid`. Errors: a grid larger than one storage binding.
    pub fn new(ctx: &GpuContext, grid: &SdfGrid) -> Result<GpuSdf> {
        let pipeline = ctx.pipeline(SHADER, "sample")?;
        let values = storage_from_slice(ctx, "sdf values", grid.values())?;
        let dims = grid.dims().map(|d| d as u32);
        Ok(GpuSdf { pipeline, values, origin: grid.origin().to_array(), cell: grid.cell(), dims })
    }

    /// Samples the grid at `points` (mesh frame) and waits for the result.
    pub fn sample(&self, ctx: &GpuContext, points: &[Vec3]) -> Result<Vec<Sample>> {
        if points.is_empty() {
            return Ok(Vec::new());
        }
        let count = u32::try_from(points.len()).map_err(|_| Error::LimitExceeded {
            what: "sdf sample points".into(),
            limit: "u32 point index",
            requested: points.len() as u64,
            max: u64::from(u32::MAX),
        })?;
        let params =
            uniform(ctx, "sdf params", &Params { origin: self.origin, cell: self.cell, dims: self.dims, count });
        let packed: Vec<[f32; 4]> = points.iter().map(|p| [p.x, p.y, p.z, 0.0]).collect();
        let points_buffer = storage_from_slice(ctx, "sdf points", &packed)?;
        let samples = storage_output(ctx, "sdf samples", points.len() as u64 * 16)?;
        let bind_group = ctx.scoped(KERNEL, || {
            Ok(bind_buffers(
                ctx,
                &self.pipeline,
                "sdf sample",
                &[(0, &params), (1, &self.values), (2, &points_buffer), (3, &samples)],
            ))
        })?;
        let job = Dispatch {
            label: "sdf sample",
            pipeline: self.pipeline.clone(),
            bind_group,
            grid: buffers::workgroup_grid(count.div_ceil(WORKGROUP_SIZE)),
        };
        let mut read = vec![[0.0f32; 4]; points.len()];
        dispatch::run_and_read_back(ctx, KERNEL, &[&job], &samples, &mut read)?;
        Ok(read.into_iter().map(|[d, x, y, z]| (d < OUTSIDE * 0.5).then(|| (d, Vec3::new(x, y, z)))).collect())
    }
}
