//! The engine's DP3 inference against burn's forward of the same network.

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Device, Distribution, Tensor, TensorData};

use super::{ChunkInputs, Dp3Weights, encode_cpu, predict};
use crate::gpu::Backend;
use crate::policy::diffusion::Ddim;
use crate::policy::net::{Dp3Net, UnetConfig};
use crate::rng::Rng;

/// Moves every parameter away from its initial value (LayerNorm and GroupNorm start at scale 1,
/// shift 0, which would leave their affine part untested).
struct Perturb;

impl ModuleMapper for Perturb {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| {
            let noise = Tensor::<D>::random(t.shape(), Distribution::Uniform(-0.2, 0.2), &t.device());
            t + noise
        })
    }
}

fn network(down_dims: Vec<usize>, device: &Device) -> (Dp3Net, Dp3Weights) {
    let config = UnetConfig { down_dims, ..UnetConfig::small(7, 5) };
    let net = Dp3Net::new(&config, device).unwrap().map(&mut Perturb);
    let weights = net.weights().unwrap();
    (net, weights)
}

fn uniform(count: usize, rng: &mut Rng) -> Vec<f32> {
    (0..count).map(|_| rng.uniform(-1.0, 1.0)).collect()
}

fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn the_cpu_encoder_and_chunk_match_burns_forward() {
    let device = Device::flex();
    let (net, weights) = network(vec![16, 32, 48], &device);
    let (batch, points, horizon) = (3usize, 300usize, 8usize);
    let mut rng = Rng::new(11);
    let clouds = uniform(batch * 2 * points * 3, &mut rng);
    let states = uniform(batch * 2 * 5, &mut rng);
    let mut noise_rng = Rng::new(12);
    let noise: Vec<f32> = (0..batch * horizon * 7).map(|_| noise_rng.normal() as f32).collect();
    let inputs = ChunkInputs { batch, points, horizon, clouds: &clouds, states: &states, noise: &noise };

    let cloud_tensor = Tensor::<4>::from_data(TensorData::new(clouds.clone(), [batch, 2, points, 3]), &device);
    let state_tensor = Tensor::<3>::from_data(TensorData::new(states.clone(), [batch, 2, 5]), &device);
    let condition: Vec<f32> =
        net.condition(cloud_tensor.clone(), state_tensor.clone()).into_data().try_to_vec::<f32>().unwrap();
    let encoded = encode_cpu(&weights, &inputs).unwrap();
    let error = worst(&encoded, &condition);
    assert!(error < 1e-4, "global condition differs by {error}");

    // burn's prediction draws its noise from the same stream.
    let ddim = Ddim::dp3();
    let reference =
        crate::policy::train::predict(&net, &ddim, cloud_tensor, state_tensor, horizon, 7, &mut Rng::new(12)).unwrap();
    let schedule = ddim.schedule();
    let ours = predict(&Backend::Cpu, &weights, &schedule, &inputs).unwrap();
    let error = worst(&ours, &reference);
    assert!(error < 2e-3, "chunk differs by {error}");
    // The chunk depends on the observations (a test that could not fail otherwise).
    let moved: Vec<f32> = states.iter().map(|v| -v).collect();
    let other = predict(&Backend::Cpu, &weights, &schedule, &ChunkInputs { states: &moved, ..inputs }).unwrap();
    assert!(worst(&other, &ours) > 1e-2);
}

#[test]
fn batch_rows_are_independent_and_bad_inputs_are_refused() {
    let device = Device::flex();
    let (_, weights) = network(vec![16, 32], &device);
    let (points, horizon) = (20usize, 8usize);
    let mut rng = Rng::new(13);
    let clouds = uniform(4 * 2 * points * 3, &mut rng);
    let states = uniform(4 * 2 * 5, &mut rng);
    let noise = uniform(4 * horizon * 7, &mut rng);
    let schedule = Ddim::dp3().schedule();
    let all = ChunkInputs { batch: 4, points, horizon, clouds: &clouds, states: &states, noise: &noise };
    let together = predict(&Backend::Cpu, &weights, &schedule, &all).unwrap();
    let (cloud_row, state_row, noise_row) = (2 * points * 3, 2 * 5, horizon * 7);
    let third = ChunkInputs {
        batch: 1,
        clouds: &clouds[2 * cloud_row..3 * cloud_row],
        states: &states[2 * state_row..3 * state_row],
        noise: &noise[2 * noise_row..3 * noise_row],
        ..all
    };
    let alone = predict(&Backend::Cpu, &weights, &schedule, &third).unwrap();
    let error = worst(&alone, &together[2 * noise_row..3 * noise_row]);
    assert!(error < 1e-5, "row 2 alone differs by {error}");

    let e = predict(&Backend::Cpu, &weights, &schedule, &ChunkInputs { horizon: 7, ..all }).unwrap_err().to_string();
    assert!(e.contains("horizon") && e.contains("multiple of 2"), "{e}");
    let e = predict(&Backend::Cpu, &weights, &schedule, &ChunkInputs { states: &states[1..], ..all })
        .unwrap_err()
        .to_string();
    assert!(e.contains("DP3 states"), "{e}");
    let mut broken = clouds.clone();
    broken[7] = f32::NAN;
    let e =
        predict(&Backend::Cpu, &weights, &schedule, &ChunkInputs { clouds: &broken, ..all }).unwrap_err().to_string();
    assert!(e.contains("clouds, value 7"), "{e}");
}
