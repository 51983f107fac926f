//! DRO's training data from grasp sets: every grasp of every file, its object's surface and
//! the hand's configuration in the object's frame, turned into [`Sample`]s on demand.
//!
//! Per grasp (components spec §4, "Shapes" and "Initial configuration"):
//!
//! * the object cloud: [`super::net::DroConfig::points`] of a pool of [`POOL_POINTS`] surface samples of the
//!   object's mesh, drawn at random with N(0, 2 mm) noise for training, a fixed draw for
//!   evaluation; normals come with the samples;
//! * the grasp-pose robot cloud: the hand's canonical cloud ([`RobotCloud`]) posed at the grasp,
//!   object frame (the grasp set's `world_T_object` taken out of the wrist);
//! * the initial robot cloud: the same points at DRO's training start: the grasp's wrist rotation
//!   turned by up to 30° about a random axis square to the hand → object direction, the wrist at
//!   the origin, the fingers 65–85 % open ([`super::initial_configuration`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::{DAffine3, DQuat, DVec3, Vec3};

use super::fit::RobotCloud;
use super::initial_configuration;
use crate::error::{Error, Result};
use crate::geom::sampling::{SurfacePoint, sample_surface};
use crate::rng::Rng;
use crate::robot::{Hand, RobotModel, wrist_pose, wrist_values};
use crate::sim::grasps::GraspSet;

#[cfg(feature = "learn")]
use super::train::Sample;

/// Surface samples kept per object to draw clouds from (DRO keeps 65 536; 8192 draws the same
/// uniform 512-point clouds at an eighth of the memory and set-up).
pub const POOL_POINTS: usize = 8192;

/// Standard deviation of the noise on training object clouds, metres (DRO: 2 mm).
pub const CLOUD_NOISE: f32 = 0.002;

/// Largest turn of the training start's wrist away from the grasp's, radians (DRO: 30°).
pub const START_TURN: f64 = std::f64::consts::PI / 6.0;

/// One object: its name, where its mesh came from, and its surface samples (object frame).
#[derive(Clone, Debug)]
pub struct ObjectSurface {
    /// The name grasps use.
    pub name: String,
    /// The mesh spec (a file path or a bundled name), as grasp sets and `--objects` name it.
    pub mesh: String,
    /// [`POOL_POINTS`] area-uniform samples with normals.
    pub pool: Vec<SurfacePoint>,
}

impl ObjectSurface {
    /// Samples `mesh` (its own frame, metres) under `name`. Errors: a mesh without area.
    pub fn new(name: &str, mesh_spec: &str, mesh: &crate::geom::TriMesh, seed: u64) -> Result<ObjectSurface> {
        let pool = sample_surface(mesh, POOL_POINTS, &mut Rng::stream(seed, 0x5EED));
        if pool.is_empty() {
            return Err(Error::InvalidValue {
                what: format!("object {name:?}"),
                problem: "its mesh has no area".into(),
            });
        }
        Ok(ObjectSurface { name: name.to_string(), mesh: mesh_spec.to_string(), pool })
    }

    /// `count` points with normals: a random draw with [`CLOUD_NOISE`] if `noisy`, else the
    /// first `count` of the pool (a fixed, seeded draw).
    pub fn cloud(&self, count: usize, noisy: bool, rng: &mut Rng) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        (0..count)
            .map(|i| {
                if noisy {
                    let p = &self.pool[rng.below(self.pool.len())];
                    let noise = Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32) * CLOUD_NOISE;
                    ((p.position + noise).to_array(), p.normal.to_array())
                } else {
                    let p = &self.pool[i % self.pool.len()];
                    (p.position.to_array(), p.normal.to_array())
                }
            })
            .unzip()
    }
}

/// One grasp of the data: its object and the hand's configuration with the wrist in the object
/// frame.
#[derive(Clone, Debug)]
pub struct GraspExample {
    /// Key into [`GraspDataset::objects`]: the object's mesh file, or its name when the grasp
    /// names a bundled object.
    pub object: String,
    /// Actuated joint values, wrist relative to the object.
    pub q: Vec<f64>,
    /// Where it came from: file and index, for messages.
    pub source: String,
}

