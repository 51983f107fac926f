//! DP3's network in burn (components spec §8): the observation encoder and the conditional 1-D
//! temporal U-Net that denoises an action sequence.
//!
//! # Observation encoder (per observation step)
//!
//! A PointNet without transform nets: a shared per-point MLP 3 → 64 → 128 → 256 (each layer
//! linear, LayerNorm, ReLU), the maximum over the points, a linear layer to 64 and LayerNorm.
//! The state goes through linear 64, ReLU, linear 64. Both together are 128 numbers per step;
//! `n_obs_steps` steps are stacked into the global condition (256 for two).
//!
//! # Denoiser
//!
//! The diffusion step's sinusoidal embedding (128) → linear 512 → Mish → linear 128, joined to
//! the global condition. The U-Net runs over time (the `horizon` actions as a 1-D signal with
//! the action channels): per level two residual blocks then a stride-2 convolution (none after
//! the last level), two middle blocks, then per level the skip joined, two residual blocks and a
//! ×2 transposed convolution, and a final convolution block and 1 × 1 convolution to the action
//! channels. A residual block is conv (kernel 5) → GroupNorm(8) → Mish, FiLM (per-channel scale
//! and bias from Mish → linear of the condition), a second conv block, plus a 1 × 1 convolution
//! of the input when the widths differ. Widths are [`UnetConfig::down_dims`]: DP3's
//! [512, 1024, 2048] (≈ 255 M parameters) or SimpleDP3's [128, 256, 384] (≈ 13 M), and a small
//! default that trains on the 2-core CPU.

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::tensor::activation::{mish, relu};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::kernels::dp3;

/// The sizes of a DP3 network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UnetConfig {
    /// Action channels (the U-Net's input and output width).
    pub action_dim: usize,
    /// State channels.
    pub state_dim: usize,
    /// Observation steps stacked into the condition.
    pub n_obs_steps: usize,
    /// Widths of the U-Net's levels.
    pub down_dims: Vec<usize>,
    /// Convolution kernel (5).
    pub kernel: usize,
    /// GroupNorm groups (8).
    pub groups: usize,
    /// Width of the diffusion step's sinusoidal embedding (128).
    pub step_embedding: usize,
    /// Widths of the point encoder's per-point layers (64, 128, 256).
    pub point_widths: Vec<usize>,
    /// Width of each observation's point feature and state feature (64).
    pub feature: usize,
}

impl UnetConfig {
    /// DP3's widths for `action_dim` actions and `state_dim` states, two observations.
    pub fn dp3(action_dim: usize, state_dim: usize) -> UnetConfig {
        UnetConfig {
            action_dim,
            state_dim,
            n_obs_steps: 2,
            down_dims: vec![512, 1024, 2048],
            kernel: 5,
            groups: 8,
            step_embedding: 128,
            point_widths: vec![64, 128, 256],
            feature: 64,
        }
    }

    /// SimpleDP3's U-Net widths [128, 256, 384].
    pub fn simple(action_dim: usize, state_dim: usize) -> UnetConfig {
        UnetConfig { down_dims: vec![128, 256, 384], ..UnetConfig::dp3(action_dim, state_dim) }
    }

    /// The engine's small default, [64, 128, 256], for training on a 2-core CPU.
    pub fn small(action_dim: usize, state_dim: usize) -> UnetConfig {
        UnetConfig { down_dims: vec![64, 128, 256], ..UnetConfig::dp3(action_dim, state_dim) }
    }

    /// Width of the global condition: per observation step a point and a state feature.
    pub fn global_condition(&self) -> usize {
        2 * self.feature * self.n_obs_steps
    }

