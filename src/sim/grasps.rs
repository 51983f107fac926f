//! The grasp-set file: what DRO, ContactOpt, `eval-grasps` and users read and write.
//!
//! JSON, one file per hand:
//!
//! ```json
//! {
//!   "format": "vm-engine grasps 1",
//!   "hand": "leap",
//!   "grasps": [
//!     { "object": "mustard_bottle",
//!       "object_pose": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],
//!       "joints": { "wrist_tx": -0.09, "wrist_ty": 0.0, "wrist_tz": 0.05,
//!                   "wrist_rx": 0.0, "wrist_ry": 1.57, "wrist_rz": 0.0, "1": 0.6 },
//!       "label": "good" }
//!   ]
//! }
//! ```
//!
//! * `hand`: a bundled hand name or a `hand.toml` path, as `--hand` takes it.
//! * `object`: a name the evaluation resolves: a bundled object, a key of `--objects`, or the
//!   name of this file's `mesh` entries.
//! * `mesh`: optional, the object's closed mesh (metres, its own frame), as a path relative to
//!   this file (or absolute); grasps taken from a video name the reconstructed `object.obj`. Every
//!   grasp naming the same `object` must name the same mesh. `eval-grasps` then needs no
//!   `--objects` for it.
//! * `mass`: optional, kg, with `mesh`; without it the protocol's density gives the mass.
//! * `object_pose`: `world_T_object`, row-major 4 × 4 (metres); the identity if absent.
//! * `joints`: joint values by name (radians or metres); the floating wrist's `wrist_tx … wrist_rz`
//!   place the hand (translation, then roll–pitch–yaw about the wrist's own axes as the model's
//!   chain applies them); joints not named take 0 clamped into their limits.
//! * `label`: free text (`good`, `marginal`, `bad` in our test sets), carried into results.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::robot::RobotModel;

/// The format tag of grasp-set files.
pub const FORMAT: &str = "vm-engine grasps 1";

/// How far past a joint's limits a grasp's value may lie, as a share of the joint's range:
/// optimisers and rounding leave values a hair outside; anything more is an input error.
pub const LIMIT_TOLERANCE: f64 = 0.01;

/// Farthest a grasping wrist can be from the object's origin, metres: a dexterous hand spans
/// about 0.2 m and graspable objects about 0.3 m, so a metre leaves room for any of them.
pub const REACH: f64 = 1.0;

/// Memory one grasp takes while a set is generated or predicted, bytes, generously: its record
/// (about 30 joint names and values, a pose) and the working copies made for it (start, trial,
/// configuration). Counts are checked against it before anything is allocated
/// ([`crate::limits::check_allocation`]).
pub const GRASP_BYTES: usize = 4096;

/// Why the row-major 4 × 4 `rows` is not a rigid transform (bottom row `0 0 0 1`, rotation
/// orthonormal with determinant +1, to 10⁻⁴), if it is not.
fn check_rigid(rows: &[[f64; 4]; 4]) -> std::result::Result<(), String> {
    if rows[3].iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(v, e)| (v - e).abs() > 1e-9) {
        return Err(format!("bottom row {:?} is not [0, 0, 0, 1]", rows[3]));
    }
    let rotation = glam::DMat3::from_cols_array_2d(&[
        [rows[0][0], rows[1][0], rows[2][0]],
        [rows[0][1], rows[1][1], rows[2][1]],
        [rows[0][2], rows[1][2], rows[2][2]],
    ]);
    let off = (rotation.transpose() * rotation - glam::DMat3::IDENTITY)
        .to_cols_array()
        .iter()
        .map(|v| v.abs())
        .fold(0.0, f64::max);
    if off > 1e-4 || rotation.determinant() < 0.0 {
        return Err(format!(
            "is not a rigid transform (RᵀR differs from I by {off:.2e}, det R = {:.4})",
            rotation.determinant()
        ));
    }
    Ok(())
}

/// One grasp.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspRecord {
    /// The object's name.
    pub object: String,
    /// The object's mesh file, relative to the grasp file (or absolute).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh: Option<String>,
    /// The object's mass with `mesh`, kg.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass: Option<f64>,
    /// `world_T_object`, row-major.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_pose: Option<[[f64; 4]; 4]>,
    /// Joint values by name.
    pub joints: BTreeMap<String, f64>,
    /// Free-text label.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
}

/// A grasp-set file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspSet {
    /// [`FORMAT`].
    pub format: String,
    /// The hand.
    pub hand: String,
    /// The grasps.
    pub grasps: Vec<GraspRecord>,
}

impl GraspSet {
    /// Reads and checks `path`: the format tag, finite values. Errors name the file and grasp.
    pub fn read(path: &Path) -> Result<GraspSet> {
        let set: GraspSet = crate::io::read_versioned_json(path, FORMAT, |s: &GraspSet| &s.format)?;
        let fail = |message: String| Error::Format { path: path.to_path_buf(), message };
        for (g, grasp) in set.grasps.iter().enumerate() {
            if let Some((name, v)) = grasp.joints.iter().find(|(_, v)| !v.is_finite()) {
                return Err(fail(format!("grasp {g}: joint {name:?} = {v} is not finite")));
            }
            if grasp.object_pose.is_some_and(|rows| rows.iter().flatten().any(|v| !v.is_finite())) {
                return Err(fail(format!("grasp {g}: object_pose is not finite")));
            }
            if let Some(m) = grasp.mass
                && !(m.is_finite() && m > 0.0)
            {
                return Err(fail(format!("grasp {g}: mass {m} kg is not positive")));
            }
            if grasp.mass.is_some() && grasp.mesh.is_none() {
                return Err(fail(format!("grasp {g}: mass without mesh (a named object brings its own mass)")));
            }
        }
        let mut meshes: BTreeMap<&str, (&str, Option<f64>)> = BTreeMap::new();
        for (g, grasp) in set.grasps.iter().enumerate() {
            let Some(mesh) = &grasp.mesh else { continue };
            match meshes.insert(&grasp.object, (mesh, grasp.mass)) {
                Some(previous) if previous != (mesh.as_str(), grasp.mass) => {
                    return Err(fail(format!(
                        "grasp {g}: object {:?} names mesh {mesh:?} (mass {:?}), an earlier grasp {:?} (mass {:?})",
                        grasp.object, grasp.mass, previous.0, previous.1
                    )));
                }
                _ => {}
            }
        }
        Ok(set)
    }

