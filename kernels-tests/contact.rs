//! Contact maps: GPU against the CPU twin, gradients against finite differences, literal cases,
//! bad input.

use vm_engine::Backend;
use vm_engine::glam::Vec3;
use vm_engine::kernels::contact::{ContactMaps, ContactModel, ContactSet, contact_maps};
use vm_engine::rng::Rng;

use crate::common::{backends, close, gpu};

type Pair = (Vec<Vec3>, Vec<Vec3>, Vec<Vec3>);

/// Grasp-like pairs (hand points, object points, object normals): object points on a 4 cm sphere
/// with outward normals, hand points in a shell from 3 mm inside to 1 cm outside over a
/// hemisphere; sizes need not be multiples of 64.
fn grasp_pairs(pairs: usize, hand: usize, object: usize, seed: u64) -> Vec<Pair> {
    let mut rng = Rng::new(seed);
    let direction = |rng: &mut Rng| loop {
        let v = Vec3::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
        if v.length() > 0.1 && v.length() < 1.0 {
            return v.normalize();
        }
    };
    (0..pairs)
        .map(|_| {
            let normals: Vec<Vec3> = (0..object).map(|_| direction(&mut rng)).collect();
            let points: Vec<Vec3> = normals.iter().map(|n| *n * 0.04).collect();
            let hand_points: Vec<Vec3> = (0..hand)
                .map(|_| {
                    let mut d = direction(&mut rng);
                    d.z = d.z.abs();
                    d * (0.04 + rng.uniform(-0.003, 0.01))
                })
                .collect();
            (hand_points, points, normals)
        })
        .collect()
}

fn set_of(pairs: &[Pair]) -> ContactSet {
    let mut set = ContactSet::new();
    for (hand, object, normals) in pairs {
        set.push(hand, object, normals).unwrap();
    }
    set
}

fn assert_maps_agree(gpu: &ContactMaps, cpu: &ContactMaps) {
    for (g, c) in gpu.hand.iter().chain(&gpu.object).zip(cpu.hand.iter().chain(&cpu.object)) {
        // A near tie between two nearest points may pick differently; then both distances agree.
        if g.nearest != c.nearest {
            assert!(close(g.distance, c.distance), "{g:?} vs {c:?}");
            continue;
        }
        assert!(
            close(g.contact, c.contact) && close(g.distance, c.distance) && close(g.penetration, c.penetration),
            "{g:?} vs {c:?}"
        );
        for k in 0..3 {
            // Gradients reach 1/radius (10³ per metre): compare relative to that scale.
            assert!((g.gradient[k] - c.gradient[k]).abs() <= 1e-3 * (1.0 + c.gradient[k].abs()), "{g:?} vs {c:?}");
        }
    }
}

#[test]
fn contact_gpu_matches_the_cpu_twin_for_both_models() {
    let Some(gpu) = gpu() else { return };
    for (pairs, hand, object) in [(1, 1, 1), (3, 101, 257), (17, 800, 130)] {
        let set = set_of(&grasp_pairs(pairs, hand, object, 7 + pairs as u64));
        for model in [ContactModel::CONTACTOPT, ContactModel::Linear { radius: 0.005 }] {
            let cpu = contact_maps(&Backend::Cpu, &set, &model).unwrap();
            let on_gpu = contact_maps(&gpu, &set, &model).unwrap();
            assert_eq!(cpu.hand.len(), pairs * hand);
            assert_eq!(cpu.object.len(), pairs * object);
            assert_maps_agree(&on_gpu, &cpu);
        }
    }
}

#[test]
fn contact_gradients_match_finite_differences() {
    let pair = grasp_pairs(1, 60, 200, 3).remove(0);
    let set = set_of(std::slice::from_ref(&pair));
    for model in
        [ContactModel::Capsule { top: 0.0005, bottom: -0.001, radius: 0.002 }, ContactModel::Linear { radius: 0.008 }]
    {
        let maps = contact_maps(&Backend::Cpu, &set, &model).unwrap();
        let mut checked = 0;
        for (i, contact) in maps.hand.iter().enumerate() {
            if contact.contact <= 0.0 || contact.contact >= 1.0 {
                continue;
            }
            // Move hand point i along each axis; its nearest object point must stay the same.
            let h = 1e-6f32;
            for axis in 0..3 {
                let value_at = |delta: f32| {
                    let mut moved = pair.clone();
                    moved.0[i][axis] += delta;
                    let m = contact_maps(&Backend::Cpu, &set_of(&[moved]), &model).unwrap();
                    (m.hand[i].contact, m.hand[i].nearest)
                };
                let ((plus, n1), (minus, n2)) = (value_at(h), value_at(-h));
                if n1 != contact.nearest || n2 != contact.nearest {
                    continue;
                }
                let numeric = (plus - minus) / (2.0 * h);
                let analytic = contact.gradient[axis];
                assert!(
                    (numeric - analytic).abs() <= 2e-2 * analytic.abs().max(10.0),
                    "point {i} axis {axis}: {numeric} vs {analytic}"
                );
                checked += 1;
            }
        }
        assert!(checked > 20, "{model:?}: only {checked} gradients checked");
    }
}

