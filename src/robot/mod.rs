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
pub mod ik;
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

use glam::{DAffine3, DQuat, DVec3, EulerRot};

/// The floating wrist's six values (`wrist_tx … wrist_rz`, in [`WRIST_JOINTS`] order) that put
/// the root at `world_T_root`: translation, then rotations about x, y and z (`R = Rx · Ry · Rz`).
pub fn wrist_values(world_T_root: &DAffine3) -> [f64; 6] {
    let (_, rotation, t) = world_T_root.to_scale_rotation_translation();
    let (rx, ry, rz) = rotation.to_euler(EulerRot::XYZ);
    [t.x, t.y, t.z, rx, ry, rz]
}

/// `world_T_root` of the floating wrist's six values (the inverse of [`wrist_values`]).
pub fn wrist_pose(values: [f64; 6]) -> DAffine3 {
    DAffine3::from_rotation_translation(
        DQuat::from_euler(EulerRot::XYZ, values[3], values[4], values[5]),
        DVec3::new(values[0], values[1], values[2]),
    )
}

impl RobotModel {
    /// Configuration indices of the floating wrist's six joints, in [`WRIST_JOINTS`] order
    /// (`None` for a model loaded without a floating wrist).
    pub fn wrist_indices(&self) -> Option<[usize; 6]> {
        let names = self.actuated_names();
        let index = |w: &str| names.iter().position(|n| *n == w);
        Some([
            index(WRIST_JOINTS[0])?,
            index(WRIST_JOINTS[1])?,
            index(WRIST_JOINTS[2])?,
            index(WRIST_JOINTS[3])?,
            index(WRIST_JOINTS[4])?,
            index(WRIST_JOINTS[5])?,
        ])
    }
}
