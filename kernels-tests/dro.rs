//! burn on the engine's own wgpu device: DRO's network gives the same matrix on it (lavapipe in
//! CI, without autotune: burn is built without that feature) as on the `flex` CPU backend.

use vm_engine::Backend;
use vm_engine::burn::module::Module;
use vm_engine::burn::tensor::{Device, Tensor};
use vm_engine::dro::model::wgpu_device;
use vm_engine::dro::net::{DroConfig, DroNet};
use vm_engine::dro::train::{Sample, prepare};
use vm_engine::rng::Rng;

use crate::common::gpu;

#[test]
fn dro_network_agrees_between_flex_and_the_shared_wgpu_device() {
    let Some(Backend::Gpu(ctx)) = gpu() else { return };
    let wgpu = wgpu_device(&ctx).unwrap();
    let config = DroConfig {
        points: 24,
        neighbours: 6,
        edge_widths: vec![8, 8],
        embedding: 8,
        heads: 2,
        feed_forward: 16,
        latent: 4,
        latent_neighbours: 6,
        head_hidden: [8, 4],
        robot_input: Default::default(),
    };
    let flex = Device::flex();
    flex.seed(3);
    let model = DroNet::new(&config, &flex);
    let on_gpu = model.clone().to_device(&wgpu);
    let mut rng = Rng::new(9);
    let mut cloud = |scale: f32| -> Vec<[f32; 3]> {
        (0..24)
            .map(|_| [scale * rng.normal() as f32, scale * rng.normal() as f32, scale * rng.normal() as f32])
            .collect()
    };
    let sample = Sample {
        object: cloud(0.03),
        object_normals: cloud(1.0),
        robot_initial: cloud(0.05),
        robot_target: cloud(0.05),
    };
    let matrix = |model: &DroNet, device: &Device| -> Vec<f32> {
        let batch = prepare(std::slice::from_ref(&sample), &config, device).unwrap();
        let features = model.features(&batch.inputs, config.neighbours);
        let z = Tensor::<2>::zeros([1, config.latent], device);
        model.distances((&features.0, &features.1), z, 0).into_data().try_to_vec::<f32>().unwrap()
    };
    let (a, b) = (matrix(&model, &flex), matrix(&on_gpu, &wgpu));
    assert_eq!(a.len(), 24 * 24);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!((x - y).abs() <= 1e-4 * (1.0 + x.abs()), "entry {i}: flex {x}, wgpu {y}");
    }
}
