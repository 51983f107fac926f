//! `shaders/sdf_sample.wgsl` ↔ `SdfGrid::sample`: the simulator's contact samples agree between
//! the GPU and the CPU twin, inside, on and outside the surface and beyond the grid.

use vm_engine::geom::TriMesh;
use vm_engine::geom::sdf::SdfGrid;
use vm_engine::glam::Vec3;
use vm_engine::kernels::sdf;
use vm_engine::rng::Rng;

use crate::common::backends;

#[test]
fn sdf_samples_agree_between_backends() {
    let meshes = [
        ("cube", TriMesh::cuboid(Vec3::new(0.04, 0.06, 0.08))),
        ("ball", TriMesh::sphere(0.03, 32)),
        ("can", TriMesh::cylinder(0.033, 0.1, 48)),
    ];
    for (name, mesh) in meshes {
        let grid = SdfGrid::from_mesh(&mesh, 0.002, 0.01, name).unwrap();
        let mut rng = Rng::new(7);
        // Near the surface, deep inside, and some beyond the grid (no sample).
        let points: Vec<Vec3> = (0..20_000).map(|_| rng.point_in_box(Vec3::ZERO, 0.08)).collect();
        let reference = sdf::sample_cpu(&grid, &points);
        assert!(reference.iter().any(|s| s.is_none()) && reference.iter().any(|s| s.is_some_and(|(d, _)| d < 0.0)));
        for backend in backends() {
            let got = sdf::sample(&backend, &grid, &points).unwrap();
            for ((p, a), b) in points.iter().zip(&reference).zip(&got) {
                match (a, b) {
                    (None, None) => {}
                    (Some((da, ga)), Some((db, gb))) => {
                        assert!((da - db).abs() <= 1e-6 + 1e-5 * da.abs(), "{name} {p}: {da} vs {db} on {backend:?}");
                        assert!((*ga - *gb).length() <= 1e-4 * (1.0 + ga.length()), "{name} {p}: {ga} vs {gb}");
                    }
                    _ => panic!("{name} {p}: {a:?} vs {b:?} on {backend:?}"),
                }
            }
        }
    }
}
