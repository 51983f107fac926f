//! Batched forward kinematics and robot point clouds: thousands of configurations at once.
//!
//! [`KinematicTable`] flattens a [`RobotModel`] into the joint table the shader reads (joints in
//! topological order, mimic joints as `multiplier · q[source] + offset`). [`forward_kinematics`]
//! gives `root_T_link` for every link of every configuration; [`place_points`] moves points fixed
//! on links (a hand's surface points, with normals) to every configuration, in the `[x, y, z, 0]`
//! layout the distance kernels take. [`hand_points`] runs both, on the GPU without reading the
//! poses back.
//!
//! Shader: `shaders/kinematics.wgsl`; the CPU twin below uses the same quaternion formulas in the
//! same order, one rayon task per configuration (forward) or per block of points (placement).
//! Both run in `f32`: against the `f64` model, link positions agree to about 1e-6 m for hands.
//!
//! Limits: configurations must be finite; every configuration's poses (`links × 32` bytes) and
//! points (`points × 16` bytes, twice) are chunked over configurations to fit a storage binding.

use std::ops::Range;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, storage_output, uniform};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::timing::PassTimer;
use crate::gpu::{Backend, GpuContext, ShaderSource, chunks};
use crate::robot::{JointKind, JointSource, RobotModel};

/// `shaders/kinematics.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource =
    ShaderSource { name: "kinematics.wgsl", wgsl: include_str!("../../shaders/kinematics.wgsl") };

/// Mirrors `WORKGROUP_SIZE` in the shader.
pub const WORKGROUP_SIZE: u32 = 64;
/// Mirrors `POINTS_PER_INVOCATION` in the shader.
pub const POINTS_PER_INVOCATION: u32 = 4;

const KIND_FIXED: u32 = 0;
const KIND_REVOLUTE: u32 = 1;
const KIND_PRISMATIC: u32 = 2;
const KERNEL: &str = "kinematics";

/// Mirrors WGSL `Params`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    configs: u32,
    links: u32,
    joints: u32,
    actuated: u32,
    points: u32,
    root: u32,
    _pad: [u32; 2],
}

/// Mirrors WGSL `KinematicJoint` (64 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct KinematicJoint {
    /// `parent_T_joint` rotation, quaternion `[x, y, z, w]`.
    pub origin_rotation: [f32; 4],
    /// `parent_T_joint` translation, metres.
    pub origin_translation: [f32; 3],
    /// Value offset (mimic joints).
    pub offset: f32,
    /// Unit axis in the joint frame.
    pub axis: [f32; 3],
    /// Value multiplier (1 for actuated joints).
    pub multiplier: f32,
    /// Parent link index.
    pub parent: u32,
    /// Child link index.
    pub child: u32,
    /// 0 fixed, 1 revolute or continuous, 2 prismatic.
    pub kind: u32,
    /// Configuration index of the value's source.
    pub source: u32,
}

/// Mirrors WGSL `LinkPose`: `root_T_link` as a unit quaternion and a translation.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LinkPose {
    /// Quaternion `[x, y, z, w]`.
    pub rotation: [f32; 4],
    /// Translation `[x, y, z, 0]`, metres.
    pub translation: [f32; 4],
}

/// Mirrors WGSL `PointOnLink` (defined with the surfaces it samples, in [`crate::robot::surface`]).
pub use crate::robot::surface::PointOnLink;

/// A robot's joints flattened for the kernels.
#[derive(Clone, Debug)]
pub struct KinematicTable {
    /// Joints in topological order.
    pub joints: Vec<KinematicJoint>,
    /// Links per configuration.
    pub links: u32,
    /// Values per configuration.
    pub actuated: u32,
    /// Root link index.
    pub root: u32,
}

impl KinematicTable {
    /// The table of `model`.
    pub fn new(model: &RobotModel) -> Self {
        let joints = model
            .joints
            .iter()
            .map(|joint| {
                let (source, multiplier, offset) = match joint.source {
                    JointSource::Fixed => (0, 0.0, 0.0),
                    JointSource::Actuated(i) => (i as u32, 1.0, 0.0),
                    JointSource::Mimic { actuated, multiplier, offset } => {
                        (actuated as u32, multiplier as f32, offset as f32)
                    }
                };
                let rotation = glam::DQuat::from_mat3(&joint.origin.matrix3).normalize().as_quat();
                KinematicJoint {
                    origin_rotation: rotation.to_array(),
                    origin_translation: joint.origin.translation.as_vec3().to_array(),
                    offset,
                    axis: joint.axis.as_vec3().to_array(),
                    multiplier,
                    parent: joint.parent as u32,
                    child: joint.child as u32,
                    kind: match joint.kind {
                        JointKind::Fixed => KIND_FIXED,
                        JointKind::Revolute | JointKind::Continuous => KIND_REVOLUTE,
                        JointKind::Prismatic => KIND_PRISMATIC,
                    },
                    source,
                }
            })
            .collect();
        KinematicTable {
            joints,
            links: model.links.len() as u32,
            actuated: model.actuated_len() as u32,
            root: model.root as u32,
        }
    }

