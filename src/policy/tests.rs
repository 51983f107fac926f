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
