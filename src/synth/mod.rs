//! `synth`: synthetic captures with ground truth, as hard as real ones.
//!
//! A [`Scene`] (`datasets/scenes/*.toml`) names a bundled object on a table, a camera (in-scene
//! with known extrinsics, or in-the-wild: tilted, extrinsics withheld), a hand (HaMeR or
//! MediaPipe outputs, left or right, its size) and a script: approach, grasp (every finger closes
//! until it touches the object), hold, then a manipulation (lift, move, tilt/pour, push).
//! [`synthesize`] renders every frame with the rasterizer kernel and writes a capture bundle (see
//! [`crate::capture`]) as the perception models would have produced it — depth with a scale
//! error, distortion, noise, flying pixels and holes; masks with boundary noise and hand
//! occlusion; keypoints with pixel noise; HaMeR's weak-perspective camera with its depth
//! ambiguity; the object mesh in its own frame at a wrong scale — plus `truth/`:
//!
//! * `truth/truth.json`: scene, seed, `world_T_cam`, gravity (world and camera frames), grasp
//!   frames `t1` and `t2`, the mesh's true scale (`mesh_scale`: metres per exported mesh unit),
//!   `object_T_mesh` (the bundled object's frame: z up, its symmetry axis), the depth scale
//!   error, per frame `world_T_mesh` and `cam_T_mesh` (rigid, row-major; apply
//!   after scaling the exported mesh by `mesh_scale`), the hand's joint values by name and its
//!   least clearance from the object (metres, negative = penetration).
//! * with a `[target]` (a task scene): `target.obj` (exported as the object's mesh is), its masks
//!   in `target_mask/`, and in `truth.json` `target` (`mesh_scale`, `target_T_mesh`,
//!   `world_T_target`) and the scene's `task`.
//! * `truth/hand_joints.npy`: `frames × 21 × 3` float32, world frame, metres.
//! * `truth/hand_surface.npy`: `frames × N × 6` float32, world-frame points and unit normals of
//!   the hand's surface (N ≈ 800).
//! * `truth/made_from.json`: the engine version, backend, scene and seed the bundle was made from,
//!   and its [`SynthSummary`]: [`up_to_date`] keeps a complete bundle made from the same inputs, so
//!   an interrupted `synth --all` re-run finishes the rest without redoing it.
//!
//! Everything random comes from the seed through per-part streams, so the same scene and seed
//! give byte-identical files on the same backend (rendering backends may differ on pixels whose
//! centre lies on a triangle edge). The bundle is written under `OUT.partial` and renamed when
//! complete.

pub mod motion;
pub mod scene;
pub mod sensors;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::{DAffine3, DMat3, DQuat, DVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use scene::Scene;

use crate::capture::{self, FileSpec, HandSource, HandSpec, Intrinsics, Manifest, ObjectSpec};
use crate::error::{Error, Result};
use crate::geom::grid::SurfaceIndex;
use crate::geom::sampling::sample_surface;
use crate::geom::{TriMesh, objects, pose_rows};
use crate::gpu::Backend;
use crate::human::{FINGERS, HandShape, HumanHand};
use crate::io::{write_atomically, write_npy_f32, write_obj, write_png};
use crate::kernels::raster::{self, Instance, MeshSet};
use crate::rng::Rng;
use crate::robot::Shape;
use sensors::{Biases, HAND_ID, HandView, OBJECT_ID, ROOM_ID, TABLE_ID, TARGET_ID};

/// Frames rendered per rasterizer dispatch (bounds memory: 8 × 640 × 480 × 8 bytes ≈ 20 MB).
const FRAMES_PER_BATCH: usize = 8;

/// What [`synthesize`] made.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SynthSummary {
    /// Scene name.
    pub scene: String,
    /// Seed used.
    pub seed: u64,
    /// Frames written.
    pub frames: usize,
    /// Grasp start frame.
    pub t1: usize,
    /// Last frame before the object moves.
    pub t2: usize,
    /// Exported mesh size relative to the true size.
    pub export_scale: f64,
    /// Global depth scale error.
    pub depth_scale: f64,
    /// Fingers touching the object at the grasp.
    pub fingers_in_contact: Vec<String>,
    /// Least hand–object clearance over the video, metres (negative: penetration).
    pub least_clearance: f64,
}

