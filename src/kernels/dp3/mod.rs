//! DP3's inference: the observation encoder and the DDIM denoising of an action chunk, for many
//! observations at once, without burn. `crate::policy::net::Dp3Net` (feature `learn`) is the trained
//! network; [`Dp3Weights`] is the same network as plain arrays (from `Dp3Net::weights`), which
//! both backends here run.
//!
//! # Why a kernel family of its own
//!
//! A chunk is ten U-Net passes over one small sequence (horizon 8). Run as a chain of tensor
//! operations, every layer is a separate allocation, launch and pass over memory; at batch 1 the
//! time goes to that overhead, at batch 256 to convolutions the backend runs as generic loops.
//! Here the whole chunk is one planned program:
//!
//! * the point encoder runs cloud by cloud in tiles of points, the three per-point layers and the
//!   running maximum over the tile without writing the per-point features out
//!   ([`POINT_TILE`]);
//! * FiLM's linear layer is split: `Mish(condition)` is `[Mish(step embedding); Mish(global)]`,
//!   so the global part of every block's scale and bias is computed once per chunk (the
//!   observations do not change between DDIM steps) and only the step part, one vector shared by
//!   the whole batch, per step;
//! * the U-Net's activations are stored channel-major over the batch, `[C][B · T]`: a convolution
//!   is one matrix product of the weights `[C_out, C_in · k]` with the unrolled input
//!   `[C_in · k, B · T]`, and joining the skip is appending rows;
//! * GroupNorm, Mish, FiLM and the residual sum are one pass over a block's output; the DDIM
//!   update runs on the final layer's output in place.
//!
//! The CPU twin ([`cpu`]) runs the matrix products with the `gemm` crate (packed, vectorised,
//! split across cores by rayon); the GPU ([`gpu`], `shaders/dp3.wgsl`) runs the same program as
//! one submission per chunk: every step's dispatches recorded once, the sample never read back
//! until the end. Both take their inputs in the layouts below and give the same numbers to
//! rounding (tests compare them with each other and with burn's forward).
//!
//! # Layouts and units
//!
//! Everything is in the policy's normalised units ([−1, 1] per channel):
//! * clouds `[B, n_obs, N, 3]`, states `[B, n_obs, state_dim]`, row-major;
//! * the global condition `[B, n_obs · 2 · feature]`, per step the point then the state feature;
//! * noise and the returned chunk `[B, horizon, action_dim]`.
//!
//! # Limits
//!
//! The horizon must be divisible by `2^(levels − 1)` (4 for three levels, as DP3 requires);
//! inputs must be finite. On the GPU every buffer must fit one storage binding: the unrolled
//! input of the widest convolution is `C_in · k · B · T` floats (≈ 5 MiB for the small network at
//! batch 256).

pub mod cpu;
pub mod gpu;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gpu::Backend;

/// Points per tile of the GPU's point encoder: per-point features of this many points are live
/// in workgroup memory at a time. Mirrors `POINT_TILE` in `shaders/dp3.wgsl`.
pub const POINT_TILE: usize = 4;

/// Widest encoder layer the GPU's workgroup memory holds (DP3's widest is 256). Mirrors
/// `MAX_WIDTH` in `shaders/dp3.wgsl`.
pub const MAX_POINT_WIDTH: usize = 256;

/// A linear layer: `y = x · weight + bias`, `weight` row-major `[input, output]` (burn's layout).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dense {
    /// Input width.
    pub input: usize,
    /// Output width.
    pub output: usize,
    /// `[input, output]`, row-major.
    pub weight: Vec<f32>,
    /// `[output]`.
    pub bias: Vec<f32>,
}

/// A normalisation's affine part and its ε (LayerNorm over a row, GroupNorm over a group).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Norm {
    /// Per-channel scale.
    pub gamma: Vec<f32>,
    /// Per-channel shift.
    pub beta: Vec<f32>,
    /// Added to the variance.
    pub epsilon: f32,
}

/// A 1-D convolution: `weight` row-major `[output, input, kernel]` (burn's and PyTorch's
/// layout), zero padding `padding` on both sides.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Conv {
    /// Input channels.
    pub input: usize,
    /// Output channels.
    pub output: usize,
    /// Kernel length.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Zeros added at each end.
    pub padding: usize,
    /// `[output, input, kernel]`.
    pub weight: Vec<f32>,
    /// `[output]`.
    pub bias: Vec<f32>,
    /// The weights packed for the CPU twin's narrow products (batch 1), made on first use.
    #[serde(skip)]
    pub panels: PanelCache,
}

