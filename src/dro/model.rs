//! A trained DRO model on disk, its training run and its predictions.
//!
//! A model folder holds `model.json` (format [`FORMAT`]: the sizes, the hand, the training so
//! far) and `weights.bpk` (burn's burnpack record of the network), and while training
//! `optimizer.bpk` (Adam's moments) so that a run picks up where it stopped. Every file is
//! written under a temporary name and renamed, `model.json` last, so a folder is always either
//! the previous checkpoint or the new one.
//!
//! [`predict`] turns objects into grasps: per object a fixed cloud, per grasp a random DRO start
//! ([`super::initial_configuration`]) and latent `z ~ N(0, I)`; the network's matrices for a
//! batch of grasps, every row multilaterated in one call of the kernel
//! ([`crate::kernels::multilateration`], on the given backend), then [`super::fit_grasp`].

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use glam::Vec3;
use serde::{Deserialize, Serialize};

use super::data::{GraspDataset, ObjectSurface, floating_hand};
use super::fit::{JointFitOptions, RobotCloud, fit_grasp};
use super::net::{DroConfig, DroNet, ROW_BLOCK, knn_indices, neighbour_tensor};
use super::train::{LossReport, Trainer, tensor3};
use crate::error::{Error, Result};
use crate::gpu::Backend;
use crate::kernels::multilateration::{AnchorSet, RangeRows, multilaterate};
use crate::rng::Rng;
use crate::robot::Hand;
use crate::sim::grasps::{GraspRecord, GraspSet};

/// The format tag of `model.json`.
pub const FORMAT: &str = "vm-engine dro model 1";

/// `model.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelInfo {
    /// [`FORMAT`].
    pub format: String,
    /// The network's sizes.
    pub config: DroConfig,
    /// The hand (bundled name or `hand.toml`), as grasp sets name it.
    pub hand: String,
    /// Seed of the weights and of the training draws.
    pub seed: u64,
    /// Learning rate (the schedule's peak).
    pub learning_rate: f64,
    /// How the learning rate changes over the run.
    #[serde(default)]
    pub schedule: Schedule,
    /// Grasps per step.
    pub batch: usize,
    /// Epochs finished.
    pub epochs: usize,
    /// Steps taken.
    pub steps: u64,
    /// Steps whose loss was not finite (dropped).
    pub dropped_steps: u64,
    /// The grasp files trained on.
    pub trained_on: Vec<PathBuf>,
    /// Per epoch: mean total loss and mean matrix L1 (metres).
    pub history: Vec<[f64; 2]>,
}

fn record_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Format { path: path.to_path_buf(), message: e.to_string() }
}

/// Renames `from` onto `to` (the last step of an atomic write).
fn rename(from: &Path, to: &Path) -> Result<()> {
    std::fs::rename(from, to).map_err(|e| Error::io(to, e))
}

/// Reads `dir/model.json`. Errors: missing, malformed, not [`FORMAT`].
pub fn read_info(dir: &Path) -> Result<ModelInfo> {
    let path = dir.join("model.json");
    crate::io::read_versioned_json(&path, FORMAT, |i: &ModelInfo| &i.format)
}

/// A model loaded for prediction.
pub struct DroModel {
    /// `model.json`.
    pub info: ModelInfo,
    /// The network (no autodiff).
    pub net: DroNet,
    /// The hand with its floating wrist.
    pub hand: Hand,
    /// Its canonical cloud.
    pub cloud: RobotCloud,
    /// Where the network runs.
    pub device: Device,
}

impl DroModel {
    /// An untrained model of `config` for hand `hand_spec` (weights seeded by `seed`): what
    /// `vm-engine bench` times prediction with (the weights do not change the work).
    pub fn untrained(config: DroConfig, hand_spec: &str, device: &Device, seed: u64) -> Result<DroModel> {
        device.seed(seed);
        let net = DroNet::new(&config, device);
        let hand = floating_hand(hand_spec)?;
        let cloud = RobotCloud::new(&hand.model, config.points)?;
        let info = ModelInfo {
            format: FORMAT.into(),
            config,
            hand: hand_spec.to_string(),
            seed,
            learning_rate: 0.0,
            schedule: Schedule::Constant,
            batch: 0,
            epochs: 0,
            steps: 0,
            dropped_steps: 0,
            trained_on: Vec::new(),
            history: Vec::new(),
        };
        Ok(DroModel { info, net, hand, cloud, device: device.clone() })
    }

