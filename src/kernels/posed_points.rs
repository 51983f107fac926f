//! Points fixed on rigid bodies, placed by per-slot body poses: the batched transform behind
//! DemoGen's edited clouds ([`crate::demogen`]).
//!
//! A synthesised demonstration does not re-render its point clouds: every point of the source
//! cloud belongs to a body (the grasped object, the target object, one of the hand's links) and
//! keeps its coordinates in that body's frame; an edited frame only changes the bodies' poses.
//! So the whole output, demos × frames × points, is one gather-and-transform: point `p` of slot
//! `s` (a slot is one frame of one demo) is `world_T_body[s, body(p)] · local(p)`.
//!
//! Shader: `shaders/posed_points.wgsl`, one invocation per (slot, point). The CPU twin runs the
//! same work items, one rayon task per slot, with the same f32 arithmetic (a pose row dotted
//! with `(x, y, z, 1)`), so the two agree to rounding.

use glam::{DAffine3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, storage_output, uniform};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::{Backend, ShaderSource};

/// `shaders/posed_points.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource =
    ShaderSource { name: "posed_points.wgsl", wgsl: include_str!("../../shaders/posed_points.wgsl") };

/// Mirrors `WORKGROUP_SIZE` in the shader.
pub const WORKGROUP_SIZE: u32 = 256;

const KERNEL: &str = "posed_points::place";

/// Mirrors WGSL `Params`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    points: u32,
    bodies: u32,
    slots: u32,
    _pad: u32,
}

/// The points of a cloud in their bodies' frames, checked once and reused for every batch.
#[derive(Clone, Debug)]
pub struct BodyPoints {
    /// Per point: x, y, z in its body's frame (m), w = the body index as f32 (exact below 2²⁴;
    /// the shader's layout).
    locals: Vec<[f32; 4]>,
    /// Per point the body index (the CPU twin's copy of `w`).
    body_index: Vec<u32>,
    bodies: usize,
}

impl BodyPoints {
    /// `points[p] = (body, position in that body's frame, m)`; `bodies` is the number of bodies
    /// a slot has poses for. Errors: no points, a body index ≥ `bodies`, a non-finite
    /// coordinate.
    pub fn new(points: &[(u32, Vec3)], bodies: usize) -> Result<BodyPoints> {
        if points.is_empty() {
            return Err(Error::InvalidValue { what: "posed points".into(), problem: "the cloud has no points".into() });
        }
        if let Some((p, (body, _))) = points.iter().enumerate().find(|(_, (b, _))| *b as usize >= bodies.min(1 << 24)) {
            return Err(Error::InvalidValue {
                what: format!("posed point {p}"),
                problem: format!("body {body}, but a slot has poses for {bodies} bodies"),
            });
        }
        if let Some(p) = points.iter().position(|(_, x)| !x.is_finite()) {
            return Err(Error::InvalidValue { what: format!("posed point {p}"), problem: "is not finite".into() });
        }
        let locals = points.iter().map(|(b, x)| [x.x, x.y, x.z, *b as f32]).collect();
        let body_index = points.iter().map(|(b, _)| *b).collect();
        Ok(BodyPoints { locals, body_index, bodies })
    }

    /// Points per slot.
    pub fn len(&self) -> usize {
        self.locals.len()
    }

    /// Never: [`BodyPoints::new`] refuses an empty cloud.
    pub fn is_empty(&self) -> bool {
        self.locals.is_empty()
    }

    /// Bodies per slot.
    pub fn bodies(&self) -> usize {
        self.bodies
    }
}

/// The three rows of `pose` in f32, the shader's pose layout.
pub fn pose_rows(pose: &DAffine3) -> [[f32; 4]; 3] {
    let m = pose.matrix3;
    let t = pose.translation;
    [
        [m.x_axis.x as f32, m.y_axis.x as f32, m.z_axis.x as f32, t.x as f32],
        [m.x_axis.y as f32, m.y_axis.y as f32, m.z_axis.y as f32, t.y as f32],
        [m.x_axis.z as f32, m.y_axis.z as f32, m.z_axis.z as f32, t.z as f32],
    ]
}