    /// Checks the sizes: positive widths, each divisible by the groups, at least one level, an
    /// odd kernel, an even step embedding.
    pub fn validate(&self) -> Result<()> {
        let bad = |problem: String| Error::InvalidValue { what: "DP3 network sizes".into(), problem };
        if self.action_dim == 0 || self.state_dim == 0 || self.n_obs_steps == 0 || self.feature == 0 {
            return Err(bad("action, state, observation steps and feature widths must be positive".into()));
        }
        if self.down_dims.is_empty() || self.down_dims.iter().any(|d| *d == 0 || d % self.groups.max(1) != 0) {
            return Err(bad(format!(
                "down_dims {:?} must be positive multiples of {} groups",
                self.down_dims, self.groups
            )));
        }
        if self.kernel.is_multiple_of(2) || !self.step_embedding.is_multiple_of(2) || self.point_widths.is_empty() {
            return Err(bad("the kernel must be odd, the step embedding even, the point encoder have layers".into()));
        }
        Ok(())
    }
}

/// Linear → LayerNorm → ReLU, one point-encoder layer.
#[derive(Module, Debug)]
struct PointLayer {
    linear: Linear,
    norm: LayerNorm,
}

/// The observation encoder (module docs).
#[derive(Module, Debug)]
pub struct ObsEncoder {
    layers: Vec<PointLayer>,
    projection: Linear,
    projection_norm: LayerNorm,
    state_in: Linear,
    state_out: Linear,
}

impl ObsEncoder {
    fn new(config: &UnetConfig, device: &Device) -> ObsEncoder {
        let mut width = 3;
        let layers = config
            .point_widths
            .iter()
            .map(|&w| {
                let layer = PointLayer {
                    linear: LinearConfig::new(width, w).init(device),
                    norm: LayerNormConfig::new(w).init(device),
                };
                width = w;
                layer
            })
            .collect();
        ObsEncoder {
            layers,
            projection: LinearConfig::new(width, config.feature).init(device),
            projection_norm: LayerNormConfig::new(config.feature).init(device),
            state_in: LinearConfig::new(config.state_dim, config.feature).init(device),
            state_out: LinearConfig::new(config.feature, config.feature).init(device),
        }
    }

    /// `points` `[B, N, 3]` and `state` `[B, D]` (normalised) → `[B, 2·feature]`.
    pub fn forward(&self, points: Tensor<3>, state: Tensor<2>) -> Tensor<2> {
        let mut h = points;
        for layer in &self.layers {
            h = relu(layer.norm.forward(layer.linear.forward(h)));
        }
        let pooled = h.max_dim(1).squeeze_dim::<2>(1);
        let point_feature = self.projection_norm.forward(self.projection.forward(pooled));
        let state_feature = self.state_out.forward(relu(self.state_in.forward(state)));
        Tensor::cat(vec![point_feature, state_feature], 1)
    }
}

/// Conv1d (same length) → GroupNorm → Mish.
#[derive(Module, Debug)]
struct ConvBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl ConvBlock {
    fn new(input: usize, output: usize, kernel: usize, groups: usize, device: &Device) -> ConvBlock {
        ConvBlock {
            conv: Conv1dConfig::new(input, output, kernel)
                .with_padding(PaddingConfig1d::Explicit(kernel / 2, kernel / 2))
                .init(device),
            norm: GroupNormConfig::new(groups, output).init(device),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(self.norm.forward(self.conv.forward(x)))
    }
}

/// The conditional residual block with FiLM (module docs).
#[derive(Module, Debug)]
struct ResidualBlock {
    first: ConvBlock,
    second: ConvBlock,
    film: Linear,
    residual: Option<Conv1d>,
    channels: usize,
}

impl ResidualBlock {
    fn new(input: usize, output: usize, condition: usize, config: &UnetConfig, device: &Device) -> ResidualBlock {
        ResidualBlock {
            first: ConvBlock::new(input, output, config.kernel, config.groups, device),
            second: ConvBlock::new(output, output, config.kernel, config.groups, device),
            film: LinearConfig::new(condition, 2 * output).init(device),
            residual: (input != output).then(|| Conv1dConfig::new(input, output, 1).init(device)),
            channels: output,
        }
    }

