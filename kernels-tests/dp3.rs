//! `shaders/dp3.wgsl` ↔ `src/kernels/dp3/cpu.rs`: DP3's batched chunk prediction (encoder,
//! FiLM, U-Net, DDIM) agrees between the GPU and the CPU twin. The twin itself is checked
//! against burn's forward in `src/kernels/dp3/tests.rs`.

use vm_engine::kernels::dp3::{ChunkInputs, Dp3Predictor, Dp3Weights, RandomSizes};
use vm_engine::policy::diffusion::Ddim;
use vm_engine::rng::Rng;

use crate::common::backends;

fn sizes(point_widths: Vec<usize>) -> RandomSizes {
    RandomSizes { action_dim: 7, state_dim: 5, down_dims: vec![16, 32, 48], point_widths }
}

#[test]
fn chunks_agree_between_the_gpu_and_the_cpu_twin() {
    let weights = Dp3Weights::random(&sizes(vec![16, 32, 64]), 3);
    // 50 points: the last tile of four is partial.
    let (batch, points, horizon) = (3usize, 50usize, 8usize);
    let mut rng = Rng::new(21);
    let clouds: Vec<f32> = (0..batch * 2 * points * 3).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let states: Vec<f32> = (0..batch * 2 * 5).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let noise: Vec<f32> = (0..batch * horizon * 7).map(|_| rng.normal() as f32).collect();
    let inputs = ChunkInputs { batch, points, horizon, clouds: &clouds, states: &states, noise: &noise };
    let schedule = Ddim::dp3().schedule();
    let reference = Dp3Predictor::new(&vm_engine::Backend::Cpu, &weights).unwrap().predict(&schedule, &inputs).unwrap();
    assert!(reference.iter().all(|v| v.is_finite() && v.abs() <= 1.0 + 1e-5));
    // Not a constant: the rows differ.
    assert!(
        reference[..horizon * 7]
            .iter()
            .zip(&reference[horizon * 7..2 * horizon * 7])
            .any(|(a, b)| (a - b).abs() > 1e-2)
    );
    for backend in backends() {
        let predictor = Dp3Predictor::new(&backend, &weights).unwrap();
        let got = predictor.predict(&schedule, &inputs).unwrap();
        let worst = got.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst < 2e-3, "{backend:?}: chunk differs from the CPU twin by {worst}");
        // A second chunk on the same uploaded weights gives the same answer.
        let again = predictor.predict(&schedule, &inputs).unwrap();
        assert!(again.iter().zip(&got).all(|(a, b)| (a - b).abs() < 1e-6));
    }
}

#[test]
fn encoders_wider_than_the_shader_holds_are_refused_on_the_gpu() {
    let weights = Dp3Weights::random(&sizes(vec![16, 512]), 4);
    for backend in backends() {
        if let vm_engine::Backend::Gpu(_) = backend {
            let e = Dp3Predictor::new(&backend, &weights).err().expect("refused").to_string();
            assert!(e.contains("512 channels"), "{e}");
        }
    }
}
