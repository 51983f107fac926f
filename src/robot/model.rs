//! The kinematic model: links, joints in topological order, actuated and mimic joints.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use glam::{DAffine3, DVec3};

use crate::error::{Error, Result};
use crate::geom::TriMesh;

/// How a joint moves its child link relative to its parent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis, within limits (radians).
    Revolute,
    /// Rotation about the axis without limits.
    Continuous,
    /// Translation along the axis, within limits (metres).
    Prismatic,
    /// No motion.
    Fixed,
}

impl JointKind {
    /// Whether the joint moves (everything but fixed).
    pub fn is_moving(self) -> bool {
        self != JointKind::Fixed
    }
}

/// Where a joint's value comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum JointSource {
    /// A fixed joint: no value.
    Fixed,
    /// An actuated joint: entry `index` of the configuration vector.
    Actuated(usize),
    /// A mimic joint: `multiplier · q[actuated] + offset`, chains already composed.
    Mimic {
        /// Configuration index of the actuated source.
        actuated: usize,
        /// Composed multiplier.
        multiplier: f64,
        /// Composed offset (radians or metres).
        offset: f64,
    },
}

impl Joint {
    /// Which configuration entry drives this joint and how much: `(actuated index, multiplier)`
    /// for an actuated (1) or mimic joint, `None` for a fixed one. A joint's motion per unit of
    /// that entry is its multiplier times its own axis motion.
    pub fn column(&self) -> Option<(usize, f64)> {
        match self.source {
            JointSource::Fixed => None,
            JointSource::Actuated(i) => Some((i, 1.0)),
            JointSource::Mimic { actuated, multiplier, .. } => Some((actuated, multiplier)),
        }
    }

    /// The joint's value (radians or metres) at configuration `q` (actuated values): 0 for a
    /// fixed joint.
    #[inline]
    pub fn value(&self, q: &[f64]) -> f64 {
        match self.source {
            JointSource::Fixed => 0.0,
            JointSource::Actuated(i) => q[i],
            JointSource::Mimic { actuated, multiplier, offset } => multiplier * q[actuated] + offset,
        }
    }

    /// The joint's unit axis and origin in the root frame, given the link poses of
    /// [`RobotModel::forward`].
    pub fn world_axis(&self, poses: &[DAffine3]) -> (DVec3, DVec3) {
        let frame = poses[self.parent] * self.origin;
        (frame.matrix3 * self.axis, frame.translation)
    }

    /// How a point `p` (root frame) on a link below this joint moves per unit joint value.
    pub fn point_motion(&self, poses: &[DAffine3], p: DVec3) -> DVec3 {
        let (axis, origin) = self.world_axis(poses);
        match self.kind {
            JointKind::Revolute | JointKind::Continuous => axis.cross(p - origin),
            JointKind::Prismatic => axis,
            JointKind::Fixed => DVec3::ZERO,
        }
    }
}

/// A joint, with its frames resolved to link indices.
#[derive(Clone, Debug)]
pub struct Joint {
    /// The URDF name.
    pub name: String,
    /// Motion type.
    pub kind: JointKind,
    /// Parent link index.
    pub parent: usize,
    /// Child link index.
    pub child: usize,
    /// `parent_T_joint`: the joint frame in the parent link's frame (URDF `<origin>`).
    pub origin: DAffine3,
    /// Unit axis in the joint frame.
    pub axis: DVec3,
    /// `(lower, upper)` limits for revolute and prismatic joints; `None` for continuous and fixed.
    pub limits: Option<(f64, f64)>,
    /// The URDF `<limit effort>`: the most force (N) or torque (N·m) the actuator gives; `None`
    /// where the URDF gives none or 0 (the floating wrist, fixed joints).
    pub effort: Option<f64>,
    /// Where the value comes from.
    pub source: JointSource,
    /// The joint this one mimics in the URDF (before chains are composed), if any.
    pub mimics: Option<String>,
}

/// A primitive or mesh shape in its own frame (URDF conventions: boxes centred, cylinders and
/// capsules along z).
#[derive(Clone, Debug)]
pub enum Shape {
    /// Full extents, metres.
    Box {
        /// x, y, z extents.
        size: DVec3,
    },
    /// Cylinder along z.
    Cylinder {
        /// Radius, metres.
        radius: f64,
        /// Length, metres.
        length: f64,
    },
    /// Capsule along z: cylinder of `length` plus hemispherical caps.
    Capsule {
        /// Radius, metres.
        radius: f64,
        /// Length of the cylindrical part, metres.
        length: f64,
    },
    /// Sphere.
    Sphere {
        /// Radius, metres.
        radius: f64,
    },
    /// A mesh file, loaded and validated, with the URDF's per-axis scale.
    Mesh {
        /// The resolved file.
        path: PathBuf,
        /// Per-axis scale.
        scale: DVec3,
        /// The mesh as loaded (unscaled).
        mesh: Arc<TriMesh>,
    },
}