    /// Loads `dir` onto `device`. Errors name the file: not a DRO model, weights of another
    /// configuration (a tensor missing or of another shape), an unknown hand.
    pub fn read(dir: &Path, device: &Device) -> Result<DroModel> {
        let info = read_info(dir)?;
        let weights = dir.join("weights.bpk");
        let record = burn::store::ModuleRecord::load(&weights).map_err(|e| record_error(&weights, e))?;
        let net = DroNet::new(&info.config, device).try_load_record(record).map_err(|e| {
            record_error(&weights, format!("{e} (weights of another configuration than model.json's?)"))
        })?;
        let hand = floating_hand(&info.hand)?;
        let cloud = RobotCloud::new(&hand.model, info.config.points)?;
        Ok(DroModel { info, net, hand, cloud, device: device.clone() })
    }
}

/// burn's wgpu runtime on the engine's own device and queue (`ctx`), registered once per
/// process (later calls return the first registration's device, whatever `ctx`). Errors:
/// burn refuses the setup (a device without what its compiler needs).
pub fn wgpu_device(ctx: &crate::gpu::GpuContext) -> Result<Device> {
    use std::sync::OnceLock;
    static SHARED: OnceLock<std::result::Result<Device, String>> = OnceLock::new();
    let shared = SHARED.get_or_init(|| {
        let setup = burn::tensor::wgpu::WgpuSetup {
            instance: ctx.instance.clone(),
            adapter: ctx.adapter.clone(),
            device: ctx.device.clone(),
            queue: ctx.queue.clone(),
            backend: ctx.info.backend,
        };
        Device::wgpu_options().setup(setup).init().map_err(|e| e.to_string())
    });
    shared.clone().map_err(|message| Error::Gpu { kernel: "burn", message })
}

/// The burn device for `backend`: on a hardware GPU, [`wgpu_device`] (burn shares the engine's
/// device); elsewhere, lavapipe included (burn there is an order of magnitude slower than its
/// CPU backend), `flex`, as also with `BURN_DEVICE=flex` or when burn refuses the GPU. Returns
/// the device and what was chosen, for the user.
pub fn burn_device(backend: &Backend) -> (Device, String) {
    let forced_cpu = std::env::var("BURN_DEVICE").is_ok_and(|v| v == "flex");
    if let (Backend::Gpu(ctx), false) = (backend, forced_cpu)
        && !ctx.is_software()
    {
        match wgpu_device(ctx) {
            Ok(device) => return (device, format!("burn on the engine's GPU ({})", ctx.info.name)),
            Err(e) => return (Device::flex(), format!("burn on the CPU (flex): the GPU was refused: {e}")),
        }
    }
    (Device::flex(), "burn on the CPU (flex)".into())
}

/// The objects `specs` name (bundled names or mesh files), sampled for prediction, keyed as
/// `eval-grasps` keys them. Errors name the spec.
pub fn objects_for_prediction(specs: &[String], seed: u64) -> Result<Vec<ObjectSurface>> {
    specs
        .iter()
        .map(|spec| {
            let mesh = crate::sim::objects::load_mesh(spec)?;
            ObjectSurface::new(&crate::sim::eval::object_key(spec), spec, &mesh, seed)
        })
        .collect()
}

/// The learning rate over a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// The same rate throughout (DRO's: 1e-4 for 200 epochs of thousands of grasps).
    #[default]
    Constant,
    /// Half a cosine from the rate down to 1 % of it at the run's last step: a short run on a
    /// CPU can start high and still end with small steps, which is what the matrix's last
    /// millimetres need (the per-step draws of clouds and starts otherwise keep it jittering).
    Cosine,
}

