//! The measurements behind `vm-engine bench`: every kernel on every available backend, side by
//! side in one run, as a table or JSON records.
//!
//! # What each column means
//!
//! * `median_ms`: median over repeated runs after warm-up (the first run of a GPU pipeline
//!   compiles it). CPU rows time the CPU twin on prepared inputs and a preallocated output; GPU
//!   rows time the kernel on resident buffers, by timestamp queries where the adapter has them
//!   (`timing = "timestamp"`), else by wall clock around submit and wait (`"wall"`).
//! * `gbps`: the bytes the kernel must read plus write, per second.
//! * `floor_ratio`: `median_ms` over the time the same backend takes to copy the kernel's output
//!   bytes ([`crate::kernels::memcopy`]), measured in the same run: 1.0 means the kernel runs as
//!   fast as memory can take its output; compute-bound kernels with small outputs sit far above.
//! * `baseline_ratio`: CPU rows only: how many times faster the CPU twin is than a plain
//!   single-threaded loop ([`crate::kernels::distances::reference`]) on the same input; on
//!   `dp3_chunk` rows (any backend), how many times faster the engine's kernels are than burn's
//!   forward of the same network (`dp3_predict`, same batch, same run).
//! * `items_per_s`, `unit`: throughput in the kernel's natural unit.
//! * `vs_matrix`: nearest-neighbour rows only: their time over the full matrix's time for the same
//!   shape and backend (below 1.0: cheaper than materialising `D`).
//!
//! Kernel rows (`distance_matrix`, `nearest_neighbors`) time the kernel alone on prepared inputs
//! and a warm, preallocated output. Rows ending in `.api` time the public entry points end to end,
//! as a caller pays: planning, a freshly allocated output (for `D`, first-touch page faults of
//! tens of MiB), and on the GPU the uploads and read-backs.
//!
//! lavapipe (a software Vulkan adapter) runs the shaders correctly but its timings say nothing
//! about a GPU; its rows are marked `software = true`.

use std::time::Instant;

use glam::Vec3;
use serde::Serialize;

use crate::error::Result;
use crate::gpu::timing::PassTimer;
use crate::gpu::{Backend, GpuContext};
use crate::kernels::distances::{self, PointPairs, cpu as dist_cpu, gpu as dist_gpu, reference};
use crate::kernels::memcopy;
use crate::rng::Rng;

/// One row of the benchmark table.
#[derive(Clone, Debug, Serialize)]
pub struct BenchRow {
    /// Kernel name, e.g. `distance_matrix`.
    pub kernel: String,
    /// Problem shape, e.g. `64x512x512` (pairs × robot points × object points).
    pub shape: String,
    /// `cpu` or `gpu`.
    pub backend: String,
    /// Adapter name (or CPU thread count).
    pub adapter: String,
    /// Whether the adapter is a software rasteriser (timings meaningless for GPUs).
    pub software: bool,
    /// Median time of one run, milliseconds.
    pub median_ms: f64,
    /// Runs the median is over.
    pub runs: usize,
    /// `timestamp` or `wall`.
    pub timing: String,
    /// Bytes read plus written per second, in GB/s (10⁹ bytes).
    pub gbps: f64,
    /// `median_ms` over the time to copy the output bytes on the same backend.
    pub floor_ratio: Option<f64>,
    /// Speed-up of the CPU twin over a plain single-threaded loop (CPU rows).
    pub baseline_ratio: Option<f64>,
    /// Throughput in `unit`s per second.
    pub items_per_s: Option<f64>,
    /// The throughput unit (`distances`, `points`, `bytes`, …).
    pub unit: Option<String>,
    /// Nearest-neighbour rows: time over the full matrix's time for the same shape and backend.
    pub vs_matrix: Option<f64>,
    /// GPU stage rows: times the host blocked on the device, per `unit` (a lockstep batch shares
    /// its waits, so this falls as the batch grows; see [`crate::gpu::transfers`]).
    pub host_waits_per_item: Option<f64>,
    /// GPU stage rows: bytes moved between host and device (both ways), per `unit`.
    pub bytes_per_item: Option<f64>,
}

impl BenchRow {
    /// A row measured by throughput alone (no bandwidth floor or plain-loop baseline): the
    /// stage-level rows (contact maps, retargeting, ContactOpt).
    /// A one-off setup cost (timed once) as a row beside the throughput it serves.
    fn setup(kernel: &str, shape: String, adapter: String, ms: f64) -> BenchRow {
        BenchRow::throughput(
            kernel,
            shape,
            &Backend::Cpu,
            adapter,
            (ms, 1),
            "wall (once per hand and object)",
            1.0,
            "setups",
        )
    }

    fn throughput(
        kernel: &str,
        shape: String,
        backend: &Backend,
        adapter: String,
        (median_ms, runs): (f64, usize),
        timing: &str,
        items: f64,
        unit: &str,
    ) -> BenchRow {
        BenchRow {
            kernel: kernel.into(),
            shape,
            backend: backend.kind().into(),
            adapter,
            software: backend.gpu().is_some_and(|ctx| ctx.is_software()),
            median_ms,
            runs,
            timing: timing.into(),
            gbps: 0.0,
            floor_ratio: None,
            baseline_ratio: None,
            items_per_s: Some(items / (median_ms * 1e-3)),
            unit: Some(unit.into()),
            vs_matrix: None,
            host_waits_per_item: None,
            bytes_per_item: None,
        }
    }
}

/// How long to measure.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    /// Run only kernels whose name contains this.
    pub filter: Option<String>,
    /// Untimed runs before measuring.
    pub warmup: usize,
    /// At least this many timed runs…
    pub min_runs: usize,
    /// …and more until this much time is spent (seconds), up to `max_runs`.
    pub target_seconds: f64,
    /// Upper bound of timed runs.
    pub max_runs: usize,
    /// A smoke run: every benchmark once, with no warm-up, on its smallest shape only (one DRO
    /// and DP3 size, batch 1, a short video, 20 demos). It shows that every benchmark works and
    /// that its rows have their fields; its figures are not measurements.
    pub smoke: bool,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig { filter: None, warmup: 2, min_runs: 7, target_seconds: 0.5, max_runs: 200, smoke: false }
    }
}

impl BenchConfig {
    /// The smoke run: see [`BenchConfig::smoke`].
    pub fn smoke() -> Self {
        BenchConfig { warmup: 0, min_runs: 1, target_seconds: 0.0, max_runs: 1, smoke: true, ..BenchConfig::default() }
    }

    /// `all` in a full run; its first (smallest) entry only in a smoke run.
    fn sizes<'a, T>(&self, all: &'a [T]) -> &'a [T] {
        if self.smoke { &all[..all.len().min(1)] } else { all }
    }

    fn wants(&self, kernel: &str) -> bool {
        self.filter.as_deref().is_none_or(|f| kernel.contains(f))
    }
}

/// Median of the timings (ms) that `run_once` returns, after `warmup` untimed runs.
fn measure(config: &BenchConfig, mut run_once: impl FnMut() -> Result<f64>) -> Result<(f64, usize)> {
    // Groups narrow the configuration for their own slow kernels; a smoke run stays one run.
    let smoke = BenchConfig::smoke();
    let config = if config.smoke { &smoke } else { config };
    for _ in 0..config.warmup {
        let _ = run_once()?;
    }
    let started = Instant::now();
    let mut times = Vec::new();
    while times.len() < config.min_runs
        || (started.elapsed().as_secs_f64() < config.target_seconds && times.len() < config.max_runs)
    {
        times.push(run_once()?);
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], times.len()))
}

/// A median time (ms) and the runs it is over, as [`measure`] gives it.
type Timed = (f64, usize);

/// [`measure`] on `backend`, also counting what crossed between host and device per call: the
/// host waits and bytes of one call divided by `items` (`None` on the CPU). Every call must do
/// the same work, and nothing else may use the device meanwhile.
fn measure_with_transfers(
    backend: &Backend,
    config: &BenchConfig,
    items: usize,
    mut run_once: impl FnMut() -> Result<f64>,
) -> Result<(Timed, Option<(f64, f64)>)> {
    let before = backend.gpu().map(|ctx| ctx.transfers.snapshot());
    let mut calls = 0usize;
    let measured = measure(config, || {
        calls += 1;
        run_once()
    })?;
    let per_item = match (backend.gpu(), before) {
        (Some(ctx), Some(before)) => {
            let moved = ctx.transfers.snapshot() - before;
            let per = (calls * items.max(1)) as f64;
            Some((moved.waits as f64 / per, moved.bytes() as f64 / per))
        }
        _ => None,
    };
    Ok((measured, per_item))
}