/// One frame of a synthetic capture's truth.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TruthFrame {
    /// `world_T_mesh` of the capture's mesh scaled by [`CaptureTruth::mesh_scale`].
    #[serde(rename = "world_T_mesh")]
    pub world_t_mesh: [[f64; 4]; 4],
    /// `cam_T_mesh` of the same.
    #[serde(rename = "cam_T_mesh")]
    pub cam_t_mesh: [[f64; 4]; 4],
    /// The true hand's joint values by name.
    pub hand_q: BTreeMap<String, f64>,
    /// Least hand–object clearance, metres (negative: penetration).
    pub clearance: f64,
}

/// The ground truth of a synthetic capture (`truth/truth.json` and `truth/hand_joints.npy`):
/// what `eval recon` and the chain evaluation compare against. Poses row-major 4 × 4.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CaptureTruth {
    /// Scene name.
    pub scene: String,
    /// Seed of the sensor noise.
    pub seed: u64,
    /// Bundled object name.
    pub object: String,
    /// Its category.
    pub category: String,
    /// Its mass, kg.
    pub mass: f64,
    /// Metres per exported mesh unit.
    pub mesh_scale: f64,
    /// The bundled object's own frame (z up, symmetry axis) from the (metric) mesh frame.
    #[serde(rename = "object_T_mesh")]
    pub object_t_mesh: [[f64; 4]; 4],
    /// Global depth scale error applied.
    pub depth_scale: f64,
    /// The person's hand size relative to the default adult hand.
    pub hand_size_ratio: f64,
    /// `world_T_cam`.
    #[serde(rename = "world_T_cam")]
    pub world_t_cam: [[f64; 4]; 4],
    /// Gravity in the world frame (unit).
    pub gravity_world: [f64; 3],
    /// Gravity in the camera frame (unit).
    pub gravity_cam: [f64; 3],
    /// Whether the capture is in the wild (no calibrated world frame in the manifest).
    pub in_the_wild: bool,
    /// Grasp start.
    pub t1: usize,
    /// Last frame of the stable grasp.
    pub t2: usize,
    /// The scene's manipulation, if any.
    pub manipulation: Option<scene::Manipulation>,
    /// Fingers touching the object at the grasp.
    pub fingers_in_contact: Vec<String>,
    /// The backend that rendered it.
    pub backend: String,
    /// Per frame.
    pub frames: Vec<TruthFrame>,
    /// The static target object, if the scene has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<TargetTruth>,
    /// The scene's task (success tests in the bundled objects' frames), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<scene::SceneTask>,
    /// The true hand joints per frame, world frame (`truth/hand_joints.npy`).
    #[serde(skip)]
    pub hand_joints: Vec<Option<[DVec3; 21]>>,
}

/// The truth of a capture's static target object.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TargetTruth {
    /// Bundled object name.
    pub name: String,
    /// Metres per unit of the exported `target.obj`.
    pub mesh_scale: f64,
    /// The bundled object's own frame from the (metric) mesh frame.
    #[serde(rename = "target_T_mesh")]
    pub target_t_mesh: [[f64; 4]; 4],
    /// Where the bundled target stands (its own frame), world.
    #[serde(rename = "world_T_target")]
    pub world_t_target: [[f64; 4]; 4],
}

impl CaptureTruth {
    /// `world_T_object` of the bundled object's own frame (the frame scene tasks are stated
    /// in) at every frame.
    pub fn world_T_object(&self) -> Vec<DAffine3> {
        let mesh_T_object = crate::geom::pose_from_rows(&self.object_t_mesh).inverse();
        self.frames.iter().map(|f| crate::geom::pose_from_rows(&f.world_t_mesh) * mesh_T_object).collect()
    }
}