impl Schedule {
    /// The rate of step `step` (0-based) of `total`, for peak rate `peak`.
    pub fn rate(self, peak: f64, step: u64, total: u64) -> f64 {
        match self {
            Schedule::Constant => peak,
            Schedule::Cosine => {
                let progress = (step as f64 / total.max(1) as f64).min(1.0);
                peak * (0.01 + 0.99 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
            }
        }
    }
}

/// Settings of a training run.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// Network sizes (ignored when resuming: the folder's are kept).
    pub config: DroConfig,
    /// Epochs to reach (a resumed run continues to this many).
    pub epochs: usize,
    /// Grasps per step (DRO: 8 per GPU).
    pub batch: usize,
    /// Adam's learning rate (DRO: 1e-4); the peak of `schedule`.
    pub learning_rate: f64,
    /// The rate over the run (ignored when resuming: the folder's is kept). A cosine decays
    /// over `epochs`, so a resumed run to the same number of epochs takes the same steps.
    pub schedule: Schedule,
    /// Seed.
    pub seed: u64,
}

/// Trains a model on `dataset` into `dir`, resuming from the checkpoint there if there is one
/// (same hand and sizes). After every epoch the folder is rewritten (weights, optimizer state,
/// `model.json`); `progress(epoch, step, steps per epoch, loss)` is called after every step.
///
/// Errors: a checkpoint of another hand; a write that fails; a batch [`super::train::prepare`]
/// refuses.
pub fn train(
    dataset: &GraspDataset,
    files: &[PathBuf],
    dir: &Path,
    options: &TrainOptions,
    device: &Device,
    mut progress: impl FnMut(usize, usize, usize, &LossReport),
) -> Result<ModelInfo> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let resumed = dir.join("model.json").exists();
    let mut info = if resumed {
        let info = read_info(dir)?;
        if info.hand != dataset.hand_name {
            return Err(record_error(
                &dir.join("model.json"),
                format!("a model of hand {:?}; these grasps are of {:?}", info.hand, dataset.hand_name),
            ));
        }
        info
    } else {
        ModelInfo {
            format: FORMAT.into(),
            config: options.config.clone(),
            hand: dataset.hand_name.clone(),
            seed: options.seed,
            learning_rate: options.learning_rate,
            schedule: options.schedule,
            batch: options.batch.max(1),
            epochs: 0,
            steps: 0,
            dropped_steps: 0,
            trained_on: files.to_vec(),
            history: Vec::new(),
        }
    };
    let mut trainer = Trainer::new(info.config.clone(), device, info.seed, info.learning_rate);
    if resumed {
        let weights = dir.join("weights.bpk");
        let record = burn::store::ModuleRecord::load(&weights).map_err(|e| record_error(&weights, e))?;
        trainer.load(record, &dir.join("optimizer.bpk")).map_err(|e| record_error(&weights, e))?;
        trainer.steps = (info.steps, info.dropped_steps);
    }
    let points = info.config.points;
    let per_epoch = dataset.grasps.len().div_ceil(info.batch);
    while info.epochs < options.epochs {
        // Each epoch's order and draws from the seed and the epoch alone: a resumed run draws
        // what an uninterrupted one would.
        let mut rng = Rng::stream(info.seed, 1 + info.epochs as u64);
        let mut order: Vec<usize> = (0..dataset.grasps.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i + 1));
        }
        let (mut total, mut distance, mut counted) = (0.0, 0.0, 0usize);
        for (step, chunk) in order.chunks(info.batch).enumerate() {
            let samples: Vec<_> =
                chunk.iter().map(|&g| dataset.sample(g, points, info.config.robot_input, &mut rng)).collect();
            trainer.learning_rate =
                info.schedule.rate(info.learning_rate, trainer.steps.0, (options.epochs * per_epoch) as u64);
            let report = trainer.step(&samples)?;
            if report.total.is_finite() {
                total += report.total;
                distance += report.distance;
                counted += 1;
            }
            progress(info.epochs + 1, step + 1, per_epoch, &report);
        }
        info.epochs += 1;
        (info.steps, info.dropped_steps) = trainer.steps;
        let n = counted.max(1) as f64;
        info.history.push([total / n, distance / n]);
        write_checkpoint(&trainer, &info, dir)?;
    }
    Ok(info)
}