/// Rows per panel of [`Panels`]: one AVX2 vector of `f32`.
pub const PANEL_ROWS: usize = 8;

/// A matrix `a` `[rows × depth]` packed for products with a few columns: panel `q` holds rows
/// `8q .. 8q + 8` as `[depth][8]`, contiguous, the last panel's missing rows zero. A product
/// then streams each panel once, front to back, and uses every weight it loads for all columns
/// (at batch 1 a chunk is bound by streaming the weights ten times, so their layout is its
/// speed).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Panels {
    /// Rows of `a` (the product's output rows).
    pub rows: usize,
    /// Columns of `a` (the product's reduction length).
    pub depth: usize,
    /// `[rows.div_ceil(8)][depth][8]`.
    pub data: Vec<f32>,
}

impl Panels {
    /// Packs the matrix whose element `(row, p)` is `element(row, p)`.
    pub fn pack(rows: usize, depth: usize, element: impl Fn(usize, usize) -> f32) -> Panels {
        let mut data = vec![0.0f32; rows.div_ceil(PANEL_ROWS) * depth * PANEL_ROWS];
        for (q, panel) in data.chunks_mut(depth * PANEL_ROWS).enumerate() {
            for (p, lanes) in panel.chunks_mut(PANEL_ROWS).enumerate() {
                for (l, lane) in lanes.iter_mut().enumerate() {
                    let row = q * PANEL_ROWS + l;
                    if row < rows {
                        *lane = element(row, p);
                    }
                }
            }
        }
        Panels { rows, depth, data }
    }
}

/// Lazily packed [`Panels`] of a layer's weights. Never part of a comparison.
#[derive(Clone, Debug, Default)]
pub struct PanelCache(std::sync::OnceLock<Panels>);

impl PartialEq for PanelCache {
    fn eq(&self, _: &PanelCache) -> bool {
        true
    }
}

impl PanelCache {
    fn get_or_pack(&self, pack: impl FnOnce() -> Panels) -> &Panels {
        self.0.get_or_init(pack)
    }
}

impl Conv {
    /// `weight` as the matrix `[output, input · kernel]` in panels (packed once).
    pub fn panels(&self) -> &Panels {
        self.panels.get_or_pack(|| {
            let depth = self.input * self.kernel;
            Panels::pack(self.output, depth, |row, p| self.weight[row * depth + p])
        })
    }

    /// Output length for an input of `length`.
    pub fn out_length(&self, length: usize) -> usize {
        (length + 2 * self.padding - self.kernel) / self.stride + 1
    }
}

/// A 1-D transposed convolution: `weight` row-major `[input, output, kernel]`; output position
/// `t · stride − padding + j` receives input `t` through tap `j`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConvTranspose {
    /// Input channels.
    pub input: usize,
    /// Output channels.
    pub output: usize,
    /// Kernel length.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Positions cut at each end.
    pub padding: usize,
    /// `[input, output, kernel]`.
    pub weight: Vec<f32>,
    /// `[output]`.
    pub bias: Vec<f32>,
    /// The weights packed for the CPU twin's narrow products (batch 1), made on first use.
    #[serde(skip)]
    pub panels: PanelCache,
}

impl ConvTranspose {
    /// `weight` as the matrix `[output · kernel, input]` (row `co · kernel + j`: tap `j` of
    /// output channel `co`) in panels (packed once).
    pub fn panels(&self) -> &Panels {
        self.panels.get_or_pack(|| {
            let taps = self.output * self.kernel;
            Panels::pack(taps, self.input, |row, p| self.weight[p * taps + row])
        })
    }

    /// Output length for an input of `length`.
    pub fn out_length(&self, length: usize) -> usize {
        (length - 1) * self.stride + self.kernel - 2 * self.padding
    }
}

/// A conditional residual block: conv → GroupNorm → Mish, FiLM from the condition, conv →
/// GroupNorm → Mish, plus the input (through a 1 × 1 convolution when the widths differ).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResBlock {
    /// The first convolution (`kernel`, same length).
    pub first: Conv,
    /// Its GroupNorm.
    pub first_norm: Norm,
    /// The second convolution.
    pub second: Conv,
    /// Its GroupNorm.
    pub second_norm: Norm,
    /// `Mish(condition) → [scale (C), bias (C)]`, input `[step embedding; global condition]`.
    pub film: Dense,
    /// The 1 × 1 convolution of the input, when the widths differ.
    pub residual: Option<Conv>,
}

