//! `shaders/multilateration.wgsl` ↔ `multilaterate_cpu`: points placed from their ranges agree
//! between the GPU and the CPU twin, for a batch of problems over several anchor sets, with rows
//! that do not fill a workgroup, and both give the points back.

use vm_engine::glam::Vec3;
use vm_engine::kernels::multilateration::{AnchorSet, RangeRows, multilaterate, multilaterate_cpu};
use vm_engine::rng::Rng;

use crate::common::backends;

fn cloud(count: usize, axes: Vec3, centre: Vec3, rng: &mut Rng) -> Vec<Vec3> {
    (0..count)
        .map(|_| centre + Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32).normalize() * axes)
        .collect()
}

#[test]
fn multilateration_agrees_between_backends() {
    let mut rng = Rng::new(11);
    let objects = [
        cloud(512, Vec3::new(0.04, 0.03, 0.05), Vec3::ZERO, &mut rng),
        cloud(300, Vec3::new(0.02, 0.06, 0.015), Vec3::new(0.1, -0.05, 0.02), &mut rng),
    ];
    let sets: Vec<AnchorSet> = objects.iter().map(|o| AnchorSet::new(o, "object").unwrap()).collect();
    // Rows per problem: a full 512-point robot cloud, and counts around the workgroup size.
    let shapes = [(0usize, 512usize), (1, 63), (0, 65), (1, 1), (1, 200)];
    let mut robots = Vec::new();
    let mut ranges = Vec::new();
    for &(set, rows) in &shapes {
        let robot: Vec<Vec3> = cloud(rows, Vec3::splat(0.07), Vec3::new(0.0, 0.0, 0.03), &mut rng);
        // 1 mm range noise: the two backends must agree on noisy (inconsistent) ranges too.
        let row: Vec<f32> = robot
            .iter()
            .flat_map(|r| objects[set].iter().map(|a| r.distance(*a)).collect::<Vec<_>>())
            .map(|d| (d as f64 + 0.001 * rng.normal()).max(0.0) as f32)
            .collect();
        robots.push(robot);
        ranges.push(row);
    }
    let problems: Vec<RangeRows> =
        shapes.iter().zip(&ranges).map(|(&(set, _), r)| RangeRows { anchors: set, ranges: r }).collect();
    let reference = multilaterate_cpu(&sets, &problems).unwrap();
    for (placed, robot) in reference.iter().zip(&robots) {
        let mean = placed.iter().zip(robot).map(|(a, b)| a.distance(*b)).sum::<f32>() / robot.len() as f32;
        assert!(mean < 1e-3, "CPU twin: mean error {mean} m under 1 mm range noise");
    }
    for backend in backends() {
        let got = multilaterate(&backend, &sets, &problems).unwrap();
        assert_eq!(got.len(), reference.len());
        for (p, (a, b)) in reference.iter().zip(&got).enumerate() {
            assert_eq!(a.len(), b.len(), "problem {p}");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!(x.distance(*y) <= 2e-6, "problem {p}, point {i}: {x} vs {y} on {backend:?}");
            }
        }
    }
}