    fn params(&self, configs: u32, points: u32) -> Params {
        Params {
            configs,
            links: self.links,
            joints: self.joints.len() as u32,
            actuated: self.actuated,
            points,
            root: self.root,
            _pad: [0; 2],
        }
    }

    /// Checks `configurations` (B × actuated values) and returns B.
    fn check_configurations(&self, configurations: &[f32]) -> Result<usize> {
        let n = self.actuated.max(1) as usize;
        if configurations.is_empty() || !configurations.len().is_multiple_of(n) {
            return Err(Error::ShapeMismatch {
                what: format!("configuration values (a multiple of {n} actuated joints, at least one configuration)"),
                expected: n * (configurations.len() / n).max(1),
                got: configurations.len(),
            });
        }
        if let Some(i) = configurations.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidValue {
                what: format!("configuration {}, joint {}", i / n, i % n),
                problem: format!("{} is not finite", configurations[i]),
            });
        }
        Ok(configurations.len() / n)
    }

    fn check_points(&self, points: &[PointOnLink]) -> Result<()> {
        if points.is_empty() {
            return Err(Error::Empty { what: "points on links".into() });
        }
        for (i, p) in points.iter().enumerate() {
            if p.link >= self.links {
                return Err(Error::InvalidValue {
                    what: format!("point {i}"),
                    problem: format!("link {} of {}", p.link, self.links),
                });
            }
            if !p.position.iter().chain(&p.normal).all(|v| v.is_finite()) {
                return Err(Error::InvalidValue {
                    what: format!("point {i}"),
                    problem: "position or normal not finite".into(),
                });
            }
        }
        Ok(())
    }
}

/// Points placed at every configuration: `B × N` positions and normals, `[x, y, z, 0]`,
/// configuration-major (entry `b * N + i` is point `i` at configuration `b`), root frame.
#[derive(Clone, Debug, PartialEq)]
pub struct PlacedPoints {
    /// Positions, metres.
    pub positions: Vec<[f32; 4]>,
    /// Unit normals.
    pub normals: Vec<[f32; 4]>,
}

/// `root_T_link` of every link at every configuration: `B × links` poses, configuration-major.
///
/// `configurations` holds B configurations of `table.actuated` values each (radians, metres).
pub fn forward_kinematics(backend: &Backend, table: &KinematicTable, configurations: &[f32]) -> Result<Vec<LinkPose>> {
    let configs = table.check_configurations(configurations)?;
    let mut poses = vec![LinkPose::default(); configs * table.links as usize];
    match backend {
        Backend::Cpu => forward_cpu(table, configurations, &mut poses),
        Backend::Gpu(ctx) => {
            for range in plan(ctx, table, configs, 0)? {
                let job = GpuJob::new(
                    ctx,
                    table,
                    &configurations[range.start * table.actuated as usize..range.end * table.actuated as usize],
                    &[],
                )?;
                let _ = job.run(ctx, None)?;
                buffers::read_back_into(
                    ctx,
                    KERNEL,
                    &job.poses,
                    &mut poses[range.start * table.links as usize..range.end * table.links as usize],
                )?;
            }
        }
    }
    Ok(poses)
}

/// `points` (fixed on links) placed by `poses` (from [`forward_kinematics`]).
pub fn place_points(
    backend: &Backend,
    table: &KinematicTable,
    poses: &[LinkPose],
    points: &[PointOnLink],
) -> Result<PlacedPoints> {
    table.check_points(points)?;
    let links = table.links as usize;
    if poses.is_empty() || !poses.len().is_multiple_of(links) {
        return Err(Error::ShapeMismatch {
            what: format!("link poses (a multiple of {links} links)"),
            expected: links,
            got: poses.len(),
        });
    }
    let configs = poses.len() / links;
    let mut placed = PlacedPoints {
        positions: vec![[0.0; 4]; configs * points.len()],
        normals: vec![[0.0; 4]; configs * points.len()],
    };
    match backend {
        Backend::Cpu => place_cpu(table, poses, points, &mut placed),
        Backend::Gpu(ctx) => {
            let n = points.len();
            for range in plan(ctx, table, configs, n)? {
                let job = GpuJob::from_poses(ctx, table, &poses[range.start * links..range.end * links], points)?;
                job.run_and_read_points(ctx, range.start * n..range.end * n, &mut placed)?;
            }
        }
    }
    Ok(placed)
}

