//! Geometry shared by every stage: triangle meshes (loading OBJ, STL, PLY, glTF/GLB; primitives), surface
//! sampling, and SE(3) helpers.
//!
//! Frames follow the house rule: a pose named `a_T_b` maps coordinates in frame `b` to frame `a`.
//! Lengths are metres.

pub mod convex;
pub mod grid;
pub mod mesh;
pub mod objects;
pub mod sampling;
pub mod sdf;
pub mod shapes;

pub use mesh::TriMesh;

/// Min-jerk timing `s ∈ [0, 1] → [0, 1]`: zero velocity and acceleration at both ends (the
/// profile of human reaching, Flash & Hogan 1985); clamped outside.
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// Centroid of `points` and their principal axes, by decreasing spread (unit, orthonormal): the
/// last is the normal of the best-fitting plane. `None` for no points.
pub fn principal_axes(points: &[DVec3]) -> Option<(DVec3, [DVec3; 3])> {
    if points.is_empty() {
        return None;
    }
    let centroid = points.iter().copied().sum::<DVec3>() / points.len() as f64;
    let mut covariance = [0.0; 9];
    for p in points {
        let d = *p - centroid;
        for i in 0..3 {
            for j in 0..3 {
                covariance[i * 3 + j] += d[i] * d[j];
            }
        }
    }
    Some((centroid, eigen_axes(&covariance)))
}

/// The eigenvectors of a symmetric row-major 3 × 3 matrix, by decreasing eigenvalue (unit).
fn eigen_axes(covariance: &[f64; 9]) -> [DVec3; 3] {
    let (_, vectors) = crate::linalg::symmetric_eigen(covariance, 3);
    [0, 1, 2].map(|c| DVec3::new(vectors[c], vectors[3 + c], vectors[6 + c]).normalize())
}

/// Area-weighted centroid and principal axes (by decreasing spread) of `mesh`'s surface, exactly
/// from its triangles (`∫ x dA` and `∫ x xᵀ dA` per triangle), unlike [`principal_axes`] of
/// samples; `None` for a mesh without area.
pub fn surface_axes(mesh: &TriMesh) -> Option<(DVec3, [DVec3; 3])> {
    let (mut area, mut first, mut second) = (0.0, DVec3::ZERO, glam::DMat3::ZERO);
    let outer = |v: DVec3| glam::DMat3::from_cols(v * v.x, v * v.y, v * v.z);
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize].as_dvec3());
        let da = 0.5 * (b - a).cross(c - a).length();
        let sum = a + b + c;
        area += da;
        first += da / 3.0 * sum;
        second += (outer(a) + outer(b) + outer(c) + outer(sum)) * (da / 12.0);
    }
    if !(area.is_finite() && area > 0.0) {
        return None;
    }
    let centroid = first / area;
    let covariance = second * (1.0 / area) - outer(centroid);
    Some((centroid, eigen_axes(&std::array::from_fn(|k| covariance.col(k % 3)[k / 3]))))
}