    /// `x` `[B, C_in, T]`, `condition` `[B, cond]` → `[B, C_out, T]`.
    fn forward(&self, x: Tensor<3>, condition: Tensor<2>) -> Tensor<3> {
        let h = self.first.forward(x.clone());
        let film = self.film.forward(mish(condition)).unsqueeze_dim::<3>(2);
        let scale = film.clone().narrow(1, 0, self.channels);
        let bias = film.narrow(1, self.channels, self.channels);
        let h = self.second.forward(scale * h + bias);
        let skip = match &self.residual {
            Some(conv) => conv.forward(x),
            None => x,
        };
        h + skip
    }
}

/// One encoder level: two residual blocks, then halving the length (not after the last).
#[derive(Module, Debug)]
struct Down {
    blocks: Vec<ResidualBlock>,
    downsample: Option<Conv1d>,
}

/// One decoder level: the skip joined, two residual blocks, then doubling the length.
#[derive(Module, Debug)]
struct Up {
    blocks: Vec<ResidualBlock>,
    upsample: ConvTranspose1d,
}

/// DP3's network: observation encoder and conditional U-Net (module docs).
#[derive(Module, Debug)]
pub struct Dp3Net {
    /// The observation encoder.
    pub encoder: ObsEncoder,
    step_in: Linear,
    step_out: Linear,
    down: Vec<Down>,
    middle: Vec<ResidualBlock>,
    up: Vec<Up>,
    last_block: ConvBlock,
    last: Conv1d,
    step_embedding: usize,
    n_obs_steps: usize,
}

impl Dp3Net {
    /// A freshly initialised network of `config` (checked) on `device`.
    pub fn new(config: &UnetConfig, device: &Device) -> Result<Dp3Net> {
        config.validate()?;
        let condition = config.step_embedding + config.global_condition();
        let mut dims = vec![config.action_dim];
        dims.extend(&config.down_dims);
        let levels = config.down_dims.len();
        let down = (0..levels)
            .map(|l| Down {
                blocks: vec![
                    ResidualBlock::new(dims[l], dims[l + 1], condition, config, device),
                    ResidualBlock::new(dims[l + 1], dims[l + 1], condition, config, device),
                ],
                downsample: (l + 1 < levels).then(|| {
                    Conv1dConfig::new(dims[l + 1], dims[l + 1], 3)
                        .with_stride(2)
                        .with_padding(PaddingConfig1d::Explicit(1, 1))
                        .init(device)
                }),
            })
            .collect();
        let widest = *config.down_dims.last().expect("validated");
        let middle = (0..2).map(|_| ResidualBlock::new(widest, widest, condition, config, device)).collect();
        // Decoder levels, deepest first: the skip joined (2 · dims[l + 1]) down to dims[l].
        let up = (1..levels)
            .rev()
            .map(|l| {
                let (dim_in, dim_out) = (dims[l], dims[l + 1]);
                Up {
                    blocks: vec![
                        ResidualBlock::new(2 * dim_out, dim_in, condition, config, device),
                        ResidualBlock::new(dim_in, dim_in, condition, config, device),
                    ],
                    upsample: ConvTranspose1dConfig::new([dim_in, dim_in], 4)
                        .with_stride(2)
                        .with_padding(1)
                        .init(device),
                }
            })
            .collect();
        let first = config.down_dims[0];
        Ok(Dp3Net {
            encoder: ObsEncoder::new(config, device),
            step_in: LinearConfig::new(config.step_embedding, 4 * config.step_embedding).init(device),
            step_out: LinearConfig::new(4 * config.step_embedding, config.step_embedding).init(device),
            down,
            middle,
            up,
            last_block: ConvBlock::new(first, first, config.kernel, config.groups, device),
            last: Conv1dConfig::new(first, config.action_dim, 1).init(device),
            step_embedding: config.step_embedding,
            n_obs_steps: config.n_obs_steps,
        })
    }