fn write_checkpoint(trainer: &Trainer, info: &ModelInfo, dir: &Path) -> Result<()> {
    let (weights, optimizer) = (dir.join("weights.bpk"), dir.join("optimizer.bpk"));
    let (weights_tmp, optimizer_tmp) = (dir.join(".weights.bpk.tmp"), dir.join(".optimizer.bpk.tmp"));
    let _unfinished = (crate::io::Unfinished::new(&weights_tmp), crate::io::Unfinished::new(&optimizer_tmp));
    trainer.model().clone().into_record().save(&weights_tmp).map_err(|e| record_error(&weights, e))?;
    trainer.save_optimizer(&optimizer_tmp).map_err(|e| record_error(&optimizer, e))?;
    rename(&weights_tmp, &weights)?;
    rename(&optimizer_tmp, &optimizer)?;
    crate::io::write_json(&dir.join("model.json"), info)
}

/// Grasps predicted per second and their parts, for `vm-engine bench`.
#[derive(Clone, Copy, Debug, Default)]
pub struct PredictTiming {
    /// Seconds in the network (encoders, attention, matrices).
    pub network: f64,
    /// Seconds in multilateration.
    pub multilateration: f64,
    /// Seconds in the rigid and joint fits.
    pub fit: f64,
    /// Grasps predicted.
    pub grasps: usize,
}

/// `count` grasps of `model` for every object of `objects` (name, mesh spec, mesh), `batch` at a
/// time through the network, seeded, each from DRO's inference start (wrist turned at random,
/// fingers mostly open: [`super::initial_configuration`]). The grasps' `object_pose` is the
/// identity (object frame) and `mesh` the spec when it is a file. Multilateration runs on
/// `backend`.
///
/// Errors: an object cloud too flat to multilaterate; a non-finite prediction.
pub fn predict(
    model: &DroModel,
    backend: &Backend,
    objects: &[ObjectSurface],
    count: usize,
    batch: usize,
    seed: u64,
) -> Result<(GraspSet, PredictTiming)> {
    crate::limits::check_allocation(
        "DRO grasps to predict (--count × objects)",
        objects.len().saturating_mul(count),
        crate::sim::grasps::GRASP_BYTES,
    )?;
    let starts: Vec<Vec<Vec<f64>>> = (0..objects.len())
        .map(|o| {
            let mut rng = Rng::stream(seed, 0x5_7A27 + o as u64);
            (0..count).map(|_| super::initial_configuration(&model.hand.model, &mut rng)).collect()
        })
        .collect();
    predict_from(model, backend, objects, &starts, batch, seed)
}

