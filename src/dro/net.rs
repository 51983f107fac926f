//! DRO's network in burn: from a robot cloud (at the initial configuration) and an object cloud
//! to the matrix of distances between them at the grasp.
//!
//! # Architecture (components spec §4)
//!
//! 1. **Per-point encoders**, one for the robot and one for the object ([`EdgeEncoder`]): a
//!    k-nearest-neighbour graph over the points (built on the host: indices need no gradient),
//!    edge features `[x_j − x_i, x_i]`, a stack of shared per-edge linear layers (DGCNN's 1 × 1
//!    convolutions) with batch norm and LeakyReLU(0.2), the maximum over the neighbours after each
//!    layer, all of them concatenated with the mean over the points of the last, and a linear
//!    layer to the embedding width. The robot cloud is centred first.
//! 2. **Cross-attention both ways** ([`CrossBranch`]): a one-layer transformer encoder over the
//!    other cloud's features, a one-layer decoder over this cloud's (self-attention, then
//!    cross-attention to the encoded other), pre-norm, no dropout, added residually.
//! 3. **CVAE latent** ([`LatentEncoder`], training only): an edge encoder over the grasp-pose
//!    robot cloud and the object cloud together (points with their transformer features), max and
//!    mean pooled, an MLP to the latent's mean and log-variance. At inference `z ~ N(0, I)`.
//!    `z` is appended to every point's features.
//! 4. **Distance head** ([`DistanceHead`]): `D_ij = softplus((f(φ_R,i, φ_O,j) + f(φ_O,j, φ_R,i)) / 2)`
//!    with `f` an MLP on the concatenated pair. Its first layer is a sum of a first-argument and a
//!    second-argument projection, so both are computed once per point and only the smaller layers
//!    run per pair (about 12× less work per pair at full size than a first layer 2F wide); rows
//!    are taken [`ROW_BLOCK`] at a time at inference to bound memory.
//!
//! Differences from DRO, by choice: the robot encoder is trained with the rest (DRO pretrains it
//! contrastively and freezes it); the latent encoder is one edge layer and a plain MLP (DRO: a
//! five-layer DGCNN and an MLP with batch norm and dropout); by default the robot's start is
//! given with its wrist rotation taken out ([`RobotInput::Wrist`]; DRO's [`RobotInput::Centred`]
//! is a setting), so a random start at prediction is a cloud training has seen.

use burn::module::Module;
use burn::nn::transformer::{
    TransformerDecoder, TransformerDecoderConfig, TransformerDecoderInput, TransformerEncoder,
    TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{leaky_relu, relu, softplus};
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Robot rows of the distance matrix evaluated together at inference: bounds the per-pair
/// activations to `ROW_BLOCK × M × hidden` floats per ordering (DRO evaluates 128 × 128 blocks).
pub const ROW_BLOCK: usize = 128;

/// The network's sizes. [`DroConfig::full`] is DRO's; [`DroConfig::small`] trains on a 2-core CPU
/// in minutes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DroConfig {
    /// Points of the robot cloud and of the object cloud (DRO: 512 each).
    pub points: usize,
    /// Neighbours of the encoders' graphs (DRO: 32).
    pub neighbours: usize,
    /// Widths of the encoders' per-edge layers (DRO: 64, 64, 128, 256, 512).
    pub edge_widths: Vec<usize>,
    /// Per-point embedding width (DRO: 512).
    pub embedding: usize,
    /// Attention heads (DRO: 4).
    pub heads: usize,
    /// Transformer feed-forward width (DRO: 1024).
    pub feed_forward: usize,
    /// Latent width (DRO: 64).
    pub latent: usize,
    /// Neighbours of the latent encoder's graph (DRO: 20).
    pub latent_neighbours: usize,
    /// Hidden widths of the distance head after its split first layer (DRO: 300, 100).
    pub head_hidden: [usize; 2],
    /// The frame the robot's start cloud is given to the network in.
    #[serde(default)]
    pub robot_input: RobotInput,
}