impl CaptureTruth {
    /// Reads the truth of the synthetic capture in `dir`. Errors name the file: no `truth/`
    /// (not a synthetic capture), malformed files, joints for another frame count.
    pub fn read(dir: &Path) -> Result<CaptureTruth> {
        let path = dir.join("truth/truth.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let mut truth: CaptureTruth =
            serde_json::from_str(&text).map_err(|e| Error::Format { path: path.clone(), message: e.to_string() })?;
        let joints_path = dir.join("truth/hand_joints.npy");
        truth.hand_joints = crate::human::read_joint_frames(&joints_path)?;
        if truth.hand_joints.len() != truth.frames.len() {
            return Err(Error::Format {
                path: joints_path,
                message: format!("{} frames, truth.json has {}", truth.hand_joints.len(), truth.frames.len()),
            });
        }
        Ok(truth)
    }
}

/// `world_T_cam` of an OpenCV camera (x right, y down, z forward) at `position` looking at
/// `look_at`, rolled by `roll` radians about its viewing direction.
pub fn look_at(position: DVec3, look_at: DVec3, roll: f64) -> DAffine3 {
    let forward = (look_at - position).normalize();
    let reference = if forward.cross(DVec3::Z).length() < 1e-6 { DVec3::Y } else { DVec3::Z };
    let right = forward.cross(reference).normalize();
    let down = forward.cross(right);
    let rotation = DMat3::from_cols(right, down, forward) * DMat3::from_rotation_z(roll);
    DAffine3::from_mat3_translation(rotation, position)
}

fn colour_of(name: &str) -> [u8; 3] {
    let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    let hue = (hash % 360) as f64;
    let (c, x) = (170.0, 170.0 * (1.0 - ((hue / 60.0) % 2.0 - 1.0).abs()));
    let (r, g, b) = match (hue / 60.0) as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    [(r + 60.0) as u8, (g + 60.0) as u8, (b + 60.0) as u8]
}

/// A mesh's size relative to the truth as an image-to-mesh model gets it wrong: log-uniform over
/// 0.5…2, away from 1 so that scale must really be recovered.
fn draw_export_scale(rng: &mut Rng) -> f64 {
    let magnitude = (1.15f64.ln() + rng.next_f64() * (2f64.ln() - 1.15f64.ln())).exp();
    if rng.next_f64() < 0.5 { 1.0 / magnitude } else { magnitude }
}

/// `mesh` (bundled frame, metres) as an image-to-mesh model exports it: centred on its
/// bounding-box centre, turned by `rotation`, scaled by `export_scale`. Returns the exported
/// mesh and `object_T_mesh` (metric, rigid: exported coordinates / `export_scale` → the
/// bundled frame).
fn exported_mesh(mesh: &TriMesh, export_scale: f64, rotation: DQuat) -> (TriMesh, DAffine3) {
    let (lo, hi) = mesh.bounds();
    let centre = (0.5 * (lo + hi)).as_dvec3();
    let object_T_mesh = DAffine3::from_rotation_translation(rotation.inverse(), centre);
    let exported = mesh
        .transformed(Vec3::splat(export_scale as f32), &DAffine3::from_quat(rotation))
        .transformed(Vec3::ONE, &DAffine3::from_translation(-(rotation * centre) * export_scale));
    (exported, object_T_mesh)
}

/// A uniformly random rotation (Shoemake's method).
fn random_rotation(rng: &mut Rng) -> DQuat {
    let (u1, u2, u3) = (rng.next_f64(), rng.next_f64() * std::f64::consts::TAU, rng.next_f64() * std::f64::consts::TAU);
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    DQuat::from_xyzw(a * u2.sin(), a * u2.cos(), b * u3.sin(), b * u3.cos()).normalize()
}

/// Renders `scene` (with `seed` instead of the scene's own, if given) into the capture bundle
/// `out` with `truth/`. An existing `out` is replaced only if it is a capture bundle (has a
/// `capture.toml`) or empty; the new bundle appears whole or not at all.
pub fn synthesize(backend: &Backend, scene: &Scene, out: &Path, seed: Option<u64>) -> Result<SynthSummary> {
    let seed = seed.unwrap_or(scene.seed);
    let mut summary = None;
    crate::io::write_dir_atomically(out, "capture.toml", |staging| {
        let made = write_bundle(backend, scene, staging, seed)?;
        let record = MadeFrom { inputs: BundleInputs::new(backend, scene, seed), summary: made.clone() };
        crate::io::write_json(&staging.join(MADE_FROM), &record)?;
        summary = Some(made);
        Ok(())
    })?;
    Ok(summary.expect("filled"))
}

/// Where a bundle records what it was made from, relative to the bundle.
const MADE_FROM: &str = "truth/made_from.json";

/// What decides a bundle's bytes: the same inputs give the same files (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct BundleInputs {
    engine: String,
    backend: String,
    scene: Scene,
    seed: u64,
}

