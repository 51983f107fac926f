//! `shaders/kinematics.wgsl` ↔ `src/kernels/kinematics.rs`: batched forward kinematics and point
//! placement, against each other and against the f64 model.

use std::path::Path;
use std::sync::Arc;

use vm_engine::Error;
use vm_engine::glam::{DQuat, DVec3, Vec3};
use vm_engine::kernels::kinematics::{self, KinematicTable, LinkPose, PointOnLink};
use vm_engine::rng::Rng;
use vm_engine::robot::{LoadOptions, RobotModel, SurfaceOptions};

use crate::common::{backends, gpu};

/// A two-finger gripper with every joint kind: revolute, continuous, prismatic, fixed, a mimic
/// chain, primitives of every type.
const GRIPPER: &str = r#"<robot name="gripper">
  <link name="palm"><visual><geometry><box size="0.08 0.06 0.02"/></geometry></visual></link>
  <link name="slide"><visual><origin xyz="0 0 0.01"/><geometry><cylinder radius="0.01" length="0.02"/></geometry></visual></link>
  <link name="f1a"><visual><origin xyz="0 0 0.02" rpy="0 0 0"/><geometry><capsule radius="0.008" length="0.03"/></geometry></visual></link>
  <link name="f1b"><visual><origin xyz="0 0 0.015"/><geometry><sphere radius="0.009"/></geometry></visual></link>
  <link name="f2a"><visual><origin xyz="0 0 0.02"/><geometry><box size="0.015 0.015 0.04"/></geometry></visual></link>
  <link name="f2b"><collision><origin xyz="0 0 0.01"/><geometry><box size="0.012 0.012 0.02"/></geometry></collision></link>
  <link name="tip"/>
  <joint name="lift" type="prismatic"><parent link="palm"/><child link="slide"/><origin xyz="0 0 0.01"/><axis xyz="0 0 1"/><limit lower="0" upper="0.02" effort="1" velocity="1"/></joint>
  <joint name="spin" type="continuous"><parent link="slide"/><child link="f1a"/><origin xyz="0.03 0 0.02" rpy="0.1 0.2 0.3"/><axis xyz="0 1 0"/></joint>
  <joint name="curl" type="revolute"><parent link="f1a"/><child link="f1b"/><origin xyz="0 0 0.04"/><axis xyz="1 1 0"/><limit lower="-1" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="mirror" type="revolute"><parent link="palm"/><child link="f2a"/><origin xyz="-0.03 0 0.02"/><axis xyz="0 -1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/><mimic joint="curl" multiplier="0.8" offset="0.05"/></joint>
  <joint name="mirror_tip" type="revolute"><parent link="f2a"/><child link="f2b"/><origin xyz="0 0 0.04"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/><mimic joint="mirror" multiplier="1.2"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="f1b"/><child link="tip"/><origin xyz="0 0 0.03"/></joint>
</robot>"#;

fn gripper(floating_wrist: bool) -> RobotModel {
    RobotModel::from_urdf_str(
        GRIPPER,
        Path::new("gripper.urdf"),
        Path::new("."),
        &LoadOptions { floating_wrist, ..Default::default() },
    )
    .unwrap()
}

fn models() -> Vec<RobotModel> {
    let wrist = LoadOptions { floating_wrist: true, ..Default::default() };
    let mut all = vec![gripper(false), gripper(true)];
    all.extend(["leap", "inspire"].map(|name| vm_engine::robot::Hand::bundled(name, &wrist).unwrap().model));
    let hands = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/hands");
    if hands.is_dir() {
        let mut options = LoadOptions { floating_wrist: true, ..Default::default() };
        let _ = options.packages.insert("handright01091".into(), hands.join("inspire_hand"));
        all.push(RobotModel::load(&hands.join("leap_hand/leap_hand_right.urdf"), &options).unwrap());
        all.push(RobotModel::load(&hands.join("inspire_hand/inspire_hand_right.urdf"), &options).unwrap());
    }
    all
}

fn random_configurations(model: &RobotModel, count: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let limits = model.actuated_limits();
    (0..count)
        .flat_map(|_| {
            limits.iter().map(|&(lo, hi)| rng.uniform(lo.max(-3.0) as f32, hi.min(3.0) as f32)).collect::<Vec<_>>()
        })
        .collect()
}

fn close3(a: &[f32], b: &[f32], tolerance: f32) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tolerance)
}

/// Quaternions q and −q are the same rotation.
fn same_rotation(a: [f32; 4], b: [f32; 4], tolerance: f32) -> bool {
    let dot: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    (1.0 - dot.abs()) <= tolerance
}

#[test]
fn kinematics_cpu_twin_matches_the_f64_model() {
    for model in models() {
        let table = KinematicTable::new(&model);
        let configs = random_configurations(&model, 50, 1);
        let poses = kinematics::forward_kinematics(&vm_engine::Backend::Cpu, &table, &configs).unwrap();
        for (b, q) in configs.chunks(model.actuated_len()).enumerate() {
            let q64: Vec<f64> = q.iter().map(|&v| f64::from(v)).collect();
            let want = model.forward(&q64);
            for (l, pose) in want.iter().enumerate() {
                let got = poses[b * model.links.len() + l];
                let t = pose.translation.as_vec3().to_array();
                assert!(
                    close3(&got.translation[..3], &t, 2e-5),
                    "{} link {l}: {:?} vs {t:?}",
                    model.name,
                    got.translation
                );
                let r = DQuat::from_mat3(&pose.matrix3).as_quat().to_array();
                assert!(same_rotation(got.rotation, r, 1e-5), "{} link {l} rotation", model.name);
            }
        }
    }
}

