//! Training DP3 on a zarr dataset, and predicting action sequences with the trained weights.
//!
//! A step takes a batch of random windows ([`super::windows`]): the first `n_obs_steps` frames'
//! clouds and states condition the network, all `horizon` actions are the clean sample; each
//! row is noised to a random training step and the network is fitted to give the clean actions
//! back (mean squared error, in normalised units). AdamW with DP3's settings (β 0.95 / 0.999,
//! ε 1e-8, weight decay 1e-6), a constant learning rate after a linear warm-up (DemoGen's), and
//! an exponential moving average of the weights (DP3's EMA: decay `1 − (1 + step)^−0.75`, at
//! most 0.9999), which is what prediction uses.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::diffusion::Ddim;
use super::net::{Dp3Net, UnetConfig};
use super::normalize::Normalizer;
use super::windows::{Steps, Window, windows};
use crate::demogen::zarr::Dp3Dataset;
use crate::error::{Error, Result};
use crate::rng::Rng;

/// A dataset ready for training: normalised clouds (xyz only), states and actions, the
/// normalisers, and the windows.
#[derive(Clone, Debug)]
pub struct PolicyData {
    /// `T × N × 3` normalised cloud coordinates.
    pub clouds: Vec<f32>,
    /// `T × D` normalised states.
    pub states: Vec<f32>,
    /// `T × A` normalised actions.
    pub actions: Vec<f32>,
    /// Points per cloud `N`.
    pub points: usize,
    /// State width `D`.
    pub state_dim: usize,
    /// Action width `A`.
    pub action_dim: usize,
    /// The normalisers (points per coordinate, states, actions).
    pub normalizers: Normalizers,
    /// Every training window.
    pub windows: Vec<Window>,
    /// The steps the windows were cut for.
    pub steps: Steps,
}

/// The three normalisers of a policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizers {
    /// Point coordinates (3 channels).
    pub points: Normalizer,
    /// States.
    pub state: Normalizer,
    /// Actions.
    pub action: Normalizer,
}

impl PolicyData {
    /// `dataset` normalised and windowed for `steps`. Errors: lengths that disagree with the
    /// episode ends, non-finite values (named), invalid steps.
    pub fn new(dataset: &Dp3Dataset, steps: &Steps) -> Result<PolicyData> {
        let frames = dataset.episode_ends.last().copied().unwrap_or(0).max(0) as usize;
        let bad = |what: &str, got: usize, expected: usize| Error::ShapeMismatch {
            what: format!("dataset {what} (episode ends say {frames} frames)"),
            expected,
            got,
        };
        let (n, c) = (dataset.points, dataset.channels);
        if dataset.point_cloud.len() != frames * n * c {
            return Err(bad("point_cloud values", dataset.point_cloud.len(), frames * n * c));
        }
        if dataset.state.len() != frames * dataset.state_width {
            return Err(bad("state values", dataset.state.len(), frames * dataset.state_width));
        }
        if dataset.action.len() != frames * dataset.action_width {
            return Err(bad("action values", dataset.action.len(), frames * dataset.action_width));
        }
        if c < 3 || n == 0 {
            return Err(Error::InvalidValue {
                what: "dataset point_cloud".into(),
                problem: format!("{n} points of {c} channels; xyz needed"),
            });
        }
        let ends: Vec<usize> = dataset.episode_ends.iter().map(|e| (*e).max(0) as usize).collect();
        let windows = windows(&ends, steps)?;
        let mut clouds: Vec<f32> = dataset.point_cloud.chunks(c).flat_map(|p| p[..3].iter().copied()).collect();
        let mut states = dataset.state.clone();
        let mut actions = dataset.action.clone();
        let normalizers = Normalizers {
            points: Normalizer::fit("point_cloud", &clouds, 3)?,
            state: Normalizer::fit("state", &states, dataset.state_width)?,
            action: Normalizer::fit("action", &actions, dataset.action_width)?,
        };
        normalizers.points.apply(&mut clouds);
        normalizers.state.apply(&mut states);
        normalizers.action.apply(&mut actions);
        Ok(PolicyData {
            clouds,
            states,
            actions,
            points: n,
            state_dim: dataset.state_width,
            action_dim: dataset.action_width,
            normalizers,
            windows,
            steps: *steps,
        })
    }