impl BundleInputs {
    fn new(backend: &Backend, scene: &Scene, seed: u64) -> BundleInputs {
        let backend = match backend {
            Backend::Cpu => "cpu".to_string(),
            Backend::Gpu(_) => backend.adapter_name(),
        };
        BundleInputs { engine: env!("CARGO_PKG_VERSION").into(), backend, scene: scene.clone(), seed }
    }
}

/// `truth/made_from.json`.
#[derive(Debug, Serialize, Deserialize)]
struct MadeFrom {
    #[serde(flatten)]
    inputs: BundleInputs,
    summary: SynthSummary,
}

/// The summary of the bundle at `out` when [`synthesize`] with these arguments would remake it
/// byte for byte: it is complete (renamed into place, so it has its `capture.toml`) and its
/// `truth/made_from.json` names the same engine version, backend, scene and seed. `None`
/// otherwise (missing, older, made from other inputs, or unreadable).
pub fn up_to_date(backend: &Backend, scene: &Scene, out: &Path, seed: Option<u64>) -> Option<SynthSummary> {
    let seed = seed.unwrap_or(scene.seed);
    if !out.join("capture.toml").is_file() {
        return None;
    }
    let text = std::fs::read_to_string(out.join(MADE_FROM)).ok()?;
    let record: MadeFrom = serde_json::from_str(&text).ok()?;
    (record.inputs == BundleInputs::new(backend, scene, seed)).then_some(record.summary)
}

fn link_meshes(hand: &HumanHand) -> Vec<(usize, DAffine3, TriMesh)> {
    let mut out = Vec::new();
    for (l, link) in hand.model.links.iter().enumerate() {
        for geometry in &link.collisions {
            // Coarser than the sampling meshes: 16 segments are plenty at video resolution.
            let mesh = match &geometry.shape {
                Shape::Capsule { radius, length } => TriMesh::capsule(*radius as f32, *length as f32, 16),
                other => other.to_mesh(),
            };
            out.push((l, geometry.origin, mesh));
        }
    }
    out
}

/// A box of `size` centred at `centre`, made of cuboid tiles no larger than `tile` a side: the
/// rasterizer skips whole triangles with a corner behind the near plane, so large surfaces that
/// pass beside or under the camera must come in pieces.
fn tiled_slab(size: [f64; 3], centre: [f64; 3], tile: f64) -> TriMesh {
    let counts = size.map(|s| (s / tile).ceil().max(1.0) as usize);
    let piece = [0, 1, 2].map(|a| size[a] / counts[a] as f64);
    let mut mesh = TriMesh::default();
    for i in 0..counts[0] {
        for j in 0..counts[1] {
            for k in 0..counts[2] {
                let at = DVec3::new(
                    centre[0] - 0.5 * size[0] + (i as f64 + 0.5) * piece[0],
                    centre[1] - 0.5 * size[1] + (j as f64 + 0.5) * piece[1],
                    centre[2] - 0.5 * size[2] + (k as f64 + 0.5) * piece[2],
                );
                let cube = TriMesh::cuboid(DVec3::from_array(piece).as_vec3());
                mesh.append(&cube.transformed(Vec3::ONE, &DAffine3::from_translation(at)));
            }
        }
    }
    mesh
}

/// The table (top at z = 0) and a room around it (floor and four walls), with their ids.
fn room_meshes() -> Vec<(u32, TriMesh)> {
    vec![
        (TABLE_ID, tiled_slab([1.4, 1.0, 0.04], [0.0, 0.0, -0.02], 0.1)),
        (ROOM_ID, tiled_slab([6.0, 6.0, 0.02], [0.0, 0.0, -0.76], 0.4)),
        (ROOM_ID, tiled_slab([6.0, 0.02, 4.0], [0.0, 2.5, 1.0], 0.4)),
        (ROOM_ID, tiled_slab([6.0, 0.02, 4.0], [0.0, -2.5, 1.0], 0.4)),
        (ROOM_ID, tiled_slab([0.02, 6.0, 4.0], [2.5, 0.0, 1.0], 0.4)),
        (ROOM_ID, tiled_slab([0.02, 6.0, 4.0], [-2.5, 0.0, 1.0], 0.4)),
    ]
}

/// A scene's script without its video: the bundled object, its surface at rest (world frame),
/// the person's hand and every frame's motion ([`motion::script`]).
pub struct Scripted {
    /// The grasped bundled object.
    pub object: objects::BundledObject,
    /// Its surface at its resting pose, world frame.
    pub surface_index: SurfaceIndex,
    /// The person's hand.
    pub hand: HumanHand,
    /// Where everything is in every frame.
    pub motion: motion::Motion,
}