/// The observation encoder's weights (see `crate::policy::net`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderWeights {
    /// Per-point layers, each linear → LayerNorm → ReLU (3 → 64 → 128 → 256 in DP3).
    pub point_layers: Vec<(Dense, Norm)>,
    /// The pooled feature's projection, then LayerNorm.
    pub projection: (Dense, Norm),
    /// State MLP: linear → ReLU → linear.
    pub state_in: Dense,
    /// Its second layer.
    pub state_out: Dense,
}

/// A whole DP3 network as plain arrays, ready for [`predict`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dp3Weights {
    /// Action channels.
    pub action_dim: usize,
    /// State channels.
    pub state_dim: usize,
    /// Observation steps in the condition.
    pub n_obs_steps: usize,
    /// GroupNorm groups.
    pub groups: usize,
    /// Width of the sinusoidal step embedding.
    pub step_embedding: usize,
    /// The observation encoder.
    pub encoder: EncoderWeights,
    /// Step embedding MLP: linear → Mish → linear.
    pub step_in: Dense,
    /// Its second layer.
    pub step_out: Dense,
    /// Encoder levels: residual blocks, then the stride-2 convolution (none after the last).
    pub down: Vec<(Vec<ResBlock>, Option<Conv>)>,
    /// The middle blocks.
    pub middle: Vec<ResBlock>,
    /// Decoder levels, deepest first: residual blocks (on the skip joined), then the ×2
    /// transposed convolution.
    pub up: Vec<(Vec<ResBlock>, ConvTranspose)>,
    /// The final conv block.
    pub last_block: (Conv, Norm),
    /// The final 1 × 1 convolution to the action channels.
    pub last: Conv,
    /// FiLM's step parts per diffusion timestep, made on first use (see `cpu::step_parts`).
    #[serde(skip)]
    pub step_parts: StepPartsCache,
}

/// Per diffusion timestep, the step's part of every block's FiLM (blocks side by side): it
/// depends on the weights and the timestep only, and a sampler visits the same ten timesteps
/// in every chunk. Never part of a comparison; a clone starts empty.
#[derive(Debug, Default)]
pub struct StepPartsCache(std::sync::Mutex<std::collections::HashMap<usize, std::sync::Arc<Vec<f32>>>>);

impl Clone for StepPartsCache {
    fn clone(&self) -> StepPartsCache {
        StepPartsCache::default()
    }
}

impl PartialEq for StepPartsCache {
    fn eq(&self, _: &StepPartsCache) -> bool {
        true
    }
}

impl StepPartsCache {
    /// The parts for `timestep`, made by `make` the first time.
    pub fn get_or_make(&self, timestep: usize, make: impl FnOnce() -> Vec<f32>) -> std::sync::Arc<Vec<f32>> {
        // A poisoned lock only means another thread panicked mid-insert; the map is still valid.
        let mut map = self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        map.entry(timestep).or_insert_with(|| std::sync::Arc::new(make())).clone()
    }
}

/// Sizes for [`Dp3Weights::random`]: DP3's structure (module docs of `crate::policy::net`).
#[derive(Clone, Debug, PartialEq)]
pub struct RandomSizes {
    /// Action channels.
    pub action_dim: usize,
    /// State channels.
    pub state_dim: usize,
    /// U-Net level widths (multiples of 8).
    pub down_dims: Vec<usize>,
    /// Per-point encoder widths (DP3: 64, 128, 256).
    pub point_widths: Vec<usize>,
}

