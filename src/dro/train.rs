//! DRO's training objective and steps.
//!
//! Per grasp the data are the object's cloud (object frame, with normals), the robot's cloud at
//! an initial configuration (what the network sees) and at the grasp (object frame: the truth).
//! The truth matrix is the plain distances between the grasp-pose robot cloud and the object
//! cloud. The loss (components spec §4):
//!
//! `1.0 · L1(D, D_gt) + 0.01 · (√(1 + KL²) − 1) + 0.01 · L_points + 1.0 · L_pen`
//!
//! * `KL` is the CVAE's divergence from `N(0, I)`, summed over the latent and the batch;
//! * `L_points` and `L_pen` are measured on the robot cloud multilaterated from the predicted
//!   matrix, here in burn with the closed form of [`crate::kernels::multilateration`] (linear in
//!   the squared ranges, so gradients pass through it): `L_pen` is the mean over robot points of
//!   the depth behind the nearest object point's tangent plane; `L_points` is the mean distance
//!   of the multilaterated points from the truth. DRO's own third term compares the link poses
//!   fitted to the two clouds (`‖Δt‖` + geodesic angle); a differentiable rigid fit needs an
//!   SVD or eigen solver burn does not have, and the per-point distance bounds both parts of it.
//!
//! Gradients that contain a NaN are dropped, as DRO does.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::net::{DroBatch, DroConfig, DroNet, knn_indices, neighbour_tensor};
use crate::error::{Error, Result};
use crate::kernels::multilateration::AnchorSet;
use crate::rng::Rng;

/// Weights of the loss terms (DRO's defaults).
#[derive(Clone, Debug)]
pub struct LossWeights {
    /// L1 on the matrix.
    pub distance: f64,
    /// The CVAE's `√(1 + KL²) − 1`.
    pub kl: f64,
    /// Multilaterated points against the truth.
    pub points: f64,
    /// Penetration of the multilaterated points.
    pub penetration: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights { distance: 1.0, kl: 0.01, points: 0.01, penetration: 1.0 }
    }
}

/// One training example (metres, object frame).
#[derive(Clone, Debug)]
pub struct Sample {
    /// The object's cloud, `M` points.
    pub object: Vec<[f32; 3]>,
    /// Their outward unit normals.
    pub object_normals: Vec<[f32; 3]>,
    /// The robot cloud at the initial configuration, `N` points.
    pub robot_initial: Vec<[f32; 3]>,
    /// The same points at the grasp.
    pub robot_target: Vec<[f32; 3]>,
}

/// The loss terms of one step, as numbers.
#[derive(Clone, Copy, Debug, Default)]
pub struct LossReport {
    /// The weighted total.
    pub total: f64,
    /// Mean absolute matrix error, metres.
    pub distance: f64,
    /// `√(1 + KL²) − 1`.
    pub kl: f64,
    /// Mean multilaterated point error, metres.
    pub points: f64,
    /// Mean penetration depth of the multilaterated points, metres.
    pub penetration: f64,
}

/// `b` clouds of `n` points each, given point after point, as a `[b, n, 3]` tensor.
pub(crate) fn tensor3(rows: impl Iterator<Item = [f32; 3]>, b: usize, n: usize, device: &Device) -> Tensor<3> {
    let flat: Vec<f32> = rows.flatten().collect();
    Tensor::from_data(TensorData::new(flat, [b, n, 3]), device)
}

/// Host data of a batch turned into tensors, with everything the loss needs.
pub struct PreparedBatch {
    /// The network's inputs.
    pub inputs: DroBatch,
    /// The grasp-pose robot clouds, `[B, N, 3]`.
    pub robot_target: Tensor<3>,
    /// Graph over `[robot_target ; object]` for the latent encoder (`3 + E` channels).
    pub latent_neighbours: Tensor<3, Int>,
    /// Truth distances `[B, N, M]`.
    pub truth: Tensor<3>,
    /// Object normals `[B, M, 3]`.
    pub normals: Tensor<3>,
    /// Multilateration per object: centroid `[B, 1, 3]`, centred anchors `[B, M, 3]`, their
    /// squared lengths `[B, 1, M]`, `solveᵀ` `[B, 3, 3]`.
    pub anchors: (Tensor<3>, Tensor<3>, Tensor<3>, Tensor<3>),
}

