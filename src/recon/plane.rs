//! The supporting plane (the table) from metric depth, and the gravity-aligned world frame.
//!
//! The paper uses GeoCalib for gravity; we estimate the plane the object stands on from depth
//! pixels outside the hand and object masks (RANSAC, then a least-squares refit on the inliers)
//! and take gravity as its downward normal. A gravity vector in the manifest overrides the
//! direction; the plane still gives the height.

use glam::{DAffine3, DMat3, DVec3};

use crate::rng::Rng;

/// A plane `normal · p = offset` in the camera frame; `normal` is unit and points towards the
/// camera (up, for a table seen from above).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// Unit normal.
    pub normal: DVec3,
    /// Offset along the normal, metres.
    pub offset: f64,
    /// Fraction of the candidate points within the inlier band.
    pub inlier_fraction: f64,
}

impl Plane {
    /// Signed distance of `p` from the plane (positive on the normal's side).
    pub fn distance(&self, p: DVec3) -> f64 {
        self.normal.dot(p) - self.offset
    }
}

/// Least-squares plane through `points` (the smallest principal direction of their spread).
fn fit(points: &[DVec3]) -> Option<(DVec3, f64)> {
    if points.len() < 3 {
        return None;
    }
    let (centroid, axes) = crate::geom::principal_axes(points)?;
    Some((axes[2], axes[2].dot(centroid)))
}

/// RANSAC plane through `points` (inlier band `threshold` metres), optionally with a known
/// normal; refit on the inliers twice. `None` with fewer than 50 points or no plane holding 10 %
/// of them.
pub fn support_plane(points: &[DVec3], threshold: f64, known_normal: Option<DVec3>, seed: u64) -> Option<Plane> {
    if points.len() < 50 {
        return None;
    }
    let mut rng = Rng::new(seed);
    let mut best: Option<(usize, DVec3, f64)> = None;
    for _ in 0..300 {
        let (normal, offset) = match known_normal {
            Some(n) => (n, n.dot(points[rng.below(points.len())])),
            None => {
                let (a, b, c) =
                    (points[rng.below(points.len())], points[rng.below(points.len())], points[rng.below(points.len())]);
                let n = (b - a).cross(c - a);
                if n.length() < 1e-9 {
                    continue;
                }
                let n = n.normalize();
                (n, n.dot(a))
            }
        };
        let inliers = points.iter().filter(|p| (normal.dot(**p) - offset).abs() < threshold).count();
        if best.is_none_or(|b| inliers > b.0) {
            best = Some((inliers, normal, offset));
        }
    }
    let (count, mut normal, mut offset) = best?;
    if count * 10 < points.len() {
        return None;
    }
    for band in [threshold, 0.5 * threshold] {
        let inliers: Vec<DVec3> = points.iter().copied().filter(|p| (normal.dot(*p) - offset).abs() < band).collect();
        match known_normal {
            Some(n) => {
                let mut along: Vec<f64> = inliers.iter().map(|p| n.dot(*p)).collect();
                along.sort_by(f64::total_cmp);
                offset = along[along.len() / 2];
            }
            None => {
                let (n, d) = fit(&inliers)?;
                (normal, offset) = (n, d);
            }
        }
    }
    // Face the camera (at the origin): the camera is on the positive side.
    if offset > 0.0 {
        normal = -normal;
        offset = -offset;
    }
    let inlier_fraction = points.iter().filter(|p| (normal.dot(**p) - offset).abs() < 0.5 * threshold).count() as f64
        / points.len() as f64;
    Some(Plane { normal, offset, inlier_fraction })
}

/// `world_T_cam` of a gravity-aligned frame: z up (the plane's normal), origin at the foot of
/// `anchor` (camera frame) on the plane, x along the camera's x projected onto the plane.
pub fn gravity_frame(plane: &Plane, anchor: DVec3) -> DAffine3 {
    let up = plane.normal;
    let mut x = DVec3::X - up * up.x;
    if x.length() < 1e-6 {
        x = DVec3::Y - up * up.y;
    }
    let x = x.normalize();
    let y = up.cross(x);
    let origin = anchor - up * plane.distance(anchor);
    // cam_T_world has columns x, y, up and translation origin.
    let cam_T_world = DAffine3::from_mat3_translation(DMat3::from_cols(x, y, up), origin);
    cam_T_world.inverse()
}

/// `world_T_cam` of the camera's own frame taken as level: x the camera's x, y its viewing
/// direction, z up in the picture (the camera's −y), origin at `origin` (camera frame). What a
/// pipeline without gravity alignment works in; a tilted camera's tilt becomes the world's.
pub fn level_camera_frame(origin: DVec3) -> DAffine3 {
    let cam_T_world = DAffine3::from_mat3_translation(DMat3::from_cols(DVec3::X, DVec3::Z, DVec3::NEG_Y), origin);
    cam_T_world.inverse()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_noisy_table_with_clutter_is_found_and_faces_the_camera() {
        let mut rng = Rng::new(4);
        let normal = DVec3::new(0.1, -0.8, -0.3).normalize();
        let offset = -0.5;
        let (u, v) = (normal.any_orthonormal_pair().0, normal.any_orthonormal_pair().1);
        let mut points: Vec<DVec3> = (0..3000)
            .map(|_| {
                let (a, b) = (rng.normal() * 0.3, rng.normal() * 0.3);
                normal * offset + u * a + v * b + normal * (0.002 * rng.normal())
            })
            .collect();
        points.extend((0..1500).map(|_| DVec3::new(rng.normal(), rng.normal(), 2.0 + rng.normal())));
        let plane = support_plane(&points, 0.01, None, 1).unwrap();
        let n = if plane.normal.dot(normal) < 0.0 { -normal } else { normal };
        assert!(plane.normal.angle_between(n) < 0.3f64.to_radians(), "{:?}", plane);
        assert!(plane.offset < 0.0 && (plane.offset.abs() - 0.5).abs() < 2e-3);
        assert!(plane.inlier_fraction > 0.5);
        let known = support_plane(&points, 0.01, Some(n), 1).unwrap();
        assert!((known.offset - plane.offset).abs() < 2e-3);
        let world_T_cam = gravity_frame(&plane, DVec3::new(0.0, 0.0, 0.6));
        let up_world = world_T_cam.transform_vector3(plane.normal);
        assert!((up_world - DVec3::Z).length() < 1e-9);
        assert!(support_plane(&points[..10], 0.01, None, 1).is_none());
    }
}
