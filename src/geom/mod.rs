//! Geometry shared by every stage: triangle meshes (loading OBJ, STL, PLY, glTF/GLB; primitives), surface
//! sampling, and SE(3) helpers.
//!
//! Frames follow the house rule: a pose named `a_T_b` maps coordinates in frame `b` to frame `a`.
//! Lengths are metres.

pub mod grid;
pub mod mesh;
pub mod objects;
pub mod sampling;
pub mod shapes;

pub use mesh::TriMesh;

/// Min-jerk timing `s ∈ [0, 1] → [0, 1]`: zero velocity and acceleration at both ends (the
/// profile of human reaching, Flash & Hogan 1985); clamped outside.
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// Angle of rotation `a` relative to `b`, radians (0…π).
pub fn rotation_angle_between(a: DQuat, b: DQuat) -> f64 {
    let dot = a.dot(b).abs().min(1.0);
    2.0 * dot.acos()
}

/// A rigid pose as a row-major 4 × 4 matrix (the layout of manifests and trajectory files).
pub fn pose_rows(pose: &DAffine3) -> [[f64; 4]; 4] {
    let m = glam::DMat4::from(*pose).transpose();
    [m.x_axis.to_array(), m.y_axis.to_array(), m.z_axis.to_array(), m.w_axis.to_array()]
}

/// The rigid pose of a row-major 4 × 4 matrix (rotation re-orthonormalised through a quaternion).
pub fn pose_from_rows(rows: &[[f64; 4]; 4]) -> DAffine3 {
    let m = glam::DMat3::from_cols(
        DVec3::new(rows[0][0], rows[1][0], rows[2][0]),
        DVec3::new(rows[0][1], rows[1][1], rows[2][1]),
        DVec3::new(rows[0][2], rows[1][2], rows[2][2]),
    );
    DAffine3::from_rotation_translation(
        DQuat::from_mat3(&m).normalize(),
        DVec3::new(rows[0][3], rows[1][3], rows[2][3]),
    )
}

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