impl Dp3Weights {
    /// A network of DP3's structure (two observation steps, kernel 5, 8 groups, step embedding
    /// 128, features 64) with seeded weights uniform in ±1/√fan-in and norms' scales and shifts
    /// near 1 and 0: for tests and benchmarks of the kernels without a trained policy.
    pub fn random(sizes: &RandomSizes, seed: u64) -> Dp3Weights {
        let mut maker = RandomLayers { rng: crate::rng::Rng::new(seed) };
        let m = &mut maker;
        let (step_embedding, feature, kernel) = (128, 64, 5);
        let condition = step_embedding + 2 * 2 * feature;
        let mut width = 3;
        let mut point_layers = Vec::new();
        for &w in &sizes.point_widths {
            point_layers.push((m.dense(width, w), m.norm(w)));
            width = w;
        }
        let encoder = EncoderWeights {
            point_layers,
            projection: (m.dense(width, feature), m.norm(feature)),
            state_in: m.dense(sizes.state_dim, feature),
            state_out: m.dense(feature, feature),
        };
        let mut dims = vec![sizes.action_dim];
        dims.extend(&sizes.down_dims);
        let levels = sizes.down_dims.len();
        let mut down = Vec::new();
        for l in 0..levels {
            let blocks = vec![m.block(dims[l], dims[l + 1], condition), m.block(dims[l + 1], dims[l + 1], condition)];
            down.push((blocks, (l + 1 < levels).then(|| m.conv(dims[l + 1], dims[l + 1], 3, 2, 1))));
        }
        let widest = dims[levels];
        let middle = vec![m.block(widest, widest, condition), m.block(widest, widest, condition)];
        let mut up = Vec::new();
        for l in (1..levels).rev() {
            let (dim_in, dim_out) = (dims[l], dims[l + 1]);
            let blocks = vec![m.block(2 * dim_out, dim_in, condition), m.block(dim_in, dim_in, condition)];
            let c = m.conv(dim_in, dim_in, 4, 2, 1);
            let upsample = ConvTranspose {
                input: dim_in,
                output: dim_in,
                kernel: 4,
                stride: 2,
                padding: 1,
                weight: c.weight,
                bias: c.bias,
                panels: PanelCache::default(),
            };
            up.push((blocks, upsample));
        }
        let first = sizes.down_dims[0];
        Dp3Weights {
            action_dim: sizes.action_dim,
            state_dim: sizes.state_dim,
            n_obs_steps: 2,
            groups: 8,
            step_embedding,
            encoder,
            step_in: m.dense(step_embedding, 4 * step_embedding),
            step_out: m.dense(4 * step_embedding, step_embedding),
            down,
            middle,
            up,
            last_block: (m.conv(first, first, kernel, 1, kernel / 2), m.norm(first)),
            last: m.conv(first, sizes.action_dim, 1, 1, 0),
            step_parts: StepPartsCache::default(),
        }
    }

    /// Width of one observation step's feature (point + state).
    pub fn step_feature(&self) -> usize {
        self.encoder.projection.0.output + self.encoder.state_out.output
    }

    /// Width of the global condition.
    pub fn global_condition(&self) -> usize {
        self.n_obs_steps * self.step_feature()
    }

    /// Every residual block in the order the U-Net runs them.
    pub fn blocks(&self) -> impl Iterator<Item = &ResBlock> {
        self.down
            .iter()
            .flat_map(|(blocks, _)| blocks.iter())
            .chain(self.middle.iter())
            .chain(self.up.iter().flat_map(|(blocks, _)| blocks.iter()))
    }

    /// The horizon must halve evenly at every downsampling.
    pub fn check_horizon(&self, horizon: usize) -> Result<()> {
        let factor = 1usize << self.down.iter().filter(|(_, d)| d.is_some()).count();
        if horizon == 0 || !horizon.is_multiple_of(factor) {
            return Err(Error::InvalidValue {
                what: "DP3 horizon".into(),
                problem: format!("{horizon} is not a positive multiple of {factor} (the U-Net halves it per level)"),
            });
        }
        Ok(())
    }
}

/// One DDIM step's coefficients: from the sample at `timestep` to the one at the next (lower)
/// timestep, `x_prev = √ᾱ_prev x₀ + √(1 − ᾱ_prev) ε` with `ε = (x − √ᾱ x₀) / √(1 − ᾱ)` taken
/// from the unclipped prediction `x₀` (`crate::policy::diffusion` derives them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DenoiseStep {
    /// The diffusion step the network is told.
    pub timestep: usize,
    /// `√ᾱ` at `timestep`.
    pub sqrt_alpha: f64,
    /// `√(1 − ᾱ)` at `timestep`.
    pub sqrt_one_minus_alpha: f64,
    /// `√ᾱ` at the next timestep (1 after the last).
    pub sqrt_alpha_prev: f64,
    /// `√(1 − ᾱ)` at the next timestep.
    pub sqrt_one_minus_alpha_prev: f64,
}

