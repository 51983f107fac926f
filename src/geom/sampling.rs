//! Surface sampling: area-weighted random points on meshes, and farthest-point subsampling.

use glam::Vec3;

use super::TriMesh;
use crate::rng::Rng;

/// A point on a surface with its outward unit normal (the triangle's, in the mesh's orientation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    /// Position, metres, in the mesh's frame.
    pub position: Vec3,
    /// Unit normal.
    pub normal: Vec3,
}

impl SurfacePoint {
    /// This point moved by the rigid `pose` (position and normal).
    pub fn transformed(&self, pose: &glam::DAffine3) -> SurfacePoint {
        SurfacePoint {
            position: pose.transform_point3(self.position.as_dvec3()).as_vec3(),
            normal: pose.transform_vector3(self.normal.as_dvec3()).as_vec3(),
        }
    }
}

/// `count` points uniformly distributed over the surface of `mesh` (each triangle is chosen with
/// probability proportional to its area, then a uniform point inside it). Degenerate triangles
/// are never chosen. Returns nothing for a mesh without area.
pub fn sample_surface(mesh: &TriMesh, count: usize, rng: &mut Rng) -> Vec<SurfacePoint> {
    // Cumulative areas for inverse-CDF selection.
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    for t in 0..mesh.triangles.len() {
        total += f64::from(mesh.triangle_area(t));
        cumulative.push(total);
    }
    if total <= 0.0 {
        return Vec::new();
    }
    (0..count)
        .map(|_| {
            let target = f64::from(rng.next_f32()) * total;
            let t = cumulative.partition_point(|&c| c <= target).min(mesh.triangles.len() - 1);
            let [a, b, c] = mesh.corners(t);
            // Uniform in the triangle: fold the unit square onto it.
            let (mut u, mut v) = (rng.next_f32(), rng.next_f32());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            let normal = (b - a).cross(c - a).normalize_or_zero();
            SurfacePoint { position: a + (b - a) * u + (c - a) * v, normal }
        })
        .collect()
}

/// Indices of `count` points chosen by farthest-point sampling: start at `first`, then repeatedly
/// take the point farthest from all chosen so far (ties: lowest index). Deterministic. Returns
/// all indices, in that order, when `count >= points.len()`.
pub fn farthest_point_indices(points: &[Vec3], count: usize, first: usize) -> Vec<usize> {
    if points.is_empty() || count == 0 {
        return Vec::new();
    }
    let count = count.min(points.len());
    let mut chosen = Vec::with_capacity(count);
    let mut nearest_squared = vec![f32::INFINITY; points.len()];
    let mut next = first.min(points.len() - 1);
    for _ in 0..count {
        chosen.push(next);
        let p = points[next];
        let mut farthest = (f32::NEG_INFINITY, 0);
        for (i, q) in points.iter().enumerate() {
            let d = p.distance_squared(*q);
            if d < nearest_squared[i] {
                nearest_squared[i] = d;
            }
            if nearest_squared[i] > farthest.0 {
                farthest = (nearest_squared[i], i);
            }
        }
        next = farthest.1;
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_lie_on_the_surface_with_outward_normals() {
        let cube = TriMesh::cuboid(Vec3::splat(2.0));
        let samples = sample_surface(&cube, 2000, &mut Rng::new(1));
        assert_eq!(samples.len(), 2000);
        let mut per_face = [0usize; 6];
        for s in &samples {
            // On a face: one coordinate at ±1, its normal pointing the same way.
            let axis = (0..3).max_by(|&a, &b| s.position[a].abs().total_cmp(&s.position[b].abs())).unwrap();
            assert!((s.position[axis].abs() - 1.0).abs() < 1e-5);
            assert!((s.normal[axis] - s.position[axis].signum()).abs() < 1e-5, "{s:?}");
            per_face[axis * 2 + usize::from(s.position[axis] > 0.0)] += 1;
        }
        // Equal faces get about equal shares (2000/6 ≈ 333 each).
        assert!(per_face.iter().all(|&n| (250..420).contains(&n)), "{per_face:?}");
    }

    #[test]
    fn farthest_point_sampling_spreads_points() {
        let points: Vec<Vec3> = (0..100).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        assert_eq!(farthest_point_indices(&points, 3, 0), vec![0, 99, 49]);
        assert_eq!(farthest_point_indices(&points, 500, 0).len(), 100);
        assert!(farthest_point_indices(&[], 5, 0).is_empty());
    }
}