/// How the network sees the robot's start: the cloud posed at the start configuration and
/// centred (DRO's), or posed with the wrist at the identity, the start's rotation taken out.
///
/// DRO trains on starts within 30° of each grasp's wrist rotation and predicts from uniformly
/// random ones, which works because its robot encoder is pretrained (InfoNCE) to give a point
/// the same embedding in any configuration, and because its data hold grasps from every side of
/// every object. Without either (grasps from a few videos: one approach per object), a start
/// facing elsewhere is a cloud the network never saw. [`RobotInput::Wrist`] makes the input
/// independent of the start's rotation by construction, so training and prediction see the same
/// clouds; the start then only seeds the joint fit, and the grasps' variety comes from `z`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotInput {
    /// The start as posed, centred: DRO's (the start's rotation tells where to approach from).
    Centred,
    /// The start's fingers with the wrist at the identity, centred (the engine's default).
    #[default]
    Wrist,
}

impl RobotInput {
    /// The configuration whose posed cloud the network is given for start `q` (floating-wrist
    /// model; a model without a wrist is taken as it is).
    pub fn network_start(self, model: &crate::robot::RobotModel, q: &[f64]) -> Vec<f64> {
        let mut out = q.to_vec();
        if let (RobotInput::Wrist, Some(wrist)) = (self, model.wrist_indices()) {
            for index in wrist {
                out[index] = 0.0;
            }
        }
        out
    }
}

impl DroConfig {
    /// DRO's sizes: 512 + 512 points, 512-wide embeddings.
    pub fn full() -> DroConfig {
        DroConfig {
            points: 512,
            neighbours: 32,
            edge_widths: vec![64, 64, 128, 256, 512],
            embedding: 512,
            heads: 4,
            feed_forward: 1024,
            latent: 64,
            latent_neighbours: 20,
            head_hidden: [300, 100],
            robot_input: RobotInput::Wrist,
        }
    }

    /// A small model for the CPU: 256 + 256 points, 64-wide embeddings.
    pub fn small() -> DroConfig {
        DroConfig {
            points: 256,
            neighbours: 16,
            edge_widths: vec![32, 32, 64],
            embedding: 64,
            heads: 2,
            feed_forward: 128,
            latent: 16,
            latent_neighbours: 12,
            head_hidden: [64, 32],
            robot_input: RobotInput::Wrist,
        }
    }

    /// Multiply-adds per robot–object pair in the distance head (both orderings), the split
    /// first layer's per-point work excluded.
    pub fn pair_work(&self) -> usize {
        2 * (self.head_hidden[0] + self.head_hidden[0] * self.head_hidden[1] + self.head_hidden[1])
    }
}

/// Indices of every point's `k` nearest other points (`points.len() × k`, row-major; the point
/// itself excluded; fewer points than `k + 1`: the nearest repeat). Host-side: the graph needs no
/// gradient, and `N²` for a 512-point cloud is a fraction of a millisecond.
pub fn knn_indices(points: &[[f32; 3]], k: usize) -> Vec<i64> {
    let n = points.len();
    let mut out = Vec::with_capacity(n * k);
    let mut order: Vec<(f32, usize)> = Vec::with_capacity(n);
    for (i, p) in points.iter().enumerate() {
        order.clear();
        order.extend(points.iter().enumerate().filter(|&(j, _)| j != i).map(|(j, q)| {
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            (d, j)
        }));
        let take = k.min(order.len());
        if take > 0 {
            order.select_nth_unstable_by(take - 1, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            order[..take].sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        }
        for slot in 0..k {
            out.push(if order.is_empty() { i as i64 } else { order[slot.min(take - 1)].1 as i64 });
        }
    }
    out
}

/// `[B, N·k, C]` gather indices for [`EdgeEncoder::forward`] from per-cloud neighbour lists.
pub fn neighbour_tensor(neighbours: &[Vec<i64>], channels: usize, device: &Device) -> Tensor<3, Int> {
    let b = neighbours.len();
    let nk = neighbours[0].len();
    let flat: Vec<i64> = neighbours.iter().flatten().copied().collect();
    Tensor::<3, Int>::from_data(TensorData::new(flat, [b, nk, 1]), device).repeat_dim(2, channels)
}

/// One layer: linear, batch norm over every row, LeakyReLU(0.2).
#[derive(Module, Debug)]
pub struct Dense {
    linear: Linear,
    norm: BatchNorm,
}

impl Dense {
    fn new(input: usize, output: usize, device: &Device) -> Dense {
        Dense { linear: LinearConfig::new(input, output).init(device), norm: BatchNormConfig::new(output).init(device) }
    }

    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dims = x.dims();
        let y = self.linear.forward(x);
        let width = y.dims()[D - 1];
        let rows: usize = dims[..D - 1].iter().product();
        let mut out_dims = dims;
        out_dims[D - 1] = width;
        let normed = self.norm.forward(y.reshape([rows, width]));
        leaky_relu(normed, 0.2).reshape(out_dims)
    }
}

