//! `shaders/raster.wgsl` ↔ `src/kernels/raster.rs`: analytic depth and silhouettes, ids and
//! occlusion, GPU against the CPU twin.

use vm_engine::Error;
use vm_engine::geom::TriMesh;
use vm_engine::glam::{Affine3A, Quat, Vec3};
use vm_engine::kernels::raster::{self, Camera, Instance, MeshSet};
use vm_engine::rng::Rng;

use crate::common::{backends, gpu};

const CAMERA: Camera = Camera { fx: 300.0, fy: 310.0, cx: 80.5, cy: 60.0, width: 160, height: 120, near: 0.01 };

fn ray(camera: &Camera, i: u32, j: u32) -> Vec3 {
    Vec3::new((i as f32 + 0.5 - camera.cx) / camera.fx, (j as f32 + 0.5 - camera.cy) / camera.fy, 1.0)
}

#[test]
fn raster_depth_of_a_tilted_plane_matches_its_formula() {
    let mut meshes = MeshSet::new();
    // 1.2 m across: large enough to fill the view, small enough that no corner is behind the camera.
    let square = meshes.add(&TriMesh::cuboid(Vec3::new(1.2, 1.2, 1e-3))).unwrap();
    // The slab's front face: normal tilted 0.4 rad about x and 0.3 about y, 1 m away.
    let rotation = Quat::from_rotation_x(0.4) * Quat::from_rotation_y(0.3);
    let centre = Vec3::new(0.05, -0.02, 1.0);
    let pose = Affine3A::from_rotation_translation(rotation, centre);
    let normal = rotation * Vec3::Z;
    let front = centre - normal * 0.5e-3;
    for backend in backends() {
        let renders = raster::rasterize(
            &backend,
            &CAMERA,
            1,
            &meshes,
            &[Instance { view: 0, mesh: square, id: 7, cam_T_mesh: pose }],
        )
        .unwrap();
        let mut checked = 0;
        for j in (0..CAMERA.height).step_by(7) {
            for i in (0..CAMERA.width).step_by(7) {
                let r = ray(&CAMERA, i, j);
                let want = normal.dot(front) / normal.dot(r);
                let got = renders.depth_at(0, i, j);
                assert!((got - want).abs() < 1e-4, "{backend:?} pixel ({i}, {j}): {got} vs {want}");
                assert_eq!(renders.id_at(0, i, j), 7);
                checked += 1;
            }
        }
        assert!(checked > 300);
    }
}

#[test]
fn raster_sphere_depth_and_silhouette_match_their_formulas() {
    let (radius, distance) = (0.1f32, 0.8f32);
    let camera = Camera { cx: 80.0, cy: 60.0, fy: 300.0, ..CAMERA };
    let mut meshes = MeshSet::new();
    let sphere = meshes.add(&TriMesh::sphere(radius, 256)).unwrap();
    let pose = Affine3A::from_translation(Vec3::new(0.0, 0.0, distance));
    for backend in backends() {
        let renders = raster::rasterize(
            &backend,
            &camera,
            1,
            &meshes,
            &[Instance { view: 0, mesh: sphere, id: 1, cam_T_mesh: pose }],
        )
        .unwrap();
        // Depth along a few rays against the ray-sphere intersection.
        for (i, j) in [(80, 60), (79, 59), (90, 65), (70, 52), (95, 60)] {
            let r = ray(&camera, i, j);
            let (b, c) = (r.z * distance, distance * distance - radius * radius);
            let a = r.length_squared();
            let t = (b - (b * b - a * c).sqrt()) / a;
            let got = renders.depth_at(0, i, j);
            assert!((got - t).abs() < 1e-4, "{backend:?} ({i}, {j}): {got} vs {t}");
        }
        // Silhouette: a circle of radius f R / sqrt(d² − R²) pixels.
        let r_px = camera.fx * radius / (distance * distance - radius * radius).sqrt();
        let want = std::f32::consts::PI * r_px * r_px;
        let covered = renders.ids.iter().filter(|&&id| id == 1).count() as f32;
        assert!((covered - want).abs() / want < 0.01, "{backend:?}: {covered} pixels vs {want}");
        assert_eq!(renders.depth.iter().filter(|&&d| d > 0.0).count() as f32, covered);
    }
}

