//! Batched rasterisation of triangle meshes into depth and instance-id images.
//!
//! Used to render synthetic captures, by reconstruction to compare candidate object scales and
//! poses with observed masks and depth (many candidates in one dispatch), and for pictures.
//!
//! A batch is `views` images of one [`Camera`] (pinhole intrinsics in pixels, OpenCV frame: x right,
//! y down, z forward). Each [`Instance`] puts one mesh of a [`MeshSet`] into one view at
//! `cam_T_mesh` with an id (≥ 1). Per pixel the output keeps the nearest surface's camera-frame
//! depth (metres; 0 where nothing is seen, as in MoGe-style depth maps) and its instance id (0 for
//! background; on exactly equal depths the smaller id). Pixels are sampled at their centres;
//! triangles with a corner nearer than `camera.near` are skipped rather than clipped.
//!
//! Shader: `shaders/raster.wgsl`, one invocation per (instance, triangle), atomicMin on depth bits
//! and then on ids. The CPU twin runs the same per-triangle loop and arithmetic, one rayon task per
//! view, keeping (depth, id) in one pass, which gives the same minimum. Backends can differ on
//! pixels whose centre lies within rounding of a triangle edge.

use rayon::prelude::*;
use wgpu::util::DeviceExt;

use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, uniform};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::{Backend, GpuContext, ShaderSource, chunks};

/// `shaders/raster.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource = ShaderSource { name: "raster.wgsl", wgsl: include_str!("../../shaders/raster.wgsl") };

/// Mirrors `WORKGROUP_SIZE` in the shader.
pub const WORKGROUP_SIZE: u32 = 64;

const KERNEL: &str = "raster";
const EMPTY_DEPTH_BITS: u32 = 0x7F80_0000; // +inf
const EMPTY_ID: u32 = u32::MAX;

/// A pinhole camera: focal lengths and principal point in pixels, image size, near plane (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Triangles with a corner nearer than this (metres) are skipped.
    pub near: f32,
}

impl Camera {
    fn validate(&self) -> Result<()> {
        let values = [self.fx, self.fy, self.cx, self.cy, self.near];
        if values.iter().any(|v| !v.is_finite()) || self.fx <= 0.0 || self.fy <= 0.0 || self.near <= 0.0 {
            return Err(Error::InvalidValue {
                what: "camera intrinsics".into(),
                problem: format!("need finite fx, fy, near > 0 and finite cx, cy; got {self:?}"),
            });
        }
        if self.width == 0 || self.height == 0 {
            return Err(Error::Empty { what: format!("camera image of {} x {} pixels", self.width, self.height) });
        }
        Ok(())
    }
}

/// Meshes packed for rasterisation: every mesh's vertices and triangles in shared arrays.
#[derive(Clone, Debug, Default)]
pub struct MeshSet {
    vertices: Vec<[f32; 4]>,
    triangles: Vec<[u32; 4]>,
    /// `(first triangle, triangle count)` per mesh.
    ranges: Vec<(u32, u32)>,
}

impl MeshSet {
    /// An empty set.
    pub fn new() -> Self {
        MeshSet::default()
    }

    /// Adds `mesh` (validated) and returns its index for [`Instance::mesh`].
    pub fn add(&mut self, mesh: &TriMesh) -> Result<usize> {
        mesh.validate()
            .map_err(|problem| Error::InvalidValue { what: format!("mesh {}", self.ranges.len()), problem })?;
        let base = self.vertices.len() as u32;
        self.vertices.extend(mesh.vertices.iter().map(|v| [v.x, v.y, v.z, 0.0]));
        let first = self.triangles.len() as u32;
        self.triangles.extend(mesh.triangles.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base, 0]));
        self.ranges.push((first, mesh.triangles.len() as u32));
        Ok(self.ranges.len() - 1)
    }
}

/// One mesh placed in one view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Instance {
    /// View index, `0..views`.
    pub view: u32,
    /// Mesh index in the [`MeshSet`].
    pub mesh: usize,
    /// Id written to covered pixels (≥ 1; 0 is background).
    pub id: u32,
    /// `cam_T_mesh`: mesh coordinates to camera coordinates.
    pub cam_T_mesh: glam::Affine3A,
}

/// Mirrors WGSL `Instance`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuInstance {
    rows: [[f32; 4]; 3],
    view: u32,
    id: u32,
    first_triangle: u32,
    triangle_count: u32,
}

/// Mirrors WGSL `Params`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: u32,
    height: u32,
    near: f32,
    triangles: u32,
    instances: u32,
    _pad: [u32; 3],
}

/// Depth and id images: `views × height × width`, row-major, view-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Renders {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Camera-frame depth of the nearest surface, metres; 0 where nothing is seen.
    pub depth: Vec<f32>,
    /// Instance id of the nearest surface; 0 for background.
    pub ids: Vec<u32>,
}