impl Shape {
    /// The shape as a triangle mesh in its own frame (primitives tessellated finely enough for
    /// sampling: 48 segments around).
    pub fn to_mesh(&self) -> TriMesh {
        match self {
            Shape::Box { size } => TriMesh::cuboid(size.as_vec3()),
            Shape::Cylinder { radius, length } => TriMesh::cylinder(*radius as f32, *length as f32, 48),
            Shape::Capsule { radius, length } => TriMesh::capsule(*radius as f32, *length as f32, 48),
            Shape::Sphere { radius } => TriMesh::sphere(*radius as f32, 48),
            Shape::Mesh { scale, mesh, .. } => mesh.transformed(scale.as_vec3(), &DAffine3::IDENTITY),
        }
    }
}

/// A shape placed on a link.
#[derive(Clone, Debug)]
pub struct Geometry {
    /// `link_T_geometry` (URDF `<origin>` of the visual or collision element).
    pub origin: DAffine3,
    /// The shape.
    pub shape: Shape,
}

/// A link: its geometry and inertia.
#[derive(Clone, Debug)]
pub struct Link {
    /// The URDF name.
    pub name: String,
    /// The joint whose child this link is (`None` for the root).
    pub parent_joint: Option<usize>,
    /// Visual geometry.
    pub visuals: Vec<Geometry>,
    /// Collision geometry.
    pub collisions: Vec<Geometry>,
    /// Mass, kilograms (0 where the URDF gives none).
    pub mass: f64,
    /// `link_T_inertial`: the centre of mass frame.
    pub inertial_origin: DAffine3,
    /// Inertia tensor about the centre of mass `[ixx, ixy, ixz, iyy, iyz, izz]`, kg·m².
    pub inertia: [f64; 6],
}

/// A robot (hand) as a kinematic tree, ready for forward kinematics.
#[derive(Clone, Debug)]
pub struct RobotModel {
    /// The URDF's robot name.
    pub name: String,
    /// The URDF file it came from, if any.
    pub source: Option<PathBuf>,
    /// Links; the root is [`RobotModel::root`].
    pub links: Vec<Link>,
    /// Joints in topological order: a joint's parent link is the root or the child of an earlier
    /// joint.
    pub joints: Vec<Joint>,
    /// Index of the root link.
    pub root: usize,
    /// Joint indices of the actuated joints, in configuration order.
    pub actuated: Vec<usize>,
    /// Surface points already sampled, by options (see [`RobotModel::surface_points`]).
    pub(crate) surface_cache: Arc<
        std::sync::Mutex<
            std::collections::HashMap<super::surface::SurfaceOptions, Arc<Vec<super::surface::PointOnLink>>>,
        >,
    >,
}

impl RobotModel {
    /// Number of moving joints (actuated and mimic): the hand's degrees of freedom as the paper
    /// counts them.
    pub fn dof(&self) -> usize {
        self.joints.iter().filter(|j| j.kind.is_moving()).count()
    }

    /// Number of actuated joints: the length of a configuration vector.
    pub fn actuated_len(&self) -> usize {
        self.actuated.len()
    }

    /// Number of mimic joints.
    pub fn mimic_len(&self) -> usize {
        self.joints.iter().filter(|j| matches!(j.source, JointSource::Mimic { .. })).count()
    }

    /// Names of the actuated joints, in configuration order.
    pub fn actuated_names(&self) -> Vec<&str> {
        self.actuated.iter().map(|&j| self.joints[j].name.as_str()).collect()
    }