#[test]
fn contact_literal_cases() {
    for backend in backends() {
        let mut set = ContactSet::new();
        // One object point at the origin with normal +z; hand points along +z and one inside.
        let hand = [
            Vec3::new(0.0, 0.0, 0.003),
            Vec3::new(0.0, 0.0, 0.0004),
            Vec3::new(0.0, 0.0, -0.002),
            Vec3::new(0.004, 0.0, 0.0),
        ];
        set.push(&hand, &[Vec3::ZERO], &[Vec3::Z]).unwrap();
        let maps = contact_maps(&backend, &set, &ContactModel::CONTACTOPT).unwrap();
        // 3 mm above: 2.5 mm from the axis top (0.5 mm) → s = 2.5, contact 1 / 2.5001.
        assert!(close(maps.hand[0].contact, 1.0 / 2.5001), "{:?}", maps.hand[0]);
        assert!(close(maps.hand[0].penetration, 0.003));
        assert!(maps.hand[0].gradient[2] < 0.0, "moving away lowers contact");
        // On the axis: inside the capsule.
        assert_eq!(maps.hand[1].contact, 1.0);
        // Below the surface: penetration −2 mm.
        assert!(close(maps.hand[2].penetration, -0.002));
        // 4 mm sideways: s = 4, contact ≈ 0.25.
        assert!(close(maps.hand[3].contact, 1.0 / 4.0001), "{:?}", maps.hand[3]);
        // The object point's nearest hand point is the one 0.4 mm above it.
        assert_eq!((maps.object[0].nearest, maps.object[0].contact), (1, 1.0));
        // The f64 formula optimisers use agrees with the kernel.
        for (k, h) in hand.iter().enumerate() {
            let (value, gradient) = vm_engine::kernels::contact::contact_value(
                &ContactModel::CONTACTOPT,
                h.as_dvec3(),
                vm_engine::glam::DVec3::ZERO,
                vm_engine::glam::DVec3::Z,
            );
            assert!(close(value as f32, maps.hand[k].contact));
            for axis in 0..3 {
                assert!(
                    (gradient[axis] as f32 - maps.hand[k].gradient[axis]).abs()
                        <= 1e-3 * (1.0 + gradient[axis].abs() as f32)
                );
            }
        }
        let linear = contact_maps(&backend, &set, &ContactModel::Linear { radius: 0.005 }).unwrap();
        assert!(close(linear.hand[0].contact, 1.0 - 0.003 / 0.005));
        assert!(close(linear.hand[0].gradient[2], -1.0 / 0.005));
        assert_eq!(linear.hand[3].contact, 1.0 - 0.004 / 0.005);
    }
}

#[test]
fn contact_bad_input_is_refused() {
    let mut set = ContactSet::new();
    assert!(contact_maps(&Backend::Cpu, &set, &ContactModel::CONTACTOPT).unwrap_err().to_string().contains("empty"));
    assert!(set.push(&[], &[Vec3::ZERO], &[Vec3::Z]).is_err());
    assert!(set.push(&[Vec3::ZERO], &[Vec3::ZERO], &[]).unwrap_err().to_string().contains("normals"));
    let err = set.push(&[Vec3::new(f32::NAN, 0.0, 0.0)], &[Vec3::ZERO], &[Vec3::Z]).unwrap_err().to_string();
    assert!(err.contains("hand point 0"), "{err}");
    let err = set.push(&[Vec3::ZERO], &[Vec3::ZERO], &[Vec3::new(0.0, 0.0, 2.0)]).unwrap_err().to_string();
    assert!(err.contains("unit vector"), "{err}");
    set.push(&[Vec3::ZERO], &[Vec3::X], &[Vec3::X]).unwrap();
    assert!(contact_maps(&Backend::Cpu, &set, &ContactModel::Linear { radius: 0.0 }).is_err());
    assert!(
        contact_maps(&Backend::Cpu, &set, &ContactModel::Capsule { top: 0.001, bottom: 0.001, radius: 0.001 }).is_err()
    );
}

/// The host–device transfer counter behind the bench's `host_waits_per_item` and
/// `bytes_per_item`: one contact dispatch is one wait, uploads at least the points and normals,
/// reads back at least one record per point, and a repeat moves exactly as much again. On a
/// context of its own: the shared one counts the other tests' work too.
#[test]
fn transfer_counter_sees_each_upload_wait_and_read_back() {
    if gpu().is_none() {
        return;
    }
    let ctx = std::sync::Arc::new(vm_engine::gpu::GpuContext::new().unwrap());
    let backend = Backend::Gpu(ctx.clone());
    let (pairs, hand, object) = (2, 100, 300);
    let set = set_of(&grasp_pairs(pairs, hand, object, 3));
    let count = |backend: &Backend| {
        let before = ctx.transfers.snapshot();
        let maps = contact_maps(backend, &set, &ContactModel::CONTACTOPT).unwrap();
        (ctx.transfers.snapshot() - before, maps.hand.len() + maps.object.len())
    };
    let (moved, records) = count(&backend);
    assert_eq!(moved.waits, 1, "{moved:?}");
    assert!(moved.bytes_to_device >= (12 * pairs * (hand + 2 * object)) as u64, "{moved:?}");
    assert!(moved.bytes_from_device >= 16 * records as u64, "{moved:?}");
    assert_eq!(count(&backend).0, moved);
    // The CPU twin moves nothing.
    assert_eq!(count(&Backend::Cpu).0, Default::default());
}