/// One grasp of `model` per start configuration of `starts[o]` for object `objects[o]` (actuated
/// joint values of the floating-wrist hand, object frame; the wrist's translation is ignored, as
/// the network centres the robot cloud). The start's wrist rotation tells the network where to
/// approach from: DRO trains on starts within 30° of the grasp's
/// ([`super::data::GraspDataset::training_start`]), so a start facing some way asks for a grasp
/// from about that side. Otherwise as [`predict`].
///
/// Errors: as [`predict`]; `starts` not one list per object, a start of the wrong length or
/// not finite.
pub fn predict_from(
    model: &DroModel,
    backend: &Backend,
    objects: &[ObjectSurface],
    starts: &[Vec<Vec<f64>>],
    batch: usize,
    seed: u64,
) -> Result<(GraspSet, PredictTiming)> {
    let hand_model = &model.hand.model;
    if starts.len() != objects.len() {
        return Err(Error::ShapeMismatch {
            what: "DRO start lists (one per object)".into(),
            expected: objects.len(),
            got: starts.len(),
        });
    }
    for (o, list) in starts.iter().enumerate() {
        for (s, q) in list.iter().enumerate() {
            if q.len() != hand_model.actuated_len() {
                return Err(Error::ShapeMismatch {
                    what: format!("object {o}: DRO start {s}"),
                    expected: hand_model.actuated_len(),
                    got: q.len(),
                });
            }
            if q.iter().any(|v| !v.is_finite()) {
                return Err(Error::InvalidValue {
                    what: format!("object {o}: DRO start {s}"),
                    problem: "not finite".into(),
                });
            }
        }
    }
    let config = &model.info.config;
    let (n, m) = (config.points, config.points);
    // The distance head runs on every robot–object pair of a batch at once: its hidden layers
    // (and the one being built from them) are the batch's largest tensors, so a batch is
    // checked against memory before the network allocates it.
    let largest = starts.iter().map(Vec::len).max().unwrap_or(0);
    let [first, second] = config.head_hidden;
    crate::limits::check_allocation(
        "DRO network batch (--batch grasps; robot × object pairs × head widths × 4 bytes each)",
        batch.max(1).min(largest),
        n.saturating_mul(m).saturating_mul(2 * first + second).saturating_mul(4),
    )?;
    let mut timing = PredictTiming::default();
    let mut set =
        GraspSet { format: crate::sim::grasps::FORMAT.into(), hand: model.info.hand.clone(), grasps: Vec::new() };
    for (o, object) in objects.iter().enumerate() {
        let mut rng = Rng::stream(seed, o as u64);
        let (cloud, _) = object.cloud(m, false, &mut rng);
        let anchors = AnchorSet::new(
            &cloud.iter().map(|p| Vec3::from(*p)).collect::<Vec<_>>(),
            &format!("object {:?} cloud", object.name),
        )?;
        let object_graph = knn_indices(&cloud, config.neighbours);
        let count = starts[o].len();
        let mut done = 0;
        while done < count {
            let b = batch.max(1).min(count - done);
            let started = std::time::Instant::now();
            let starts = &starts[o][done..done + b];
            let robots: Vec<Vec<[f32; 3]>> = starts
                .iter()
                .map(|q| {
                    let input = config.robot_input.network_start(hand_model, q);
                    model.cloud.posed(hand_model, &input).iter().map(|p| p.to_array()).collect()
                })
                .collect();
            let robot_graphs: Vec<Vec<i64>> = robots.iter().map(|r| knn_indices(r, config.neighbours)).collect();
            let device = &model.device;
            let inputs = super::net::DroBatch {
                robot_initial: tensor3(robots.iter().flatten().copied(), b, n, device),
                robot_neighbours: neighbour_tensor(&robot_graphs, 3, device),
                object: tensor3((0..b).flat_map(|_| cloud.iter().copied()), b, m, device),
                object_neighbours: neighbour_tensor(&vec![object_graph.clone(); b], 3, device),
            };
            let features = model.net.features(&inputs, config.neighbours);
            let z: Vec<f32> = (0..b * config.latent).map(|_| rng.normal() as f32).collect();
            let z = Tensor::<2>::from_data(TensorData::new(z, [b, config.latent]), device);
            let distances = model.net.distances((&features.0, &features.1), z, ROW_BLOCK);
            let ranges: Vec<f32> = distances
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| Error::InvalidValue { what: "DRO distances".into(), problem: format!("{e:?}") })?;
            timing.network += started.elapsed().as_secs_f64();
            let started = std::time::Instant::now();
            let problems: Vec<RangeRows> = ranges.chunks(n * m).map(|r| RangeRows { anchors: 0, ranges: r }).collect();
            let placed = multilaterate(backend, std::slice::from_ref(&anchors), &problems)?;
            timing.multilateration += started.elapsed().as_secs_f64();
            let started = std::time::Instant::now();
            use rayon::prelude::*;
            let fits: Vec<Result<Vec<f64>>> = placed
                .par_iter()
                .zip(starts)
                .map(|(points, start)| {
                    Ok(fit_grasp(hand_model, &model.cloud, points, start, &JointFitOptions::default())?.q)
                })
                .collect();
            timing.fit += started.elapsed().as_secs_f64();
            for q in fits {
                set.grasps.push(GraspRecord {
                    object: object.name.clone(),
                    mesh: Path::new(&object.mesh).is_file().then(|| {
                        std::path::absolute(&object.mesh)
                            .unwrap_or_else(|_| object.mesh.clone().into())
                            .display()
                            .to_string()
                    }),
                    mass: None,
                    object_pose: None,
                    joints: hand_model.named(&q?),
                    label: Some("dro".into()),
                });
            }
            done += b;
            timing.grasps += b;
        }
    }
    Ok((set, timing))
}
