//! Geometry shared by every stage: triangle meshes (loading OBJ, STL, PLY, glTF/GLB; primitives), surface
//! sampling, and SE(3) helpers.
//!
//! Frames follow the house rule: a pose named `a_T_b` maps coordinates in frame `b` to frame `a`.
//! Lengths are metres.

pub mod mesh;
pub mod objects;
pub mod sampling;
pub mod shapes;

pub use mesh::TriMesh;

use glam::{DAffine3, DQuat, DVec3, EulerRot};

/// The rotation of a URDF `rpy` triple: fixed-axis roll about x, then pitch about y, then yaw about
/// z, i.e. `R = Rz(yaw) · Ry(pitch) · Rx(roll)`.
pub fn rotation_from_rpy(rpy: [f64; 3]) -> DQuat {
    DQuat::from_euler(EulerRot::ZYX, rpy[2], rpy[1], rpy[0])
}

/// The pose of a URDF `<origin xyz rpy>`.
pub fn pose_from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> DAffine3 {
    DAffine3::from_rotation_translation(rotation_from_rpy(rpy), DVec3::from_array(xyz))
}