impl Scripted {
    /// Scripts `scene` with the surface samples of `seed` (as [`synthesize`] does). Errors: an
    /// unknown object, a hand that cannot reach it.
    pub fn new(scene: &Scene, seed: u64) -> Result<Scripted> {
        let object = objects::bundled_object(&scene.object.name)?;
        let (lo, hi) = object.mesh.bounds();
        let height = f64::from(hi.z - lo.z);
        let world_T_rest = scene.object.world_T_rest();
        let samples = sample_surface(&object.mesh, 20_000, &mut Rng::stream(seed, 1))
            .into_iter()
            .map(|s| s.transformed(&world_T_rest))
            .collect();
        let surface_index = SurfaceIndex::new(samples, object.mesh.total_area())?;
        let hand = HumanHand::new(&HandShape::default().scaled(scene.hand.scale), scene.hand.side)?;
        let motion = motion::script(scene, &hand, &surface_index, &world_T_rest, height)?;
        Ok(Scripted { object, surface_index, hand, motion })
    }

    /// The scene's task on the scripted motion, with the target shifted by `target_shift`
    /// (world, m; zero for the scene as written). Errors: a scene without a task.
    pub fn task_verdict(&self, scene: &Scene, target_shift: DVec3) -> Result<(bool, Vec<crate::task::Verdict>)> {
        let (Some(task), Some(target)) = (&scene.task, &scene.target) else {
            return Err(Error::InvalidValue {
                what: format!("scene {:?}", scene.name),
                problem: "has no [task] and [target]".into(),
            });
        };
        let world_T_target = DAffine3::from_translation(target_shift) * target.world_T_target();
        crate::task::check_all(&task.success, &self.motion.world_T_object, &world_T_target)
    }
}