/// Rigid transform taking points `a` onto `b` in the least-squares sense (Horn's quaternion
/// method: the quaternion is the top eigenvector of a symmetric 4 × 4 matrix).
pub fn rigid_fit(a: &[DVec3], b: &[DVec3]) -> DAffine3 {
    let n = a.len().min(b.len()).max(1) as f64;
    let (ca, cb) = (a.iter().copied().sum::<DVec3>() / n, b.iter().copied().sum::<DVec3>() / n);
    let mut s = [[0.0f64; 3]; 3];
    for (p, q) in a.iter().zip(b) {
        let (p, q) = (*p - ca, *q - cb);
        for i in 0..3 {
            for j in 0..3 {
                s[i][j] += p[i] * q[j];
            }
        }
    }
    let (sxx, sxy, sxz, syx, syy, syz, szx, szy, szz) =
        (s[0][0], s[0][1], s[0][2], s[1][0], s[1][1], s[1][2], s[2][0], s[2][1], s[2][2]);
    let m = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (_, vectors) = crate::linalg::symmetric_eigen(&m.concat(), 4);
    let v = [vectors[0], vectors[4], vectors[8], vectors[12]];
    let rotation = DQuat::from_xyzw(v[1], v[2], v[3], v[0]).normalize();
    DAffine3::from_rotation_translation(rotation, cb - rotation * ca)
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

/// The affine map of a row-major 4 × 4 matrix, exactly as given (the bottom row is ignored; no
/// re-orthonormalisation): the inverse of [`pose_rows`], so stored poses read back bit for bit.
pub fn affine_from_rows(rows: &[[f64; 4]; 4]) -> DAffine3 {
    let column = |c: usize| DVec3::new(rows[0][c], rows[1][c], rows[2][c]);
    DAffine3 { matrix3: glam::DMat3::from_cols(column(0), column(1), column(2)), translation: column(3) }
}

/// What keeps row-major `rows` from being a rigid transform (rotation and translation, the
/// rotation orthonormal to `tolerance` with determinant +1), or `None` when it is one.
pub fn rigid_problem(rows: &[[f64; 4]; 4], tolerance: f64) -> Option<&'static str> {
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Some("is not finite");
    }
    if rows[3] != [0.0, 0.0, 0.0, 1.0] {
        return Some("has a bottom row other than 0 0 0 1");
    }
    let pose = affine_from_rows(rows);
    let gram = pose.matrix3.transpose() * pose.matrix3;
    if (gram - glam::DMat3::IDENTITY).abs().to_cols_array().iter().any(|v| *v > tolerance)
        || pose.matrix3.determinant() < 0.0
    {
        return Some("is not a rotation and translation (rigid)");
    }
    None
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random_rotation(rng: &mut Rng) -> DQuat {
        DQuat::from_xyzw(rng.normal(), rng.normal(), rng.normal(), rng.normal()).normalize()
    }

    /// On random point sets and motions: exact correspondences give the motion back; with noise
    /// no small turn or shift of the fit lowers the squared error (it is the least-squares
    /// optimum); the fit is always a proper rotation.
    #[test]
    fn rigid_fit_is_the_least_squares_motion_on_random_sets() {
        let mut rng = Rng::new(23);
        for trial in 0..200 {
            let n = 3 + trial % 40;
            let a: Vec<DVec3> = (0..n).map(|_| DVec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.1).collect();
            let motion = DAffine3::from_rotation_translation(
                random_rotation(&mut rng),
                DVec3::new(rng.normal(), rng.normal(), rng.normal()),
            );
            let exact: Vec<DVec3> = a.iter().map(|p| motion.transform_point3(*p)).collect();
            assert!(rigid_fit(&a, &exact).abs_diff_eq(motion, 1e-8), "trial {trial}: exact motion not recovered");
            let noisy: Vec<DVec3> =
                exact.iter().map(|p| *p + DVec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01).collect();
            let fit = rigid_fit(&a, &noisy);
            assert!((fit.matrix3.determinant() - 1.0).abs() < 1e-9, "trial {trial}: not a rotation");
            let error = |t: &DAffine3| {
                a.iter().zip(&noisy).map(|(p, q)| t.transform_point3(*p).distance_squared(*q)).sum::<f64>()
            };
            let best = error(&fit);
            for _ in 0..10 {
                let nudge = DAffine3::from_rotation_translation(
                    DQuat::from_scaled_axis(DVec3::new(rng.normal(), rng.normal(), rng.normal()) * 1e-3),
                    DVec3::new(rng.normal(), rng.normal(), rng.normal()) * 1e-4,
                );
                assert!(error(&(nudge * fit)) >= best - 1e-12, "trial {trial}: a nudge improved the fit");
            }
        }
    }

    #[test]
    fn pose_rows_round_trip_and_rotations_compose() {
        let mut rng = Rng::new(5);
        for _ in 0..100 {
            let pose = DAffine3::from_rotation_translation(
                random_rotation(&mut rng),
                DVec3::new(rng.normal(), rng.normal(), rng.normal()),
            );
            assert!(pose_from_rows(&pose_rows(&pose)).abs_diff_eq(pose, 1e-12));
            assert!(rigid_problem(&pose_rows(&pose), 1e-6).is_none());
            // A turn by a known angle about a random axis reads as that angle, from either side.
            let a = random_rotation(&mut rng);
            let theta = std::f64::consts::PI * rng.next_f64();
            let axis = DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
            let turned = a * DQuat::from_axis_angle(axis, theta);
            assert!((rotation_angle_between(turned, a) - theta).abs() < 1e-6, "{theta}");
            assert!((rotation_angle_between(-turned, a) - theta).abs() < 1e-6, "q and -q are one rotation");
        }
    }
}
