//! Robot hands from URDF: the kinematic model, forward kinematics and Jacobians, surface points.
//!
//! Any URDF a user has loads: revolute, continuous, prismatic and fixed joints, `<mimic>` joints
//! (chains included: a mimic of a mimic resolves to its actuated source with the multipliers and
//! offsets composed), limits, inertials, and visual and collision geometry (boxes, cylinders,
//! spheres, capsules, and OBJ, STL, PLY or glTF/GLB meshes with their `scale`). Mesh paths written as
//! `package://NAME/...` resolve through the directories the user gives for `NAME`
//! ([`LoadOptions::packages`]), then next to the URDF.
//!
//! Joint values cross the engine's edges keyed by joint name ([`RobotModel::configuration`],
//! [`RobotModel::named`]); inside, a configuration is the vector of *actuated* joint values in
//! [`RobotModel::actuated_names`] order, and mimic joints follow their sources.
//!
//! With [`LoadOptions::floating_wrist`], six joints are put in front of the URDF's root:
//! `wrist_tx`, `wrist_ty`, `wrist_tz` (prismatic along the world axes, metres) then `wrist_rx`,
//! `wrist_ry`, `wrist_rz` (revolute, radians), so that `world_T_root = T(t) · Rx · Ry · Rz`. LEAP
//! then has 22 degrees of freedom and Inspire 18 (12 joints, 6 of them mimics), as in the paper.
//!
//! Kinematics is computed in `f64` here (Jacobians are checked against finite differences to
//! 1e-4); the batched kernels in [`crate::kernels::kinematics`] run it in `f32` for thousands of
//! configurations at once.

mod hand;
pub mod kinematics;
mod load;
pub mod model;
pub mod surface;
#[cfg(test)]
mod tests;

pub use hand::{HUMAN_KEYPOINTS, Hand, KeypointFrame};
pub use load::{LoadOptions, WRIST_JOINTS, read_urdf_str};
pub use model::{Geometry, Joint, JointKind, JointSource, Link, RobotModel, Shape};
pub use surface::{SurfaceOptions, SurfaceSource};