    /// The global condition of a batch: `points` `[B, n_obs, N, 3]`, `state` `[B, n_obs, D]`
    /// (normalised) → `[B, n_obs · 2 · feature]`, the steps' features side by side.
    pub fn condition(&self, points: Tensor<4>, state: Tensor<3>) -> Tensor<2> {
        let [b, steps, n, _] = points.dims();
        let d = state.dims()[2];
        let features = self.encoder.forward(points.reshape([b * steps, n, 3]), state.reshape([b * steps, d]));
        let width = features.dims()[1];
        features.reshape([b, steps * width])
    }

    /// The sinusoidal embedding of diffusion steps `timesteps` (one per batch row): half sines,
    /// half cosines of `t · 10000^(−k / (half − 1))`.
    fn step_features(&self, timesteps: &[usize], device: &Device) -> Tensor<2> {
        let half = self.step_embedding / 2;
        let scale = (10000f64).ln() / (half as f64 - 1.0).max(1.0);
        let mut values = Vec::with_capacity(timesteps.len() * self.step_embedding);
        for &t in timesteps {
            let angles: Vec<f64> = (0..half).map(|k| t as f64 * (-(k as f64) * scale).exp()).collect();
            values.extend(angles.iter().map(|a| a.sin() as f32));
            values.extend(angles.iter().map(|a| a.cos() as f32));
        }
        Tensor::from_data(TensorData::new(values, [timesteps.len(), self.step_embedding]), device)
    }

    /// The predicted clean action sequence `[B, horizon, action_dim]` from the noisy one
    /// `sample` (same shape), diffusion steps `timesteps` (one per row) and the global condition
    /// from [`Dp3Net::condition`].
    pub fn forward(&self, sample: Tensor<3>, timesteps: &[usize], global_condition: Tensor<2>) -> Tensor<3> {
        let device = sample.device();
        let step = self.step_out.forward(mish(self.step_in.forward(self.step_features(timesteps, &device))));
        let condition = Tensor::cat(vec![step, global_condition], 1);
        let mut x = sample.swap_dims(1, 2);
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            for block in &level.blocks {
                x = block.forward(x, condition.clone());
            }
            skips.push(x.clone());
            if let Some(conv) = &level.downsample {
                x = conv.forward(x);
            }
        }
        for block in &self.middle {
            x = block.forward(x, condition.clone());
        }
        // The skips are taken deepest first (the deepest joins the middle's output at its
        // length); the first level's is left unused, as in DP3.
        for level in &self.up {
            let skip = skips.pop().expect("one skip per decoder level");
            x = Tensor::cat(vec![x, skip], 1);
            x = self.up_blocks(level, x, &condition);
        }
        self.last.forward(self.last_block.forward(x)).swap_dims(1, 2)
    }

    fn up_blocks(&self, level: &Up, mut x: Tensor<3>, condition: &Tensor<2>) -> Tensor<3> {
        for block in &level.blocks {
            x = block.forward(x, condition.clone());
        }
        level.upsample.forward(x)
    }

    /// Observation steps the condition stacks.
    pub fn n_obs_steps(&self) -> usize {
        self.n_obs_steps
    }
}

/// The values of a parameter tensor.
fn values<const D: usize>(tensor: Tensor<D>) -> Result<Vec<f32>> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| Error::InvalidValue { what: "DP3 weights".into(), problem: format!("{e:?}") })
}

fn dense(linear: &Linear) -> Result<dp3::Dense> {
    let [input, output] = linear.weight.val().dims();
    let bias = match &linear.bias {
        Some(b) => values(b.val())?,
        None => vec![0.0; output],
    };
    Ok(dp3::Dense { input, output, weight: values(linear.weight.val())?, bias })
}

fn layer_norm(norm: &LayerNorm) -> Result<dp3::Norm> {
    let gamma = values(norm.gamma.val())?;
    let beta = match &norm.beta {
        Some(b) => values(b.val())?,
        None => vec![0.0; gamma.len()],
    };
    // LayerNorm keeps its ε private; every one here is built with the config's default.
    Ok(dp3::Norm { gamma, beta, epsilon: LayerNormConfig::new(1).epsilon as f32 })
}