/// A deterministic sampler's steps, in the order they run.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    /// The steps.
    pub steps: Vec<DenoiseStep>,
    /// Clip the predicted clean sample to [−1, 1] (after taking its noise).
    pub clip_sample: bool,
}

/// One deterministic DDIM update of `sample` in place from the network's clean prediction
/// (element by element, in `f64`).
pub fn denoise_update(step: &DenoiseStep, clip_sample: bool, predicted_clean: &[f32], sample: &mut [f32]) {
    for (x, &x0) in sample.iter_mut().zip(predicted_clean) {
        let x0 = f64::from(x0);
        let epsilon = (f64::from(*x) - step.sqrt_alpha * x0) / step.sqrt_one_minus_alpha;
        let x0 = if clip_sample { x0.clamp(-1.0, 1.0) } else { x0 };
        *x = (step.sqrt_alpha_prev * x0 + step.sqrt_one_minus_alpha_prev * epsilon) as f32;
    }
}

/// Seeded layers for [`Dp3Weights::random`].
struct RandomLayers {
    rng: crate::rng::Rng,
}

impl RandomLayers {
    fn values(&mut self, count: usize, fan_in: usize) -> Vec<f32> {
        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
        (0..count).map(|_| self.rng.uniform(-bound, bound)).collect()
    }

    fn dense(&mut self, input: usize, output: usize) -> Dense {
        Dense { input, output, weight: self.values(input * output, input), bias: self.values(output, input) }
    }

    fn norm(&mut self, width: usize) -> Norm {
        let gamma = (0..width).map(|_| self.rng.uniform(0.8, 1.2)).collect();
        let beta = (0..width).map(|_| self.rng.uniform(-0.2, 0.2)).collect();
        Norm { gamma, beta, epsilon: 1e-5 }
    }

    fn conv(&mut self, input: usize, output: usize, kernel: usize, stride: usize, padding: usize) -> Conv {
        let weight = self.values(output * input * kernel, input * kernel);
        let bias = self.values(output, input * kernel);
        Conv { input, output, kernel, stride, padding, weight, bias, panels: PanelCache::default() }
    }

    fn block(&mut self, input: usize, output: usize, condition: usize) -> ResBlock {
        ResBlock {
            first: self.conv(input, output, 5, 1, 2),
            first_norm: self.norm(output),
            second: self.conv(output, output, 5, 1, 2),
            second_norm: self.norm(output),
            film: self.dense(condition, 2 * output),
            residual: (input != output).then(|| self.conv(input, output, 1, 1, 0)),
        }
    }
}

/// The sinusoidal embedding of diffusion step `t` (`width` values: half sines, half cosines of
/// `t · 10000^(−k / (half − 1))`), as `crate::policy::net::Dp3Net` computes it.
pub fn step_features(t: usize, width: usize) -> Vec<f32> {
    let half = width / 2;
    let scale = (10000f64).ln() / (half as f64 - 1.0).max(1.0);
    let angles: Vec<f64> = (0..half).map(|k| t as f64 * (-(k as f64) * scale).exp()).collect();
    angles.iter().map(|a| a.sin() as f32).chain(angles.iter().map(|a| a.cos() as f32)).collect()
}

/// `x · tanh(softplus(x))` with one exponential: `tanh(ln(1 + eˣ)) = n / (n + 2)` for
/// `n = eˣ (eˣ + 2)`; above 20 it is `x` to rounding (and `n` would overflow).
#[inline]
pub fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * n / (n + 2.0)
}

/// `[rows, channels]` row-major → channel-major `[channels][rows]` (the U-Net's layout).
pub(crate) fn to_channel_major(values: &[f32], channels: usize) -> Vec<f32> {
    let rows = values.len() / channels;
    let mut out = vec![0.0f32; values.len()];
    for (i, v) in values.iter().enumerate() {
        out[(i % channels) * rows + i / channels] = *v;
    }
    out
}

/// Undoes [`to_channel_major`].
pub(crate) fn from_channel_major(values: &[f32], channels: usize) -> Vec<f32> {
    let rows = values.len() / channels;
    (0..values.len()).map(|i| values[(i % channels) * rows + i / channels]).collect()
}