/// Checks `samples` against `config` and uploads them. Errors name the sample and the problem:
/// clouds of the wrong size, non-finite coordinates, an object cloud too flat to multilaterate.
pub fn prepare(samples: &[Sample], config: &DroConfig, device: &Device) -> Result<PreparedBatch> {
    if samples.is_empty() {
        return Err(Error::Empty { what: "DRO training batch".into() });
    }
    let (n, m) = (config.points, config.points);
    for (s, sample) in samples.iter().enumerate() {
        for (what, cloud, len) in [
            ("object cloud", &sample.object, m),
            ("object normals", &sample.object_normals, m),
            ("initial robot cloud", &sample.robot_initial, n),
            ("grasp robot cloud", &sample.robot_target, n),
        ] {
            if cloud.len() != len {
                return Err(Error::ShapeMismatch {
                    what: format!("sample {s}: {what}"),
                    expected: len,
                    got: cloud.len(),
                });
            }
            if let Some(i) = cloud.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
                return Err(Error::InvalidValue {
                    what: format!("sample {s}: {what}, point {i}"),
                    problem: "not finite".into(),
                });
            }
        }
    }
    let b = samples.len();
    let k = config.neighbours;
    let robot_graphs: Vec<Vec<i64>> = samples.iter().map(|s| knn_indices(&s.robot_initial, k)).collect();
    let object_graphs: Vec<Vec<i64>> = samples.iter().map(|s| knn_indices(&s.object, k)).collect();
    let latent_graphs: Vec<Vec<i64>> = samples
        .iter()
        .map(|s| {
            let joint: Vec<[f32; 3]> = s.robot_target.iter().chain(&s.object).copied().collect();
            knn_indices(&joint, config.latent_neighbours)
        })
        .collect();
    let mut truth = Vec::with_capacity(b * n * m);
    for s in samples {
        for r in &s.robot_target {
            truth.extend(
                s.object.iter().map(|o| ((r[0] - o[0]).powi(2) + (r[1] - o[1]).powi(2) + (r[2] - o[2]).powi(2)).sqrt()),
            );
        }
    }
    let (mut centroid, mut centred, mut squared, mut solve_t) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (s, sample) in samples.iter().enumerate() {
        let points: Vec<glam::Vec3> = sample.object.iter().map(|p| glam::Vec3::from(*p)).collect();
        let set = AnchorSet::new(&points, &format!("sample {s}: object cloud"))?;
        centroid.extend(set.centroid());
        for a in set.centred() {
            centred.extend([a[0], a[1], a[2]]);
            squared.push(a[3]);
        }
        let solve = set.solve();
        // Row-major `solveᵀ`: entry (row, col) is `solve[col][row]`.
        solve_t.extend((0..3).flat_map(|row| solve.iter().map(move |column| column[row])));
    }
    let e = config.embedding;
    Ok(PreparedBatch {
        inputs: DroBatch {
            robot_initial: tensor3(samples.iter().flat_map(|s| s.robot_initial.iter().copied()), b, n, device),
            robot_neighbours: neighbour_tensor(&robot_graphs, 3, device),
            object: tensor3(samples.iter().flat_map(|s| s.object.iter().copied()), b, m, device),
            object_neighbours: neighbour_tensor(&object_graphs, 3, device),
        },
        robot_target: tensor3(samples.iter().flat_map(|s| s.robot_target.iter().copied()), b, n, device),
        latent_neighbours: neighbour_tensor(&latent_graphs, 3 + e, device),
        truth: Tensor::from_data(TensorData::new(truth, [b, n, m]), device),
        normals: tensor3(samples.iter().flat_map(|s| s.object_normals.iter().copied()), b, m, device),
        anchors: (
            Tensor::from_data(TensorData::new(centroid, [b, 1, 3]), device),
            Tensor::from_data(TensorData::new(centred, [b, m, 3]), device),
            Tensor::from_data(TensorData::new(squared, [b, 1, m]), device),
            Tensor::from_data(TensorData::new(solve_t, [b, 3, 3]), device),
        ),
    })
}

/// Robot points `[B, N, 3]` multilaterated from distances `[B, N, M]` to the prepared objects
/// (differentiable: linear in the squared distances).
pub fn multilaterate(distances: Tensor<3>, anchors: &(Tensor<3>, Tensor<3>, Tensor<3>, Tensor<3>)) -> Tensor<3> {
    let (centroid, centred, squared, solve_t) = anchors;
    let weights = distances.powi_scalar(2) - squared.clone();
    weights.matmul(centred.clone()).matmul(solve_t.clone()) + centroid.clone()
}

/// Mean depth `[1]` of `points` `[B, N, 3]` behind the tangent plane of their nearest object
/// point (`object` and `normals` `[B, M, 3]`); the nearest point is chosen without gradient.
pub fn penetration(points: Tensor<3>, object: Tensor<3>, normals: Tensor<3>) -> Tensor<1> {
    let [b, n, _] = points.dims();
    let gaps = (points.clone().detach().unsqueeze_dim::<4>(2) - object.clone().unsqueeze_dim::<4>(1))
        .powi_scalar(2)
        .sum_dim(3)
        .squeeze_dim::<3>(3);
    let nearest = gaps.argmin(2).reshape([b, n, 1]).repeat_dim(2, 3);
    let anchor = object.gather(1, nearest.clone());
    let normal = normals.gather(1, nearest);
    let depth = ((points - anchor) * normal).sum_dim(2);
    burn::tensor::activation::relu(-depth).mean()
}

