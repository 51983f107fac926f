//! `shaders/posed_points.wgsl` ↔ `src/kernels/posed_points.rs`: points on bodies placed by
//! per-slot body poses (DemoGen's edited clouds).

use vm_engine::glam::{DAffine3, DQuat, DVec3, Vec3};
use vm_engine::kernels::posed_points::{BodyPoints, place, pose_rows};
use vm_engine::rng::Rng;

use crate::common::backends;

#[test]
fn posed_points_agree_with_the_reference_on_every_backend() {
    let mut rng = Rng::new(31);
    let bodies = 5;
    // 1000 points (not a multiple of the workgroup), 37 slots.
    let points: Vec<(u32, Vec3)> = (0..1000)
        .map(|i| {
            ((i % bodies) as u32, Vec3::new(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.0, 0.2)))
        })
        .collect();
    let cloud = BodyPoints::new(&points, bodies).unwrap();
    let poses: Vec<DAffine3> = (0..37 * bodies)
        .map(|_| {
            let axis = DVec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5).normalize();
            DAffine3::from_rotation_translation(
                DQuat::from_axis_angle(axis, 6.0 * rng.next_f64()),
                DVec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64()),
            )
        })
        .collect();
    let rows: Vec<[[f32; 4]; 3]> = poses.iter().map(pose_rows).collect();
    for backend in backends() {
        let placed = place(&backend, &cloud, &rows).unwrap();
        assert_eq!(placed.len(), 37 * 1000 * 3);
        for slot in 0..37 {
            for (p, (body, local)) in points.iter().enumerate() {
                let want = poses[slot * bodies + *body as usize].transform_point3(local.as_dvec3());
                let at = (slot * 1000 + p) * 3;
                let got = DVec3::new(placed[at].into(), placed[at + 1].into(), placed[at + 2].into());
                assert!(got.distance(want) < 2e-6, "slot {slot} point {p}: {got} vs {want} on {backend:?}");
            }
        }
    }
    // Bad input: a body index past the slot's bodies, an empty cloud, poses not slots × bodies.
    assert!(BodyPoints::new(&[(5, Vec3::ZERO)], 5).unwrap_err().to_string().contains("body 5"));
    assert!(BodyPoints::new(&[], 5).is_err());
    assert!(BodyPoints::new(&[(0, Vec3::NAN)], 5).unwrap_err().to_string().contains("not finite"));
    assert!(place(&vm_engine::Backend::Cpu, &cloud, &rows[..7]).is_err());
}
