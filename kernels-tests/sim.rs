//! The simulator on the GPU (`sdf_sample` batched over trials in lockstep) against its CPU twin:
//! the same verdicts on the same LEAP trials, displacements within a stated tolerance.

use std::path::Path;

use vm_engine::robot::{Hand, LoadOptions};
use vm_engine::sim::{self, Protocol, SimHand, generate, objects};

use crate::common::gpu;

/// Displacement tolerance between backends: 0.5 mm plus 2 %. The samples differ in the last bits
/// where a GPU fuses multiply-adds, and a held object's path amplifies that a little; a lost one
/// flies metres either way and only its verdict is compared.
fn close_displacement(a: f64, b: f64) -> bool {
    (a - b).abs() <= 5e-4 + 0.02 * a.abs().max(b.abs())
}

#[test]
fn sim_gpu_matches_the_cpu_twin_on_leap_grasps() {
    let Some(backend) = gpu() else { return };
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let leap = Hand::bundled("leap", &options).unwrap();
    let hand = SimHand::new(&leap.model, &leap.closing, 1024).unwrap();
    let object = objects::load_object("soup_can").unwrap();
    let closed = leap.model.configuration(&leap.closing).unwrap();
    let set = generate::grasp_set(&hand, "leap", &closed, &[("soup_can".into(), &object)], 12, 5).unwrap();
    let trials = set.trials(&leap.model, Path::new("set")).unwrap();
    // GenDexGrasp's damped protocol: most of these grasps hold there, so displacements of held
    // objects are compared too (under videomanip the squeeze sends most of them off).
    let protocol = Protocol::gendexgrasp();
    let cpu = sim::simulate_batch(&vm_engine::Backend::Cpu, &hand, &object, &trials, &protocol, false).unwrap();
    let gpu = sim::simulate_batch(&backend, &hand, &object, &trials, &protocol, false).unwrap();
    let (mut held, mut worst) = (0, 0.0f64);
    for (g, (a, b)) in cpu.into_iter().zip(gpu).enumerate() {
        let (a, b) = (a.unwrap(), b.unwrap());
        assert_eq!(a.success, b.success, "grasp {g}: cpu {a:?} gpu {b:?}");
        if a.success {
            held += 1;
            worst = worst.max((a.displacement - b.displacement).abs());
            assert!(
                close_displacement(a.displacement, b.displacement),
                "grasp {g}: {} vs {}",
                a.displacement,
                b.displacement
            );
        }
    }
    eprintln!("{} trials, {held} held; largest displacement difference {worst:.2e} m", trials.len());
    assert!(held > 0, "no held grasp to compare displacements on");
}