    /// Index of the link called `name`.
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }

    /// Index of the joint called `name`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Total mass, kilograms.
    pub fn mass(&self) -> f64 {
        self.links.iter().map(|l| l.mass).sum()
    }

    /// The configuration vector for joint values given by name.
    ///
    /// Joints not named take 0 clamped into their limits. Errors: a name the model lacks, a mimic
    /// joint (set its source instead), or a non-finite value ([`Error::InvalidValue`]).
    pub fn configuration(&self, values: &BTreeMap<String, f64>) -> Result<Vec<f64>> {
        let mut q: Vec<f64> = self.actuated.iter().map(|&j| clamp_to(&self.joints[j], 0.0)).collect();
        for (name, &value) in values {
            let Some(joint) = self.joint_index(name) else {
                return Err(Error::InvalidValue {
                    what: format!("joint {name:?}"),
                    problem: format!(
                        "robot {:?} has no such joint (actuated: {})",
                        self.name,
                        self.actuated_names().join(", ")
                    ),
                });
            };
            if !value.is_finite() {
                return Err(Error::InvalidValue {
                    what: format!("joint {name:?}"),
                    problem: format!("{value} is not finite"),
                });
            }
            match self.joints[joint].source {
                JointSource::Actuated(index) => q[index] = value,
                JointSource::Mimic { .. } => {
                    return Err(Error::InvalidValue {
                        what: format!("joint {name:?}"),
                        problem: format!(
                            "is a mimic of {:?}; set that joint instead",
                            self.joints[joint].mimics.as_deref().unwrap_or("?")
                        ),
                    });
                }
                JointSource::Fixed => {
                    return Err(Error::InvalidValue { what: format!("joint {name:?}"), problem: "is fixed".into() });
                }
            }
        }
        Ok(q)
    }

    /// The actuated values of `q` keyed by joint name.
    pub fn named(&self, q: &[f64]) -> BTreeMap<String, f64> {
        self.actuated.iter().zip(q).map(|(&j, &v)| (self.joints[j].name.clone(), v)).collect()
    }

    /// Clamps every actuated value into its joint's limits (continuous joints are left as they are).
    pub fn clamp(&self, q: &mut [f64]) {
        for (&j, value) in self.actuated.iter().zip(q.iter_mut()) {
            *value = clamp_to(&self.joints[j], *value);
        }
    }

    /// `(lower, upper)` of every actuated joint (±∞ for continuous ones).
    pub fn actuated_limits(&self) -> Vec<(f64, f64)> {
        self.actuated.iter().map(|&j| self.joints[j].limits.unwrap_or((f64::NEG_INFINITY, f64::INFINITY))).collect()
    }

    /// The value of every joint (0 for fixed ones) for configuration `q`.
    pub fn joint_values(&self, q: &[f64]) -> Vec<f64> {
        self.joints.iter().map(|j| j.value(q)).collect()
    }
}

