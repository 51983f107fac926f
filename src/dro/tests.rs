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
                assert!(
                    error <= 2e-3,
                    "{name}, trial {trial}, link {}: {:.2} mm",
                    model.links[*link].name,
                    1e3 * error
                );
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
            glam::DQuat::from_mat3(&pose.matrix3),
            glam::DQuat::from_mat3(&truth[link].matrix3),
        );
        assert!(angle < 1e-4, "link {link}: {angle} rad");
    }
    let e = link_poses(&cloud, &[Vec3::ZERO; 10]).unwrap_err().to_string();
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

#[cfg(feature = "learn")]
mod learned {
    use burn::tensor::{Device, Tensor, TensorData};

    use super::super::net::{DroConfig, DroNet, knn_indices};
    use super::super::train::{Sample, Trainer, multilaterate, prepare};
    use crate::kernels::multilateration::{AnchorSet, RangeRows, multilaterate_cpu};
    use crate::rng::Rng;

    fn tiny(points: usize) -> DroConfig {
        DroConfig {
            points,
            neighbours: 8,
            edge_widths: vec![16, 16],
            embedding: 16,
            heads: 2,
            feed_forward: 32,
            latent: 4,
            latent_neighbours: 8,
            head_hidden: [16, 8],
            robot_input: Default::default(),
        }
    }