/// Places `points` for every slot of `poses` (`slots × bodies` pose rows from [`pose_rows`],
/// slot-major) on `backend`; returns `slots × points × 3` world coordinates (m), slot-major.
///
/// Limits: on the GPU the output of one call must fit one storage binding (128 MiB on
/// lavapipe); callers batch slots (one demo's frames at a time is a few MB).
pub fn place(backend: &Backend, points: &BodyPoints, poses: &[[[f32; 4]; 3]]) -> Result<Vec<f32>> {
    let mut placed = Vec::new();
    place_into(backend, points, poses, &mut placed)?;
    Ok(placed)
}

/// [`place`] into `placed` (resized; its allocation is reused across batches, which spares
/// the page faults of a fresh output of tens of MB per call).
pub fn place_into(
    backend: &Backend,
    points: &BodyPoints,
    poses: &[[[f32; 4]; 3]],
    placed: &mut Vec<f32>,
) -> Result<()> {
    if !poses.len().is_multiple_of(points.bodies) {
        return Err(Error::ShapeMismatch {
            what: "posed-point poses (slots × bodies)".into(),
            expected: points.bodies * (poses.len() / points.bodies).max(1),
            got: poses.len(),
        });
    }
    let slots = poses.len() / points.bodies;
    placed.resize(slots * points.len() * 3, 0.0);
    match backend {
        Backend::Cpu => place_cpu(points, poses, placed),
        Backend::Gpu(ctx) => {
            let count = slots * points.len();
            let too_many = |what: &str| Error::LimitExceeded {
                what: format!("posed points: {what}"),
                limit: "u32 invocation index",
                requested: count as u64 * 3,
                max: u64::from(u32::MAX),
            };
            let count32 = u32::try_from(count * 3).map_err(|_| too_many("slots × points × 3"))?;
            let params = Params {
                points: points.len() as u32,
                bodies: points.bodies as u32,
                slots: u32::try_from(slots).map_err(|_| too_many("slots"))?,
                _pad: 0,
            };
            let pipeline = ctx.pipeline(SHADER, "place")?;
            let params_buffer = uniform(ctx, "posed_points params", &params);
            let locals = storage_from_slice(ctx, "posed_points locals", &points.locals)?;
            let flat: Vec<[f32; 4]> = poses.iter().flatten().copied().collect();
            let pose_buffer = storage_from_slice(ctx, "posed_points poses", &flat)?;
            let output = storage_output(ctx, "posed_points placed", u64::from(count32) * 4)?;
            let bind_group = ctx.scoped(KERNEL, || {
                Ok(bind_buffers(
                    ctx,
                    &pipeline,
                    "place",
                    &[(0, &params_buffer), (1, &locals), (2, &pose_buffer), (3, &output)],
                ))
            })?;
            let groups = count.div_ceil(WORKGROUP_SIZE as usize) as u32;
            let job = Dispatch { label: "place", pipeline, bind_group, grid: buffers::workgroup_grid(groups) };
            dispatch::run_and_read_back(ctx, KERNEL, &[&job], &output, placed)?;
        }
    }
    Ok(())
}

/// The CPU twin: slot `s` is one rayon task running the shader's work items for its points
/// (iterated as zipped chunks, so the loop has no bounds checks and streams its output).
pub fn place_cpu(points: &BodyPoints, poses: &[[[f32; 4]; 3]], placed: &mut [f32]) {
    let n = points.len();
    assert_eq!(placed.len(), poses.len() / points.bodies * n * 3, "place_cpu needs slots × points × 3 outputs");
    placed.par_chunks_mut(n * 3).zip(poses.par_chunks(points.bodies)).for_each(|(out, slot_poses)| {
        for ((xyz, local), &body) in out.chunks_exact_mut(3).zip(&points.locals).zip(&points.body_index) {
            let rows = &slot_poses[body as usize];
            for (value, row) in xyz.iter_mut().zip(rows) {
                *value = row[0] * local[0] + row[1] * local[1] + row[2] * local[2] + row[3];
            }
        }
    });
}