impl RobotModel {
    pub(crate) fn lock_surface_cache(
        &self,
    ) -> std::sync::MutexGuard<
        '_,
        std::collections::HashMap<super::surface::SurfaceOptions, Arc<Vec<super::surface::PointOnLink>>>,
    > {
        // Entries are inserted whole; a poisoned lock still holds a consistent map.
        self.surface_cache.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

fn clamp_to(joint: &Joint, value: f64) -> f64 {
    match joint.limits {
        Some((lower, upper)) => value.clamp(lower, upper),
        None => value,
    }
}

impl RobotModel {
    /// A human-readable summary: tree, degrees of freedom, joints with limits and mimic relations,
    /// links with geometry counts, mass.
    pub fn describe(&self) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        let _ = writeln!(out, "robot {:?}: {} links, {} joints", self.name, self.links.len(), self.joints.len());
        let _ = writeln!(
            out,
            "dof {} ({} actuated, {} mimic), mass {:.4} kg",
            self.dof(),
            self.actuated_len(),
            self.mimic_len(),
            self.mass()
        );
        let _ = writeln!(out, "tree (root {:?}):", self.links[self.root].name);
        fn walk(model: &RobotModel, link: usize, depth: usize, out: &mut String) {
            for joint in model.joints.iter().filter(|j| j.parent == link) {
                let motion = match (joint.kind, joint.limits) {
                    (JointKind::Fixed, _) => "fixed".to_string(),
                    (kind, Some((lo, hi))) => {
                        format!("{kind:?} [{lo:.4}, {hi:.4}] axis {:?}", joint.axis.to_array()).to_lowercase()
                    }
                    (kind, None) => format!("{kind:?} axis {:?}", joint.axis.to_array()).to_lowercase(),
                };
                let source = match joint.source {
                    JointSource::Mimic { actuated, multiplier, offset } => format!(
                        ", mimic of {:?} (source {:?}: q = {multiplier} q_src + {offset})",
                        joint.mimics.as_deref().unwrap_or("?"),
                        model.joints[model.actuated[actuated]].name
                    ),
                    _ => String::new(),
                };
                let child = &model.links[joint.child];
                let _ = writeln!(
                    out,
                    "{:indent$}{} --[{} {motion}{source}]--> {} ({} visual, {} collision, {:.4} kg)",
                    "",
                    model.links[link].name,
                    joint.name,
                    child.name,
                    child.visuals.len(),
                    child.collisions.len(),
                    child.mass,
                    indent = 2 * depth + 2
                );
                walk(model, joint.child, depth + 1, out);
            }
        }
        walk(self, self.root, 0, &mut out);
        out
    }
}

/// Which hand a robot model is, by its name: `Some(true)` for a name with `left` in it,
/// `Some(false)` for `right`, `None` where the name says neither (or both).
pub fn name_is_left(name: &str) -> Option<bool> {
    let lower = name.to_ascii_lowercase();
    match (lower.contains("left"), lower.contains("right")) {
        (true, false) => Some(true),
        (false, true) => Some(false),
        _ => None,
    }
}

/// The reflection a mirrored model is built with: `y → −y` in the URDF root's frame. Any plane
/// gives the mirror-image hand (two mirror images differ by a rotation, which the floating wrist
/// absorbs); this one keeps URDF primitives (boxes centred, cylinders and capsules along z)
/// symmetric in their own frames, so only their placements change.
const MIRROR: DVec3 = DVec3::new(1.0, -1.0, 1.0);

/// `M · pose · M` for the reflection `M` = diag([`MIRROR`]): the pose of a mirrored frame, a
/// proper rigid transform again.
fn mirror_pose(pose: &DAffine3) -> DAffine3 {
    let m = glam::DMat3::from_diagonal(MIRROR);
    DAffine3 { matrix3: m * pose.matrix3 * m, translation: MIRROR * pose.translation }
}

impl RobotModel {
    /// The mirror image of this hand (a left hand from a right one and back), as the maker's
    /// other-handed URDF would be: every link's geometry and inertia reflected through the root
    /// frame's x–z plane, every joint frame reflected, revolute axes turned so that the same
    /// joint value gives the mirrored motion (`M R(a, θ) M = R(−M a, θ)`), prismatic axes
    /// reflected. Joint names, limits and the configuration layout stay as they are, so joint
    /// values carry over by name; the floating wrist's six joints (world axes) are not reflected.
    /// The name swaps `right` ↔ `left` (or gains `_mirrored`).
    pub fn mirrored(&self) -> RobotModel {
        let mut model = self.clone();
        let lower = model.name.to_ascii_lowercase();
        model.name = if let Some(at) = lower.find("right") {
            format!("{}left{}", &model.name[..at], &model.name[at + 5..])
        } else if let Some(at) = lower.find("left") {
            format!("{}right{}", &model.name[..at], &model.name[at + 4..])
        } else {
            format!("{}_mirrored", model.name)
        };
        model.surface_cache = Default::default();
        for joint in &mut model.joints {
            if super::WRIST_JOINTS.contains(&joint.name.as_str()) {
                continue;
            }
            joint.origin = mirror_pose(&joint.origin);
            joint.axis = match joint.kind {
                JointKind::Revolute | JointKind::Continuous => -(MIRROR * joint.axis),
                JointKind::Prismatic | JointKind::Fixed => MIRROR * joint.axis,
            };
        }
        for link in &mut model.links {
            for geometry in link.visuals.iter_mut().chain(link.collisions.iter_mut()) {
                geometry.origin = mirror_pose(&geometry.origin);
                if let Shape::Mesh { mesh, .. } = &mut geometry.shape {
                    let reflected = TriMesh {
                        vertices: mesh.vertices.iter().map(|v| MIRROR.as_vec3() * *v).collect(),
                        // A reflection turns a face's winding; swap two corners to keep normals out.
                        triangles: mesh.triangles.iter().map(|t| [t[0], t[2], t[1]]).collect(),
                    };
                    *mesh = Arc::new(reflected);
                }
            }
            link.inertial_origin = mirror_pose(&link.inertial_origin);
            // I' = M I M: the products of inertia with one y index change sign.
            let [ixx, ixy, ixz, iyy, iyz, izz] = link.inertia;
            link.inertia = [ixx, -ixy, ixz, iyy, -iyz, izz];
        }
        model
    }

    /// The point `p` (root frame of this model) as it lies on the [`RobotModel::mirrored`] model.
    pub fn mirror_point(p: DVec3) -> DVec3 {
        MIRROR * p
    }
}