/// DGCNN-style per-point encoder (see the module docs, step 1).
#[derive(Module, Debug)]
pub struct EdgeEncoder {
    layers: Vec<Dense>,
    fuse: Linear,
}

impl EdgeEncoder {
    /// An encoder of `input`-channel points through `widths` to `output` channels.
    pub fn new(input: usize, widths: &[usize], output: usize, device: &Device) -> EdgeEncoder {
        let mut layers = Vec::with_capacity(widths.len());
        let mut width = 2 * input;
        for &w in widths {
            layers.push(Dense::new(width, w, device));
            width = w;
        }
        let concatenated: usize = widths.iter().sum::<usize>() + widths.last().copied().unwrap_or(0);
        EdgeEncoder { layers, fuse: LinearConfig::new(concatenated, output).init(device) }
    }

    /// `points` `[B, N, C]`, `neighbours` `[B, N·k, C]` (from [`neighbour_tensor`]) → `[B, N, output]`.
    pub fn forward(&self, points: Tensor<3>, neighbours: Tensor<3, Int>, k: usize) -> Tensor<3> {
        let [b, n, c] = points.dims();
        let gathered = points.clone().gather(1, neighbours).reshape([b, n, k, c]);
        let centre = points.unsqueeze_dim::<4>(2).repeat_dim(2, k);
        let mut h = Tensor::cat(vec![gathered - centre.clone(), centre], 3);
        let mut pooled = Vec::with_capacity(self.layers.len() + 1);
        for layer in &self.layers {
            h = layer.forward(h);
            pooled.push(h.clone().max_dim(2).squeeze_dim::<3>(2));
        }
        let last = pooled.last().expect("an encoder has layers").clone();
        pooled.push(last.mean_dim(1).repeat_dim(1, n));
        self.fuse.forward(Tensor::cat(pooled, 2))
    }
}

/// One direction of the cross-attention (module docs, step 2).
#[derive(Module, Debug)]
pub struct CrossBranch {
    encoder: TransformerEncoder,
    decoder: TransformerDecoder,
}

impl CrossBranch {
    fn new(config: &DroConfig, device: &Device) -> CrossBranch {
        let (d, heads, ff) = (config.embedding, config.heads, config.feed_forward);
        CrossBranch {
            encoder: TransformerEncoderConfig::new(d, ff, heads, 1)
                .with_dropout(0.0)
                .with_norm_first(true)
                .init(device),
            decoder: TransformerDecoderConfig::new(d, ff, heads, 1)
                .with_dropout(0.0)
                .with_norm_first(true)
                .init(device),
        }
    }

    /// `own` `[B, N, E]` attending to `other` `[B, M, E]` → `[B, N, E]`.
    fn forward(&self, own: Tensor<3>, other: Tensor<3>) -> Tensor<3> {
        let memory = self.encoder.forward(TransformerEncoderInput::new(other));
        own.clone() + self.decoder.forward(TransformerDecoderInput::new(own, memory))
    }
}

