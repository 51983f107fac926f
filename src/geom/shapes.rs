//! Procedural closed shapes: solids of revolution and tori, and the checks that a mesh is
//! watertight and outward-oriented.

use std::collections::HashMap;

use glam::Vec3;

use super::TriMesh;

/// The solid of revolution of `profile` about z: points `(r, z)` from a point on the axis
/// (`r = 0`) through the outline to another point on the axis, `segments` around. The result is
/// closed (each pole a single vertex) and outward-oriented when the profile runs from bottom to
/// top with the solid on its left (r decreasing towards the axis).
pub fn revolve(profile: &[[f32; 2]], segments: u32) -> TriMesh {
    let segments = segments.max(3);
    let n = profile.len();
    assert!(n >= 3 && profile[0][0] == 0.0 && profile[n - 1][0] == 0.0, "profile must start and end on the axis");
    let mut mesh = TriMesh::default();
    mesh.vertices.push(Vec3::new(0.0, 0.0, profile[0][1]));
    for &[r, z] in &profile[1..n - 1] {
        for s in 0..segments {
            let a = std::f32::consts::TAU * s as f32 / segments as f32;
            mesh.vertices.push(Vec3::new(r * a.cos(), r * a.sin(), z));
        }
    }
    mesh.vertices.push(Vec3::new(0.0, 0.0, profile[n - 1][1]));
    let top = mesh.vertices.len() as u32 - 1;
    let ring = |k: usize, s: u32| 1 + (k as u32) * segments + s % segments;
    let rings = n - 2;
    for s in 0..segments {
        mesh.triangles.push([0, ring(0, s + 1), ring(0, s)]);
        mesh.triangles.push([top, ring(rings - 1, s), ring(rings - 1, s + 1)]);
        for k in 0..rings - 1 {
            let (a, b, c, d) = (ring(k, s), ring(k, s + 1), ring(k + 1, s), ring(k + 1, s + 1));
            mesh.triangles.push([a, b, d]);
            mesh.triangles.push([a, d, c]);
        }
    }
    mesh
}

/// A torus about z: tube of radius `minor` around a circle of radius `major` in the xy plane.
pub fn torus(major: f32, minor: f32, segments: u32, tube_segments: u32) -> TriMesh {
    let (segments, tube_segments) = (segments.max(3), tube_segments.max(3));
    let mut mesh = TriMesh::default();
    for s in 0..segments {
        let a = std::f32::consts::TAU * s as f32 / segments as f32;
        for t in 0..tube_segments {
            let b = std::f32::consts::TAU * t as f32 / tube_segments as f32;
            let r = major + minor * b.cos();
            mesh.vertices.push(Vec3::new(r * a.cos(), r * a.sin(), minor * b.sin()));
        }
    }
    let index = |s: u32, t: u32| (s % segments) * tube_segments + t % tube_segments;
    for s in 0..segments {
        for t in 0..tube_segments {
            let (a, b, c, d) = (index(s, t), index(s + 1, t), index(s, t + 1), index(s + 1, t + 1));
            mesh.triangles.push([a, b, d]);
            mesh.triangles.push([a, d, c]);
        }
    }
    mesh
}

/// Whether every edge is shared by exactly two triangles that traverse it in opposite directions
/// (closed, consistently oriented, manifold), and the enclosed volume is positive (outward normals).
pub fn is_watertight(mesh: &TriMesh) -> bool {
    let mut edges: HashMap<(u32, u32), i32> = HashMap::new();
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            *edges.entry((a, b)).or_default() += 1;
        }
    }
    let paired = edges.iter().all(|(&(a, b), &count)| count == 1 && edges.get(&(b, a)) == Some(&1));
    paired && signed_volume(mesh) > 0.0
}

/// Enclosed volume (positive for outward-oriented closed meshes), m³.
pub fn signed_volume(mesh: &TriMesh) -> f32 {
    (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.corners(t);
            a.dot(b.cross(c)) / 6.0
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn revolved_cylinder_and_torus_are_watertight_with_the_right_volume() {
        let cylinder = revolve(&[[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [0.0, 2.0]], 256);
        assert!(is_watertight(&cylinder));
        let want = std::f32::consts::PI * 2.0;
        assert!((signed_volume(&cylinder) - want).abs() / want < 1e-3);
        let ring = torus(1.0, 0.25, 128, 64);
        assert!(is_watertight(&ring));
        let want = 2.0 * std::f32::consts::PI * std::f32::consts::PI * 1.0 * 0.0625;
        assert!((signed_volume(&ring) - want).abs() / want < 2e-3, "{}", signed_volume(&ring));
        // A cube from the primitives, and a mesh with a hole.
        assert!(is_watertight(&TriMesh::cuboid(Vec3::ONE)));
        let mut open = TriMesh::cuboid(Vec3::ONE);
        let _ = open.triangles.pop();
        assert!(!is_watertight(&open));
    }
}