/// The hand `spec` names (a bundled name, else a `hand.toml` path) with its floating wrist, as
/// DRO poses it in the object's frame.
pub fn floating_hand(spec: &str) -> Result<Hand> {
    let options = crate::robot::LoadOptions { floating_wrist: true, ..Default::default() };
    Hand::bundled(spec, &options).or_else(|_| Hand::load(Path::new(spec), &options))
}

/// Whether hands `a` and `b` are each other's mirror image as the engine names them (`NAME` and
/// `NAME_left`, as `eval grasps` names the hand of a left-handed video).
fn mirror_images(a: &str, b: &str) -> bool {
    a.strip_suffix("_left") == Some(b) || b.strip_suffix("_left") == Some(a)
}

/// `p` reflected through the object frame's x–z plane (`y → −y`).
fn mirror(p: Vec3) -> Vec3 {
    Vec3::new(p.x, -p.y, p.z)
}

/// The configuration `q` (floating-wrist model, world frame) with its wrist moved into the frame
/// of an object at `world_T_object`.
pub fn in_object_frame(model: &RobotModel, q: &[f64], world_T_object: &DAffine3) -> Vec<f64> {
    let mut out = q.to_vec();
    if let Some(wrist) = model.wrist_indices() {
        let values = wrist.map(|i| q[i]);
        let object_T_root = world_T_object.inverse() * wrist_pose(values);
        for (index, value) in wrist.iter().zip(wrist_values(&object_T_root)) {
            out[*index] = value;
        }
    }
    out
}

/// Every grasp of some grasp-set files, for one hand.
#[derive(Clone, Debug)]
pub struct GraspDataset {
    /// The hand (with its floating wrist).
    pub hand: Hand,
    /// Its name as the grasp sets give it.
    pub hand_name: String,
    /// The canonical robot cloud the matrices' rows stand for.
    pub cloud: RobotCloud,
    /// The objects by mesh (the file, or the bundled object's name).
    pub objects: BTreeMap<String, ObjectSurface>,
    /// The grasps.
    pub grasps: Vec<GraspExample>,
}