/// The CVAE's posterior encoder (module docs, step 3).
#[derive(Module, Debug)]
pub struct LatentEncoder {
    edges: EdgeEncoder,
    hidden: Linear,
    mean: Linear,
    log_variance: Linear,
}

impl LatentEncoder {
    fn new(config: &DroConfig, device: &Device) -> LatentEncoder {
        let e = config.embedding;
        LatentEncoder {
            edges: EdgeEncoder::new(3 + e, &[e / 2, e / 2], e, device),
            hidden: LinearConfig::new(2 * e, e).init(device),
            mean: LinearConfig::new(e, config.latent).init(device),
            log_variance: LinearConfig::new(e, config.latent).init(device),
        }
    }

    /// `points` `[B, P, 3 + E]` with their graph → (mean, log-variance), each `[B, L]`.
    fn forward(&self, points: Tensor<3>, neighbours: Tensor<3, Int>, k: usize) -> (Tensor<2>, Tensor<2>) {
        let features = self.edges.forward(points, neighbours, k);
        let pooled = Tensor::cat(
            vec![features.clone().max_dim(1).squeeze_dim::<2>(1), features.mean_dim(1).squeeze_dim::<2>(1)],
            1,
        );
        let h = leaky_relu(self.hidden.forward(pooled), 0.2);
        (self.mean.forward(h.clone()), self.log_variance.forward(h))
    }
}

/// The pairwise distance head with its split first layer (module docs, step 4).
#[derive(Module, Debug)]
pub struct DistanceHead {
    first_of_first: Linear,
    first_of_second: Linear,
    second: Linear,
    out: Linear,
}

impl DistanceHead {
    fn new(config: &DroConfig, device: &Device) -> DistanceHead {
        let f = config.embedding + config.latent;
        let [h1, h2] = config.head_hidden;
        DistanceHead {
            first_of_first: LinearConfig::new(f, h1).init(device),
            first_of_second: LinearConfig::new(f, h1).with_bias(false).init(device),
            second: LinearConfig::new(h1, h2).init(device),
            out: LinearConfig::new(h2, 1).init(device),
        }
    }

    /// `f` on every pair from the two projections: `[B, R, H1]` (rows) + `[B, C, H1]` (columns)
    /// → `[B, R, C]`.
    fn pairs(&self, rows: Tensor<3>, columns: Tensor<3>) -> Tensor<3> {
        let h = relu(rows.unsqueeze_dim::<4>(2) + columns.unsqueeze_dim::<4>(1));
        self.out.forward(relu(self.second.forward(h))).squeeze_dim::<3>(3)
    }

    /// `robot` `[B, N, F]`, `object` `[B, M, F]` → distances `[B, N, M]`, metres, rows in
    /// blocks of `block` (0: all at once).
    pub fn forward(&self, robot: Tensor<3>, object: Tensor<3>, block: usize) -> Tensor<3> {
        let (robot_a, robot_b) = (self.first_of_first.forward(robot.clone()), self.first_of_second.forward(robot));
        let (object_a, object_b) = (self.first_of_first.forward(object.clone()), self.first_of_second.forward(object));
        let n = robot_a.dims()[1];
        let block = if block == 0 { n } else { block };
        let mut blocks = Vec::with_capacity(n.div_ceil(block));
        for start in (0..n).step_by(block) {
            let end = (start + block).min(n);
            let ra = robot_a.clone().narrow(1, start, end - start);
            let rb = robot_b.clone().narrow(1, start, end - start);
            let forward = self.pairs(ra, object_b.clone());
            let backward = self.pairs(rb, object_a.clone());
            blocks.push(softplus((forward + backward) * 0.5, 1.0));
        }
        Tensor::cat(blocks, 1)
    }
}

