//! ContactOpt's lockstep batch path (the contact kernel picks every nearest point) against the
//! CPU path (nearest-point fields): the same losses and gradients, and refinements that reach
//! the same place.

use vm_engine::Backend;
use vm_engine::contactopt::{self, ContactOptOptions, HandGeometry, eval, evaluate_batch, optimize_batch};
use vm_engine::rng::Rng;
use vm_engine::synth::Scene;

use crate::common::gpu;

/// The true grasp's human hand with ContactOpt's 800 surface points.
fn hand_geometry(grasp: &eval::TrueGrasp) -> HandGeometry<'_> {
    HandGeometry::new(&grasp.hand.model, grasp.hand.surface(800).unwrap().as_ref().clone()).unwrap()
}

#[test]
fn contactopt_gpu_losses_and_gradients_match_the_cpu_fields() {
    let Some(backend) = gpu() else { return };
    let grasp = eval::true_grasp(&Scene::find("bottle_lift").unwrap()).unwrap();
    let geometry = hand_geometry(&grasp);
    let problem = grasp.problem(&geometry);
    let options = ContactOptOptions::default();
    // The true grasp, a few near it, and one pulled 3 cm off (most points out of reach).
    let mut rng = Rng::new(3);
    let mut qs: Vec<Vec<f64>> =
        (0..4).map(|k| grasp.q.iter().map(|v| v + 0.005 * k as f64 * rng.normal()).collect()).collect();
    let tx = grasp.hand.model.actuated_names().iter().position(|n| *n == "wrist_tx").unwrap();
    qs[3][tx] -= 0.03;
    let problems = vec![problem; qs.len()];
    let fields = evaluate_batch(&Backend::Cpu, &problems, &qs, &options).unwrap();
    let kernel = evaluate_batch(&backend, &problems, &qs, &options).unwrap();
    for (k, ((loss_a, grad_a), (loss_b, grad_b))) in fields.iter().zip(&kernel).enumerate() {
        // Only ties between equidistant points may differ: one point's share of the loss.
        assert!((loss_a - loss_b).abs() <= 1e-6 * loss_a.abs().max(1.0), "configuration {k}: {loss_a} vs {loss_b}");
        let scale = grad_a.iter().map(|g| g.abs()).fold(0.0, f64::max);
        for (i, (a, b)) in grad_a.iter().zip(grad_b).enumerate() {
            assert!((a - b).abs() <= 1e-4 * scale + 1e-9, "configuration {k}, entry {i}: {a} vs {b}");
        }
    }
    // The CPU row is the path `optimize` takes.
    let single =
        contactopt::optimize(&problem, &qs[0], &ContactOptOptions { iterations: 0, restarts: 1, ..options.clone() }, 0)
            .unwrap();
    assert_eq!(single.before.loss, fields[0].0);
}

#[test]
fn contactopt_gpu_batch_refines_like_the_cpu() {
    let Some(backend) = gpu() else { return };
    let grasp = eval::true_grasp(&Scene::find("bottle_lift").unwrap()).unwrap();
    let geometry = hand_geometry(&grasp);
    let problem = grasp.problem(&geometry);
    let tx = grasp.hand.model.actuated_names().iter().position(|n| *n == "wrist_tx").unwrap();
    // Pushed 1.2 cm into the bottle, and pulled 1.5 cm off it.
    let starts: Vec<Vec<f64>> = [0.012, -0.015]
        .iter()
        .map(|shift| {
            let mut q = grasp.q.clone();
            q[tx] += shift;
            q
        })
        .collect();
    let options = ContactOptOptions { iterations: 60, restarts: 2, ..Default::default() };
    let problems = vec![problem; starts.len()];
    let cpu = optimize_batch(&Backend::Cpu, &problems, &starts, &options, 5).unwrap();
    let gpu = optimize_batch(&backend, &problems, &starts, &options, 5).unwrap();
    for (g, (a, b)) in cpu.into_iter().zip(gpu).enumerate() {
        let (a, b) = (a.unwrap(), b.unwrap());
        eprintln!("grasp {g}: cpu {:?}\n         gpu {:?}", a.after, b.after);
        assert_eq!(a.before, b.before, "grasp {g}: before is measured on the CPU in both");
        assert!(b.after.loss < b.before.loss, "grasp {g}: {:?}", b.after);
        // Same starts, same Adam, the same nearest points but for ties: the same refinement.
        assert!(
            (a.after.loss - b.after.loss).abs() <= 1e-3 * a.after.loss,
            "grasp {g}: {} vs {}",
            a.after.loss,
            b.after.loss
        );
        let worst = a.q.iter().zip(&b.q).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-3, "grasp {g}: configurations differ by {worst}");
    }
    // Bad input in a batch fails only its own grasp.
    let mut bad = starts.clone();
    bad[1][0] = f64::NAN;
    let results = optimize_batch(&backend, &problems, &bad, &options, 5).unwrap();
    assert!(results[0].is_ok());
    assert!(results[1].as_ref().unwrap_err().to_string().contains("not finite"));
}
