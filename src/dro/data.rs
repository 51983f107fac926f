//! DRO's training data from grasp sets: every grasp of every file, its object's surface and
//! the hand's configuration in the object's frame, turned into [`Sample`]s on demand.
//!
//! Per grasp (components spec §4, "Shapes" and "Initial configuration"):
//!
//! * the object cloud: [`DroConfig::points`] of a pool of [`POOL_POINTS`] surface samples of the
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
    /// Key into [`GraspDataset::objects`].
    pub object: String,
    /// Actuated joint values, wrist relative to the object.
    pub q: Vec<f64>,
    /// Where it came from: file and index, for messages.
    pub source: String,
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
    /// The objects by name.
    pub objects: BTreeMap<String, ObjectSurface>,
    /// The grasps.
    pub grasps: Vec<GraspExample>,
}

impl GraspDataset {
    /// Reads `files` (grasp sets, all of hand `hand_name`: a bundled name or a `hand.toml`),
    /// keeps the grasps whose label is not `bad` and whose object has a mesh (a grasp's `mesh`,
    /// or a bundled object of that name), and samples every object once. `points`: the robot
    /// cloud's size.
    ///
    /// Errors name the file: unreadable or malformed; a set of another hand; a joint the hand
    /// lacks; an object with no mesh; no grasps at all.
    pub fn from_files(files: &[PathBuf], hand_name: &str, points: usize, seed: u64) -> Result<GraspDataset> {
        let hand = Hand::bundled(hand_name, &crate::robot::LoadOptions { floating_wrist: true, ..Default::default() })
            .or_else(|_| {
                Hand::load(
                    Path::new(hand_name),
                    &crate::robot::LoadOptions { floating_wrist: true, ..Default::default() },
                )
            })?;
        let cloud = RobotCloud::new(&hand.model, points)?;
        let mut objects: BTreeMap<String, ObjectSurface> = BTreeMap::new();
        let mut grasps = Vec::new();
        for file in files {
            let set = GraspSet::read(file)?;
            if set.hand != hand_name {
                return Err(Error::Format {
                    path: file.clone(),
                    message: format!("grasps of hand {:?}; this model is for {hand_name:?}", set.hand),
                });
            }
            let base = file.parent().unwrap_or(Path::new(""));
            for (g, record) in set.grasps.iter().enumerate() {
                if record.label.as_deref() == Some("bad") {
                    continue;
                }
                if !objects.contains_key(&record.object) {
                    let spec = match &record.mesh {
                        Some(mesh) => base.join(mesh).display().to_string(),
                        None => record.object.clone(),
                    };
                    let mesh = crate::sim::objects::load_mesh(&spec).map_err(|e| Error::Format {
                        path: file.clone(),
                        message: format!("grasp {g}: object {:?}: {e}", record.object),
                    })?;
                    let surface = ObjectSurface::new(&record.object, &spec, &mesh, seed)?;
                    let _ = objects.insert(record.object.clone(), surface);
                }
                let q = record.configuration(&hand.model, g, file)?;
                grasps.push(GraspExample {
                    object: record.object.clone(),
                    q: in_object_frame(&hand.model, &q, &record.world_T_object()),
                    source: format!("{} grasp {g}", file.display()),
                });
            }
        }
        if grasps.is_empty() {
            return Err(Error::Empty { what: format!("grasps (not labelled bad) in {} grasp files", files.len()) });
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
            let rotation = turn * DQuat::from_mat3(&grasp.matrix3.into());
            let start_pose = DAffine3::from_rotation_translation(rotation, DVec3::ZERO);
            for (index, value) in wrist.iter().zip(wrist_values(&start_pose)) {
                start[*index] = value;
            }
        }
        start
    }

    /// Grasp `index` as a training sample of `points` object points (noisy draw) from a fresh
    /// training start.
    #[cfg(feature = "learn")]
    pub fn sample(&self, index: usize, points: usize, rng: &mut Rng) -> Sample {
        let grasp = &self.grasps[index];
        let (object, object_normals) = self.objects[&grasp.object].cloud(points, true, rng);
        let start = self.training_start(&grasp.q, rng);
        let model = &self.hand.model;
        let to_array = |v: Vec<Vec3>| v.into_iter().map(|p| p.to_array()).collect();
        Sample {
            object,
            object_normals,
            robot_initial: to_array(self.cloud.posed(model, &start)),
            robot_target: to_array(self.cloud.posed(model, &grasp.q)),
        }
    }
}