#[test]
fn kinematics_literal_prismatic_and_revolute_poses_on_every_backend() {
    let model = gripper(false);
    let table = KinematicTable::new(&model);
    // lift 0.02, everything else 0: the slide link is 0.01 + 0.02 above the palm.
    let mut q = vec![0f32; model.actuated_len()];
    q[0] = 0.02;
    for backend in backends() {
        let poses = kinematics::forward_kinematics(&backend, &table, &q).unwrap();
        let slide = poses[model.link_index("slide").unwrap()];
        assert!(close3(&slide.translation[..3], &[0.0, 0.0, 0.03], 1e-7), "{backend:?}: {slide:?}");
        assert!(same_rotation(slide.rotation, [0.0, 0.0, 0.0, 1.0], 1e-7));
    }
}

#[test]
fn kinematics_gpu_matches_cpu_twin() {
    let Some(gpu) = gpu() else { return };
    for model in models() {
        let table = KinematicTable::new(&model);
        for count in [1, 63, 1000] {
            let configs = random_configurations(&model, count, 7 + count as u64);
            let cpu: Vec<LinkPose> =
                kinematics::forward_kinematics(&vm_engine::Backend::Cpu, &table, &configs).unwrap();
            let got = kinematics::forward_kinematics(&gpu, &table, &configs).unwrap();
            for (k, (g, c)) in got.iter().zip(&cpu).enumerate() {
                // Tolerance: f32 with sin/cos that may differ by a few ulps between backends.
                assert!(close3(&g.translation, &c.translation, 1e-5), "{} pose {k}: {g:?} vs {c:?}", model.name);
                assert!(same_rotation(g.rotation, c.rotation, 1e-5), "{} pose {k}", model.name);
            }
        }
    }
}

#[test]
fn kinematics_points_gpu_matches_cpu_and_the_model() {
    for model in models() {
        let table = KinematicTable::new(&model);
        let points: Arc<Vec<PointOnLink>> =
            model.surface_points(&SurfaceOptions { count: 300, ..Default::default() }).unwrap();
        assert_eq!(points.len(), 300);
        let configs = random_configurations(&model, 37, 3);
        let cpu = kinematics::hand_points(&vm_engine::Backend::Cpu, &table, &configs, &points).unwrap();
        // Against the f64 model for the first configuration.
        let q64: Vec<f64> = configs[..model.actuated_len()].iter().map(|&v| f64::from(v)).collect();
        let poses = model.forward(&q64);
        for (i, p) in points.iter().enumerate() {
            let want = poses[p.link as usize].transform_point3(DVec3::from_array(p.position.map(f64::from))).as_vec3();
            assert!(close3(&cpu.positions[i][..3], &want.to_array(), 2e-5), "{} point {i}", model.name);
            let n = Vec3::from_slice(&cpu.normals[i][..3]);
            assert!((n.length() - 1.0).abs() < 1e-4, "normal {i} not unit: {n}");
        }
        for backend in backends().into_iter().skip(1) {
            let got = kinematics::hand_points(&backend, &table, &configs, &points).unwrap();
            assert!(
                got.positions.iter().zip(&cpu.positions).all(|(a, b)| close3(a, b, 1e-5)),
                "{}: positions",
                model.name
            );
            assert!(got.normals.iter().zip(&cpu.normals).all(|(a, b)| close3(a, b, 1e-5)), "{}: normals", model.name);
            // Placement alone, from poses computed on the CPU.
            let cpu_poses = kinematics::forward_kinematics(&vm_engine::Backend::Cpu, &table, &configs).unwrap();
            let placed = kinematics::place_points(&backend, &table, &cpu_poses, &points).unwrap();
            assert!(
                placed.positions.iter().zip(&cpu.positions).all(|(a, b)| close3(a, b, 1e-5)),
                "{}: place_points",
                model.name
            );
        }
    }
}

#[test]
fn kinematics_surface_points_are_cached_deterministic_and_on_every_link_with_geometry() {
    let model = gripper(false);
    let options = SurfaceOptions { count: 200, ..Default::default() };
    let a = model.surface_points(&options).unwrap();
    let b = model.surface_points(&options).unwrap();
    assert!(Arc::ptr_eq(&a, &b), "second call must come from the cache");
    let fresh = gripper(false).surface_points(&options).unwrap();
    assert_eq!(*a, *fresh, "same seed, same points");
    for link in ["palm", "slide", "f1a", "f1b", "f2a", "f2b"] {
        let index = model.link_index(link).unwrap() as u32;
        assert!(a.iter().any(|p| p.link == index), "no point on {link}");
    }
    assert!(!a.iter().any(|p| p.link == model.link_index("tip").unwrap() as u32));
}

#[test]
fn kinematics_reject_bad_input() {
    let model = gripper(false);
    let table = KinematicTable::new(&model);
    let cpu = vm_engine::Backend::Cpu;
    let err = kinematics::forward_kinematics(&cpu, &table, &[0.0; 5]).unwrap_err();
    assert!(matches!(err, Error::ShapeMismatch { got: 5, .. }), "{err}");
    let mut q = vec![0f32; 2 * model.actuated_len()];
    q[model.actuated_len() + 1] = f32::NAN;
    let err = kinematics::forward_kinematics(&cpu, &table, &q).unwrap_err();
    assert_eq!(err.to_string(), "configuration 1, joint 1: NaN is not finite");
    let bad_point = [PointOnLink::new(99, [0.0; 3], [0.0, 0.0, 1.0])];
    let err = kinematics::hand_points(&cpu, &table, &vec![0f32; model.actuated_len()], &bad_point).unwrap_err();
    assert!(err.to_string().contains("point 0: link 99"), "{err}");
    let err = kinematics::hand_points(&cpu, &table, &vec![0f32; model.actuated_len()], &[]).unwrap_err();
    assert!(matches!(err, Error::Empty { .. }));
}