    fn ball(count: usize, radius: f32, centre: [f32; 3], rng: &mut Rng) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        (0..count)
            .map(|_| {
                let v = glam::Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32).normalize();
                ((glam::Vec3::from(centre) + v * radius).to_array(), v.to_array())
            })
            .unzip()
    }

    fn sample(points: usize, rng: &mut Rng) -> Sample {
        let (object, object_normals) = ball(points, 0.03, [0.0; 3], rng);
        let robot_initial: Vec<[f32; 3]> = (0..points)
            .map(|_| [0.05 * rng.normal() as f32, 0.02 * rng.normal() as f32, 0.01 * rng.normal() as f32])
            .collect();
        let robot_target = robot_initial.iter().map(|p| [p[0], p[1] + 0.04, p[2] + 0.02]).collect();
        Sample { object, object_normals, robot_initial, robot_target }
    }

    #[test]
    fn knn_lists_the_nearest_other_points_in_order() {
        let points = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 2.5, 0.0]];
        assert_eq!(knn_indices(&points, 2), vec![1, 3, 0, 2, 1, 0, 0, 1]);
        // Fewer others than k: the farthest repeats.
        assert_eq!(knn_indices(&points[..2], 3), vec![1, 1, 1, 0, 0, 0]);
    }

    #[test]
    fn the_network_gives_a_non_negative_matrix_of_the_clouds_sizes() {
        let device = Device::flex();
        device.seed(1);
        let config = tiny(48);
        let model = DroNet::new(&config, &device);
        let mut rng = Rng::new(2);
        let samples = [sample(48, &mut rng), sample(48, &mut rng)];
        let batch = prepare(&samples, &config, &device).unwrap();
        let features = model.features(&batch.inputs, config.neighbours);
        let z = Tensor::<2>::zeros([2, config.latent], &device);
        let whole = model.distances((&features.0, &features.1), z.clone(), 0);
        assert_eq!(whole.dims(), [2, 48, 48]);
        let values = whole.clone().into_data().try_to_vec::<f32>().unwrap();
        assert!(values.iter().all(|v| v.is_finite() && *v >= 0.0));
        // Row blocks give the same matrix as all rows at once.
        let blocked = model.distances((&features.0, &features.1), z, 20).into_data().try_to_vec::<f32>().unwrap();
        for (a, b) in values.iter().zip(&blocked) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{a} vs {b}");
        }
    }

    #[test]
    fn multilateration_in_burn_matches_the_kernel() {
        let device = Device::flex();
        let mut rng = Rng::new(3);
        let config = tiny(64);
        let samples = [sample(64, &mut rng)];
        let batch = prepare(&samples, &config, &device).unwrap();
        let placed = multilaterate(batch.truth.clone(), &batch.anchors).into_data().try_to_vec::<f32>().unwrap();
        let anchors: Vec<glam::Vec3> = samples[0].object.iter().map(|p| glam::Vec3::from(*p)).collect();
        let set = AnchorSet::new(&anchors, "object").unwrap();
        let ranges = batch.truth.into_data().try_to_vec::<f32>().unwrap();
        let kernel = multilaterate_cpu(&[set], &[RangeRows { anchors: 0, ranges: &ranges }]).unwrap();
        for (i, (p, truth)) in kernel[0].iter().zip(&samples[0].robot_target).enumerate() {
            let q = glam::Vec3::new(placed[3 * i], placed[3 * i + 1], placed[3 * i + 2]);
            assert!(p.distance(q) < 2e-5, "point {i}: kernel {p}, burn {q}");
            assert!(q.distance(glam::Vec3::from(*truth)) < 1e-4, "point {i}: {q} vs truth {truth:?}");
        }
    }

    #[test]
    fn bad_batches_are_refused_with_the_sample_named() {
        let device = Device::flex();
        let mut rng = Rng::new(4);
        let config = tiny(32);
        let mut short = sample(32, &mut rng);
        short.robot_target.pop();
        let e = prepare(&[sample(32, &mut rng), short], &config, &device).err().unwrap().to_string();
        assert!(e.contains("sample 1: grasp robot cloud") && e.contains("expected 32, got 31"), "{e}");
        let mut broken = sample(32, &mut rng);
        broken.object[3][1] = f32::NAN;
        let e = prepare(&[broken], &config, &device).err().unwrap().to_string();
        assert!(e.contains("sample 0: object cloud, point 3"), "{e}");
        assert!(prepare(&[], &config, &device).err().unwrap().to_string().contains("is empty"));
    }

    #[test]
    fn the_cosine_schedule_falls_from_the_rate_to_a_hundredth_of_it() {
        use super::super::model::Schedule;
        let rates: Vec<f64> = (0..=100).map(|t| Schedule::Cosine.rate(2e-3, t, 100)).collect();
        assert!((rates[0] - 2e-3).abs() < 1e-12 && (rates[100] - 2e-5).abs() < 1e-12);
        assert!((rates[50] - 2e-3 * (0.01 + 0.99 * 0.5)).abs() < 1e-12);
        assert!(rates.windows(2).all(|w| w[1] < w[0]));
        assert_eq!(Schedule::Cosine.rate(2e-3, 500, 100), rates[100]);
        assert_eq!(Schedule::Constant.rate(1e-4, 77, 100), 1e-4);
    }

    #[test]
    fn the_wrist_input_does_not_depend_on_the_start_rotation() {
        use super::super::net::RobotInput;
        use super::super::{RobotCloud, initial_configuration};
        use crate::robot::{Hand, LoadOptions};
        use glam::Vec3;
        let hand = Hand::bundled("inspire", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
        let model = &hand.model;
        let cloud = RobotCloud::new(model, 64).unwrap();
        let mut rng = Rng::new(3);
        let a = initial_configuration(model, &mut rng);
        let mut b = a.clone();
        for i in model.wrist_indices().unwrap().into_iter().skip(3) {
            b[i] += 1.0;
        }
        let posed = |input: RobotInput, q: &[f64]| cloud.posed(model, &input.network_start(model, q));
        let gap = |x: Vec<Vec3>, y: Vec<Vec3>| x.iter().zip(&y).map(|(p, q)| p.distance(*q)).fold(0.0f32, f32::max);
        assert!(gap(posed(RobotInput::Wrist, &a), posed(RobotInput::Wrist, &b)) < 1e-6);
        assert!(gap(posed(RobotInput::Centred, &a), posed(RobotInput::Centred, &b)) > 0.01);
    }

    #[test]
    fn training_on_one_grasp_fits_its_matrix() {
        let mut rng = Rng::new(5);
        let config = tiny(48);
        let samples = [sample(48, &mut rng)];
        let mut trainer = Trainer::new(config, &Device::flex(), 6, 3e-3);
        let first = trainer.step(&samples).unwrap();
        let mut last = first;
        for _ in 0..150 {
            last = trainer.step(&samples).unwrap();
        }
        eprintln!(
            "one grasp: L1 {:.4} -> {:.4} m, total {:.4} -> {:.4}",
            first.distance, last.distance, first.total, last.total
        );
        assert!(last.distance < 0.3 * first.distance, "L1 {} -> {}", first.distance, last.distance);
        assert_eq!(trainer.steps, (151, 0));
        let _ = TensorData::new(vec![0.0f32], [1]);
    }

    /// A grasp-set file in a fresh `dir` with one Inspire grasp of the bundled mustard bottle
    /// from the grasp generator (not a `bad` one: those the dataset leaves out).
    fn one_grasp_file(dir: &std::path::Path) -> std::path::PathBuf {
        use crate::robot::{Hand, LoadOptions};
        let _ = std::fs::remove_dir_all(dir);
        std::fs::create_dir_all(dir).unwrap();
        let hand = Hand::bundled("inspire", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
        let sim_hand = crate::sim::SimHand::new(&hand.model, &hand.closing, crate::sim::CONTACT_POINTS).unwrap();
        let object = crate::sim::objects::load_object("mustard_bottle").unwrap();
        let closed = hand.model.configuration(&hand.closing).unwrap();
        let mut set =
            crate::sim::generate::grasp_set(&sim_hand, "inspire", &closed, &[("mustard_bottle".into(), &object)], 6, 7)
                .unwrap();
        set.grasps.retain(|g| g.label.as_deref() != Some("bad"));
        set.grasps.truncate(1);
        assert_eq!(set.grasps.len(), 1, "the generator gave only bad grasps");
        let file = dir.join("one.json");
        set.write(&file).unwrap();
        file
    }

    #[test]
    fn grasps_of_the_mirror_image_hand_are_reflected_with_their_objects() {
        use super::super::data::GraspDataset;
        let dir = std::env::temp_dir().join(format!("vm-engine-dro-mirror-{}", std::process::id()));
        let file = one_grasp_file(&dir);
        let right = GraspDataset::from_files(std::slice::from_ref(&file), "inspire", 32, 0, &[]).unwrap();
        let left = GraspDataset::from_files(std::slice::from_ref(&file), "inspire_left", 32, 0, &[]).unwrap();
        let m = glam::DMat3::from_diagonal(glam::DVec3::new(1.0, -1.0, 1.0));
        let (frames_right, frames_left) =
            (right.hand.model.forward(&right.grasps[0].q), left.hand.model.forward(&left.grasps[0].q));
        for (link, (r, l)) in frames_right.iter().zip(&frames_left).enumerate() {
            let expected = glam::DAffine3 { matrix3: m * r.matrix3 * m, translation: m * r.translation };
            let error = (glam::DMat4::from(expected) - glam::DMat4::from(*l))
                .to_cols_array()
                .iter()
                .fold(0.0f64, |e, v| e.max(v.abs()));
            assert!(error < 1e-9, "link {link}: {error}");
        }
        let (object_right, object_left) =
            (&right.objects[&right.grasps[0].object], &left.objects[&left.grasps[0].object]);
        assert!(left.grasps[0].object.ends_with("(mirrored)"));
        for (a, b) in object_right.pool.iter().zip(&object_left.pool).take(100) {
            assert_eq!((a.position.y, a.normal.y), (-b.position.y, -b.normal.y));
        }
        let e = GraspDataset::from_files(std::slice::from_ref(&file), "inspire", 32, 0, &["contactopt".to_string()])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("labelled contactopt"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn objects_are_told_apart_by_their_meshes_not_their_names() {
        use super::super::data::GraspDataset;
        use crate::sim::grasps::GraspSet;
        let dir = std::env::temp_dir().join(format!("vm-engine-dro-meshes-{}", std::process::id()));
        let file = one_grasp_file(&dir);
        let set = GraspSet::read(&file).unwrap();
        // Two videos' sets, each naming its own reconstruction "recon" (as `eval grasps` does).
        let mut files = Vec::new();
        for (video, object) in [("one", "mustard_bottle"), ("two", "soda_can")] {
            let folder = dir.join(video);
            std::fs::create_dir_all(&folder).unwrap();
            crate::io::write_obj(&folder.join("object.obj"), &crate::sim::objects::load_mesh(object).unwrap()).unwrap();
            let mut copy = set.clone();
            copy.grasps[0].object = "recon".into();
            copy.grasps[0].mesh = Some("object.obj".into());
            copy.grasps[0].label = Some("contactopt".into());
            let path = folder.join("grasps.json");
            copy.write(&path).unwrap();
            files.push(path);
        }
        let dataset = GraspDataset::from_files(&files, "inspire", 32, 0, &["contactopt".to_string()]).unwrap();
        assert_eq!((dataset.grasps.len(), dataset.objects.len()), (2, 2));
        let heights: Vec<f32> =
            dataset.objects.values().map(|o| o.pool.iter().map(|p| p.position.z).fold(f32::MIN, f32::max)).collect();
        assert!((heights[0] - heights[1]).abs() > 0.05, "two different meshes: {heights:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn models_and_grasp_sets_that_do_not_fit_are_refused_by_name() {
        use super::super::data::GraspDataset;
        use super::super::model::{DroModel, Schedule, TrainOptions, train};
        let dir = std::env::temp_dir().join(format!("vm-engine-dro-bad-model-{}", std::process::id()));
        let file = one_grasp_file(&dir);
        let config = tiny(32);
        let dataset = GraspDataset::from_files(std::slice::from_ref(&file), "inspire", config.points, 0, &[]).unwrap();
        let e = GraspDataset::from_files(std::slice::from_ref(&file), "leap", 32, 0, &[]).err().unwrap().to_string();
        assert!(e.contains("one.json") && e.contains("grasps of hand \"inspire\""), "{e}");
        let model_dir = dir.join("model");
        let options =
            TrainOptions { config, epochs: 1, batch: 1, learning_rate: 1e-3, schedule: Schedule::Constant, seed: 0 };
        let _ = train(&dataset, std::slice::from_ref(&file), &model_dir, &options, &Device::flex(), |_, _, _, _| {})
            .unwrap();
        let model = DroModel::read(&model_dir, &Device::flex()).unwrap();
        let objects = super::super::model::objects_for_prediction(&["mustard_bottle".to_string()], 0).unwrap();
        let short = vec![vec![vec![0.0; 3]]];
        let e = super::super::model::predict_from(&model, &crate::gpu::Backend::Cpu, &objects, &short, 1, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("DRO start 0"), "{e}");
        // A count beyond memory is refused before anything is allocated for it.
        let e = super::super::model::predict(&model, &crate::gpu::Backend::Cpu, &objects, usize::MAX / 2, 1, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--count × objects") && e.contains("half the memory available now"), "{e}");
        // So is a network batch whose pair tensors would not fit, before the network runs.
        let c = &model.info.config;
        let per_grasp = (c.points * c.points * (2 * c.head_hidden[0] + c.head_hidden[1]) * 4) as u64;
        let too_many = (crate::limits::allocation_limit() / per_grasp + 1) as usize;
        let starts = vec![vec![vec![0.0; model.hand.model.actuated_len()]; too_many]];
        let e = super::super::model::predict_from(&model, &crate::gpu::Backend::Cpu, &objects, &starts, too_many, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("DRO network batch (--batch grasps") && e.contains(&format!("= {too_many} ×")), "{e}");
        let json_path = model_dir.join("model.json");
        let json = std::fs::read_to_string(&json_path).unwrap();
        // Weights of another configuration than model.json says.
        std::fs::write(&json_path, json.replace("\"embedding\": 16", "\"embedding\": 24")).unwrap();
        let e = DroModel::read(&model_dir, &Device::flex()).err().unwrap().to_string();
        assert!(e.contains("weights.bpk") && e.contains("another configuration"), "{e}");
        // Not one of ours.
        std::fs::write(&json_path, json.replace("vm-engine dro model 1", "something else")).unwrap();
        let e = DroModel::read(&model_dir, &Device::flex()).err().unwrap().to_string();
        assert!(e.contains("model.json") && e.contains("this engine reads"), "{e}");
        std::fs::write(&json_path, "{ not json").unwrap();
        assert!(DroModel::read(&model_dir, &Device::flex()).err().unwrap().to_string().contains("model.json"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Issue 25's overfit criterion: trained on one grasp of one object, the grasps predicted
    /// from DRO's random starts have their links within 5 mm of it (the default robot input
    /// takes the start's rotation out, so these starts are clouds training has seen).
    /// `VM_DRO_OVERFIT_EPOCHS` and `VM_DRO_OVERFIT_LR` override the run's length and learning
    /// rate, `VM_DRO_OVERFIT_TINY` takes the tests' tiny network instead of [`DroConfig::small`],
    /// `VM_DRO_OVERFIT_POINTS` the points, `VM_DRO_OVERFIT_INPUT=centred` DRO's robot input.
    ///
    /// Measured on the 2-core CPU (small network, peak rate 2e-3, cosine): 400 steps, links
    /// 8.6 mm off on average and 26.9 mm at worst (DRO's centred input: 75 and 135 mm); 1500
    /// steps, 4.6 and 15.2 mm, the matrix L1 3.3 mm and the multilaterated points 6.3 mm off.
    /// The error is the matrix's: Gauss–Newton on the unsquared ranges instead of the closed
    /// form places the points no better (11.2 against 10.8 mm at 400 steps).
    #[test]
    #[ignore = "not met yet (issue 25): after 1500 steps (9 min) links 4.6 mm off on average, the worst 15.2 mm"]
    fn trained_on_one_grasp_the_model_predicts_that_grasp() {
        use super::super::data::GraspDataset;
        use super::super::model::{DroModel, Schedule, TrainOptions, objects_for_prediction, predict, train};
        let env = |name: &str, default: f64| std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default);
        let dir = std::env::temp_dir().join(format!("vm-engine-dro-overfit-{}", std::process::id()));
        let file = one_grasp_file(&dir);
        let mut config = if std::env::var("VM_DRO_OVERFIT_TINY").is_ok() { tiny(64) } else { DroConfig::small() };
        config.points = env("VM_DRO_OVERFIT_POINTS", config.points as f64) as usize;
        if std::env::var("VM_DRO_OVERFIT_INPUT").is_ok_and(|v| v == "centred") {
            config.robot_input = super::super::net::RobotInput::Centred;
        }
        let dataset = GraspDataset::from_files(std::slice::from_ref(&file), "inspire", config.points, 0, &[]).unwrap();
        let epochs = env("VM_DRO_OVERFIT_EPOCHS", 1500.0) as usize;
        let options = TrainOptions {
            config,
            epochs,
            batch: 1,
            learning_rate: env("VM_DRO_OVERFIT_LR", 2e-3),
            schedule: Schedule::Cosine,
            seed: 0,
        };
        let model_dir = dir.join("model");
        let info = train(&dataset, std::slice::from_ref(&file), &model_dir, &options, &Device::flex(), |_, _, _, _| {})
            .unwrap();
        let model = DroModel::read(&model_dir, &Device::flex()).unwrap();
        let objects = objects_for_prediction(&["mustard_bottle".to_string()], 0).unwrap();
        let (predicted, _) = predict(&model, &crate::gpu::Backend::Cpu, &objects, 8, 4, 1).unwrap();
        let truth = model.hand.model.forward(&dataset.grasps[0].q);
        {
            // Where the error arises: the matrix and the multilaterated points of the trained
            // network (inference mode) on a training draw, with the posterior's mean and with
            // z = 0 as the latent.
            let device = Device::flex();
            let config = &model.info.config;
            let mut rng = Rng::new(9);
            let sample = dataset.sample(0, config.points, config.robot_input, &mut rng);
            let batch = prepare(std::slice::from_ref(&sample), config, &device).unwrap();
            let features = model.net.features(&batch.inputs, config.neighbours);
            let (mean, _) = model.net.posterior(
                batch.robot_target.clone(),
                batch.inputs.object.clone(),
                (&features.0, &features.1),
                batch.latent_neighbours.clone(),
                config.latent_neighbours,
            );
            for (label, z) in [("posterior mean", mean.clone()), ("z = 0", mean.zeros_like())] {
                let d = model.net.distances((&features.0, &features.1), z, 0);
                let l1 = f64::from((d.clone() - batch.truth.clone()).abs().mean().into_scalar::<f32>());
                let placed = multilaterate(d, &batch.anchors);
                let off = (placed - batch.robot_target.clone()).powi_scalar(2).sum_dim(2).sqrt().mean();
                eprintln!(
                    "{label}: matrix L1 {:.2} mm, multilaterated points {:.2} mm off",
                    1e3 * l1,
                    1e3 * f64::from(off.into_scalar::<f32>())
                );
            }
        }
        let mut worst = 0.0f64;
        let mut sum = 0.0f64;
        let mut count = 0usize;
        for grasp in &predicted.grasps {
            let q = model.hand.model.configuration(&grasp.joints).unwrap();
            let poses = model.hand.model.forward(&q);
            for (link, _) in &model.cloud.links {
                let off = poses[*link].translation.distance(truth[*link].translation);
                worst = worst.max(off);
                sum += off;
                count += 1;
            }
        }
        eprintln!(
            "one grasp, {} epochs: last matrix L1 {:.2} mm; predicted links {:.2} mm off on average, at most {:.2} mm",
            info.epochs,
            1e3 * info.history.last().unwrap()[1],
            1e3 * sum / count as f64,
            1e3 * worst
        );
        let _ = std::fs::remove_dir_all(&dir);
        assert!(worst <= 5e-3, "a predicted link {:.2} mm from the trained grasp's", 1e3 * worst);
    }
}