impl Renders {
    /// Depth of pixel `(i, j)` (column, row) in `view`.
    pub fn depth_at(&self, view: usize, i: u32, j: u32) -> f32 {
        self.depth[(view * self.height as usize + j as usize) * self.width as usize + i as usize]
    }
    /// Id of pixel `(i, j)` in `view`.
    pub fn id_at(&self, view: usize, i: u32, j: u32) -> u32 {
        self.ids[(view * self.height as usize + j as usize) * self.width as usize + i as usize]
    }
}

fn gpu_instance(instance: &Instance, meshes: &MeshSet) -> GpuInstance {
    let m = glam::Mat4::from(instance.cam_T_mesh).transpose();
    let (first_triangle, triangle_count) = meshes.ranges[instance.mesh];
    GpuInstance {
        rows: [m.x_axis.to_array(), m.y_axis.to_array(), m.z_axis.to_array()],
        view: instance.view,
        id: instance.id,
        first_triangle,
        triangle_count,
    }
}

/// Renders `views` images of `camera` with `instances` of `meshes` on `backend`.
///
/// Errors: invalid intrinsics, an instance naming a view or mesh that does not exist, an id of 0
/// or `u32::MAX`, a non-finite pose; one view's images larger than a storage binding.
pub fn rasterize(
    backend: &Backend,
    camera: &Camera,
    views: u32,
    meshes: &MeshSet,
    instances: &[Instance],
) -> Result<Renders> {
    camera.validate()?;
    if views == 0 {
        return Err(Error::Empty { what: "batch of views".into() });
    }
    for (k, instance) in instances.iter().enumerate() {
        let problem = if instance.view >= views {
            Some(format!("view {} of {views}", instance.view))
        } else if instance.mesh >= meshes.ranges.len() {
            Some(format!("mesh {} of {}", instance.mesh, meshes.ranges.len()))
        } else if instance.id == 0 || instance.id == EMPTY_ID {
            Some(format!("id {} (must be 1..{})", instance.id, EMPTY_ID - 1))
        } else if !instance.cam_T_mesh.is_finite() {
            Some("pose is not finite".into())
        } else {
            None
        };
        if let Some(problem) = problem {
            return Err(Error::InvalidValue { what: format!("instance {k}"), problem });
        }
    }
    let pixels = camera.width as usize * camera.height as usize;
    let mut depth_bits = vec![EMPTY_DEPTH_BITS; views as usize * pixels];
    let mut ids = vec![EMPTY_ID; views as usize * pixels];
    // Instances grouped by view, in input order within a view.
    let mut by_view: Vec<Vec<GpuInstance>> = vec![Vec::new(); views as usize];
    for instance in instances {
        by_view[instance.view as usize].push(gpu_instance(instance, meshes));
    }
    match backend {
        Backend::Cpu => {
            depth_bits.par_chunks_mut(pixels).zip(ids.par_chunks_mut(pixels)).zip(&by_view).for_each(
                |((depth, id), list)| {
                    for instance in list {
                        for t in 0..instance.triangle_count {
                            let triangle = meshes.triangles[(instance.first_triangle + t) as usize];
                            rasterize_triangle(camera, &meshes.vertices, instance, triangle, depth, id);
                        }
                    }
                },
            );
        }
        Backend::Gpu(ctx) => {
            let costs = vec![(pixels * 8) as u64; views as usize];
            for range in chunks::split_additive(&costs, ctx.max_binding_bytes(), "one view's depth and id images")? {
                let mut list: Vec<GpuInstance> = by_view[range.clone()].iter().flatten().copied().collect();
                for instance in &mut list {
                    instance.view -= range.start as u32;
                }
                let out = range.start * pixels..range.end * pixels;
                rasterize_gpu(ctx, camera, meshes, &list, &mut depth_bits[out.clone()], &mut ids[out])?;
            }
        }
    }
    Ok(Renders {
        width: camera.width,
        height: camera.height,
        depth: depth_bits.iter().map(|&b| if b == EMPTY_DEPTH_BITS { 0.0 } else { f32::from_bits(b) }).collect(),
        ids: ids.iter().map(|&i| if i == EMPTY_ID { 0 } else { i }).collect(),
    })
}