    /// The batch of windows `chosen`: clouds `[B, n_obs, N, 3]`, states `[B, n_obs, D]` and
    /// actions `[B, horizon, A]`, host side.
    fn batch(&self, chosen: &[usize]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (mut clouds, mut states, mut actions) = (Vec::new(), Vec::new(), Vec::new());
        let (n3, d, a) = (self.points * 3, self.state_dim, self.action_dim);
        for &w in chosen {
            let window = &self.windows[w];
            for &f in &window[..self.steps.n_obs_steps] {
                clouds.extend_from_slice(&self.clouds[f * n3..(f + 1) * n3]);
                states.extend_from_slice(&self.states[f * d..(f + 1) * d]);
            }
            for &f in window {
                actions.extend_from_slice(&self.actions[f * a..(f + 1) * a]);
            }
        }
        (clouds, states, actions)
    }
}

/// How to train.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Windows per step (DemoGen's DP3: 512; DP3: 128).
    pub batch: usize,
    /// Learning rate after warm-up (1e-4).
    pub learning_rate: f64,
    /// Warm-up steps (500).
    pub warmup: u64,
    /// Seed of the weights, the batches, the steps and the noise.
    pub seed: u64,
}

impl Default for TrainOptions {
    fn default() -> TrainOptions {
        TrainOptions { batch: 128, learning_rate: 1e-4, warmup: 500, seed: 0 }
    }
}

/// AdamW with DP3's settings.
fn adamw() -> burn::optim::ModuleOptimizer {
    AdamWConfig::new().with_beta_1(0.95).with_beta_2(0.999).with_epsilon(1e-8).with_weight_decay(1e-6).init()
}

/// A network, its EMA copy and AdamW's state.
pub struct PolicyTrainer {
    model: Option<Dp3Net>,
    /// The moving average of the weights (what prediction uses).
    pub ema: Dp3Net,
    optimizer: burn::optim::ModuleOptimizer,
    /// The sizes.
    pub config: UnetConfig,
    /// The options.
    pub options: TrainOptions,
    /// The schedule.
    pub ddim: Ddim,
    /// Steps taken.
    pub step: u64,
    rng: Rng,
}

/// Collects every float parameter of a module, flattened, in visiting order.
struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        let count = value.shape().num_elements();
        self.0.push(value.reshape([count]).detach());
    }
}

/// Moves every float parameter towards the collected ones: `ema ← decay · ema + (1 − decay) · model`.
struct Blend {
    model: std::vec::IntoIter<Tensor<1>>,
    decay: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let model = self.model.next().expect("the EMA copy has the model's parameters");
        param.map(|ema| {
            let dims = ema.dims();
            (ema * self.decay + model.reshape(dims) * (1.0 - self.decay)).detach()
        })
    }
}

impl PolicyTrainer {
    /// A new network of `config` on `device` (made autodiff here), seeded by `options.seed`.
    pub fn new(config: UnetConfig, device: &Device, options: TrainOptions) -> Result<PolicyTrainer> {
        let device = device.clone().autodiff();
        device.seed(options.seed);
        let model = Dp3Net::new(&config, &device)?;
        let optimizer = adamw();
        Ok(PolicyTrainer {
            ema: model.clone(),
            model: Some(model),
            optimizer,
            config,
            rng: Rng::stream(options.seed, 0xD93),
            options,
            ddim: Ddim::dp3(),
            step: 0,
        })
    }

    /// The model being trained.
    pub fn model(&self) -> &Dp3Net {
        self.model.as_ref().expect("the model is back after every step")
    }