fn write_bundle(backend: &Backend, scene: &Scene, dir: &Path, seed: u64) -> Result<SynthSummary> {
    let mkdir = |p: PathBuf| std::fs::create_dir_all(&p).map_err(|e| Error::io(&p, e));
    for sub in ["depth", "mask", "hand_mask", "rgb", "hand", "truth"] {
        mkdir(dir.join(sub))?;
    }
    let mut scene_rng = Rng::stream(seed, 0);
    let Scripted { object, surface_index, hand, motion } = Scripted::new(scene, seed)?;
    let (lo, hi) = object.mesh.bounds();
    let world_T_rest = scene.object.world_T_rest();
    let frames = motion.hand_q.len();

    // Camera and intrinsics.
    let c = &scene.camera;
    let world_T_cam = look_at(DVec3::from_array(c.position), DVec3::from_array(c.look_at), c.roll_deg.to_radians());
    let cam_T_world = world_T_cam.inverse();
    let intrinsics =
        Intrinsics { fx: c.focal, fy: c.focal, cx: 0.5 * f64::from(scene.width), cy: 0.5 * f64::from(scene.height) };
    let camera = intrinsics.camera(scene.width, scene.height, 0.02);

    let export_scale = scene.object.export_scale.unwrap_or_else(|| draw_export_scale(&mut scene_rng));
    let export_rotation = random_rotation(&mut scene_rng);
    let (exported, object_T_mesh) = exported_mesh(&object.mesh, export_scale, export_rotation);
    write_obj(&dir.join("object.obj"), &exported)?;
    let biases = Biases::draw(&scene.noise, scene.hand.scale, &mut scene_rng);
    let size_hint = scene.object.size_hint.then(|| {
        let extent = f64::from((hi - lo).max_element());
        extent * (1.0 + 0.03 * scene_rng.normal())
    });

    // The target: its own random stream, so that scenes without one draw what they always did.
    let target = match &scene.target {
        Some(spec) => {
            let mut rng = Rng::stream(seed, 2);
            let bundled = objects::bundled_object(&spec.name)?;
            let export_scale = spec.export_scale.unwrap_or_else(|| draw_export_scale(&mut rng));
            let (exported, target_T_mesh) = exported_mesh(&bundled.mesh, export_scale, random_rotation(&mut rng));
            write_obj(&dir.join("target.obj"), &exported)?;
            mkdir(dir.join("target_mask"))?;
            let (lo, hi) = bundled.mesh.bounds();
            let size_hint = f64::from((hi - lo).max_element()) * (1.0 + 0.03 * rng.normal());
            Some((bundled, spec.world_T_target(), target_T_mesh, export_scale, size_hint))
        }
        None => None,
    };

    // Meshes for the rasterizer.
    let mut meshes = MeshSet::new();
    let object_mesh = meshes.add(&object.mesh)?;
    let target_mesh = target.as_ref().map(|t| meshes.add(&t.0.mesh)).transpose()?;
    let hand_parts: Vec<(usize, DAffine3, usize)> = link_meshes(&hand)
        .into_iter()
        .map(|(l, origin, mesh)| meshes.add(&mesh).map(|m| (l, origin, m)))
        .collect::<Result<_>>()?;
    let room: Vec<(u32, usize)> =
        room_meshes().into_iter().map(|(id, mesh)| meshes.add(&mesh).map(|m| (id, m))).collect::<Result<_>>()?;

    let surface = hand.surface(800)?;
    let flat = hand.model.forward(&vec![0.0; hand.model.actuated_len()]);
    let mano_order = [1usize, 2, 4, 3, 0];
    let finger_links: Vec<[usize; 4]> = mano_order
        .iter()
        .map(|&f| {
            let finger = FINGERS[f];
            ["wrist".to_string(), format!("{finger}_base"), format!("{finger}_bone1"), format!("{finger}_bone2")]
                .map(|n| hand.model.link_index(&n).expect("human hand link"))
        })
        .collect();
    let object_colour = colour_of(&object.name);
    let mirrored = true;
    let mut joints_all = Vec::with_capacity(frames * 63);
    let mut surface_all = Vec::with_capacity(frames * surface.len() * 6);
    let mut truth_frames = Vec::with_capacity(frames);
    let mut least = f64::INFINITY;

    for batch_start in (0..frames).step_by(FRAMES_PER_BATCH) {
        let batch: Vec<usize> = (batch_start..(batch_start + FRAMES_PER_BATCH).min(frames)).collect();
        let poses: Vec<Vec<DAffine3>> = batch.iter().map(|&f| hand.model.forward(&motion.hand_q[f])).collect();
        let mut instances = Vec::new();
        for (view, &frame) in batch.iter().enumerate() {
            let view = view as u32;
            let to_affine = |pose: DAffine3| glam::Affine3A::from_mat4(glam::DMat4::from(cam_T_world * pose).as_mat4());
            instances.push(Instance {
                view,
                mesh: object_mesh,
                id: OBJECT_ID,
                cam_T_mesh: to_affine(motion.world_T_object[frame]),
            });
            for &(link, origin, mesh) in &hand_parts {
                instances.push(Instance {
                    view,
                    mesh,
                    id: HAND_ID,
                    cam_T_mesh: to_affine(poses[view as usize][link] * origin),
                });
            }
            for &(id, mesh) in &room {
                instances.push(Instance { view, mesh, id, cam_T_mesh: to_affine(DAffine3::IDENTITY) });
            }
            if let (Some(mesh), Some((_, world_T_target, ..))) = (target_mesh, &target) {
                instances.push(Instance { view, mesh, id: TARGET_ID, cam_T_mesh: to_affine(*world_T_target) });
            }
        }
        let renders = raster::rasterize(backend, &camera, batch.len() as u32, &meshes, &instances)?;
        let pixels = (scene.width * scene.height) as usize;
        // Sensor models and files, one task per frame, each with its own random stream.
        batch
            .par_iter()
            .enumerate()
            .map(|(view, &frame)| {
                let mut rng = Rng::stream(seed, 1000 + frame as u64);
                let depth_true = &renders.depth[view * pixels..(view + 1) * pixels];
                let ids = &renders.ids[view * pixels..(view + 1) * pixels];
                let depth =
                    sensors::observe_depth(depth_true, scene.width, scene.height, &scene.noise, &biases, &mut rng);
                let name = format!("{frame:05}");
                write_npy_f32(
                    &dir.join(format!("depth/{name}.npy")),
                    &[scene.height as usize, scene.width as usize],
                    &depth,
                )?;
                let mask = sensors::observe_mask(ids, scene.width, scene.height, OBJECT_ID, &scene.noise, &mut rng);
                write_png(&dir.join(format!("mask/{name}.png")), scene.width, scene.height, 1, &mask)?;
                let hand_mask = sensors::observe_mask(ids, scene.width, scene.height, HAND_ID, &scene.noise, &mut rng);
                write_png(&dir.join(format!("hand_mask/{name}.png")), scene.width, scene.height, 1, &hand_mask)?;
                if target.is_some() {
                    let target_mask =
                        sensors::observe_mask(ids, scene.width, scene.height, TARGET_ID, &scene.noise, &mut rng);
                    write_png(
                        &dir.join(format!("target_mask/{name}.png")),
                        scene.width,
                        scene.height,
                        1,
                        &target_mask,
                    )?;
                }
                let rgb = sensors::shade_rgb(
                    depth_true,
                    ids,
                    scene.width,
                    scene.height,
                    &intrinsics,
                    object_colour,
                    &mut rng,
                );
                write_png(&dir.join(format!("rgb/{name}.png")), scene.width, scene.height, 3, &rgb)?;

                let link_poses = &poses[view];
                let joints_cam: [DVec3; 21] =
                    hand.keypoint_links.map(|l| cam_T_world.transform_point3(link_poses[l].translation));
                let cam_R_wrist =
                    DQuat::from_mat3(&(cam_T_world.matrix3 * link_poses[hand.keypoint_links[0]].matrix3)).normalize();
                let finger_rotations: [DMat3; 15] = std::array::from_fn(|k| {
                    let (chain, joint) = (&finger_links[k / 3], k % 3);
                    let relative =
                        |poses: &[DAffine3]| poses[chain[joint]].matrix3.transpose() * poses[chain[joint + 1]].matrix3;
                    relative(link_poses) * relative(&flat).transpose()
                });
                let view_of_hand = HandView {
                    joints_cam: &joints_cam,
                    cam_R_wrist,
                    finger_rotations: &finger_rotations,
                    side: scene.hand.side,
                    hand_scale: scene.hand.scale,
                };
                let visible = joints_cam.iter().all(|p| {
                    let [u, v] = sensors::project(&intrinsics, *p);
                    p.z > 0.05
                        && (0.0..f64::from(scene.width)).contains(&u)
                        && (0.0..f64::from(scene.height)).contains(&v)
                });
                let detected = visible && rng.next_f64() >= scene.noise.hand_dropout;
                let json = match (scene.hand.source, detected) {
                    (_, false) => serde_json::to_string(&capture::HandFile::<capture::HamerHand> { hands: vec![] }),
                    (HandSource::Hamer, true) => serde_json::to_string(&capture::HandFile {
                        hands: vec![sensors::hamer(&view_of_hand, &intrinsics, &scene.noise, &biases, &mut rng)],
                    }),
                    (HandSource::Mediapipe, true) => serde_json::to_string(&capture::HandFile {
                        hands: vec![sensors::mediapipe(
                            &view_of_hand,
                            &intrinsics,
                            scene.width,
                            scene.height,
                            mirrored,
                            &scene.noise,
                            &biases,
                            &mut rng,
                        )],
                    }),
                }
                .map_err(|e| Error::Format { path: dir.join("hand"), message: e.to_string() })?;
                write_atomically(&dir.join(format!("hand/{name}.json")), json.as_bytes())
            })
            .collect::<Result<Vec<()>>>()?;

        for (view, &frame) in batch.iter().enumerate() {
            let link_poses = &poses[view];
            for l in hand.keypoint_links {
                joints_all.extend(link_poses[l].translation.to_array().map(|v| v as f32));
            }
            let mut frame_least = f64::INFINITY;
            // Clearance against the object where it is in this frame.
            let rest_T_now = world_T_rest * motion.world_T_object[frame].inverse();
            for p in surface.iter() {
                let pose = link_poses[p.link as usize];
                let position = pose.transform_point3(Vec3::from(p.position).as_dvec3());
                let normal = pose.transform_vector3(Vec3::from(p.normal).as_dvec3());
                surface_all.extend(position.to_array().into_iter().chain(normal.to_array()).map(|v| v as f32));
                // The index holds the object at rest: bring the point there.
                if let Some(d) = surface_index.signed_distance(rest_T_now.transform_point3(position).as_vec3(), 0.1) {
                    frame_least = frame_least.min(f64::from(d));
                }
            }
            least = least.min(frame_least);
            let world_T_mesh = motion.world_T_object[frame] * object_T_mesh;
            truth_frames.push(TruthFrame {
                world_t_mesh: pose_rows(&world_T_mesh),
                cam_t_mesh: pose_rows(&(cam_T_world * world_T_mesh)),
                hand_q: hand.model.named(&motion.hand_q[frame]),
                clearance: if frame_least.is_finite() { frame_least } else { 0.1 },
            });
        }
    }
    write_npy_f32(&dir.join("truth/hand_joints.npy"), &[frames, 21, 3], &joints_all)?;
    write_npy_f32(&dir.join("truth/hand_surface.npy"), &[frames, surface.len(), 6], &surface_all)?;

    let gravity_cam = cam_T_world.transform_vector3(DVec3::NEG_Z);
    let in_the_wild = scene.camera.kind == scene::CameraKind::InTheWild;
    let manifest = Manifest {
        fps: scene.fps,
        frames,
        width: scene.width,
        height: scene.height,
        intrinsics: Some(intrinsics),
        world_t_cam: (!in_the_wild).then(|| pose_rows(&world_T_cam)),
        gravity_cam: (!in_the_wild || scene.camera.gravity).then(|| gravity_cam.to_array()),
        hand: HandSpec { source: scene.hand.source, side: scene.hand.side, mediapipe_mirrored: mirrored },
        object: ObjectSpec {
            mesh: "object.obj".into(),
            size_hint,
            mass: Some(object.mass),
            category: Some(object.category.clone()),
        },
        target: target.as_ref().map(|(bundled, _, _, _, size_hint)| ObjectSpec {
            mesh: "target.obj".into(),
            size_hint: Some(*size_hint),
            mass: Some(bundled.mass),
            category: Some(bundled.category.clone()),
        }),
        files: FileSpec {
            depth: "depth/{frame}.npy".into(),
            object_mask: "mask/{frame}.png".into(),
            hand: "hand/{frame}.json".into(),
            rgb: Some("rgb/{frame}.png".into()),
            hand_mask: Some("hand_mask/{frame}.png".into()),
            target_mask: target.is_some().then(|| "target_mask/{frame}.png".into()),
        },
    };
    let text = toml::to_string(&manifest)
        .map_err(|e| Error::Format { path: dir.join("capture.toml"), message: e.to_string() })?;
    let header = format!("# vm-engine synthetic capture of scene {:?} (seed {seed}); truth in truth/\n", scene.name);
    write_atomically(&dir.join("capture.toml"), (header + &text).as_bytes())?;

    let fingers_in_contact: Vec<String> =
        FINGERS.iter().zip(motion.finger_contact).filter(|(_, c)| *c).map(|(f, _)| f.to_string()).collect();
    let truth = CaptureTruth {
        scene: scene.name.clone(),
        seed,
        object: object.name.clone(),
        category: object.category.clone(),
        mass: object.mass,
        mesh_scale: 1.0 / export_scale,
        object_t_mesh: pose_rows(&object_T_mesh),
        depth_scale: biases.depth_scale,
        hand_size_ratio: biases.hand_size_ratio,
        world_t_cam: pose_rows(&world_T_cam),
        gravity_world: [0.0, 0.0, -1.0],
        gravity_cam: gravity_cam.to_array(),
        in_the_wild,
        t1: motion.t1,
        t2: motion.t2,
        manipulation: scene.manipulation.clone(),
        fingers_in_contact: fingers_in_contact.clone(),
        backend: format!("{} ({})", backend.kind(), backend.adapter_name()),
        frames: truth_frames,
        target: target.as_ref().map(|(bundled, world_T_target, target_T_mesh, export_scale, _)| TargetTruth {
            name: bundled.name.clone(),
            mesh_scale: 1.0 / export_scale,
            target_t_mesh: pose_rows(target_T_mesh),
            world_t_target: pose_rows(world_T_target),
        }),
        task: scene.task.clone(),
        hand_joints: Vec::new(),
    };
    crate::io::write_json(&dir.join("truth/truth.json"), &truth)?;
    Ok(SynthSummary {
        scene: scene.name.clone(),
        seed,
        frames,
        t1: motion.t1,
        t2: motion.t2,
        export_scale,
        depth_scale: biases.depth_scale,
        fingers_in_contact,
        least_clearance: least,
    })
}

#[cfg(test)]
mod tests;