/// One chunk's inputs, checked: batch rows and their arrays in the module's layouts.
#[derive(Clone, Copy, Debug)]
pub struct ChunkInputs<'a> {
    /// Batch rows.
    pub batch: usize,
    /// Points per cloud.
    pub points: usize,
    /// Actions per chunk.
    pub horizon: usize,
    /// `[B, n_obs, N, 3]`.
    pub clouds: &'a [f32],
    /// `[B, n_obs, state_dim]`.
    pub states: &'a [f32],
    /// `[B, horizon, action_dim]`: the starting sample (standard normal).
    pub noise: &'a [f32],
}

impl ChunkInputs<'_> {
    fn check(&self, weights: &Dp3Weights) -> Result<()> {
        weights.check_horizon(self.horizon)?;
        let (b, s) = (self.batch, weights.n_obs_steps);
        let expect = [
            ("DP3 clouds", self.clouds.len(), b * s * self.points * 3),
            ("DP3 states", self.states.len(), b * s * weights.state_dim),
            ("DP3 noise", self.noise.len(), b * self.horizon * weights.action_dim),
        ];
        for (what, got, expected) in expect {
            if got != expected {
                return Err(Error::ShapeMismatch { what: what.into(), expected, got });
            }
        }
        if self.batch == 0 || self.points == 0 {
            return Err(Error::Empty { what: "DP3 batch (rows and points)".into() });
        }
        for (what, values) in [("clouds", self.clouds), ("states", self.states), ("noise", self.noise)] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(Error::InvalidValue {
                    what: format!("DP3 {what}, value {i}"),
                    problem: format!("{} is not finite", values[i]),
                });
            }
        }
        Ok(())
    }
}

/// A network ready to predict chunks on one backend: on the GPU its weights stay uploaded
/// between chunks.
pub enum Dp3Predictor {
    /// The CPU twin.
    Cpu(Box<Dp3Weights>),
    /// The weights on a GPU.
    Gpu(Box<gpu::Dp3Gpu>),
}

impl Dp3Predictor {
    /// `weights` on `backend` (uploaded once on a GPU).
    pub fn new(backend: &Backend, weights: &Dp3Weights) -> Result<Dp3Predictor> {
        Ok(match backend {
            Backend::Cpu => Dp3Predictor::Cpu(Box::new(weights.clone())),
            Backend::Gpu(ctx) => Dp3Predictor::Gpu(Box::new(gpu::Dp3Gpu::new(ctx, weights)?)),
        })
    }

    /// The network's weights.
    pub fn weights(&self) -> &Dp3Weights {
        match self {
            Dp3Predictor::Cpu(w) => w,
            Dp3Predictor::Gpu(g) => g.weights(),
        }
    }

    /// As [`predict`].
    pub fn predict(&self, schedule: &Schedule, inputs: &ChunkInputs) -> Result<Vec<f32>> {
        inputs.check(self.weights())?;
        match self {
            Dp3Predictor::Cpu(w) => Ok(cpu::predict(w, schedule, inputs)),
            Dp3Predictor::Gpu(g) => g.predict(schedule, inputs),
        }
    }
}

/// The denoised action chunk `[B, horizon, action_dim]` (normalised) from `inputs`: the
/// observations encoded once, then `ddim`'s steps from `inputs.noise`, each step's clean-sample
/// prediction clipped and stepped by [`denoise_update`].
///
/// Errors: arrays of the wrong lengths, a horizon the U-Net cannot halve, a non-finite input; on
/// the GPU, a buffer over one storage binding (split the batch).
pub fn predict(backend: &Backend, weights: &Dp3Weights, schedule: &Schedule, inputs: &ChunkInputs) -> Result<Vec<f32>> {
    inputs.check(weights)?;
    match backend {
        Backend::Cpu => Ok(cpu::predict(weights, schedule, inputs)),
        Backend::Gpu(ctx) => gpu::Dp3Gpu::new(ctx, weights)?.predict(schedule, inputs),
    }
}

/// The global condition `[B, n_obs · 2 · feature]` of `inputs`' observations (the noise is not
/// used), on the CPU: for tests and for callers that denoise elsewhere.
pub fn encode_cpu(weights: &Dp3Weights, inputs: &ChunkInputs) -> Result<Vec<f32>> {
    inputs.check(weights)?;
    Ok(cpu::encode(weights, inputs))
}

#[cfg(all(test, feature = "learn"))]
mod tests;