    /// One AdamW step on a random batch of `data`; returns the loss before the step (mean
    /// squared error of the clean actions, normalised). Errors: data of other widths than the
    /// network's.
    pub fn step(&mut self, data: &PolicyData) -> Result<f64> {
        if data.action_dim != self.config.action_dim
            || data.state_dim != self.config.state_dim
            || data.steps.n_obs_steps != self.config.n_obs_steps
        {
            return Err(Error::InvalidValue {
                what: "training data".into(),
                problem: format!(
                    "actions {} / state {} / {} observations; the network takes {} / {} / {}",
                    data.action_dim,
                    data.state_dim,
                    data.steps.n_obs_steps,
                    self.config.action_dim,
                    self.config.state_dim,
                    self.config.n_obs_steps
                ),
            });
        }
        let device = self.model().devices().into_iter().next().expect("a model has parameters");
        let b = self.options.batch.max(1);
        let chosen: Vec<usize> = (0..b).map(|_| self.rng.below(data.windows.len())).collect();
        let (clouds, states, actions) = data.batch(&chosen);
        let (obs, h, a) = (data.steps.n_obs_steps, data.steps.horizon, data.action_dim);
        let timesteps: Vec<usize> = (0..b).map(|_| self.rng.below(self.ddim.training_steps())).collect();
        let mut noisy = Vec::with_capacity(actions.len());
        let mut row = Vec::new();
        for (r, clean) in actions.chunks(h * a).enumerate() {
            let noise: Vec<f32> = (0..h * a).map(|_| self.rng.normal() as f32).collect();
            self.ddim.add_noise(clean, &noise, timesteps[r], &mut row);
            noisy.extend_from_slice(&row);
        }
        let cloud = Tensor::<4>::from_data(TensorData::new(clouds, [b, obs, data.points, 3]), &device);
        let state = Tensor::<3>::from_data(TensorData::new(states, [b, obs, data.state_dim]), &device);
        let target = Tensor::<3>::from_data(TensorData::new(actions, [b, h, a]), &device);
        let sample = Tensor::<3>::from_data(TensorData::new(noisy, [b, h, a]), &device);
        let model = self.model();
        let predicted = model.forward(sample, &timesteps, model.condition(cloud, state));
        let loss = (predicted - target).powi_scalar(2).mean();
        let value = f64::from(loss.clone().into_scalar::<f32>());
        self.step += 1;
        if !value.is_finite() {
            return Err(Error::InvalidValue {
                what: format!("training step {}", self.step),
                problem: format!("the loss is {value}"),
            });
        }
        let gradients = GradientsParams::from_grads(loss.backward(), self.model());
        let rate = self.options.learning_rate * ((self.step as f64) / self.options.warmup.max(1) as f64).min(1.0);
        let model = self.model.take().expect("the model is back after every step");
        let model = self.optimizer.step(rate, model, gradients);
        // DP3's EMA: power 0.75, inv_gamma 1, at most 0.9999, from step 0.
        let decay = (1.0 - (1.0 + self.step as f64).powf(-0.75)).clamp(0.0, 0.9999);
        let mut collect = Collect(Vec::new());
        model.visit(&mut collect);
        let ema = std::mem::replace(&mut self.ema, model.clone());
        self.ema = ema.map(&mut Blend { model: collect.0.into_iter(), decay });
        self.model = Some(model);
        Ok(value)
    }

    /// Writes AdamW's state to `path`.
    pub fn save_optimizer(&self, path: &std::path::Path) -> std::result::Result<(), burn::store::RecordError> {
        self.optimizer.save(path)
    }

    /// Takes up training from the checkpoint in `dir` ([`super::model`]): raw and EMA weights,
    /// AdamW's state and the step count. Errors name the file.
    pub fn resume(&mut self, dir: &std::path::Path) -> Result<()> {
        let failed = |path: &std::path::Path, e: &dyn std::fmt::Display| Error::Format {
            path: path.to_path_buf(),
            message: format!("cannot resume from it: {e}"),
        };
        let load = |module: Dp3Net, name: &str| -> Result<Dp3Net> {
            let path = dir.join(name);
            let record = burn::store::ModuleRecord::load(&path).map_err(|e| failed(&path, &e))?;
            module.try_load_record(record).map_err(|e| failed(&path, &e))
        };
        let model = load(self.model().clone(), "model.bpk")?;
        self.ema = load(self.ema.clone(), "weights.bpk")?;
        self.model = Some(model);
        let path = dir.join("optimizer.bpk");
        let fresh = std::mem::replace(&mut self.optimizer, adamw());
        self.optimizer = fresh.load(&path).map_err(|e| failed(&path, &e))?;
        let info: super::model::PolicyInfo = crate::io::read_versioned_json(
            &dir.join("policy.json"),
            super::model::FORMAT,
            |i: &super::model::PolicyInfo| &i.format,
        )?;
        self.step = info.step;
        Ok(())
    }

    /// The EMA weights without autodiff, for prediction.
    pub fn inference_model(&self) -> Dp3Net {
        self.ema.valid()
    }
}

/// Predicted action sequences `B × horizon × A` (normalised) for observations `clouds`
/// (`B × n_obs × N × 3`, normalised) and `states` (`B × n_obs × D`): DDIM from noise drawn
/// from `rng`, every row denoised together.
pub fn predict(
    model: &Dp3Net,
    ddim: &Ddim,
    clouds: Tensor<4>,
    states: Tensor<3>,
    horizon: usize,
    action_dim: usize,
    rng: &mut Rng,
) -> Result<Vec<f32>> {
    let device = clouds.device();
    let b = clouds.dims()[0];
    let condition = model.condition(clouds, states);
    let mut sample: Vec<f32> = (0..b * horizon * action_dim).map(|_| rng.normal() as f32).collect();
    for (index, &t) in ddim.timesteps.iter().enumerate() {
        let input = Tensor::<3>::from_data(TensorData::new(sample.clone(), [b, horizon, action_dim]), &device);
        let clean = model.forward(input, &vec![t; b], condition.clone());
        let clean = clean
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| Error::InvalidValue { what: "DP3 prediction".into(), problem: format!("{e:?}") })?;
        ddim.step(index, &clean, &mut sample);
    }
    Ok(sample)
}