fn group_norm(norm: &GroupNorm) -> Result<dp3::Norm> {
    let c = norm.num_channels;
    let gamma = match &norm.gamma {
        Some(g) => values(g.val())?,
        None => vec![1.0; c],
    };
    let beta = match &norm.beta {
        Some(b) => values(b.val())?,
        None => vec![0.0; c],
    };
    Ok(dp3::Norm { gamma, beta, epsilon: norm.epsilon as f32 })
}

fn conv(conv: &Conv1d) -> Result<dp3::Conv> {
    let [output, input, kernel] = conv.weight.val().dims();
    let padding = match conv.padding {
        PaddingConfig1d::Valid => 0,
        PaddingConfig1d::Explicit(left, right) if left == right => left,
        ref other => {
            return Err(Error::InvalidValue {
                what: "DP3 convolution".into(),
                problem: format!("padding {other:?} is not symmetric"),
            });
        }
    };
    let bias = match &conv.bias {
        Some(b) => values(b.val())?,
        None => vec![0.0; output],
    };
    let weight = values(conv.weight.val())?;
    Ok(dp3::Conv { input, output, kernel, stride: conv.stride, padding, weight, bias, panels: Default::default() })
}

fn conv_transpose(conv: &ConvTranspose1d) -> Result<dp3::ConvTranspose> {
    let [input, output, kernel] = conv.weight.val().dims();
    let bias = match &conv.bias {
        Some(b) => values(b.val())?,
        None => vec![0.0; output],
    };
    Ok(dp3::ConvTranspose {
        input,
        output,
        kernel,
        stride: conv.stride,
        padding: conv.padding,
        weight: values(conv.weight.val())?,
        bias,
        panels: Default::default(),
    })
}

fn res_block(block: &ResidualBlock) -> Result<dp3::ResBlock> {
    Ok(dp3::ResBlock {
        first: conv(&block.first.conv)?,
        first_norm: group_norm(&block.first.norm)?,
        second: conv(&block.second.conv)?,
        second_norm: group_norm(&block.second.norm)?,
        film: dense(&block.film)?,
        residual: block.residual.as_ref().map(conv).transpose()?,
    })
}

impl Dp3Net {
    /// The network as plain arrays for the engine's own inference kernels
    /// ([`crate::kernels::dp3`]), read from wherever its tensors live.
    pub fn weights(&self) -> Result<dp3::Dp3Weights> {
        let blocks = |blocks: &[ResidualBlock]| blocks.iter().map(res_block).collect::<Result<Vec<_>>>();
        let encoder = &self.encoder;
        let groups = self.last_block.norm.num_groups;
        Ok(dp3::Dp3Weights {
            action_dim: self.last.weight.val().dims()[0],
            state_dim: encoder.state_in.weight.val().dims()[0],
            n_obs_steps: self.n_obs_steps,
            groups,
            step_embedding: self.step_embedding,
            encoder: dp3::EncoderWeights {
                point_layers: encoder
                    .layers
                    .iter()
                    .map(|l| Ok((dense(&l.linear)?, layer_norm(&l.norm)?)))
                    .collect::<Result<Vec<_>>>()?,
                projection: (dense(&encoder.projection)?, layer_norm(&encoder.projection_norm)?),
                state_in: dense(&encoder.state_in)?,
                state_out: dense(&encoder.state_out)?,
            },
            step_in: dense(&self.step_in)?,
            step_out: dense(&self.step_out)?,
            down: self
                .down
                .iter()
                .map(|level| Ok((blocks(&level.blocks)?, level.downsample.as_ref().map(conv).transpose()?)))
                .collect::<Result<Vec<_>>>()?,
            middle: blocks(&self.middle)?,
            up: self
                .up
                .iter()
                .map(|level| Ok((blocks(&level.blocks)?, conv_transpose(&level.upsample)?)))
                .collect::<Result<Vec<_>>>()?,
            last_block: (conv(&self.last_block.conv)?, group_norm(&self.last_block.norm)?),
            last: conv(&self.last)?,
            step_parts: Default::default(),
        })
    }
}