impl BenchRow {
    /// Adds the host waits and bytes per item that [`measure_with_transfers`] counted.
    fn with_transfers(mut self, per_item: Option<(f64, f64)>) -> BenchRow {
        if let Some((waits, bytes)) = per_item {
            self.host_waits_per_item = Some(waits);
            self.bytes_per_item = Some(bytes);
        }
        self
    }
}

/// Wall-clock milliseconds of `f`.
fn wall_ms(f: impl FnOnce()) -> f64 {
    let started = Instant::now();
    f();
    started.elapsed().as_secs_f64() * 1e3
}

/// The problem shapes the distance rows use: `(pairs, robot points, object points)`.
pub const DISTANCE_SHAPES: &[(usize, usize, usize)] = &[(1, 1024, 2048), (64, 512, 512)];

/// Deterministic grasp-like point pairs of the given shape (seeded, the same on every machine):
/// object points on the surface of a 5 cm sphere, robot points in the shell 0–2 cm outside it
/// over one hemisphere, as a hand's surface points lie around a grasped object.
pub fn synthetic_pairs(pairs: usize, robot: usize, object: usize, seed: u64) -> Result<PointPairs> {
    const OBJECT_RADIUS: f32 = 0.05;
    let mut rng = Rng::new(seed);
    let direction = |rng: &mut Rng| loop {
        let v = rng.point_in_box(Vec3::ZERO, 1.0);
        if (1e-3..=1.0).contains(&v.length_squared()) {
            break v.normalize();
        }
    };
    let mut robot_sets = Vec::with_capacity(pairs);
    let mut object_sets = Vec::with_capacity(pairs);
    for _ in 0..pairs {
        object_sets.push((0..object).map(|_| direction(&mut rng) * OBJECT_RADIUS).collect::<Vec<Vec3>>());
        robot_sets.push(
            (0..robot)
                .map(|_| {
                    let mut d = direction(&mut rng);
                    d.z = d.z.abs();
                    d * (OBJECT_RADIUS + rng.uniform(0.0, 0.02))
                })
                .collect::<Vec<Vec3>>(),
        );
    }
    PointPairs::new(&robot_sets, &object_sets)
}

fn shape_name(&(b, n, m): &(usize, usize, usize)) -> String {
    if b == 1 { format!("{n}x{m}") } else { format!("{b}x{n}x{m}") }
}

/// Times copying `bytes` on `backend` (the floor), in ms.
fn copy_floor(config: &BenchConfig, backend: &Backend, bytes: u64) -> Result<(f64, usize, String)> {
    let len = (bytes as usize).div_ceil(16).max(1);
    let source: Vec<[u32; 4]> = (0..len as u32).map(|i| [i, i ^ 1, i ^ 2, i ^ 3]).collect();
    match backend {
        Backend::Cpu => {
            let mut destination = vec![[0u32; 4]; len];
            let (ms, runs) = measure(config, || Ok(wall_ms(|| memcopy::copy_cpu(&source, &mut destination))))?;
            Ok((ms, runs, "wall".into()))
        }
        Backend::Gpu(ctx) => {
            let job = memcopy::GpuCopy::new(ctx, &source)?;
            let mut timer = PassTimer::new(ctx, 1);
            let timing = timing_name(&timer);
            let (ms, runs) = measure(config, || gpu_time(ctx, timer.as_mut(), |ctx, t| job.run(ctx, t)))?;
            Ok((ms, runs, timing))
        }
    }
}

fn timing_name(timer: &Option<PassTimer>) -> String {
    if timer.is_some() { "timestamp".into() } else { "wall".into() }
}

/// Runs `run` once; its timestamp time if it has one, else the wall time around it.
fn gpu_time(
    ctx: &GpuContext,
    timer: Option<&mut PassTimer>,
    run: impl FnOnce(&GpuContext, Option<&mut PassTimer>) -> Result<Option<f64>>,
) -> Result<f64> {
    let started = Instant::now();
    let gpu_ms = run(ctx, timer)?;
    Ok(gpu_ms.unwrap_or_else(|| started.elapsed().as_secs_f64() * 1e3))
}

/// Measures running every prepared chunk in turn (one run = all chunks).
fn measure_gpu_chunks(
    config: &BenchConfig,
    ctx: &GpuContext,
    kernel: &'static str,
    chunks: &[dist_gpu::PreparedChunk],
) -> Result<Measured> {
    let mut timer = PassTimer::new(ctx, 1);
    let timing = timing_name(&timer);
    let (ms, runs) = measure(config, || {
        let mut total = 0.0;
        for chunk in chunks {
            total += gpu_time(ctx, timer.as_mut(), |ctx, t| chunk.run(ctx, kernel, t))?;
        }
        Ok(total)
    })?;
    Ok(Measured { ms, runs, timing })
}

struct Measured {
    ms: f64,
    runs: usize,
    timing: String,
}

/// Configurations per run of the hand-points rows.
pub const HAND_CONFIGS: usize = 4096;
/// Surface points per configuration of the hand-points rows (DRO's count).
pub const HAND_POINTS: usize = 512;

/// Forward kinematics plus placement of 512 surface points of the bundled LEAP hand (with the
/// floating wrist: 22 DoF) for [`HAND_CONFIGS`] random configurations, per backend.
fn hand_point_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::kernels::kinematics::{self, GpuJob, KinematicTable, PlacedPoints};
    use crate::robot::{Hand, LoadOptions, SurfaceOptions};
    let hand = Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() })?;
    let model = &hand.model;
    let table = KinematicTable::new(model);
    let points = model.surface_points(&SurfaceOptions { count: HAND_POINTS, ..Default::default() })?;
    let mut rng = Rng::new(9);
    let limits = model.actuated_limits();
    let configurations: Vec<f32> = (0..HAND_CONFIGS)
        .flat_map(|_| {
            limits.iter().map(|&(lo, hi)| rng.uniform(lo.max(-1.0) as f32, hi.min(1.0) as f32)).collect::<Vec<_>>()
        })
        .collect();
    let out_bytes = (HAND_CONFIGS * HAND_POINTS * 32) as u64;
    let in_bytes = (configurations.len() * 4 + points.len() * 32) as u64;
    let shape = format!("leap22 {HAND_POINTS}pts x{HAND_CONFIGS}");
    let mut rows = Vec::new();
    for backend in backends {
        let floor = copy_floor(config, backend, out_bytes)?;
        let m = match backend {
            Backend::Cpu => {
                let mut poses = vec![kinematics::LinkPose::default(); HAND_CONFIGS * model.links.len()];
                let mut placed = PlacedPoints {
                    positions: vec![[0.0; 4]; HAND_CONFIGS * HAND_POINTS],
                    normals: vec![[0.0; 4]; HAND_CONFIGS * HAND_POINTS],
                };
                let (ms, runs) = measure(config, || {
                    Ok(wall_ms(|| {
                        kinematics::forward_cpu(&table, &configurations, &mut poses);
                        kinematics::place_cpu(&table, &poses, &points, &mut placed);
                    }))
                })?;
                Measured { ms, runs, timing: "wall".into() }
            }
            Backend::Gpu(ctx) => {
                let job = GpuJob::new(ctx, &table, &configurations, &points)?;
                let mut timer = PassTimer::new(ctx, 2);
                let timing = timing_name(&timer);
                let (ms, runs) = measure(config, || gpu_time(ctx, timer.as_mut(), |ctx, t| job.run(ctx, t)))?;
                Measured { ms, runs, timing }
            }
        };
        let baseline_ratio = match backend {
            // The plain loop: the model's forward kinematics, then every point and normal
            // transformed with glam and stored, one thread, same outputs.
            Backend::Cpu => {
                let quick = BenchConfig { warmup: 1, min_runs: 3, target_seconds: 0.2, ..config.clone() };
                let configs64: Vec<f64> = configurations.iter().map(|&v| f64::from(v)).collect();
                let mut positions = vec![[0f32; 4]; HAND_CONFIGS * HAND_POINTS];
                let mut normals = vec![[0f32; 4]; HAND_CONFIGS * HAND_POINTS];
                let (ms, _) = measure(&quick, || {
                    Ok(wall_ms(|| {
                        for (b, q) in configs64.chunks(model.actuated_len()).enumerate() {
                            let poses: Vec<glam::Affine3A> = model.forward(q).iter().map(|p| p.as_affine3a()).collect();
                            for (i, p) in points.iter().enumerate() {
                                let pose = &poses[p.link as usize];
                                let x = pose.transform_point3(Vec3::from_array(p.position));
                                let n = pose.transform_vector3(Vec3::from_array(p.normal));
                                positions[b * HAND_POINTS + i] = [x.x, x.y, x.z, 0.0];
                                normals[b * HAND_POINTS + i] = [n.x, n.y, n.z, 0.0];
                            }
                        }
                    }))
                })?;
                Some(ms / m.ms)
            }
            Backend::Gpu(_) => None,
        };
        rows.push(BenchRow {
            kernel: "hand_points".into(),
            shape: shape.clone(),
            backend: backend.kind().into(),
            adapter: backend.adapter_name(),
            software: backend.gpu().is_some_and(|ctx| ctx.is_software()),
            median_ms: m.ms,
            runs: m.runs,
            timing: m.timing,
            gbps: (out_bytes + in_bytes) as f64 / (m.ms * 1e-3) / 1e9,
            floor_ratio: Some(m.ms / floor.0),
            baseline_ratio,
            items_per_s: Some(HAND_CONFIGS as f64 / (m.ms * 1e-3)),
            unit: Some("configurations".into()),
            vs_matrix: None,
            host_waits_per_item: None,
            bytes_per_item: None,
        });
    }
    Ok(rows)
}