/// The loss of `model` on `batch` with reparameterisation noise `noise` `[B, L]`: the weighted
/// total (for backward) and its terms.
pub fn loss(
    model: &DroNet,
    batch: &PreparedBatch,
    config: &DroConfig,
    weights: &LossWeights,
    noise: Tensor<2>,
) -> (Tensor<1>, LossReport) {
    let (robot_features, object_features) = model.features(&batch.inputs, config.neighbours);
    let (mean, log_variance) = model.posterior(
        batch.robot_target.clone(),
        batch.inputs.object.clone(),
        (&robot_features, &object_features),
        batch.latent_neighbours.clone(),
        config.latent_neighbours,
    );
    let z = mean.clone() + (log_variance.clone() * 0.5).exp() * noise;
    let distances = model.distances((&robot_features, &object_features), z, 0);
    let distance = (distances.clone() - batch.truth.clone()).abs().mean();
    let kl_sum = ((log_variance.clone().exp() + mean.powi_scalar(2) - log_variance - 1.0) * 0.5).sum();
    let kl = (kl_sum.powi_scalar(2) + 1.0).sqrt() - 1.0;
    let placed = multilaterate(distances, &batch.anchors);
    let points =
        (placed.clone() - batch.robot_target.clone()).powi_scalar(2).sum_dim(2).add_scalar(1e-12).sqrt().mean();
    let penetration = penetration(placed, batch.inputs.object.clone(), batch.normals.clone());
    let total = distance.clone() * weights.distance
        + kl.clone() * weights.kl
        + points.clone() * weights.points
        + penetration.clone() * weights.penetration;
    let scalar = |t: &Tensor<1>| f64::from(t.clone().into_scalar::<f32>());
    let report = LossReport {
        total: scalar(&total),
        distance: scalar(&distance),
        kl: scalar(&kl),
        points: scalar(&points),
        penetration: scalar(&penetration),
    };
    (total, report)
}

/// A model with its Adam state: [`Trainer::step`] takes one batch.
pub struct Trainer {
    /// The model (on an autodiff device); `None` only while a step holds it.
    model: Option<DroNet>,
    optimizer: burn::optim::ModuleOptimizer,
    /// Learning rate (DRO: 1e-4).
    pub learning_rate: f64,
    /// Loss weights.
    pub weights: LossWeights,
    /// The sizes.
    pub config: DroConfig,
    /// Steps taken, and steps whose gradient held a NaN and was dropped.
    pub steps: (u64, u64),
    rng: Rng,
}

impl Trainer {
    /// A new model of `config` on `device` (made autodiff here), its weights seeded by `seed`.
    pub fn new(config: DroConfig, device: &Device, seed: u64, learning_rate: f64) -> Trainer {
        let device = device.clone().autodiff();
        device.seed(seed);
        let model = DroNet::new(&config, &device);
        let optimizer = AdamConfig::new().init();
        Trainer {
            model: Some(model),
            optimizer,
            learning_rate,
            weights: LossWeights::default(),
            config,
            steps: (0, 0),
            rng: Rng::stream(seed, 0xD50),
        }
    }

    /// One step of Adam on `samples`; returns the loss terms before the step.
    pub fn step(&mut self, samples: &[Sample]) -> Result<LossReport> {
        let device = self.device();
        let batch = prepare(samples, &self.config, &device)?;
        let latent = self.config.latent;
        let noise: Vec<f32> = (0..samples.len() * latent).map(|_| self.rng.normal() as f32).collect();
        let noise = Tensor::<2>::from_data(TensorData::new(noise, [samples.len(), latent]), &device);
        let (total, report) = loss(self.model(), &batch, &self.config, &self.weights, noise);
        self.steps.0 += 1;
        if !report.total.is_finite() {
            self.steps.1 += 1;
            return Ok(report);
        }
        let gradients = GradientsParams::from_grads(total.backward(), self.model());
        let model = self.model.take().expect("the model is back after every step");
        self.model = Some(self.optimizer.step(self.learning_rate, model, gradients));
        Ok(report)
    }

    /// Replaces the weights by `record` and, if `optimizer` exists, Adam's state by the one
    /// saved there (a resumed run). On an error the trainer keeps its own weights.
    pub fn load(
        &mut self,
        record: burn::store::ModuleRecord,
        optimizer: &std::path::Path,
    ) -> Result<(), burn::store::RecordError> {
        let model = self.model().clone().try_load_record(record)?;
        self.model = Some(model);
        if optimizer.exists() {
            let fresh = std::mem::replace(&mut self.optimizer, AdamConfig::new().init());
            self.optimizer = fresh.load(optimizer)?;
        }
        Ok(())
    }

    /// Writes Adam's state to `path`.
    pub fn save_optimizer(&self, path: &std::path::Path) -> Result<(), burn::store::RecordError> {
        self.optimizer.save(path)
    }

    /// The model being trained.
    pub fn model(&self) -> &DroNet {
        self.model.as_ref().expect("the model is back after every step")
    }

    /// The device the model lives on.
    pub fn device(&self) -> Device {
        self.model().devices().into_iter().next().expect("a model has parameters")
    }

    /// The model without autodiff, for inference.
    pub fn inference_model(&self) -> DroNet {
        self.model().valid()
    }
}
