//! Our hand-written geometry against parry's (dimforge; the f64 build of the version rapier
//! uses) on the bundled objects and, where `../shared` has them, YCB meshes: the simulator's
//! signed distance grid at its nodes (exact distances within its band), and mesh mass properties.
//! The grid stays ours because its lookups are the simulator's hot loop (a trilinear read per
//! hand point and substep); parry is the reference it must agree with.

use glam::DVec3;
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::{TriMesh as ParryMesh, TriMeshFlags};
use vm_engine::geom::TriMesh;

fn meshes() -> Vec<(String, TriMesh)> {
    let mut out: Vec<(String, TriMesh)> = vec![("box".into(), TriMesh::cuboid(glam::Vec3::new(0.1, 0.2, 0.3)))];
    out.extend(
        vm_engine::geom::objects::bundled_objects()
            .unwrap()
            .into_iter()
            .filter(|o| {
                ["soup_can", "mug", "bowl", "tennis_ball", "cracker_box", "glasses_case"].contains(&o.name.as_str())
            })
            .map(|o| (o.name, o.mesh)),
    );
    let ycb = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/objects/ycb/YcbBanana");
    if ycb.is_dir() {
        out.push(("YcbBanana".into(), vm_engine::sim::objects::load_mesh(ycb.to_str().unwrap()).unwrap()));
    }
    out
}

fn parry_mesh(mesh: &TriMesh) -> ParryMesh {
    let vertices: Vec<DVec3> = mesh.vertices.iter().map(|v| v.as_dvec3()).collect();
    ParryMesh::with_flags(vertices, mesh.triangles.clone(), TriMeshFlags::ORIENTED).unwrap()
}

/// The closed parts of `mesh`, each as a parry mesh.
fn parry_parts(mesh: &TriMesh) -> Vec<ParryMesh> {
    vm_engine::geom::convex::closed_part_triangles(mesh)
        .into_iter()
        .map(|triangles| parry_mesh(&TriMesh { vertices: mesh.vertices.clone(), triangles }))
        .collect()
}

/// Every grid node within the band (where the grid stores exact distances) holds parry's signed
/// distance (pseudo-normal sign) to 1e-6 m; nodes farther outside are clamped to the band, nodes
/// deeper inside hold the chamfer-carried depth, within 5 % of parry's.
#[test]
fn parry_signed_distances_agree_with_the_grid_inside_its_band() {
    for (name, mesh) in meshes() {
        // The distance to the nearest triangle from the whole mesh; inside from its closed parts
        // (pseudo-normal sign per part): the bundled mug and bowl are unions of overlapping closed
        // parts, where one mesh's pseudo-normals call a point inside the handle but near the
        // body's buried wall outside. Our grid's winding numbers count the union right.
        let parry = parry_mesh(&mesh);
        let parts = parry_parts(&mesh);
        let grid = vm_engine::geom::sdf::SdfGrid::from_mesh(&mesh, 0.002, 0.01, &name).unwrap();
        let [nx, ny, nz] = grid.dims();
        let (origin, cell, band) = (grid.origin().as_dvec3(), f64::from(grid.cell()), f64::from(grid.band()));
        let values = grid.values();
        let (mut checked, mut worst) = (0usize, 0.0f64);
        // Every 7th node (a prime stride covers every residue of the axes).
        for index in (0..values.len()).step_by(7) {
            let (i, j, k) = (index % nx, (index / nx) % ny, index / (nx * ny));
            assert!(k < nz);
            let p = origin + cell * DVec3::new(i as f64, j as f64, k as f64);
            let projection = parry.project_local_point(p, false);
            let distance = p.distance(projection.point);
            let inside = parts.iter().any(|part| part.project_local_point(p, false).is_inside);
            let signed = if inside { -distance } else { distance };
            let stored = f64::from(values[index]);
            if signed.abs() < band - 1e-4 {
                worst = worst.max((stored - signed).abs());
                checked += 1;
                assert!((stored - signed).abs() < 1e-6, "{name}: node {p}: grid {stored}, parry {signed}");
            } else if signed > band + 1e-4 {
                assert!(
                    (stored - band).abs() < 1e-6,
                    "{name}: node {p} outside: grid {stored} (clamped), parry {signed}"
                );
            } else if signed < -band - 1e-4 {
                // Deeper inside, the grid carries depth inwards by chamfer sweeps: a few per cent.
                assert!(
                    stored <= -band + 1e-6 && (stored - signed).abs() < 0.05 * signed.abs(),
                    "{name}: node {p} deep inside: grid {stored}, parry {signed}"
                );
            }
        }
        eprintln!("{name}: {checked} nodes within the band, worst difference {worst:.2e} m");
        assert!(checked > 500, "{name}: only {checked} nodes near the surface");
    }
}

/// Volume, centre of mass and the sum of the principal moments of inertia agree with parry's to
/// 1e-9 relative, each moment to 1e-8. The tensor's axes are not compared: parry 0.31's principal
/// frame from `from_trimesh` is wrong on these meshes (it puts the soup can's axis of symmetry
/// along x though the can stands along z, and drops the mug's x–z product of inertia), so its
/// `reconstruct_inertia_matrix` is no reference; the axes are checked against closed forms in
/// `geom::shapes`' tests (a box, a shifted cylinder).
#[test]
fn parry_mass_properties_agree_with_ours() {
    for (name, mesh) in meshes() {
        let ours = vm_engine::geom::shapes::mass_properties(&mesh);
        let vertices: Vec<DVec3> = mesh.vertices.iter().map(|v| v.as_dvec3()).collect();
        let theirs = parry3d_f64::mass_properties::MassProperties::from_trimesh(1.0, &vertices, &mesh.triangles);
        let relative = |a: f64, b: f64, scale: f64| (a - b).abs() / scale;
        assert!(
            relative(ours.volume, theirs.mass(), ours.volume) < 1e-9,
            "{name}: volume {} vs {}",
            ours.volume,
            theirs.mass()
        );
        let size = mesh.bounds().1.as_dvec3().distance(mesh.bounds().0.as_dvec3());
        assert!(
            ours.centre.distance(theirs.local_com) / size < 1e-9,
            "{name}: centre {} vs {}",
            ours.centre,
            theirs.local_com
        );
        let mut principal: Vec<f64> = theirs.inv_principal_inertia.to_array().map(|v| 1.0 / v).to_vec();
        principal.sort_by(f64::total_cmp);
        let (mut moments, _) =
            vm_engine::linalg::symmetric_eigen(&ours.inertia_per_density.transpose().to_cols_array(), 3);
        moments.sort_by(f64::total_cmp);
        let scale = principal[2];
        let trace = |m: &[f64]| m.iter().sum::<f64>();
        assert!(relative(trace(&moments), trace(&principal), scale) < 1e-9, "{name}: {moments:?} vs {principal:?}");
        // Each moment to 1e-8: where two coincide, rounding in the off-diagonal sums (1e-15 on
        // moments of 4e-7 for the soup can) splits them by a few 1e-9 in either code.
        for (a, b) in moments.iter().zip(&principal) {
            assert!(relative(*a, *b, scale) < 1e-8, "{name}: principal moments {moments:?} vs {principal:?}");
        }
        eprintln!("{name}: volume {:.3e} m³, centre and principal moments agree", ours.volume);
    }
}
