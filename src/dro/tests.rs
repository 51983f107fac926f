use glam::{DVec3, Vec3};

use super::*;
use crate::rng::Rng;
use crate::robot::{Hand, LoadOptions, wrist_pose, wrist_values};

fn floating(name: &str) -> Hand {
    Hand::bundled(name, &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap()
}

/// A random grasp-like configuration: the wrist anywhere within 5 cm turned any way, the
/// fingers anywhere within their limits.
fn random_configuration(model: &crate::robot::RobotModel, rng: &mut Rng) -> Vec<f64> {
    let mut q: Vec<f64> = model
        .actuated_limits()
        .iter()
        .map(|&(lo, hi)| if lo.is_finite() && hi.is_finite() { lo + (hi - lo) * rng.next_f64() } else { 0.0 })
        .collect();
    let wrist = model.wrist_indices().unwrap();
    let turn = glam::DQuat::from_scaled_axis(
        DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize() * (std::f64::consts::PI * rng.next_f64()),
    );
    let t = DVec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.03;
    for (index, value) in wrist.iter().zip(wrist_values(&glam::DAffine3::from_rotation_translation(turn, t))) {
        q[*index] = value;
    }
    q
}

#[test]
fn joint_fit_recovers_configurations_from_their_own_link_positions() {
    for name in ["leap", "inspire"] {
        let hand = floating(name);
        let model = &hand.model;
        let cloud = RobotCloud::new(model, 512).unwrap();
        let mut rng = Rng::new(21);
        let mut worst = 0.0f64;
        for trial in 0..12 {
            let truth = random_configuration(model, &mut rng);
            let predicted = cloud.posed(model, &truth);
            let start = initial_configuration(model, &mut rng);
            let fit = fit_grasp(model, &cloud, &predicted, &start, &JointFitOptions::default()).unwrap();
            let (fitted, wanted) = (model.forward(&fit.q), model.forward(&truth));
            for (link, _) in &cloud.links {
                let error = fitted[*link].translation.distance(wanted[*link].translation);
                assert!(error <= 2e-3, "{name}, trial {trial}, link {}: {:.2} mm", model.links[*link].name, 1e3 * error);
                worst = worst.max(error);
            }
            // Every point of the cloud lands where it was.
            let placed = cloud.posed(model, &fit.q);
            let point_error = placed.iter().zip(&predicted).map(|(a, b)| a.distance(*b)).fold(0.0, f32::max);
            assert!(point_error <= 3e-3, "{name}, trial {trial}: a point {:.2} mm off", 1e3 * point_error);
        }
        eprintln!("{name}: worst link error {:.3} mm", 1e3 * worst);
    }
}

#[test]
fn link_poses_are_rigid_fits_of_each_links_points() {
    let hand = floating("leap");
    let cloud = RobotCloud::new(&hand.model, 512).unwrap();
    let mut rng = Rng::new(2);
    let q = random_configuration(&hand.model, &mut rng);
    let poses = link_poses(&cloud, &cloud.posed(&hand.model, &q)).unwrap();
    let truth = hand.model.forward(&q);
    assert!(!poses.is_empty());
    for (link, pose) in poses {
        assert!(pose.translation.distance(truth[link].translation) < 1e-5);
        let angle = crate::geom::rotation_angle_between(
            glam::DQuat::from_mat3(&pose.matrix3.into()),
            glam::DQuat::from_mat3(&truth[link].matrix3.into()),
        );
        assert!(angle < 1e-4, "link {link}: {angle} rad");
    }
    let e = link_poses(&cloud, &vec![Vec3::ZERO; 10]).unwrap_err().to_string();
    assert!(e.contains("expected 512, got 10"), "{e}");
    let mut broken = cloud.posed(&hand.model, &q);
    broken[5].x = f32::NAN;
    assert!(link_poses(&cloud, &broken).unwrap_err().to_string().contains("predicted robot point 5"));
}

#[test]
fn the_initial_configuration_is_mostly_open_and_turned() {
    let hand = floating("inspire");
    let mut rng = Rng::new(3);
    let limits = hand.model.actuated_limits();
    let wrist = hand.model.wrist_indices().unwrap();
    for _ in 0..50 {
        let q = initial_configuration(&hand.model, &mut rng);
        for (i, (&v, &(lo, hi))) in q.iter().zip(&limits).enumerate() {
            if wrist.contains(&i) {
                continue;
            }
            let toward_lower = (hi - v) / (hi - lo);
            assert!((0.65 - 1e-9..=0.85 + 1e-9).contains(&toward_lower), "joint {i}: {toward_lower}");
        }
        let pose = wrist_pose([q[wrist[0]], q[wrist[1]], q[wrist[2]], q[wrist[3]], q[wrist[4]], q[wrist[5]]]);
        assert_eq!(pose.translation, DVec3::ZERO);
        assert!(q[wrist[5]].abs() <= std::f64::consts::FRAC_PI_2);
    }
}

#[test]
fn joint_fit_under_point_noise_stays_near_the_grasp() {
    // Multilaterated points carry about 0.5 mm of error from 2 mm range noise (the kernel's
    // tests); at 2 mm per point the fitted links stay within a few millimetres.
    for name in ["leap", "inspire"] {
        let hand = floating(name);
        let model = &hand.model;
        let cloud = RobotCloud::new(model, 512).unwrap();
        let mut rng = Rng::new(8);
        let mut errors = Vec::new();
        for _ in 0..8 {
            let truth = random_configuration(model, &mut rng);
            let noisy: Vec<Vec3> = cloud
                .posed(model, &truth)
                .iter()
                .map(|p| *p + Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32) * 0.002)
                .collect();
            let start = initial_configuration(model, &mut rng);
            let fit = fit_grasp(model, &cloud, &noisy, &start, &JointFitOptions::default()).unwrap();
            let (fitted, wanted) = (model.forward(&fit.q), model.forward(&truth));
            errors.extend(cloud.links.iter().map(|(l, _)| fitted[*l].translation.distance(wanted[*l].translation)));
        }
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        let worst = errors.iter().copied().fold(0.0, f64::max);
        eprintln!("{name}, 2 mm point noise: link error mean {:.2} mm, worst {:.2} mm", 1e3 * mean, 1e3 * worst);
        assert!(mean <= 1.5e-3 && worst <= 6e-3, "{name}: mean {:.2} mm, worst {:.2} mm", 1e3 * mean, 1e3 * worst);
    }
}
