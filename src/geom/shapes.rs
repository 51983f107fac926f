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

/// Volume, centre of mass and inertia of a solid bounded by a closed, outward-oriented mesh of
/// uniform density.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MassProperties {
    /// Volume, m³.
    pub volume: f64,
    /// Centre of mass (the mesh frame), m.
    pub centre: glam::DVec3,
    /// Inertia tensor about the centre of mass per unit density (the mesh frame's axes), m⁵;
    /// multiply by the density (kg/m³) for kg·m².
    pub inertia_per_density: glam::DMat3,
}

/// [`MassProperties`] of `mesh`: each triangle spans a tetrahedron with the origin, whose signed
/// volume, centroid and second moment (`V/20 · (Σ vᵢvᵢᵀ + (Σ vᵢ)(Σ vᵢ)ᵀ)`) add up to the solid's,
/// then the parallel-axis theorem moves the inertia to the centre of mass. Exact for closed
/// meshes (overlapping closed parts count twice where they overlap).
pub fn mass_properties(mesh: &TriMesh) -> MassProperties {
    use glam::{DMat3, DVec3};
    let (mut volume, mut first, mut second) = (0.0, DVec3::ZERO, DMat3::ZERO);
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(t).map(|v| v.as_dvec3());
        let v = a.dot(b.cross(c)) / 6.0;
        volume += v;
        first += v * (a + b + c) / 4.0;
        let s = a + b + c;
        let outer = |x: DVec3, y: DVec3| DMat3::from_cols(x * y.x, x * y.y, x * y.z);
        second += (outer(a, a) + outer(b, b) + outer(c, c) + outer(s, s)) * (v / 20.0);
    }
    let centre = if volume.abs() > 0.0 { first / volume } else { DVec3::ZERO };
    let covariance = second - DMat3::from_cols(centre * centre.x, centre * centre.y, centre * centre.z) * volume;
    let trace = covariance.x_axis.x + covariance.y_axis.y + covariance.z_axis.z;
    MassProperties { volume, centre, inertia_per_density: DMat3::from_diagonal(DVec3::splat(trace)) - covariance }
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

    #[test]
    fn mass_properties_of_a_box_and_a_shifted_cylinder() {
        let cuboid = TriMesh::cuboid(glam::Vec3::new(0.1, 0.2, 0.3));
        let m = mass_properties(&cuboid);
        assert!((m.volume - 0.006).abs() < 1e-9 && m.centre.length() < 1e-9);
        // I_xx = V (b² + c²) / 12.
        let expected =
            [0.2f64 * 0.2 + 0.3 * 0.3, 0.1 * 0.1 + 0.3 * 0.3, 0.1 * 0.1 + 0.2 * 0.2].map(|s| 0.006 * s / 12.0);
        let diagonal = [m.inertia_per_density.x_axis.x, m.inertia_per_density.y_axis.y, m.inertia_per_density.z_axis.z];
        for (got, want) in diagonal.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6 * want.max(1e-9) + 1e-12, "{got} vs {want}");
        }
        let cylinder = revolve(&[[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [0.0, 2.0]], 512);
        let shifted =
            cylinder.transformed(glam::Vec3::ONE, &glam::DAffine3::from_translation(glam::DVec3::new(3.0, 0.0, 0.0)));
        let m = mass_properties(&shifted);
        assert!((m.centre - glam::DVec3::new(3.0, 0.0, 1.0)).length() < 1e-4, "{}", m.centre);
        // About its own axis: V r² / 2.
        let want = std::f64::consts::PI * 2.0 / 2.0;
        assert!((m.inertia_per_density.z_axis.z - want).abs() / want < 2e-3, "{}", m.inertia_per_density.z_axis.z);
    }
}
