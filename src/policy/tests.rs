use super::diffusion::Ddim;
use super::normalize::Normalizer;
use super::windows::{Steps, windows};

#[test]
fn ddim_has_dp3s_schedule_and_timesteps() {
    let ddim = Ddim::dp3();
    assert_eq!(ddim.training_steps(), 100);
    assert_eq!(ddim.timesteps, vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
    // Squared cosine: ᾱ falls from just under 1 to nearly 0, and β is capped at 0.999.
    let a = &ddim.alphas_cumprod;
    assert!(a.windows(2).all(|w| w[1] < w[0]));
    assert!((a[0] - (1.0 - 6.32e-4)).abs() < 1e-5, "{}", a[0]);
    assert!(a[99] < 1e-6 && a[99] > 0.0, "{}", a[99]);
    // ᾱ(t) of the continuous schedule at the midpoint, over ᾱ(0).
    let bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
    assert!((a[49] - bar(0.5) / bar(0.0)).abs() < 1e-12, "{} vs {}", a[49], bar(0.5) / bar(0.0));
    assert!(Ddim::squared_cosine(10, 20).is_err() && Ddim::squared_cosine(0, 1).is_err());
    assert_eq!(Ddim::squared_cosine(100, 3).unwrap().timesteps, vec![66, 33, 0]);
}

#[test]
fn a_denoiser_that_knows_the_clean_sample_walks_the_noising_path_back_to_it() {
    let ddim = Ddim::dp3();
    let clean: Vec<f32> = (0..24).map(|i| ((i as f32) * 0.37).sin() * 0.9).collect();
    let noise: Vec<f32> = (0..24).map(|i| ((i as f32) * 1.91 + 0.3).cos() * 1.3).collect();
    let mut sample = Vec::new();
    ddim.add_noise(&clean, &noise, ddim.timesteps[0], &mut sample);
    let mut expected = Vec::new();
    for index in 0..ddim.timesteps.len() {
        ddim.step(index, &clean, &mut sample);
        // Deterministic DDIM with the true x₀ lands on the noising of x₀ with the same ε at
        // the next timestep, and on x₀ itself after the last.
        match ddim.timesteps.get(index + 1) {
            Some(&t) => ddim.add_noise(&clean, &noise, t, &mut expected),
            None => expected = clean.clone(),
        }
        for (s, e) in sample.iter().zip(&expected) {
            assert!((s - e).abs() < 1e-5, "step {index}: {s} vs {e}");
        }
    }
    // The prediction is clipped to [−1, 1]; the noise it implies is not.
    let mut sample = vec![0.5f32; 3];
    ddim.step(9, &[2.0, -3.0, 0.2], &mut sample);
    assert_eq!(sample[..2], [1.0, -1.0]);
    assert!((sample[2] - 0.2).abs() < 1e-6);
}

#[test]
fn the_normaliser_maps_limits_to_plus_minus_one_centres_constants_and_inverts() {
    // Three channels: a range, a constant, a negative range.
    let values = [0.0f32, 5.0, -2.0, 10.0, 5.0, -4.0, 4.0, 5.0, -3.0];
    let n = Normalizer::fit("actions", &values, 3).unwrap();
    let mut y = values.to_vec();
    n.apply(&mut y);
    assert_eq!([y[0], y[3]], [-1.0, 1.0]);
    assert_eq!([y[1], y[4], y[7]], [0.0, 0.0, 0.0]);
    assert_eq!([y[5], y[2]], [-1.0, 1.0]);
    assert!((y[6] - (-0.2)).abs() < 1e-6);
    n.invert(&mut y);
    for (a, b) in y.iter().zip(&values) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
    let e = Normalizer::fit("actions", &[0.0, f32::NAN, 1.0, 2.0], 2).unwrap_err().to_string();
    assert!(e.contains("row 0 channel 1"), "{e}");
    assert!(Normalizer::fit("state", &[1.0, 2.0, 3.0], 2).is_err());
    assert!(Normalizer::fit("state", &[], 2).is_err());
}

#[test]
fn windows_pad_each_episode_with_its_own_end_frames_as_dp3s_sampler() {
    let steps = Steps::default(); // 8 / 2 / 5
    // Two episodes of 10 and 12 frames.
    let all = windows(&[10, 22], &steps).unwrap();
    // Per episode: L − H + (n_obs − 1) + (n_act − 1) + 1 windows.
    assert_eq!(all.len(), (10 - 8 + 1 + 4 + 1) + (12 - 8 + 1 + 4 + 1));
    assert_eq!(all[0], vec![0, 0, 1, 2, 3, 4, 5, 6]);
    assert_eq!(all[7], vec![6, 7, 8, 9, 9, 9, 9, 9]);
    assert_eq!(all[8], vec![10, 10, 11, 12, 13, 14, 15, 16]);
    assert_eq!(*all.last().unwrap(), vec![18, 19, 20, 21, 21, 21, 21, 21]);
    for w in &all {
        assert_eq!(w.len(), 8);
        assert!(w.iter().all(|&f| f < 10) || w.iter().all(|&f| f >= 10), "{w:?} crosses episodes");
    }
    // An episode shorter than the horizon still gives its padded windows.
    assert_eq!(windows(&[3], &steps).unwrap()[0], vec![0, 0, 1, 2, 2, 2, 2, 2]);
    assert!(windows(&[5, 5], &steps).is_err());
    assert!(Steps { horizon: 6, ..steps }.validate().is_err());
    assert!(Steps { n_action_steps: 8, ..steps }.validate().is_err());
    assert!(Steps { n_obs_steps: 0, ..steps }.validate().is_err());
}

#[cfg(feature = "learn")]
mod network {
    use burn::module::Module;
    use burn::tensor::{Device, Distribution, Tensor};

    use crate::policy::net::{Dp3Net, UnetConfig};

    #[test]
    fn the_network_maps_a_noisy_action_sequence_to_one_of_the_same_shape_conditioned_on_observations() {
        let device = Device::flex();
        let config = UnetConfig { down_dims: vec![16, 32, 48], ..UnetConfig::small(22, 25) };
        let net = Dp3Net::new(&config, &device).unwrap();
        let (batch, horizon, points) = (3, 8, 64);
        let cloud = Tensor::<4>::random([batch, 2, points, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let state = Tensor::<3>::random([batch, 2, 25], Distribution::Uniform(-1.0, 1.0), &device);
        let condition = net.condition(cloud.clone(), state.clone());
        assert_eq!(condition.dims(), [batch, config.global_condition()]);
        let sample = Tensor::<3>::random([batch, horizon, 22], Distribution::Normal(0.0, 1.0), &device);
        let out = net.forward(sample.clone(), &[90, 40, 0], condition.clone());
        assert_eq!(out.dims(), [batch, horizon, 22]);
        let values: Vec<f32> = out.clone().into_data().try_to_vec::<f32>().unwrap();
        assert!(values.iter().all(|v| v.is_finite()));
        // The condition and the step matter: other observations or another step, another output.
        let other = net.condition(cloud.clone() * 0.5, state);
        let moved: Vec<f32> = net.forward(sample.clone(), &[90, 40, 0], other).into_data().try_to_vec::<f32>().unwrap();
        assert!(values.iter().zip(&moved).any(|(a, b)| (a - b).abs() > 1e-4));
        let stepped: Vec<f32> = net.forward(sample, &[10, 40, 0], condition).into_data().try_to_vec::<f32>().unwrap();
        assert!(values[..8 * 22].iter().zip(&stepped[..8 * 22]).any(|(a, b)| (a - b).abs() > 1e-4));
        assert!(values[8 * 22..].iter().zip(&stepped[8 * 22..]).all(|(a, b)| (a - b).abs() < 1e-5));
        // The point feature is a maximum over points: their order does not matter.
        let reversed = cloud.clone().flip([2]);
        let a: Vec<f32> = net
            .encoder
            .forward(cloud.narrow(1, 0, 1).squeeze_dim::<3>(1), Tensor::zeros([batch, 25], &device))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let b: Vec<f32> = net
            .encoder
            .forward(reversed.narrow(1, 0, 1).squeeze_dim::<3>(1), Tensor::zeros([batch, 25], &device))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
        // Sizes: SimpleDP3's U-Net is about 13 M parameters as the spec counts it.
        let simple = Dp3Net::new(&UnetConfig::simple(22, 25), &device).unwrap();
        let count = simple.num_params();
        assert!((10_000_000..16_000_000).contains(&count), "{count} parameters");
        assert!(Dp3Net::new(&UnetConfig { down_dims: vec![12, 30], ..config.clone() }, &device).is_err());
        assert!(Dp3Net::new(&UnetConfig { kernel: 4, ..config }, &device).is_err());
    }
}

#[cfg(feature = "learn")]
mod training {
    use burn::tensor::{Device, Tensor, TensorData};

    use crate::demogen::zarr::Dp3Dataset;
    use crate::policy::net::UnetConfig;
    use crate::policy::train::{PolicyData, PolicyTrainer, TrainOptions, predict};
    use crate::policy::windows::Steps;
    use crate::rng::Rng;

    /// Two episodes of 16 frames: a 32-point cloud offset per episode, a 4-D state moving along
    /// a line, 3-D actions that depend on the episode's offset and the time.
    fn tiny() -> Dp3Dataset {
        let (frames, points) = (16usize, 32usize);
        let (mut point_cloud, mut state, mut action) = (Vec::new(), Vec::new(), Vec::new());
        for episode in 0..2 {
            let offset = if episode == 0 { -0.1f32 } else { 0.15 };
            for t in 0..frames {
                let s = t as f32 / frames as f32;
                for p in 0..points {
                    let a = p as f32 * 0.7;
                    point_cloud.extend([offset + 0.02 * a.cos(), 0.02 * a.sin(), 0.05 + 0.001 * p as f32]);
                }
                state.extend([offset + 0.1 * s, 0.2 * s, 0.1, s]);
                action.extend([offset * (1.0 - s), 0.05 * (6.0 * s).sin(), if episode == 0 { s } else { -s }]);
            }
        }
        Dp3Dataset {
            point_cloud,
            points,
            channels: 3,
            state,
            state_width: 4,
            action,
            action_width: 3,
            episode_ends: vec![16, 32],
        }
    }

    #[test]
    fn on_a_tiny_dataset_the_loss_goes_near_zero_and_prediction_gives_the_demos_actions() {
        let dataset = tiny();
        let steps = Steps::default();
        let data = PolicyData::new(&dataset, &steps).unwrap();
        assert_eq!(data.windows.len(), 2 * (16 - 8 + 1 + 4 + 1));
        let config = UnetConfig { down_dims: vec![32, 64], ..UnetConfig::small(3, 4) };
        let options = TrainOptions { batch: 32, learning_rate: 2e-3, warmup: 20, seed: 3 };
        let mut trainer = PolicyTrainer::new(config, &Device::flex(), options).unwrap();
        let losses: Vec<f64> = (0..500).map(|_| trainer.step(&data).unwrap()).collect();
        let mean = |l: &[f64]| l.iter().sum::<f64>() / l.len() as f64;
        let (first, last) = (mean(&losses[..20]), mean(&losses[losses.len() - 50..]));
        eprintln!("loss {first:.4} (first 20 steps) → {last:.4} (last 50 of 500)");
        assert!(first > 0.1 && last < 0.02, "loss {first:.4} → {last:.4}");
        // The EMA weights predict each episode's first window from its first observations.
        let model = trainer.inference_model();
        let device = Device::flex();
        for (episode, window) in [(0, 0), (1, data.windows.len() / 2)] {
            let chosen = &data.windows[window];
            let n3 = data.points * 3;
            let clouds: Vec<f32> =
                chosen[..2].iter().flat_map(|&f| data.clouds[f * n3..(f + 1) * n3].iter().copied()).collect();
            let states: Vec<f32> =
                chosen[..2].iter().flat_map(|&f| data.states[f * 4..(f + 1) * 4].iter().copied()).collect();
            let clouds = Tensor::<4>::from_data(TensorData::new(clouds, [1, 2, data.points, 3]), &device);
            let states = Tensor::<3>::from_data(TensorData::new(states, [1, 2, 4]), &device);
            let mut predicted = predict(&model, &trainer.ddim, clouds, states, 8, 3, &mut Rng::new(11)).unwrap();
            data.normalizers.action.invert(&mut predicted);
            let truth: Vec<f32> =
                chosen.iter().flat_map(|&f| dataset.action[f * 3..(f + 1) * 3].iter().copied()).collect();
            let worst = predicted.iter().zip(&truth).map(|(p, t)| (p - t).abs()).fold(0.0f32, f32::max);
            eprintln!("episode {episode}: worst predicted action error {worst:.4} (actions span about 0.5)");
            assert!(worst < 0.05, "episode {episode}: worst action error {worst}\n{predicted:?}\n{truth:?}");
        }
    }

    #[test]
    fn datasets_that_do_not_add_up_are_refused_with_the_reason() {
        let mut short = tiny();
        short.action.truncate(short.action.len() - 3);
        let e = PolicyData::new(&short, &Steps::default()).unwrap_err().to_string();
        assert!(e.contains("action"), "{e}");
        let mut nan = tiny();
        nan.action[7] = f32::NAN;
        let e = PolicyData::new(&nan, &Steps::default()).unwrap_err().to_string();
        assert!(e.contains("action row 2 channel 1"), "{e}");
        let data = PolicyData::new(&tiny(), &Steps::default()).unwrap();
        let mut trainer = PolicyTrainer::new(
            UnetConfig { down_dims: vec![16], ..UnetConfig::small(5, 4) },
            &Device::flex(),
            TrainOptions::default(),
        )
        .unwrap();
        let e = trainer.step(&data).unwrap_err().to_string();
        assert!(e.contains("actions 3"), "{e}");
    }
}

/// `source` with other per-frame joints and object poses (checked again).
fn remade(
    source: &crate::demogen::Source,
    q: Vec<Vec<f64>>,
    world_T_object: Vec<glam::DAffine3>,
) -> crate::demogen::Source {
    crate::demogen::Source::new(
        source.model.clone(),
        q,
        world_T_object,
        source.world_T_target,
        source.object_cloud.clone(),
        source.target_cloud.clone(),
        source.hand_points.clone(),
        source.segments.clone(),
        source.fps,
    )
    .unwrap()
}

mod rollouts {
    use glam::DVec3;

    use crate::demogen::{self, ActionForm, Placement, Planner, Source, example_source, synthesize};
    use crate::kernels::posed_points;
    use crate::policy::rollout::{Scene, start_frame};
    use crate::policy::windows::Steps;

    fn moved_placement(source: &Source) -> Placement {
        let (object_pivot, target_pivot) = source.pivots();
        Placement {
            object: Placement::about(object_pivot, DVec3::new(0.05, -0.03, 0.0), 0.4),
            target: Placement::about(target_pivot.unwrap(), DVec3::new(-0.04, 0.06, 0.0), -0.3),
        }
    }

    fn worst_difference(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    /// The rollout loop fed a demo's own actions, cut into windows as training cuts them, must
    /// give the demo back: the start, the observations and the integration of every action
    /// form agree with how DemoGen wrote them.
    #[test]
    fn replaying_a_demos_own_actions_gives_the_demo_back_in_every_action_form() {
        let source = example_source(40, [64, 32, 96], true).unwrap();
        let placement = moved_placement(&source);
        let planner = Planner::Stepped { vertical_step: 0.015 };
        let demo = synthesize(&source, &placement, planner);
        let start = start_frame(&source).unwrap();
        // The example's object rests until frame 40/3 = 13, then rises with the hand.
        assert_eq!(start, 12);
        let steps = Steps::default();
        let total = source.frames();
        let (d, bodies) = (demogen::state_width(&source), source.body_points_bodies());
        let points = source.body_points().unwrap();
        for form in [ActionForm::Delta { fingers: true }, ActionForm::Delta { fingers: false }, ActionForm::Absolute] {
            let actions = demo.actions(&source, form);
            let width = demogen::action_width(&source, form);
            let scene = Scene::new(&source, form, steps).unwrap();
            let mut episodes = scene.starts(&[placement], planner).unwrap();
            // The first observation is the demo's frame as written (both history slots).
            let observed = scene.observe(&episodes).unwrap();
            let states = demo.states(&source);
            assert!(worst_difference(&observed.states[..d], &states[start * d..(start + 1) * d]) < 1e-6);
            assert_eq!(&observed.states[..d], &observed.states[d..2 * d]);
            let poses = demo.body_poses(&source);
            let cloud =
                posed_points::place(&crate::Backend::Cpu, &points, &poses[start * bodies..(start + 1) * bodies])
                    .unwrap();
            assert!(worst_difference(&observed.clouds[..points.len() * 3], &cloud) < 1e-5);
            let mut calls = 0;
            scene
                .roll_out(&mut episodes, total - 1 - start, |observations| {
                    assert_eq!(observations.batch, 1);
                    let now = start + calls * steps.n_action_steps;
                    calls += 1;
                    Ok((0..steps.horizon)
                        .flat_map(|k| {
                            let f = (now + k).saturating_sub(steps.n_obs_steps - 1).min(total - 1);
                            actions[f * width..(f + 1) * width].iter().copied()
                        })
                        .collect())
                })
                .unwrap();
            let episode = &episodes[0];
            assert_eq!(episode.world_T_wrist.len(), total - start + 1);
            for (i, (wrist, object)) in episode.world_T_wrist.iter().zip(&episode.world_T_object).enumerate() {
                let t = episode.first_frame + i;
                let (want_wrist, want_object) = (demo.world_T_wrist[t], demo.world_T_object[t]);
                assert!(wrist.translation.distance(want_wrist.translation) < 1e-5, "{form:?} frame {t}");
                assert!(
                    (wrist.matrix3 - want_wrist.matrix3).to_cols_array().iter().all(|v| v.abs() < 1e-5),
                    "{form:?} frame {t}"
                );
                assert!(object.translation.distance(want_object.translation) < 1e-5, "{form:?} frame {t}");
                for &j in &source.finger_indices() {
                    assert!((episode.q[i][j] - demo.q[t][j]).abs() < 1e-6, "{form:?} frame {t} joint {j}");
                }
            }
        }
    }

    #[test]
    fn rollouts_refuse_bad_answers_and_sources_without_a_grasp() {
        let source = example_source(24, [16, 8, 32], true).unwrap();
        let scene = Scene::new(&source, ActionForm::Delta { fingers: true }, Steps::default()).unwrap();
        let mut episodes = scene.starts(&[moved_placement(&source)], Planner::Linear).unwrap();
        let e = scene.roll_out(&mut episodes, 5, |_| Ok(vec![0.0; 7])).unwrap_err().to_string();
        assert!(e.contains("policy actions"), "{e}");
        let width = demogen::action_width(&source, ActionForm::Delta { fingers: true });
        let e = scene
            .roll_out(&mut episodes, 5, |_| {
                let mut a = vec![0.0; 8 * width];
                a[width + 2] = f32::NAN;
                Ok(a)
            })
            .unwrap_err()
            .to_string();
        assert!(e.contains("value 2 is NaN"), "{e}");
        let still = super::remade(&source, source.q.clone(), vec![source.world_T_object[0]; source.frames()]);
        let e = start_frame(&still).unwrap_err().to_string();
        assert!(e.contains("never moves"), "{e}");
    }
}

#[cfg(feature = "learn")]
mod evaluation {
    use burn::tensor::Device;
    use glam::DVec3;

    use crate::demogen::record::DemoSetup;
    use crate::demogen::{self, ActionForm, GenerateOptions, Placement, PlacementRange, example_source};
    use crate::policy::eval::evaluate;
    use crate::policy::model::{Policy, train};
    use crate::policy::net::UnetConfig;
    use crate::policy::train::{PolicyData, TrainOptions};
    use crate::policy::windows::Steps;

    /// The overfit check on the chain: one DemoGen demo written as zarr (with its
    /// source and task), a policy trained on it to a near-zero loss, rolled out in closed loop
    /// from the demo's grasp: it follows the demo within 1 cm and does the task.
    #[test]
    fn a_policy_overfit_on_one_demo_rolls_it_out_within_a_centimetre_and_does_its_task() {
        // The example closes its fingers at once and then holds still for three frames before
        // the lift: observations that cannot tell when the lift begins. Here the fingers close
        // over the frames at the object instead, so every frame's observation is its own.
        let example = example_source(24, [24, 12, 32], true).unwrap();
        let (approach, hold) = (24 / 4, 24 / 3);
        let (open, closed) = (example.q[0].clone(), example.q[hold].clone());
        let mut q = example.q.clone();
        for (t, row) in q.iter_mut().enumerate().take(hold).skip(approach) {
            let f = (t + 1 - approach) as f64 / (hold - approach) as f64;
            for j in example.finger_indices() {
                row[j] = open[j] + (closed[j] - open[j]) * f;
            }
        }
        let source = super::remade(&example, q, example.world_T_object.clone());
        let (object_pivot, target_pivot) = source.pivots();
        let placement = Placement {
            object: Placement::about(object_pivot, DVec3::new(0.03, 0.02, 0.0), 0.2),
            target: Placement::about(target_pivot.unwrap(), DVec3::new(-0.02, 0.04, 0.0), -0.2),
        };
        let task = demogen::task::Task {
            name: "example pour".into(),
            success: crate::demogen::tests::example_end_tests(&source),
            mesh_t_object: crate::geom::pose_rows(&glam::DAffine3::IDENTITY),
            mesh_t_target: crate::geom::pose_rows(&glam::DAffine3::IDENTITY),
        };
        let dir = std::env::temp_dir().join(format!("vm-policy-overfit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let zarr = dir.join("demo.zarr");
        let setup = DemoSetup {
            hand: "leap".into(),
            side: crate::human::Side::Right,
            object_range: PlacementRange::square(0.05, 0.3),
            target_range: PlacementRange::square(0.05, 0.3),
        };
        // Absolute actions (DP3's advice): errors of a step do not carry into the next.
        let options = GenerateOptions {
            task: Some(task.clone()),
            setup: Some(setup),
            actions: ActionForm::Absolute,
            ..Default::default()
        };
        let report =
            demogen::generate(&crate::Backend::Cpu, &source, &[placement], &options, &zarr, |_, _| {}).unwrap();
        assert_eq!(report.task_successes, Some(1));
        let dataset = demogen::zarr::read_dp3(&zarr).unwrap();
        let data = PolicyData::new(&dataset, &Steps::default()).unwrap();
        let config = UnetConfig { down_dims: vec![32, 64], ..UnetConfig::small(data.action_dim, data.state_dim) };
        let options = TrainOptions { batch: 32, learning_rate: 2e-3, warmup: 20, seed: 1 };
        let record = demogen::record::SourceRecord::read(&zarr).unwrap();
        let folder = dir.join("policy");
        let device = Device::flex();
        let info = train(&data, "demo.zarr", config, options, 800, 100, &folder, Some(&record), &device, |_, _, _| {})
            .unwrap();
        let (first, last) = (info.history[0].1, info.history.last().unwrap().1);
        eprintln!("loss {first:.4} (first 100 steps) → {last:.5} (last 100 of {})", info.step);
        assert!(last < 0.01, "loss {first} → {last}");
        let policy = Policy::read(&folder, &device).unwrap();
        let scene_source = policy.source.as_ref().unwrap().source().unwrap();
        let planner = record.planner;
        let evaluation =
            evaluate(&policy, &scene_source, record.actions, planner, &task, &[placement], 4, &crate::Backend::Cpu)
                .unwrap();
        let demo = demogen::synthesize(&source, &placement, planner);
        let episode = &evaluation.episodes[0];
        let worst = episode
            .world_T_wrist
            .iter()
            .enumerate()
            .map(|(i, w)| w.translation.distance(demo.world_T_wrist[episode.first_frame + i].translation))
            .fold(0.0, f64::max);
        let each: Vec<String> = episode
            .world_T_wrist
            .iter()
            .enumerate()
            .map(|(i, w)| {
                format!("{:.1}", 1e3 * w.translation.distance(demo.world_T_wrist[episode.first_frame + i].translation))
            })
            .collect();
        eprintln!("per frame mm: {}", each.join(" "));
        eprintln!("rollout: worst wrist distance from the demo {:.2} mm; {:?}", 1e3 * worst, evaluation.rows[0]);
        assert!(worst < 0.01, "the rollout leaves the demo by {:.1} mm", 1e3 * worst);
        assert!(evaluation.rows[0].done, "{:?}", evaluation.rows[0]);
        // A policy for another action space is refused with the reason.
        let e = evaluate(
            &policy,
            &scene_source,
            ActionForm::Delta { fingers: true },
            planner,
            &task,
            &[placement],
            4,
            &crate::Backend::Cpu,
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("another hand or action space"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