/// The whole model (module docs).
#[derive(Module, Debug)]
pub struct DroNet {
    robot_encoder: EdgeEncoder,
    object_encoder: EdgeEncoder,
    robot_branch: CrossBranch,
    object_branch: CrossBranch,
    latent_encoder: LatentEncoder,
    head: DistanceHead,
}

/// One batch of inputs, on the model's device: clouds `[B, N, 3]` / `[B, M, 3]` (metres, the
/// object frame; the robot's initial cloud centred by the network) with their graphs.
#[derive(Clone, Debug)]
pub struct DroBatch {
    /// The robot's cloud at its initial configuration, `[B, N, 3]`.
    pub robot_initial: Tensor<3>,
    /// Its graph, from [`neighbour_tensor`] with 3 channels.
    pub robot_neighbours: Tensor<3, Int>,
    /// The object's cloud, `[B, M, 3]`.
    pub object: Tensor<3>,
    /// Its graph.
    pub object_neighbours: Tensor<3, Int>,
}

impl DroNet {
    /// A freshly initialised network of `config` on `device` (seed the device first for a
    /// reproducible start).
    pub fn new(config: &DroConfig, device: &Device) -> DroNet {
        let e = config.embedding;
        DroNet {
            robot_encoder: EdgeEncoder::new(3, &config.edge_widths, e, device),
            object_encoder: EdgeEncoder::new(3, &config.edge_widths, e, device),
            robot_branch: CrossBranch::new(config, device),
            object_branch: CrossBranch::new(config, device),
            latent_encoder: LatentEncoder::new(config, device),
            head: DistanceHead::new(config, device),
        }
    }

    /// Per-point features after the encoders and the cross-attention: `([B, N, E], [B, M, E])`.
    pub fn features(&self, batch: &DroBatch, k: usize) -> (Tensor<3>, Tensor<3>) {
        let robot = batch.robot_initial.clone();
        let centred = robot.clone() - robot.mean_dim(1);
        let robot_embedding = self.robot_encoder.forward(centred, batch.robot_neighbours.clone(), k);
        let object_embedding = self.object_encoder.forward(batch.object.clone(), batch.object_neighbours.clone(), k);
        let robot_features = self.robot_branch.forward(robot_embedding.clone(), object_embedding.clone());
        let object_features = self.object_branch.forward(object_embedding, robot_embedding);
        (robot_features, object_features)
    }

    /// The latent posterior of the grasp whose robot cloud (at the grasp, object frame) is
    /// `robot_target` `[B, N, 3]`, from the features and the joint graph over
    /// `[robot_target ; object]` (`latent_neighbours` from [`neighbour_tensor`] with `3 + E`
    /// channels): (mean, log-variance), `[B, L]` each.
    pub fn posterior(
        &self,
        robot_target: Tensor<3>,
        object: Tensor<3>,
        features: (&Tensor<3>, &Tensor<3>),
        latent_neighbours: Tensor<3, Int>,
        k: usize,
    ) -> (Tensor<2>, Tensor<2>) {
        let points = Tensor::cat(
            vec![
                Tensor::cat(vec![robot_target, features.0.clone()], 2),
                Tensor::cat(vec![object, features.1.clone()], 2),
            ],
            1,
        );
        self.latent_encoder.forward(points, latent_neighbours, k)
    }

    /// The predicted distances `[B, N, M]` (metres) from the features and a latent `z` `[B, L]`.
    pub fn distances(&self, features: (&Tensor<3>, &Tensor<3>), z: Tensor<2>, block: usize) -> Tensor<3> {
        let (robot, object) = features;
        let (n, m) = (robot.dims()[1], object.dims()[1]);
        let z = z.unsqueeze_dim::<3>(1);
        let robot = Tensor::cat(vec![robot.clone(), z.clone().repeat_dim(1, n)], 2);
        let object = Tensor::cat(vec![object.clone(), z.repeat_dim(1, m)], 2);
        self.head.forward(robot, object, block)
    }
}