/// Forward kinematics then point placement for B configurations: the robot point cloud of each.
pub fn hand_points(
    backend: &Backend,
    table: &KinematicTable,
    configurations: &[f32],
    points: &[PointOnLink],
) -> Result<PlacedPoints> {
    let configs = table.check_configurations(configurations)?;
    table.check_points(points)?;
    let n = points.len();
    let mut placed = PlacedPoints { positions: vec![[0.0; 4]; configs * n], normals: vec![[0.0; 4]; configs * n] };
    match backend {
        Backend::Cpu => {
            let mut poses = vec![LinkPose::default(); configs * table.links as usize];
            forward_cpu(table, configurations, &mut poses);
            place_cpu(table, &poses, points, &mut placed);
        }
        Backend::Gpu(ctx) => {
            let a = table.actuated as usize;
            for range in plan(ctx, table, configs, n)? {
                let job = GpuJob::new(ctx, table, &configurations[range.start * a..range.end * a], points)?;
                job.run_and_read_points(ctx, range.start * n..range.end * n, &mut placed)?;
            }
        }
    }
    Ok(placed)
}

/// Configuration ranges whose poses and placed points each fit one storage binding.
fn plan(ctx: &GpuContext, table: &KinematicTable, configs: usize, points: usize) -> Result<Vec<Range<usize>>> {
    let per_config = (table.links as u64 * 32).max(points as u64 * 16).max(u64::from(table.actuated) * 4);
    let costs = vec![per_config; configs];
    chunks::split_additive(&costs, ctx.max_binding_bytes(), "one configuration's poses or points")
}

// ---- CPU twin ---------------------------------------------------------------------------------

/// Mirrors WGSL `quat_mul`.
#[inline(always)]
fn quat_mul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    [
        a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1],
        a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0],
        a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3],
        a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2],
    ]
}

#[inline(always)]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Mirrors WGSL `quat_rotate`.
#[inline(always)]
fn quat_rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let c = cross([q[0], q[1], q[2]], v);
    let t = [c[0] + q[3] * v[0], c[1] + q[3] * v[1], c[2] + q[3] * v[2]];
    let u = cross([q[0], q[1], q[2]], t);
    [v[0] + 2.0 * u[0], v[1] + 2.0 * u[1], v[2] + 2.0 * u[2]]
}

/// CPU twin of `forward_kinematics`: one rayon task per configuration.
pub fn forward_cpu(table: &KinematicTable, configurations: &[f32], poses: &mut [LinkPose]) {
    let links = table.links as usize;
    let actuated = table.actuated as usize;
    poses.par_chunks_mut(links).enumerate().for_each(|(config, config_poses)| {
        let q = &configurations[config * actuated..(config + 1) * actuated];
        config_poses[table.root as usize] = LinkPose { rotation: [0.0, 0.0, 0.0, 1.0], translation: [0.0; 4] };
        for joint in &table.joints {
            let parent = config_poses[joint.parent as usize];
            let mut rotation = quat_mul(parent.rotation, joint.origin_rotation);
            let moved = quat_rotate(parent.rotation, joint.origin_translation);
            let mut translation =
                [parent.translation[0] + moved[0], parent.translation[1] + moved[1], parent.translation[2] + moved[2]];
            if joint.kind != KIND_FIXED {
                let value = joint.multiplier * q[joint.source as usize] + joint.offset;
                if joint.kind == KIND_REVOLUTE {
                    let half = 0.5 * value;
                    let s = half.sin();
                    rotation =
                        quat_mul(rotation, [joint.axis[0] * s, joint.axis[1] * s, joint.axis[2] * s, half.cos()]);
                } else {
                    let slide =
                        quat_rotate(rotation, [joint.axis[0] * value, joint.axis[1] * value, joint.axis[2] * value]);
                    translation = [translation[0] + slide[0], translation[1] + slide[1], translation[2] + slide[2]];
                }
            }
            config_poses[joint.child as usize] =
                LinkPose { rotation, translation: [translation[0], translation[1], translation[2], 0.0] };
        }
    });
}

/// CPU twin of `place_points`: one rayon task per configuration.
pub fn place_cpu(table: &KinematicTable, poses: &[LinkPose], points: &[PointOnLink], placed: &mut PlacedPoints) {
    let links = table.links as usize;
    let n = points.len();
    placed.positions.par_chunks_mut(n).zip(placed.normals.par_chunks_mut(n)).enumerate().for_each(
        |(config, (positions, normals))| {
            let config_poses = &poses[config * links..(config + 1) * links];
            for (i, point) in points.iter().enumerate() {
                let pose = config_poses[point.link as usize];
                let p = quat_rotate(pose.rotation, point.position);
                positions[i] =
                    [pose.translation[0] + p[0], pose.translation[1] + p[1], pose.translation[2] + p[2], 0.0];
                let m = quat_rotate(pose.rotation, point.normal);
                normals[i] = [m[0], m[1], m[2], 0.0];
            }
        },
    );
}