/// The simulator's signed distance grid of the bundled mustard bottle and mug (2 mm cells, exact
/// within 1 cm), built ours (winding-number signs, exact distances in the band, chamfer depth
/// beyond: [`crate::geom::sdf::SdfGrid::from_mesh`]) and with parry's mesh queries at every node of the
/// same grid (BVH point projection for the distance, pseudo-normal inside test per closed part for
/// the sign, rayon over the nodes): the setup the simulator and ContactOpt pay per object, side
/// by side. The shape says how far apart the two grids are within the band.
fn sdf_rows(config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use parry3d::query::PointQuery;
    use parry3d::shape::{TriMesh as ParryMesh, TriMeshFlags};
    use rayon::prelude::*;
    let threads = format!("{} threads", rayon::current_num_threads());
    // Three runs each (one in a smoke run: `measure` sees to that).
    let runs = BenchConfig { warmup: 0, min_runs: 3, max_runs: 3, ..config.clone() };
    let mut rows = Vec::new();
    for name in ["mustard_bottle", "mug"] {
        let mesh = crate::geom::objects::bundled_object(name)?.mesh;
        let (cell, band) = (0.002_f32, 0.01_f32);
        let mut built = None;
        let (ours_ms, _) = measure(&runs, || {
            let started = Instant::now();
            built = Some(crate::geom::sdf::SdfGrid::from_mesh(&mesh, cell, band, name)?);
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        let grid = built.expect("measure runs its closure at least once");
        let [nx, ny, _] = grid.dims();
        let parry_mesh = |triangles: Vec<[u32; 3]>| {
            ParryMesh::with_flags(mesh.vertices.clone(), triangles, TriMeshFlags::ORIENTED).map_err(|e| {
                crate::error::Error::InvalidValue { what: format!("{name}: parry mesh"), problem: e.to_string() }
            })
        };
        let parry_values = || -> Result<Vec<f32>> {
            let whole = parry_mesh(mesh.triangles.clone())?;
            let parts = crate::geom::convex::closed_part_triangles(&mesh)
                .into_iter()
                .map(parry_mesh)
                .collect::<Result<Vec<_>>>()?;
            Ok((0..grid.values().len())
                .into_par_iter()
                .map(|index| {
                    let (i, j, k) = (index % nx, (index / nx) % ny, index / (nx * ny));
                    let p = grid.origin() + grid.cell() * glam::Vec3::new(i as f32, j as f32, k as f32);
                    let distance = p.distance(whole.project_local_point(p, false).point);
                    let inside = parts.iter().any(|part| part.project_local_point(p, false).is_inside);
                    if inside { -distance } else { distance.min(band) }
                })
                .collect())
        };
        let mut queried = Vec::new();
        let (parry_ms, _) = measure(&runs, || {
            let started = Instant::now();
            queried = parry_values()?;
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        let parry = queried;
        let worst = grid
            .values()
            .iter()
            .zip(&parry)
            .filter(|(_, p)| p.abs() < band - 1e-4)
            .map(|(ours, p)| (ours - p).abs())
            .fold(0.0_f32, f32::max);
        let shape = format!(
            "{name}, {} nodes, 2 mm cells, 1 cm band; grids {:.1} µm apart in it",
            grid.values().len(),
            1e6 * worst
        );
        rows.push(BenchRow::setup("sdf_grid", shape.clone(), format!("ours, {threads}"), ours_ms));
        rows.push(BenchRow::setup("sdf_grid", shape, format!("parry3d queries, {threads}"), parry_ms));
    }
    Ok(rows)
}

/// Views per run of the raster rows.
pub const RASTER_VIEWS: u32 = 16;

/// A 640 × 480 render of a 20 480-triangle sphere and a box in each of [`RASTER_VIEWS`] views
/// (the scale-and-pose candidates of reconstruction), per backend.
fn raster_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::geom::TriMesh;
    use crate::kernels::raster::{self, Camera, Instance, MeshSet};
    let camera = Camera { fx: 600.0, fy: 600.0, cx: 320.0, cy: 240.0, width: 640, height: 480, near: 0.01 };
    let mut meshes = MeshSet::new();
    let sphere = meshes.add(&TriMesh::sphere(0.06, 160))?;
    let cube = meshes.add(&TriMesh::cuboid(glam::Vec3::new(0.3, 0.02, 0.3)))?;
    let instances: Vec<Instance> = (0..RASTER_VIEWS)
        .flat_map(|view| {
            let shift = glam::Vec3::new(0.01 * view as f32, 0.0, 0.5);
            [
                Instance { view, mesh: sphere, id: 1, cam_T_mesh: glam::Affine3A::from_translation(shift) },
                Instance {
                    view,
                    mesh: cube,
                    id: 2,
                    cam_T_mesh: glam::Affine3A::from_translation(shift + glam::Vec3::new(0.0, 0.08, 0.05)),
                },
            ]
        })
        .collect();
    let triangles: usize = 160 * 80 * 2 + 12;
    let out_bytes = (RASTER_VIEWS * camera.width * camera.height * 8) as u64;
    let mut rows = Vec::new();
    for backend in backends {
        let floor = copy_floor(config, backend, out_bytes)?;
        let (ms, runs) = measure(config, || {
            let started = Instant::now();
            let _ = raster::rasterize(backend, &camera, RASTER_VIEWS, &meshes, &instances)?;
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        rows.push(BenchRow {
            kernel: "rasterize".into(),
            shape: format!("{RASTER_VIEWS}x640x480 {}k tris", triangles / 1000),
            backend: backend.kind().into(),
            adapter: backend.adapter_name(),
            software: backend.gpu().is_some_and(|ctx| ctx.is_software()),
            median_ms: ms,
            runs,
            timing: "wall".into(),
            gbps: out_bytes as f64 / (ms * 1e-3) / 1e9,
            floor_ratio: Some(ms / floor.0),
            baseline_ratio: None,
            items_per_s: Some(f64::from(RASTER_VIEWS) / (ms * 1e-3)),
            unit: Some("frames".into()),
            vs_matrix: None,
            host_waits_per_item: None,
            bytes_per_item: None,
        });
    }
    Ok(rows)
}

/// Position retargeting of smooth synthetic human motion onto the bundled LEAP hand (CPU: the
/// per-frame solve is a small dense problem): one sequence frame after frame, and eight
/// sequences in parallel; then the vector and DexPilot objectives on a fast, varied sequence.
fn retarget_rows(config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::retarget::{RetargetOptions, Retargeter, eval::synthetic_motion};
    use crate::robot::{Hand, LoadOptions};
    let hand = Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() })?;
    let options = RetargetOptions { scaling_factor: Retargeter::suggested_scaling(&hand)?, ..Default::default() };
    let solver = Retargeter::for_hand(&hand, options)?;
    let rest = hand.model.configuration(&Default::default())?;
    let frames = 300;
    let sequences: Vec<Vec<Option<[glam::DVec3; 21]>>> = (0..8)
        .map(|seed| synthetic_motion(frames, 1.0, seed).map(|m| m.into_iter().map(Some).collect()))
        .collect::<Result<_>>()?;
    let mut rows = Vec::new();
    for (shape, batch) in [("leap 1x300 frames", &sequences[..1]), ("leap 8x300 frames", &sequences[..])] {
        let (ms, runs) = measure(config, || {
            let started = Instant::now();
            let _ = solver.solve_batch(batch, &rest)?;
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        let solved = (batch.len() * frames) as f64;
        let threads = format!("{} threads", rayon::current_num_threads());
        rows.push(BenchRow::throughput(
            "retarget_position",
            shape.into(),
            &Backend::Cpu,
            threads,
            (ms, runs),
            "wall",
            solved,
            "frames",
        ));
    }
    // The vector and DexPilot objectives on the same hand, one fast, varied sequence (fists,
    // thumb oppositions): the motion where the sequence's cold re-solves run.
    let varied: Vec<Vec<Option<[glam::DVec3; 21]>>> =
        vec![crate::retarget::eval::varied_motion(frames, 1.0, 1)?.into_iter().map(Some).collect()];
    for (mode, objective) in crate::retarget::eval::objectives(&hand, &solver.options)? {
        let (ms, runs) = measure(config, || {
            let started = Instant::now();
            let _ = objective.solve_batch(&varied, &rest)?;
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        rows.push(BenchRow::throughput(
            &format!("retarget_{mode}"),
            "leap 1x300 varied frames".into(),
            &Backend::Cpu,
            "1 thread".into(),
            (ms, runs),
            "wall",
            frames as f64,
            "frames",
        ));
    }
    Ok(rows)
}

/// Contact maps (ContactOpt's capsule model) of 16 grasp-like pairs of 800 hand and 2048 object
/// points, brute force, on every backend.
fn contact_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::kernels::contact::{ContactModel, ContactSet, contact_maps};
    let (pairs, hand, object) = (16, 800, 2048);
    let source = synthetic_pairs(pairs, hand, object, 43)?;
    let mut set = ContactSet::new();
    for pair in 0..pairs {
        let span = source.span(pair);
        let points = source.points();
        let to_vec = |range: std::ops::Range<usize>| -> Vec<glam::Vec3> {
            points[range].iter().map(|p| glam::Vec3::new(p[0], p[1], p[2])).collect()
        };
        let object_points = to_vec(span.object());
        // The synthetic object points lie on a sphere about the origin: normals are radial.
        let normals: Vec<glam::Vec3> = object_points.iter().map(|p| p.normalize()).collect();
        set.push(&to_vec(span.robot()), &object_points, &normals)?;
    }
    let mut rows = Vec::new();
    for backend in backends {
        let (ms, runs) = measure(config, || {
            let started = Instant::now();
            let _ = contact_maps(backend, &set, &ContactModel::CONTACTOPT)?;
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        let distances = (2 * pairs * hand * object) as f64;
        let shape = format!("{pairs}x{hand}x{object}");
        rows.push(BenchRow::throughput(
            "contact_maps",
            shape,
            backend,
            backend.adapter_name(),
            (ms, runs),
            "wall",
            distances,
            "distances",
        ));
    }
    Ok(rows)
}

/// ContactOpt on the CPU: the human hand model (800 surface points) against a 2048-sample ball of
/// 3.3 cm radius, hand pushed 5 mm in, on the full schedule (250 iterations × 8 restarts) for a
/// batch of grasps, `items_per_s` in grasps.
///
/// On each hardware GPU in `backends` a larger batch (64 grasps: the lockstep path's throughput
/// grows with the batch) runs through [`crate::contactopt::optimize_batch`], one contact-kernel
/// dispatch per iteration; a software adapter runs one grasp for [`SOFTWARE_ITERATIONS`]
/// iterations, for the host waits and bytes.
fn contactopt_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    with_contactopt_problem(|problem, q0, setup_ms| contactopt_rows_on(backends, config, problem, q0, setup_ms))
}

/// The `contactopt` bench problem: the default right human hand model (800 surface points) with
/// its wrist 5 mm into a 2048-sample ball of 3.3 cm radius and the index and middle fingers flexed
/// 0.8 rad, targets from the built-in estimate (1 cm reach). Calls `f` with the problem, its
/// starting configuration and the milliseconds the hand and object fields took to build.
pub fn with_contactopt_problem<R>(
    f: impl FnOnce(&crate::contactopt::ContactProblem, &[f64], f64) -> Result<R>,
) -> Result<R> {
    use crate::contactopt::{ContactProblem, HandGeometry, ObjectGeometry, estimate_targets};
    use crate::human::{HandShape, HumanHand, Side};
    let hand = HumanHand::new(&HandShape::default(), Side::Right)?;
    let ball = crate::geom::TriMesh::sphere(0.033, 48);
    // Setup, once per hand and per object (shared by every grasp of a batch).
    let setup_started = Instant::now();
    let hand_geometry = HandGeometry::new(&hand.model, hand.surface(800)?.as_ref().clone())?;
    let object = ObjectGeometry::from_mesh(&ball, 2048, 4, "bench ball")?;
    let setup_ms = setup_started.elapsed().as_secs_f64() * 1e3;
    let world_T_object = glam::DAffine3::from_translation(glam::DVec3::new(0.06, 0.0, -0.045));
    let values = std::collections::BTreeMap::from([
        ("wrist_tz".to_string(), 0.005),
        ("index_mcp".to_string(), 0.8),
        ("middle_mcp".to_string(), 0.8),
    ]);
    let q0 = hand.model.configuration(&values)?;
    let (object_targets, hand_targets) = estimate_targets(&hand_geometry, &object, &world_T_object, &q0, 0.01)?;
    let problem = ContactProblem {
        hand: &hand_geometry,
        object: &object,
        world_T_object,
        object_targets: &object_targets,
        hand_targets: &hand_targets,
    };
    f(&problem, &q0, setup_ms)
}

fn contactopt_rows_on(
    backends: &[Backend],
    config: &BenchConfig,
    problem: &crate::contactopt::ContactProblem,
    q0: &[f64],
    setup_ms: f64,
) -> Result<Vec<BenchRow>> {
    use crate::contactopt::ContactOptOptions;
    let problem = *problem;
    let tx = problem.hand.model.actuated_names().iter().position(|n| *n == "wrist_tx").unwrap_or(0);
    let full = ContactOptOptions::default();
    // `grasps` copies of the problem, the wrist shifted by `spacing` metres from one to the next,
    // refined on `backend` (on the full schedule but on a software adapter).
    let time_batch = |backend: &Backend, grasps: usize, spacing: f64, options: &ContactOptOptions| {
        let starts: Vec<Vec<f64>> = (0..grasps)
            .map(|g| {
                let mut q = q0.to_vec();
                q[tx] += spacing * (g as f64 - 0.5 * grasps as f64);
                q
            })
            .collect();
        let problems = vec![problem; grasps];
        let config = BenchConfig { warmup: 0, min_runs: 1, max_runs: 3, ..config.clone() };
        measure_with_transfers(backend, &config, grasps, || {
            let started = Instant::now();
            for result in crate::contactopt::optimize_batch(backend, &problems, &starts, options, 1)? {
                result?;
            }
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })
    };
    // On the CPU, a few grasps per thread, one rayon task per grasp as a grasp-dataset run does it.
    let grasps = 2 * rayon::current_num_threads().max(1);
    let threads = format!("{} threads", rayon::current_num_threads());
    let row = |backend: &Backend,
               adapter: String,
               grasps: usize,
               options: &ContactOptOptions,
               (measured, transfers)| {
        BenchRow::throughput(
            "contactopt",
            format!("{grasps} grasps 800x2048 {}itx{}", options.iterations, options.restarts),
            backend,
            adapter,
            measured,
            if options.iterations == full.iterations { "wall (full schedule)" } else { "wall (shortened schedule)" },
            grasps as f64,
            "grasps",
        )
        .with_transfers(transfers)
    };
    let mut rows = vec![
        row(&Backend::Cpu, threads.clone(), grasps, &full, time_batch(&Backend::Cpu, grasps, 0.004, &full)?),
        BenchRow::setup("contactopt_setup", "hand 800 + object 2048 fields".into(), threads, setup_ms),
    ];
    for backend in backends.iter().filter(|b| b.gpu().is_some()) {
        // A software adapter runs one grasp for a few iterations (the full schedule takes it
        // minutes): its time means nothing, but its host waits and bytes per grasp are the
        // design's for that schedule (a lockstep batch shares its waits).
        let (grasps, options) = if backend.gpu().is_some_and(|ctx| ctx.is_software()) {
            (1, ContactOptOptions { iterations: SOFTWARE_ITERATIONS, ..full.clone() })
        } else {
            (64, full.clone())
        };
        rows.push(row(
            backend,
            backend.adapter_name(),
            grasps,
            &options,
            time_batch(backend, grasps, 0.0005, &options)?,
        ));
    }
    Ok(rows)
}

/// Trials the simulator row runs on a software adapter, for their host waits and bytes (its
/// timings mean nothing).
const SOFTWARE_BATCH: usize = 4;

/// ContactOpt iterations (of one grasp) on a software adapter, for the host waits and bytes.
const SOFTWARE_ITERATIONS: usize = 10;

/// The `videomanip` disturbance protocol with LEAP on the YCB mustard bottle (its convex parts;
/// the bundled mustard bottle where `../shared/assets` is absent): trials per second over a batch
/// of generated grasps, one rayon task per trial, plus the one-off setup (distance grid, points).
///
/// On each hardware GPU in `backends` the same batch runs again through the lockstep GPU path
/// (one `sdf_sample` dispatch per substep for all trials); a software adapter runs
/// [`SOFTWARE_BATCH`] trials once, for the host waits and bytes per trial.
fn sim_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::sim::{Protocol, SimHand, generate, objects::load_object, simulate_batch};
    let hand =
        crate::robot::Hand::bundled("leap", &crate::robot::LoadOptions { floating_wrist: true, ..Default::default() })?;
    let ycb = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/objects/ycb/YcbMustardBottle");
    let spec = if ycb.is_dir() { ycb.display().to_string() } else { "mustard_bottle".to_string() };
    let setup_started = Instant::now();
    let object = load_object(&spec)?;
    let sim_hand = SimHand::new(&hand.model, &hand.closing, crate::sim::CONTACT_POINTS)?;
    let setup_ms = setup_started.elapsed().as_secs_f64() * 1e3;
    let closed = hand.model.configuration(&hand.closing)?;
    let trials_n = if config.smoke { 32 } else { 96 };
    let set = generate::grasp_set(&sim_hand, "leap", &closed, &[("mustard".into(), &object)], trials_n, 7)?;
    let trials = set.trials(&hand.model, std::path::Path::new("bench"))?;
    let protocol = Protocol::videomanip();
    let (ms, runs) = measure(&BenchConfig { warmup: 1, min_runs: 3, max_runs: 10, ..config.clone() }, || {
        let started = Instant::now();
        for result in simulate_batch(&Backend::Cpu, &sim_hand, &object, &trials, &protocol, false)? {
            result?;
        }
        Ok(started.elapsed().as_secs_f64() * 1e3)
    })?;
    let object_name = if ycb.is_dir() { "YCB mustard (vhacd)" } else { "bundled mustard" };
    let threads = format!("{} threads", rayon::current_num_threads());
    let shape = format!(
        "leap {} pts, {object_name}, {} trials x {} steps",
        crate::sim::CONTACT_POINTS,
        trials.len(),
        protocol.total_steps()
    );
    let mut rows = vec![
        BenchRow::throughput(
            "sim_videomanip",
            shape.clone(),
            &Backend::Cpu,
            threads.clone(),
            (ms, runs),
            "wall",
            trials.len() as f64,
            "trials",
        ),
        BenchRow::setup("sim_setup", format!("{object_name} distance grid + leap points"), threads, setup_ms),
    ];
    for backend in backends.iter().filter(|b| b.gpu().is_some()) {
        // A software adapter runs the first few trials once: its time means nothing, but its host
        // waits and bytes per trial are the design's (for a batch of that size).
        let software = backend.gpu().is_some_and(|ctx| ctx.is_software());
        let (trials, shape) = if software {
            let few = &trials[..SOFTWARE_BATCH.min(trials.len())];
            (few, shape.replacen(&format!("{} trials", trials.len()), &format!("{} trials", few.len()), 1))
        } else {
            (&trials[..], shape.clone())
        };
        let config = if software {
            BenchConfig { warmup: 0, min_runs: 1, max_runs: 1, ..config.clone() }
        } else {
            BenchConfig { warmup: 1, min_runs: 3, max_runs: 10, ..config.clone() }
        };
        let (measured, transfers) = measure_with_transfers(backend, &config, trials.len(), || {
            let started = Instant::now();
            for result in simulate_batch(backend, &sim_hand, &object, trials, &protocol, false)? {
                result?;
            }
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        rows.push(
            BenchRow::throughput(
                "sim_videomanip",
                shape,
                backend,
                backend.adapter_name(),
                measured,
                "wall",
                trials.len() as f64,
                "trials",
            )
            .with_transfers(transfers),
        );
    }
    Ok(rows)
}

/// The grasp chain on one synthesised video (`bottle_lift`, LEAP): reconstruct → retarget →
/// robot ContactOpt → the grasp at t2 placed and settled, `raw` and `placed` variants beside it
/// (what `eval grasps` runs per video); the synthesis is done once, outside the timing. On the
/// CPU (reconstruction's rasterizer on the CPU twin).
fn chain_rows(config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::robot::{Hand, LoadOptions};
    use crate::sim::chain::{ChainOptions, chain_from_capture};
    let hand = Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() })?;
    let sim_hand = crate::sim::SimHand::new(&hand.model, &hand.closing, crate::sim::CONTACT_POINTS)?;
    let work = std::env::temp_dir().join(format!("vm-engine-bench-chain-{}", std::process::id()));
    let scene = crate::synth::Scene::find("bottle_lift")?;
    // A smoke run takes the short version of the video (fewer frames, a smaller image).
    let scene = if config.smoke { scene.shortened(96) } else { scene };
    let capture = work.join("capture");
    let _ = crate::synth::synthesize(&Backend::Cpu, &scene, &capture, None)?;
    let options = ChainOptions {
        seeds: 1,
        protocol: crate::sim::Protocol::videomanip(),
        contactopt: Default::default(),
        work: work.clone(),
        recon: Default::default(),
    };
    // A video takes seconds: a few runs, whatever the configuration asks for short kernels.
    let chain_config = BenchConfig { warmup: 0, min_runs: config.min_runs.min(3), max_runs: 3, ..config.clone() };
    let measured = measure(&chain_config, || {
        let started = Instant::now();
        let entries =
            chain_from_capture(&Backend::Cpu, &hand, &sim_hand, &capture, &work, &work.join("grasps.json"), &options);
        if let Some((variant, Err(e))) = entries.iter().find(|(_, e)| e.is_err()) {
            return Err(crate::error::Error::InvalidValue {
                what: format!("bench chain variant {variant}"),
                problem: e.clone(),
            });
        }
        Ok(started.elapsed().as_secs_f64() * 1e3)
    });
    let _ = std::fs::remove_dir_all(&work);
    let threads = format!("{} threads", rayon::current_num_threads());
    Ok(vec![BenchRow::throughput(
        "grasp_chain",
        format!("bottle_lift {} frames, leap", scene.frames()),
        &Backend::Cpu,
        threads,
        measured?,
        "wall (synth excluded)",
        1.0,
        "videos",
    )])
}

/// Bytes of every file under `dir` (0 for what cannot be read).
fn folder_bytes(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|entry| {
            let path = entry.path();
            if path.is_dir() { folder_bytes(&path) } else { entry.metadata().map_or(0, |m| m.len()) }
        })
        .sum()
}

/// DemoGen end to end: 1000 demos of 1024-point clouds (384 object, 128 target, 512 hand) from
/// the 200-frame example source (two objects), random placements, written to a zarr folder in
/// the temporary directory — the target is ≤ 5 s on the 2-core CPU. Then the cloud
/// kernel alone (one batch of 16 demos) on every backend.
fn demogen_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::demogen::{self, ActionForm, PlacementRange, Planner, Sampling, Table};
    let source = demogen::example_source(200, [384, 128, 512], true)?;
    let range = PlacementRange::square(0.1, 0.5);
    let demos = if config.smoke { 20 } else { 1000 };
    let placements =
        demogen::placements(&source, &range, &range, demos, Sampling::Random { seed: 7 }, &Table::default())?;
    let output = std::env::temp_dir().join(format!("vm-engine-bench-demogen-{}.zarr", std::process::id()));
    let planner = Planner::Stepped { vertical_step: 0.015 };
    let threads = format!("{} threads", rayon::current_num_threads());
    let mut rows = Vec::new();
    if config.wants("demogen_zarr") {
        // The default (zstd 1), then DP3's own level (3).
        for &zstd_level in config.sizes(&[1, crate::demogen::zarr::DP3_ZSTD_LEVEL]) {
            let options = demogen::GenerateOptions {
                planner,
                actions: ActionForm::Delta { fingers: true },
                zstd_level,
                task: None,
                setup: None,
            };
            let demo_config =
                BenchConfig { warmup: 0, min_runs: config.min_runs.min(2), max_runs: 2, ..config.clone() };
            let mut bytes = 0;
            let measured = measure(&demo_config, || {
                let started = Instant::now();
                let _ = demogen::generate(&Backend::Cpu, &source, &placements, &options, &output, |_, _| {})?;
                let ms = started.elapsed().as_secs_f64() * 1e3;
                // Removing a dataset takes a while too: not part of writing the next.
                bytes = folder_bytes(&output);
                let _ = std::fs::remove_dir_all(&output);
                Ok(ms)
            });
            let mut row = BenchRow::throughput(
                "demogen_zarr",
                format!("{demos} demos x 200 frames x 1024 points, zstd {zstd_level} ({:.0} MB)", bytes as f64 / 1e6),
                &Backend::Cpu,
                threads.clone(),
                measured?,
                "wall (synthesis, clouds, Blosc zstd, files)",
                demos as f64,
                "demos",
            );
            row.gbps = (demos as u64 * 200 * 1024 * 12) as f64 / (row.median_ms * 1e-3) / 1e9;
            rows.push(row);
        }
    }
    if config.wants("posed_points") {
        let points = source.body_points()?;
        let poses: Vec<[[f32; 4]; 3]> = placements[..16]
            .iter()
            .flat_map(|p| demogen::synthesize(&source, p, planner).body_poses(&source))
            .collect();
        let out_bytes = (16 * 200 * points.len() * 12) as u64;
        for backend in backends {
            let measured = measure(config, || {
                let started = Instant::now();
                let placed = crate::kernels::posed_points::place(backend, &points, &poses)?;
                std::hint::black_box(&placed);
                Ok(started.elapsed().as_secs_f64() * 1e3)
            })?;
            let (floor_ms, _, _) = copy_floor(config, backend, out_bytes)?;
            let mut row = BenchRow::throughput(
                "posed_points.api",
                format!("16 demos x 200 frames x {} points", points.len()),
                backend,
                backend.adapter_name(),
                measured,
                "wall (uploads and read-back included)",
                (16 * 200 * points.len()) as f64,
                "points",
            );
            row.gbps = out_bytes as f64 / (row.median_ms * 1e-3) / 1e9;
            row.floor_ratio = Some(row.median_ms / floor_ms);
            rows.push(row);
        }
    }
    Ok(rows)
}

/// DRO's grasp prediction (network, multilateration, fits) with an untrained model (the weights
/// do not change the work) of each size on the Inspire hand and the bundled mustard bottle:
/// grasps per second, `batch` grasps per network call; burn on the engine's GPU where there is a
/// hardware one, else on the CPU. Then the multilateration kernel alone on every backend.
#[cfg(feature = "learn")]
fn dro_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::dro::model::{DroModel, burn_device, objects_for_prediction, predict};
    use crate::dro::net::DroConfig;
    let mut rows = Vec::new();
    let objects = objects_for_prediction(&["mustard_bottle".to_string()], 0)?;
    // Prediction takes a second or more: a few runs.
    let slow = BenchConfig { warmup: 1, min_runs: config.min_runs.min(3), max_runs: 3, ..config.clone() };
    let backend = backends.last().unwrap_or(&Backend::Cpu);
    let (device, reason) = burn_device(backend);
    let threads = format!("{} threads; {reason}", rayon::current_num_threads());
    if config.wants("dro_predict") {
        for (name, dro) in config.sizes(&[("small", DroConfig::small()), ("full", DroConfig::full())]).iter().cloned() {
            let batch = 8;
            let shape = format!("{name} {0}+{0} points, inspire, batch {batch}", dro.points);
            let model = DroModel::untrained(dro, "inspire", &device, 1)?;
            let measured = measure(&slow, || {
                let started = Instant::now();
                let _ = predict(&model, backend, &objects, batch, batch, 2)?;
                Ok(started.elapsed().as_secs_f64() * 1e3)
            })?;
            rows.push(BenchRow::throughput(
                "dro_predict",
                shape,
                backend,
                threads.clone(),
                measured,
                "wall",
                batch as f64,
                "grasps",
            ));
        }
    }
    if config.wants("multilateration") {
        use crate::kernels::multilateration::{AnchorSet, RangeRows, multilaterate};
        let pairs = synthetic_pairs(8, 512, 512, 5)?;
        let object: Vec<glam::Vec3> = (0..512).map(|j| glam::Vec3::from_slice(&pairs.points()[512 + j][..3])).collect();
        let set = AnchorSet::new(&object, "bench object")?;
        let matrices = crate::kernels::distances::distance_matrix(&Backend::Cpu, &pairs)?;
        let problems: Vec<RangeRows> =
            (0..matrices.len()).map(|p| RangeRows { anchors: 0, ranges: matrices.matrix(p) }).collect();
        for backend in backends {
            let measured = measure(config, || {
                let started = Instant::now();
                let _ = multilaterate(backend, std::slice::from_ref(&set), &problems)?;
                Ok(started.elapsed().as_secs_f64() * 1e3)
            })?;
            let adapter = backend.adapter_name();
            rows.push(BenchRow::throughput(
                "multilateration",
                "8x512 points x 512 anchors".into(),
                backend,
                adapter,
                measured,
                "wall (upload and read-back included)",
                8.0 * 512.0,
                "points",
            ));
        }
    }
    Ok(rows)
}

/// DP3 (the small network, 1024 points, 22-D actions, 25-D state, horizon 8, 2 observations):
/// one action chunk (10 DDIM steps) for batch 1 and 256, and one training step of batch 128.
#[cfg(feature = "learn")]
fn policy_rows(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    use crate::policy::diffusion::Ddim;
    use crate::policy::net::{Dp3Net, UnetConfig};
    use burn::tensor::{Distribution, Tensor};
    let mut rows = Vec::new();
    let backend = backends.last().unwrap_or(&Backend::Cpu);
    let (device, reason) = crate::dro::model::burn_device(backend);
    let threads = format!("{} threads; {reason}", rayon::current_num_threads());
    let slow = BenchConfig { warmup: 1, min_runs: config.min_runs.min(5), max_runs: 5, ..config.clone() };
    let net_config = UnetConfig::small(22, 25);
    let net = Dp3Net::new(&net_config, &device)?;
    let ddim = Ddim::dp3();
    // burn's chunk time per batch, for the engine rows' ratio.
    let mut burn_ms = std::collections::HashMap::new();
    if config.wants("dp3_predict") {
        for &batch in config.sizes(&[1usize, 256]) {
            let clouds = Tensor::<4>::random([batch, 2, 1024, 3], Distribution::Uniform(-1.0, 1.0), &device);
            let states = Tensor::<3>::random([batch, 2, 25], Distribution::Uniform(-1.0, 1.0), &device);
            let mut rng = crate::rng::Rng::new(1);
            let measured = measure(&slow, || {
                let started = Instant::now();
                let _ = crate::policy::train::predict(&net, &ddim, clouds.clone(), states.clone(), 8, 22, &mut rng)?;
                Ok(started.elapsed().as_secs_f64() * 1e3)
            })?;
            burn_ms.insert(batch, measured.0);
            rows.push(BenchRow::throughput(
                "dp3_predict",
                format!("burn, small {:?}, 1024 points, 10 DDIM steps, batch {batch}", net_config.down_dims),
                backend,
                threads.clone(),
                measured,
                "wall",
                batch as f64,
                "action chunks",
            ));
        }
    }
    if config.wants("dp3_chunk") {
        // The same network on the engine's kernels, every backend.
        let weights = net.weights()?;
        let schedule = ddim.schedule();
        for engine_backend in backends {
            let predictor = crate::kernels::dp3::Dp3Predictor::new(engine_backend, &weights)?;
            let adapter = match engine_backend {
                Backend::Cpu => format!("{} threads", rayon::current_num_threads()),
                Backend::Gpu(ctx) => ctx.info.name.clone(),
            };
            for &batch in config.sizes(&[1usize, 256]) {
                if batch > 1 && engine_backend.gpu().is_some_and(|ctx| ctx.is_software()) {
                    continue; // minutes on a software adapter, and its timings mean nothing
                }
                let mut rng = crate::rng::Rng::new(3);
                let clouds: Vec<f32> = (0..batch * 2 * 1024 * 3).map(|_| rng.uniform(-1.0, 1.0)).collect();
                let states: Vec<f32> = (0..batch * 2 * 25).map(|_| rng.uniform(-1.0, 1.0)).collect();
                let noise: Vec<f32> = (0..batch * 8 * 22).map(|_| rng.normal() as f32).collect();
                let inputs = crate::kernels::dp3::ChunkInputs {
                    batch,
                    points: 1024,
                    horizon: 8,
                    clouds: &clouds,
                    states: &states,
                    noise: &noise,
                };
                let runs = if batch == 1 { config.clone() } else { slow.clone() };
                let measured = measure(&runs, || {
                    let started = Instant::now();
                    let _ = predictor.predict(&schedule, &inputs)?;
                    Ok(started.elapsed().as_secs_f64() * 1e3)
                })?;
                let mut row = BenchRow::throughput(
                    "dp3_chunk",
                    format!("engine, small {:?}, 1024 points, 10 DDIM steps, batch {batch}", net_config.down_dims),
                    engine_backend,
                    adapter.clone(),
                    measured,
                    "wall",
                    batch as f64,
                    "action chunks",
                );
                row.baseline_ratio = burn_ms.get(&batch).map(|b| b / measured.0);
                rows.push(row);
            }
        }
    }
    if config.wants("dp3_train_step") {
        // A dataset of 20 demos × 50 frames of random clouds and smooth actions.
        let (episodes, frames) = (20usize, 50usize);
        let total = episodes * frames;
        let mut rng = crate::rng::Rng::new(2);
        let dataset = crate::demogen::zarr::Dp3Dataset {
            point_cloud: (0..total * 1024 * 3).map(|_| rng.next_f64() as f32).collect(),
            points: 1024,
            channels: 3,
            state: (0..total * 25).map(|i| ((i % 97) as f32 * 0.1).sin()).collect(),
            state_width: 25,
            action: (0..total * 22).map(|i| ((i % 89) as f32 * 0.1).cos()).collect(),
            action_width: 22,
            episode_ends: (1..=episodes).map(|e| (e * frames) as i64).collect(),
        };
        let data = crate::policy::train::PolicyData::new(&dataset, &Default::default())?;
        let batch = if config.smoke { 8 } else { 128 };
        let options = crate::policy::train::TrainOptions { batch, ..Default::default() };
        let mut trainer = crate::policy::train::PolicyTrainer::new(net_config.clone(), &device, options)?;
        let measured = measure(&slow, || {
            let started = Instant::now();
            trainer.step(&data)?;
            Ok(started.elapsed().as_secs_f64() * 1e3)
        })?;
        rows.push(BenchRow::throughput(
            "dp3_train_step",
            format!("small {:?}, 1024 points, batch {batch}", net_config.down_dims),
            backend,
            threads,
            measured,
            "wall",
            batch as f64,
            "windows",
        ));
    }
    Ok(rows)
}

/// Every kernel on every backend in `backends`, in one run.
pub fn run(backends: &[Backend], config: &BenchConfig) -> Result<Vec<BenchRow>> {
    // The stage groups in table order: a name for the progress bar, the kernels whose filter
    // selects the group, and what measures it.
    type Rows = fn(&[Backend], &BenchConfig) -> Result<Vec<BenchRow>>;
    let mut groups: Vec<(&str, &[&str], Rows)> = vec![
        ("contactopt", &["contactopt"], contactopt_rows),
        ("sim", &["sim_videomanip", "sim_setup"], sim_rows),
        ("sdf_grid", &["sdf_grid"], |_, config| sdf_rows(config)),
        ("contact_maps", &["contact_maps"], contact_rows),
        ("retarget", &["retarget_position", "retarget_vector", "retarget_dexpilot"], |_, config| retarget_rows(config)),
        ("grasp_chain", &["grasp_chain"], |_, config| chain_rows(config)),
    ];
    #[cfg(feature = "learn")]
    groups.push(("dro", &["dro_predict", "multilateration"], dro_rows));
    groups.push(("demogen", &["demogen_zarr", "posed_points"], demogen_rows));
    #[cfg(feature = "learn")]
    groups.push(("dp3", &["dp3_predict", "dp3_chunk", "dp3_train_step"], policy_rows));
    groups.push(("rasterize", &["rasterize"], raster_rows));
    groups.push(("hand_points", &["hand_points"], hand_point_rows));
    groups.retain(|(_, kernels, _)| kernels.iter().any(|k| config.wants(k)));
    let distances_wanted = ["distance_matrix", "nearest_neighbors", "memcopy"].iter().any(|k| config.wants(k));
    let progress =
        crate::progress::Progress::new("bench", (groups.len() + usize::from(distances_wanted)) as u64, "groups");
    let mut rows = Vec::new();
    for (name, _, measure_rows) in groups {
        progress.set_message(name);
        rows.extend(measure_rows(backends, config)?);
        progress.inc(1);
    }
    progress.set_message("distances");
    for shape in DISTANCE_SHAPES {
        let want_matrix = config.wants("distance_matrix");
        let want_nearest = config.wants("nearest_neighbors");
        let want_copy = config.wants("memcopy");
        if !(want_matrix || want_nearest || want_copy) {
            continue;
        }
        let pairs = synthetic_pairs(shape.0, shape.1, shape.2, 42)?;
        let matrix_plan = distances::plan_matrix(&pairs, dist_cpu::CHUNK_BYTES)?;
        let nearest_plan = distances::plan_nearest(&pairs, dist_cpu::CHUNK_BYTES)?;
        let input_bytes = (pairs.points().len() * 16) as u64;
        let matrix_bytes = (pairs.matrix_len() * 4) as u64;
        let nearest_bytes = (pairs.points().len() * 8) as u64;

        // Plain-loop baselines, CPU only and once per shape.
        let cpu_baseline = |config: &BenchConfig, which: &str| -> Result<f64> {
            let quick = BenchConfig { warmup: 1, min_runs: 3, target_seconds: 0.2, ..config.clone() };
            let mut scratch = Vec::with_capacity(pairs.matrix_len());
            let (ms, _) = measure(&quick, || {
                Ok(wall_ms(|| {
                    if which == "matrix" {
                        reference::distance_matrix_into(&pairs, &mut scratch);
                    } else {
                        scratch.clear();
                        scratch.extend(reference::nearest_neighbors(&pairs).iter().map(|n| n.distance));
                    }
                }))
            })?;
            Ok(ms)
        };

        for backend in backends {
            let adapter = backend.adapter_name();
            let software = backend.gpu().is_some_and(|ctx| ctx.is_software());
            let row =
                |kernel: &str, m: &Measured, bytes: u64, floor_ms: Option<f64>, items: f64, unit: &str| BenchRow {
                    kernel: kernel.into(),
                    shape: shape_name(shape),
                    backend: backend.kind().into(),
                    adapter: adapter.clone(),
                    software,
                    median_ms: m.ms,
                    runs: m.runs,
                    timing: m.timing.clone(),
                    gbps: bytes as f64 / (m.ms * 1e-3) / 1e9,
                    floor_ratio: floor_ms.map(|f| m.ms / f),
                    baseline_ratio: None,
                    items_per_s: Some(items / (m.ms * 1e-3)),
                    unit: Some(unit.into()),
                    vs_matrix: None,
                    host_waits_per_item: None,
                    bytes_per_item: None,
                };

            let matrix_floor = copy_floor(config, backend, matrix_bytes)?;
            if want_copy {
                let m = Measured { ms: matrix_floor.0, runs: matrix_floor.1, timing: matrix_floor.2.clone() };
                let mut copy_row =
                    row("memcopy", &m, 2 * matrix_bytes, Some(matrix_floor.0), matrix_bytes as f64, "bytes");
                copy_row.shape = format!("{} MiB", matrix_bytes >> 20);
                rows.push(copy_row);
            }

            let mut matrix_ms = None;
            if want_matrix {
                let m = match backend {
                    Backend::Cpu => {
                        let mut out = vec![0f32; pairs.matrix_len()];
                        let (ms, runs) = measure(config, || {
                            Ok(wall_ms(|| dist_cpu::distance_matrix(&pairs, &matrix_plan, &mut out)))
                        })?;
                        Measured { ms, runs, timing: "wall".into() }
                    }
                    Backend::Gpu(ctx) => {
                        let plan = distances::plan_matrix(&pairs, ctx.max_binding_bytes())?;
                        let chunks = plan
                            .iter()
                            .map(|c| dist_gpu::PreparedChunk::matrix(ctx, &pairs, c))
                            .collect::<Result<Vec<_>>>()?;
                        measure_gpu_chunks(config, ctx, "distance_matrix", &chunks)?
                    }
                };
                let mut r = row(
                    "distance_matrix",
                    &m,
                    matrix_bytes + input_bytes,
                    Some(matrix_floor.0),
                    pairs.matrix_len() as f64,
                    "distances",
                );
                if matches!(backend, Backend::Cpu) {
                    r.baseline_ratio = Some(cpu_baseline(config, "matrix")? / m.ms);
                }
                matrix_ms = Some(m.ms);
                rows.push(r);
            }

            if want_nearest {
                let nearest_floor = copy_floor(config, backend, nearest_bytes)?;
                let m = match backend {
                    Backend::Cpu => {
                        let mut out = vec![distances::Nearest::default(); pairs.points().len()];
                        let (ms, runs) =
                            measure(config, || Ok(wall_ms(|| dist_cpu::nearest_neighbors(&nearest_plan, &mut out))))?;
                        Measured { ms, runs, timing: "wall".into() }
                    }
                    Backend::Gpu(ctx) => {
                        let plan = distances::plan_nearest(&pairs, ctx.max_binding_bytes())?;
                        let chunks = plan
                            .chunks
                            .iter()
                            .map(|c| dist_gpu::PreparedChunk::nearest(ctx, &plan, c))
                            .collect::<Result<Vec<_>>>()?;
                        measure_gpu_chunks(config, ctx, "nearest_neighbors", &chunks)?
                    }
                };
                let mut r = row(
                    "nearest_neighbors",
                    &m,
                    nearest_bytes + input_bytes,
                    Some(nearest_floor.0),
                    pairs.points().len() as f64,
                    "points",
                );
                if matches!(backend, Backend::Cpu) {
                    r.baseline_ratio = Some(cpu_baseline(config, "nearest")? / m.ms);
                }
                r.vs_matrix = matrix_ms.map(|matrix| m.ms / matrix);
                rows.push(r);
            }

            // What a caller of the public entry points pays: planning, allocating the output
            // (first-touch page faults of a fresh D), on the GPU uploads and read-backs too.
            if want_matrix && want_nearest {
                let api = |f: &mut dyn FnMut() -> Result<()>| -> Result<Measured> {
                    let (ms, runs) = measure(config, || {
                        let started = Instant::now();
                        f()?;
                        Ok(started.elapsed().as_secs_f64() * 1e3)
                    })?;
                    Ok(Measured { ms, runs, timing: "wall".into() })
                };
                let matrix_api = api(&mut || distances::distance_matrix(backend, &pairs).map(drop))?;
                let nearest_api = api(&mut || distances::nearest_neighbors(backend, &pairs).map(drop))?;
                let r = row(
                    "distance_matrix.api",
                    &matrix_api,
                    matrix_bytes + input_bytes,
                    Some(matrix_floor.0),
                    pairs.matrix_len() as f64,
                    "distances",
                );
                rows.push(r);
                let mut r = row(
                    "nearest_neighbors.api",
                    &nearest_api,
                    nearest_bytes + input_bytes,
                    None,
                    pairs.points().len() as f64,
                    "points",
                );
                r.vs_matrix = Some(nearest_api.ms / matrix_api.ms);
                rows.push(r);
            }
        }
    }
    Ok(rows)
}

/// `value` to three significant digits with an SI prefix (`11.8`, `592`, `1.23 k`, `45.6 G`).
fn si(value: f64) -> String {
    if !value.is_finite() || value == 0.0 {
        return format!("{value}");
    }
    let (scaled, prefix) = [(1e12, " T"), (1e9, " G"), (1e6, " M"), (1e3, " k")]
        .into_iter()
        .find(|(scale, _)| value.abs() >= *scale)
        .map_or((value, ""), |(scale, prefix)| (value / scale, prefix));
    let digits = if scaled.abs() >= 100.0 {
        0
    } else if scaled.abs() >= 10.0 {
        1
    } else if scaled.abs() >= 1.0 {
        2
    } else {
        3
    };
    format!("{scaled:.digits$}{prefix}")
}

fn opt(value: Option<f64>, digits: usize) -> String {
    value.map_or_else(|| "-".into(), |v| format!("{v:.digits$}"))
}

/// The rows as a table ([`crate::table`]) with its legend.
pub fn format_table(rows: &[BenchRow]) -> String {
    let mut table = crate::table::Table::new([
        "kernel",
        "shape",
        "backend",
        "adapter",
        "median ms",
        "GB/s",
        "x floor",
        "x plain loop",
        "items/s",
        "vs D",
        "waits/item",
        "kB/item",
    ]);
    for r in rows {
        table.row([
            r.kernel.clone(),
            r.shape.clone(),
            format!("{}{}", r.backend, if r.software { " (sw)" } else { "" }),
            r.adapter.clone(),
            format!("{:.3}", r.median_ms),
            if r.gbps > 0.0 { format!("{:.2}", r.gbps) } else { "-".into() },
            opt(r.floor_ratio, 2),
            opt(r.baseline_ratio, 1),
            match (r.items_per_s, &r.unit) {
                (Some(v), Some(u)) => format!("{} {u}", si(v)),
                _ => "-".into(),
            },
            opt(r.vs_matrix, 2),
            opt(r.host_waits_per_item, 1),
            opt(r.bytes_per_item.map(|b| b / 1e3), 1),
        ]);
    }
    table.legend(
        "x floor: time over copying the output on the same backend; x plain loop: speed-up over a plain \
         single-threaded loop (dp3_chunk: over burn); items/s with k, M, G prefixes; vs D: time over the full \
         distance matrix's; waits/item, kB/item: host waits on the device and kB moved, per item (GPU stage \
         rows); (sw): software adapter, its times mean nothing",
    );
    table.to_string()
}

#[cfg(test)]
mod tests {
    use super::si;

    #[test]
    fn rates_read_with_three_digits_and_a_prefix() {
        assert_eq!(si(11.82), "11.8");
        assert_eq!(si(592.3), "592");
        assert_eq!(si(0.52), "0.520");
        assert_eq!(si(1234.0), "1.23 k");
        assert_eq!(si(4.56e10), "45.6 G");
        assert_eq!(si(-2.5e6), "-2.50 M");
    }
}