#[test]
fn raster_nearest_instance_wins_and_views_are_separate() {
    let mut meshes = MeshSet::new();
    let cube = meshes.add(&TriMesh::cuboid(Vec3::splat(0.1))).unwrap();
    let near = Affine3A::from_translation(Vec3::new(0.0, 0.0, 0.5));
    let far = Affine3A::from_translation(Vec3::new(0.02, 0.0, 0.6));
    let instances = [
        Instance { view: 0, mesh: cube, id: 2, cam_T_mesh: far },
        Instance { view: 0, mesh: cube, id: 1, cam_T_mesh: near },
        Instance { view: 1, mesh: cube, id: 3, cam_T_mesh: far },
    ];
    for backend in backends() {
        let renders = raster::rasterize(&backend, &CAMERA, 3, &meshes, &instances).unwrap();
        let (i, j) = (80, 60); // on the optical axis
        assert_eq!(renders.id_at(0, i, j), 1, "{backend:?}");
        assert!((renders.depth_at(0, i, j) - 0.45).abs() < 1e-5);
        assert_eq!(renders.id_at(1, i, j), 3);
        assert!((renders.depth_at(1, i, j) - 0.55).abs() < 1e-5);
        assert_eq!(renders.id_at(0, 0, 0), 0, "background");
        assert_eq!(renders.depth_at(0, 0, 0), 0.0);
        assert!(renders.ids[2 * 160 * 120..].iter().all(|&id| id == 0), "view 2 is empty");
        // The far cube shows where the near one does not cover it.
        assert!(renders.ids[..160 * 120].contains(&2));
    }
}

#[test]
fn raster_gpu_matches_cpu_twin_on_random_scenes() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(17);
    let mut meshes = MeshSet::new();
    let shapes = [
        meshes.add(&TriMesh::sphere(0.05, 32)).unwrap(),
        meshes.add(&TriMesh::cuboid(Vec3::new(0.08, 0.03, 0.05))).unwrap(),
        meshes.add(&TriMesh::capsule(0.02, 0.06, 24)).unwrap(),
        meshes.add(&TriMesh::cylinder(0.03, 0.1, 40)).unwrap(),
    ];
    let views = 12;
    let mut instances = Vec::new();
    for view in 0..views {
        for k in 0..5 {
            let rotation = Quat::from_euler(
                vm_engine::glam::EulerRot::XYZ,
                rng.uniform(-3.0, 3.0),
                rng.uniform(-3.0, 3.0),
                rng.uniform(-3.0, 3.0),
            );
            let translation = Vec3::new(rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.3, 0.9));
            instances.push(Instance {
                view,
                mesh: shapes[rng.below(shapes.len())],
                id: 1 + k,
                cam_T_mesh: Affine3A::from_rotation_translation(rotation, translation),
            });
        }
    }
    let cpu = raster::rasterize(&vm_engine::Backend::Cpu, &CAMERA, views, &meshes, &instances).unwrap();
    let got = raster::rasterize(&gpu, &CAMERA, views, &meshes, &instances).unwrap();
    let covered = cpu.depth.iter().filter(|&&d| d > 0.0).count();
    let mut coverage_mismatch = 0;
    let mut id_mismatch = 0;
    for (k, (g, c)) in got.depth.iter().zip(&cpu.depth).enumerate() {
        match (*g > 0.0, *c > 0.0) {
            (true, true) => {
                // Tolerance: f32 projection and interpolation may round differently by a few ulps.
                assert!((g - c).abs() <= 1e-5 * c.max(1.0), "pixel {k}: {g} vs {c}");
                id_mismatch += usize::from(got.ids[k] != cpu.ids[k]);
            }
            (false, false) => assert_eq!(got.ids[k], 0),
            _ => coverage_mismatch += 1,
        }
    }
    assert!(covered > 10_000, "scene too sparse: {covered}");
    // Only pixels whose centre lies within rounding of a triangle edge may differ.
    assert!(coverage_mismatch * 1000 <= covered, "{coverage_mismatch} of {covered} covered pixels differ");
    assert!(id_mismatch * 1000 <= covered, "{id_mismatch} ids differ");
}

#[test]
fn raster_rejects_bad_input() {
    let mut meshes = MeshSet::new();
    let cube = meshes.add(&TriMesh::cuboid(Vec3::ONE)).unwrap();
    let cpu = vm_engine::Backend::Cpu;
    let at = |view, id| Instance { view, mesh: cube, id, cam_T_mesh: Affine3A::from_translation(Vec3::Z * 3.0) };
    let nan_camera = Camera { fx: f32::NAN, ..CAMERA };
    assert!(matches!(
        raster::rasterize(&cpu, &nan_camera, 1, &meshes, &[at(0, 1)]).unwrap_err(),
        Error::InvalidValue { .. }
    ));
    let err = raster::rasterize(&cpu, &CAMERA, 1, &meshes, &[at(1, 1)]).unwrap_err();
    assert_eq!(err.to_string(), "instance 0: view 1 of 1");
    let err = raster::rasterize(&cpu, &CAMERA, 1, &meshes, &[at(0, 0)]).unwrap_err();
    assert!(err.to_string().contains("id 0"), "{err}");
    let err = meshes.add(&TriMesh::default()).unwrap_err();
    assert!(err.to_string().contains("no triangle of positive area"), "{err}");
    let empty = Camera { width: 0, ..CAMERA };
    assert!(matches!(raster::rasterize(&cpu, &empty, 1, &meshes, &[]).unwrap_err(), Error::Empty { .. }));
}