impl GraspDataset {
    /// Reads `files` (grasp sets of hand `hand_name`, a bundled name or a `hand.toml`, or of its
    /// mirror image `NAME_left`: those grasps are reflected, with their objects, through the
    /// object frame's x–z plane, the same fingers on the mirrored wrist `M · wrist · M`, which
    /// is exactly `hand_name`'s grasp of the mirrored object),
    /// keeps the grasps whose label is one of `labels` (empty: any label but `bad`) and whose
    /// object has a mesh (a grasp's `mesh`, or a bundled object of that name), and samples every
    /// object once. `points`: the robot cloud's size. `labels` picks one variant of the sets
    /// `eval grasps` leaves per video (`contactopt`, `raw`, …).
    ///
    /// Errors name the file: unreadable or malformed; a set of another hand; a joint the hand
    /// lacks; an object with no mesh; no grasps at all.
    pub fn from_files(
        files: &[PathBuf],
        hand_name: &str,
        points: usize,
        seed: u64,
        labels: &[String],
    ) -> Result<GraspDataset> {
        let hand = floating_hand(hand_name)?;
        let cloud = RobotCloud::new(&hand.model, points)?;
        let mut objects: BTreeMap<String, ObjectSurface> = BTreeMap::new();
        let mut grasps = Vec::new();
        for file in files {
            let set = GraspSet::read(file)?;
            let mirrored = if set.hand == hand_name {
                false
            } else if mirror_images(&set.hand, hand_name) {
                true
            } else {
                return Err(Error::Format {
                    path: file.clone(),
                    message: format!("grasps of hand {:?}; this model is for {hand_name:?}", set.hand),
                });
            };
            let base = file.parent().unwrap_or(Path::new(""));
            for (g, record) in set.grasps.iter().enumerate() {
                let wanted = match record.label.as_deref() {
                    Some(label) if !labels.is_empty() => labels.iter().any(|l| l == label),
                    None if !labels.is_empty() => false,
                    label => label != Some("bad"),
                };
                if !wanted {
                    continue;
                }
                // Keyed by the mesh, not the name: sets from different videos name their own
                // reconstructions alike ("recon").
                let spec = match &record.mesh {
                    Some(mesh) => base.join(mesh).display().to_string(),
                    None => record.object.clone(),
                };
                let key = if mirrored { format!("{spec} (mirrored)") } else { spec.clone() };
                if !objects.contains_key(&key) {
                    let mesh = crate::sim::objects::load_mesh(&spec).map_err(|e| Error::Format {
                        path: file.clone(),
                        message: format!("grasp {g}: object {:?}: {e}", record.object),
                    })?;
                    let mut surface = ObjectSurface::new(&record.object, &spec, &mesh, seed)?;
                    if mirrored {
                        for p in &mut surface.pool {
                            p.position = mirror(p.position);
                            p.normal = mirror(p.normal);
                        }
                    }
                    let _ = objects.insert(key.clone(), surface);
                }
                let q = record.configuration(&hand.model, g, file)?;
                let mut q = in_object_frame(&hand.model, &q, &record.world_T_object());
                if mirrored && let Some(wrist) = hand.model.wrist_indices() {
                    let m = glam::DMat3::from_diagonal(DVec3::new(1.0, -1.0, 1.0));
                    let pose = wrist_pose(wrist.map(|i| q[i]));
                    let reflected = DAffine3 { matrix3: m * pose.matrix3 * m, translation: m * pose.translation };
                    for (index, value) in wrist.iter().zip(wrist_values(&reflected)) {
                        q[*index] = value;
                    }
                }
                grasps.push(GraspExample { object: key, q, source: format!("{} grasp {g}", file.display()) });
            }
        }
        if grasps.is_empty() {
            let which = if labels.is_empty() {
                "not labelled bad".to_string()
            } else {
                format!("labelled {}", labels.join(" or "))
            };
            return Err(Error::Empty { what: format!("grasps ({which}) in {} grasp files", files.len()) });
        }
        Ok(GraspDataset { hand, hand_name: hand_name.to_string(), cloud, objects, grasps })
    }

    /// DRO's training start for grasp `q` (object frame): see the module docs.
    pub fn training_start(&self, q: &[f64], rng: &mut Rng) -> Vec<f64> {
        let model = &self.hand.model;
        let mut start = initial_configuration(model, rng);
        if let Some(wrist) = model.wrist_indices() {
            let grasp = wrist_pose(wrist.map(|i| q[i]));
            let toward_object = (-grasp.translation).normalize_or(DVec3::Z);
            let random = DVec3::new(rng.normal(), rng.normal(), rng.normal());
            let axis = (random - toward_object * random.dot(toward_object))
                .normalize_or(toward_object.any_orthonormal_vector());
            let turn = DQuat::from_axis_angle(axis, START_TURN * rng.next_f64());
            let rotation = turn * DQuat::from_mat3(&grasp.matrix3);
            let start_pose = DAffine3::from_rotation_translation(rotation, DVec3::ZERO);
            for (index, value) in wrist.iter().zip(wrist_values(&start_pose)) {
                start[*index] = value;
            }
        }
        start
    }

    /// Grasp `index` as a training sample of `points` object points (noisy draw) from a fresh
    /// training start, given to the network as `input` says.
    #[cfg(feature = "learn")]
    pub fn sample(&self, index: usize, points: usize, input: super::net::RobotInput, rng: &mut Rng) -> Sample {
        let grasp = &self.grasps[index];
        let (object, object_normals) = self.objects[&grasp.object].cloud(points, true, rng);
        let start = self.training_start(&grasp.q, rng);
        let model = &self.hand.model;
        let to_array = |v: Vec<Vec3>| v.into_iter().map(|p| p.to_array()).collect();
        Sample {
            object,
            object_normals,
            robot_initial: to_array(self.cloud.posed(model, &input.network_start(model, &start))),
            robot_target: to_array(self.cloud.posed(model, &grasp.q)),
        }
    }
}