#[inline(always)]
fn edge_raw(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

/// Mirrors WGSL `edge`: endpoints in a canonical order so shared edges leave no cracks.
#[inline(always)]
fn edge(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
    if a[0] < b[0] || (a[0] == b[0] && a[1] < b[1]) { edge_raw(a, b, p) } else { -edge_raw(b, a, p) }
}

/// Mirrors WGSL `project`.
#[inline(always)]
fn project(camera: &Camera, instance: &GpuInstance, corner: [f32; 4]) -> [f32; 3] {
    let dot = |row: [f32; 4]| row[0] * corner[0] + row[1] * corner[1] + row[2] * corner[2] + row[3];
    let (x, y, z) = (dot(instance.rows[0]), dot(instance.rows[1]), dot(instance.rows[2]));
    [camera.fx * (x / z) + camera.cx, camera.fy * (y / z) + camera.cy, z]
}

/// Mirrors WGSL `rasterize` (both passes at once: nearest depth, then the smallest id on ties).
fn rasterize_triangle(
    camera: &Camera,
    vertices: &[[f32; 4]],
    instance: &GpuInstance,
    triangle: [u32; 4],
    depth: &mut [u32],
    ids: &mut [u32],
) {
    let a = project(camera, instance, vertices[triangle[0] as usize]);
    let b = project(camera, instance, vertices[triangle[1] as usize]);
    let c = project(camera, instance, vertices[triangle[2] as usize]);
    if a[2] < camera.near || b[2] < camera.near || c[2] < camera.near {
        return;
    }
    let (a2, b2, c2) = ([a[0], a[1]], [b[0], b[1]], [c[0], c[1]]);
    let area = edge(a2, b2, c2);
    if area.abs() < 1e-12 {
        return;
    }
    let low_x = a[0].min(b[0]).min(c[0]).floor().max(0.0);
    let low_y = a[1].min(b[1]).min(c[1]).floor().max(0.0);
    let high_x = a[0].max(b[0]).max(c[0]).ceil().min(camera.width as f32);
    let high_y = a[1].max(b[1]).max(c[1]).ceil().min(camera.height as f32);
    if low_x >= high_x || low_y >= high_y {
        return;
    }
    for j in low_y as u32..high_y as u32 {
        for i in low_x as u32..high_x as u32 {
            let p = [i as f32 + 0.5, j as f32 + 0.5];
            let l0 = edge(b2, c2, p) / area;
            let l1 = edge(c2, a2, p) / area;
            let l2 = edge(a2, b2, p) / area;
            if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                continue;
            }
            let z = 1.0 / (l0 / a[2] + l1 / b[2] + l2 / c[2]);
            let pixel = (j * camera.width + i) as usize;
            let bits = z.to_bits();
            if bits < depth[pixel] {
                depth[pixel] = bits;
                ids[pixel] = instance.id;
            } else if bits == depth[pixel] {
                ids[pixel] = ids[pixel].min(instance.id);
            }
        }
    }
}

fn rasterize_gpu(
    ctx: &GpuContext,
    camera: &Camera,
    meshes: &MeshSet,
    instances: &[GpuInstance],
    depth_bits: &mut [u32],
    ids: &mut [u32],
) -> Result<()> {
    if instances.is_empty() {
        return Ok(());
    }
    let mut item_starts = Vec::with_capacity(instances.len() + 1);
    let mut items = 0u64;
    for instance in instances {
        item_starts.push(items as u32);
        items += u64::from(instance.triangle_count);
    }
    item_starts.push(items as u32);
    if items > u64::from(u32::MAX) {
        return Err(Error::LimitExceeded {
            what: "triangles in one batch".into(),
            limit: "u32 work items",
            requested: items,
            max: u64::from(u32::MAX),
        });
    }
    let params = uniform(
        ctx,
        "raster params",
        &Params {
            fx: camera.fx,
            fy: camera.fy,
            cx: camera.cx,
            cy: camera.cy,
            width: camera.width,
            height: camera.height,
            near: camera.near,
            triangles: items as u32,
            instances: instances.len() as u32,
            _pad: [0; 3],
        },
    );
    let vertices = storage_from_slice(ctx, "raster vertices", &meshes.vertices)?;
    let triangles = storage_from_slice(ctx, "raster triangles", &meshes.triangles)?;
    let instance_buffer = storage_from_slice(ctx, "raster instances", instances)?;
    let starts = storage_from_slice(ctx, "raster item starts", &item_starts)?;
    let image = |label: &str, fill: &[u32]| -> Result<wgpu::Buffer> {
        buffers::check_binding(ctx, label, std::mem::size_of_val(fill) as u64)?;
        ctx.transfers.record_upload(std::mem::size_of_val(fill) as u64);
        Ok(ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytemuck::cast_slice(fill),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        }))
    };
    let depth_buffer = image("raster depth", depth_bits)?;
    let id_buffer = image("raster ids", ids)?;
    let grid = buffers::workgroup_grid((items as u32).div_ceil(WORKGROUP_SIZE));
    let mut passes = Vec::new();
    // Both entry points share the `rasterize` function, so both layouts hold all seven bindings.
    for entry in ["rasterize_depth", "rasterize_ids"] {
        let pipeline = ctx.pipeline(SHADER, entry)?;
        let bindings = [
            (0, &params),
            (1, &vertices),
            (2, &triangles),
            (3, &instance_buffer),
            (4, &starts),
            (5, &depth_buffer),
            (6, &id_buffer),
        ];
        let bind_group = ctx.scoped(KERNEL, || Ok(bind_buffers(ctx, &pipeline, entry, &bindings)))?;
        passes.push(Dispatch { label: entry, pipeline, bind_group, grid });
    }
    let _ = dispatch::run(ctx, KERNEL, &passes.iter().collect::<Vec<_>>(), None)?;
    buffers::read_back_into(ctx, KERNEL, &depth_buffer, depth_bits)?;
    buffers::read_back_into(ctx, KERNEL, &id_buffer, ids)
}