    /// The objects this set names by `mesh`, loaded for the simulator and keyed by `object`;
    /// `path` is the file the set came from (mesh paths are relative to its folder). Errors name
    /// the grasp file and the mesh: a missing or unreadable mesh, one that is not watertight.
    pub fn mesh_objects(&self, path: &Path) -> Result<BTreeMap<String, super::SimObject>> {
        use rayon::prelude::*;
        let mut specs: BTreeMap<&str, (&str, Option<f64>)> = BTreeMap::new();
        for grasp in &self.grasps {
            if let Some(mesh) = &grasp.mesh {
                let _ = specs.insert(&grasp.object, (mesh, grasp.mass));
            }
        }
        let base = path.parent().unwrap_or(Path::new(""));
        specs
            .into_par_iter()
            .map(|(name, (mesh, mass))| {
                let mesh_path = base.join(mesh);
                let loaded = crate::geom::TriMesh::load(&mesh_path)
                    .and_then(|m| super::SimObject::from_mesh(&m, mass, name))
                    .map_err(|e| Error::Format {
                        path: path.to_path_buf(),
                        message: format!("object {name:?}: mesh {}: {e}", mesh_path.display()),
                    })?;
                Ok((name.to_string(), loaded))
            })
            .collect()
    }

    /// Every grasp as a [`super::Trial`] of `model`, in order. Errors: a joint `model` lacks
    /// (naming the grasp and `path`, the file the set came from).
    pub fn trials(&self, model: &RobotModel, path: &Path) -> Result<Vec<super::Trial>> {
        self.grasps
            .iter()
            .enumerate()
            .map(|(g, r)| Ok(super::Trial { q: r.configuration(model, g, path)?, world_T_object: r.world_T_object() }))
            .collect()
    }

    /// The set to add grasps of `hand` to: the one in `path` when `append` and it exists (it
    /// must be of `hand`), else an empty one. Errors: a malformed file, another hand.
    pub fn for_appending(path: &Path, hand: &str, append: bool) -> Result<GraspSet> {
        if !(append && path.exists()) {
            return Ok(GraspSet { format: FORMAT.into(), hand: hand.to_string(), grasps: Vec::new() });
        }
        let set = GraspSet::read(path)?;
        if set.hand != hand {
            return Err(Error::InvalidValue {
                what: format!("grasp set {}", path.display()),
                problem: format!("hand {:?}, not {hand:?}: append to a set of the same hand", set.hand),
            });
        }
        Ok(set)
    }

    /// Writes the set to `path` (atomically).
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::io::write_json(path, self)
    }
}

impl GraspRecord {
    /// The configuration of `model` this grasp names. Errors (named with the grasp's index `g`
    /// and `path`): a joint `model` lacks; a value outside its joint's limits by more than
    /// [`LIMIT_TOLERANCE`] of the range (at least 10⁻³ rad or m); a wrist (`wrist_tx … tz`) more
    /// than [`REACH`] from the object's origin, where no hand can touch it; an `object_pose` that
    /// is not a rigid transform.
    pub fn configuration(&self, model: &RobotModel, g: usize, path: &Path) -> Result<Vec<f64>> {
        let fail =
            |message: String| Error::Format { path: path.to_path_buf(), message: format!("grasp {g}: {message}") };
        let names = model.actuated_names();
        if let Some(missing) = self.joints.keys().find(|k| !names.contains(&k.as_str())) {
            return Err(fail(format!("hand {:?} has no actuated joint {missing:?}", model.name)));
        }
        let q = model.configuration(&self.joints).map_err(|e| fail(e.to_string()))?;
        for ((name, &(lower, upper)), &value) in names.iter().zip(&model.actuated_limits()).zip(&q) {
            let slack = if (upper - lower).is_finite() { (LIMIT_TOLERANCE * (upper - lower)).max(1e-3) } else { 0.0 };
            if value < lower - slack || value > upper + slack {
                let shown = if value.abs() < 1e6 { format!("{value}") } else { format!("{value:e}") };
                return Err(fail(format!("joint {name:?} = {shown} is outside its limits [{lower}, {upper}]")));
            }
        }
        if let Some(rows) = &self.object_pose {
            check_rigid(rows).map_err(|problem| fail(format!("object_pose {problem}")))?;
        }
        let wrist: Vec<f64> =
            ["wrist_tx", "wrist_ty", "wrist_tz"].iter().filter_map(|n| self.joints.get(*n).copied()).collect();
        if let [x, y, z] = wrist[..] {
            let distance = (glam::DVec3::new(x, y, z) - self.world_T_object().translation).length();
            if distance > REACH {
                return Err(fail(format!(
                    "the wrist is {distance:.3} m from the object's origin; no hand reaches beyond {REACH} m"
                )));
            }
        }
        Ok(q)
    }

    /// `world_T_object`.
    pub fn world_T_object(&self) -> glam::DAffine3 {
        self.object_pose.as_ref().map_or(glam::DAffine3::IDENTITY, crate::geom::pose_from_rows)
    }
}