// ---- GPU dispatch -----------------------------------------------------------------------------

/// A resident GPU job: forward kinematics for a range of configurations, and, with points,
/// their placement, recorded as two dispatches in one submission.
pub struct GpuJob {
    dispatches: Vec<Dispatch>,
    poses: wgpu::Buffer,
    outputs: Option<(wgpu::Buffer, wgpu::Buffer)>,
    _inputs: Vec<wgpu::Buffer>,
}

impl GpuJob {
    /// Uploads `configurations` (and `points`, if any).
    pub fn new(
        ctx: &GpuContext,
        table: &KinematicTable,
        configurations: &[f32],
        points: &[PointOnLink],
    ) -> Result<Self> {
        let configs = configurations.len() / table.actuated.max(1) as usize;
        let params = uniform(ctx, "kinematics params", &table.params(configs as u32, points.len() as u32));
        let joint_table = storage_from_slice(ctx, "kinematic joints", &table.joints)?;
        let values = storage_from_slice(ctx, "configurations", configurations)?;
        let poses = storage_output(ctx, "link poses", configs as u64 * u64::from(table.links) * 32)?;
        let forward = ctx.pipeline(SHADER, "forward_kinematics")?;
        let dispatches = vec![Dispatch {
            label: "forward_kinematics",
            bind_group: ctx.scoped(KERNEL, || {
                Ok(bind_buffers(
                    ctx,
                    &forward,
                    "forward_kinematics",
                    &[(0, &params), (1, &joint_table), (2, &values), (3, &poses)],
                ))
            })?,
            pipeline: forward,
            grid: buffers::workgroup_grid(configs.div_ceil(WORKGROUP_SIZE as usize) as u32),
        }];
        let mut job = GpuJob { dispatches, poses, outputs: None, _inputs: vec![params, joint_table, values] };
        if !points.is_empty() {
            job.add_placement(ctx, configs, points)?;
        }
        Ok(job)
    }

    /// A placement-only job on poses computed elsewhere.
    pub fn from_poses(
        ctx: &GpuContext,
        table: &KinematicTable,
        poses: &[LinkPose],
        points: &[PointOnLink],
    ) -> Result<Self> {
        let configs = poses.len() / table.links.max(1) as usize;
        let params = uniform(ctx, "kinematics params", &table.params(configs as u32, points.len() as u32));
        let poses = storage_from_slice(ctx, "link poses", poses)?;
        let mut job = GpuJob { dispatches: Vec::new(), poses, outputs: None, _inputs: vec![params] };
        job.add_placement(ctx, configs, points)?;
        Ok(job)
    }

    /// Appends the `place_points` dispatch reading this job's poses (`_inputs[0]` holds params).
    fn add_placement(&mut self, ctx: &GpuContext, configs: usize, points: &[PointOnLink]) -> Result<()> {
        let link_points = storage_from_slice(ctx, "points on links", points)?;
        let bytes = (configs * points.len() * 16) as u64;
        let positions = storage_output(ctx, "placed positions", bytes)?;
        let normals = storage_output(ctx, "placed normals", bytes)?;
        let place = ctx.pipeline(SHADER, "place_points")?;
        let block = (WORKGROUP_SIZE * POINTS_PER_INVOCATION) as usize;
        let bindings = [(0, &self._inputs[0]), (3, &self.poses), (4, &link_points), (5, &positions), (6, &normals)];
        self.dispatches.push(Dispatch {
            label: "place_points",
            bind_group: ctx.scoped(KERNEL, || Ok(bind_buffers(ctx, &place, "place_points", &bindings)))?,
            pipeline: place,
            grid: buffers::workgroup_grid((configs * points.len().div_ceil(block)) as u32),
        });
        self._inputs.push(link_points);
        self.outputs = Some((positions, normals));
        Ok(())
    }

    /// Runs the job once and waits; the GPU time in ms when `timer` is given.
    pub fn run(&self, ctx: &GpuContext, timer: Option<&mut PassTimer>) -> Result<Option<f64>> {
        let dispatches: Vec<&Dispatch> = self.dispatches.iter().collect();
        dispatch::run(ctx, KERNEL, &dispatches, timer)
    }

    /// Runs the job and reads its placed points into `placed`'s entries `range`.
    fn run_and_read_points(&self, ctx: &GpuContext, range: Range<usize>, placed: &mut PlacedPoints) -> Result<()> {
        let _ = self.run(ctx, None)?;
        let (positions, normals) = self.outputs.as_ref().expect("a job with points");
        buffers::read_back_into(ctx, KERNEL, positions, &mut placed.positions[range.clone()])?;
        buffers::read_back_into(ctx, KERNEL, normals, &mut placed.normals[range])
    }
}
