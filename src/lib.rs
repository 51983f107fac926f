//! # vm-engine
//!
//! A GPU-compute engine for the VideoManip pipeline: dexterous robot hands learning grasping and
//! manipulation from ordinary RGB videos of people. Perception outputs come in (metric depth,
//! masks, hand keypoints, an object mesh); reconstructed hand–object trajectories, robot grasps
//! and policies come out. The heavy work runs as WGSL compute kernels on any Vulkan adapter through
//! wgpu, and every kernel has a native CPU twin that serves machines without a GPU and that tests
//! compare the GPU against.
//!
//! ## Quick start
//!
//! ```no_run
//! use glam::Vec3;
//! use vm_engine::{Backend, kernels::distances};
//!
//! # fn main() -> vm_engine::Result<()> {
//! let backend = Backend::from_env()?.backend; // VM_BACKEND=auto|gpu|cpu
//! let robot = vec![vec![Vec3::ZERO, Vec3::X]];
//! let object = vec![vec![Vec3::new(0.0, 0.0, 0.1)]];
//! let pairs = distances::PointPairs::new(&robot, &object)?;
//! let d = distances::distance_matrix(&backend, &pairs)?;
//! assert!((d.get(0, 0, 0) - 0.1).abs() < 1e-6);
//! # Ok(()) }
//! ```
//!
//! ## Modules
//!
//! | module | what it holds |
//! | --- | --- |
//! | [`gpu`] | backend choice, the wgpu device, buffers, dispatch, chunking, timing |
//! | [`kernels`] | every kernel: WGSL dispatch and CPU twin side by side |
//! | [`geom`] | triangle meshes (OBJ, STL, PLY, glTF/GLB, primitives), surface sampling, SE(3) |
//! | [`robot`] | URDF hands: kinematic model, FK, Jacobians, surface points, bundled hands; the Levenberg–Marquardt IK recon and retarget share ([`robot::ik`]) |
//! | [`human`] | the 21-keypoint human hand skeleton with a capsule surface |
//! | [`task`] | task success tests as data (pour, inside, near, turned), stated by scenes, checked on demos and rollouts |
//! | [`capture`] | capture bundles: manifest, perception-output loaders, checks, pictures |
//! | [`synth`] | synthetic captures with ground truth from scene specs |
//! | [`recon`] | capture → hand–object trajectory ([`recon::Trajectory`]: hand depth, object scale and pose, gravity, segments) |
//! | [`retarget`] | human keypoints → robot configurations ([`retarget::RobotTrajectory`]; position, vector, DexPilot; dex-retargeting configs) |
//! | [`contactopt`] | ContactOpt grasp refinement (contact and penetration terms, Adam, restarts; [`contactopt::RefinedTrajectory`]) |
//! | [`sim`] | batched grasp disturbance checks (hand holds object, pushes, protocols as data); grasps from videos placed to start clear and settle ([`sim::video`]); the video-to-grasp chain evaluation ([`sim::chain`]) |
//! | [`dro`] | DRO grasp synthesis: robot cloud, link rigid fits and the joint fit after multilateration, DRO's initial configuration |
//! | [`demogen`] | DemoGen: one manipulation → many demos for new object placements (SE(3)), edited clouds, DP3 zarr; the seven task scenes through the chain ([`demogen::scenes`]) |
//! | [`policy`] | DP3: the point-cloud diffusion policy trained on DemoGen's demos (burn, feature `learn`) and rolled out on the task scenes, its chunks on the engine's DP3 kernels ([`kernels::dp3`]) |
//! | [`view`] | pictures for people: hands with objects for grasps, trajectory frames and simulated trials (contacts marked), contact sheets, animated trials |
//! | [`linalg`] | small dense solvers (Cholesky, symmetric eigen, box-limited quadratic programs) |
//! | [`table`] | the one table style of every command (padded Markdown, units in headers, legends) |
//! | [`io`] | atomic output files (registered while unfinished), PLY point clouds, PNG, `.npy`, OBJ |
//! | [`limits`] | what the machine can hold: counts and sizes from input checked before allocating |
//! | [`interrupt`] | stopping cleanly on SIGINT, SIGTERM or a closed stdout, no half-written output |
//! | [`mod@bench`] | the measurements behind `vm-engine bench` |
//! | [`run`] | `vm-engine run`: the whole pipeline into one folder, its report, sweeps |
//! | [`rng`] | the seeded generator every random draw comes from |
//!
//! Modules import only leftward in the data flow (error, table, limits, rng, linalg, gpu, geom, io, interrupt, robot,
//! kernels, human, task, capture, synth, recon, retarget, contactopt, sim, dro, demogen, policy, view, bench, run; checked by
//! `kernels-tests/layers.rs`). The folders stages hand each other are typed values with `read` /
//! `write`, documented in `docs/formats.md`.
//!
//! ## Backends
//!
//! | `VM_BACKEND` | backend |
//! | --- | --- |
//! | `auto` (default) | hardware GPU, else software Vulkan (lavapipe), else CPU |
//! | `gpu` | any Vulkan adapter; error without one |
//! | `cpu` | CPU twins only |
//!
//! `WGPU_ADAPTER_NAME=substring` picks among several adapters. Units throughout: metres, radians,
//! seconds, kilograms; right-handed frames.

#![warn(missing_docs)]
#![deny(unused_must_use)]
#![forbid(unsafe_op_in_unsafe_fn)]
// Library code returns errors on bad input, never panics on it (kernels-tests/layers.rs checks the
// same without clippy).
#![cfg_attr(not(test), deny(clippy::unwrap_used))]
// Frame names follow the house convention `obj_T_world` (maps world coordinates to the object frame).
#![allow(non_snake_case)]

pub mod bench;
pub mod capture;
pub mod contactopt;
pub mod demogen;
pub mod dro;
pub mod error;
pub mod geom;
pub mod gpu;
pub mod human;
pub mod interrupt;
pub mod io;
pub mod kernels;
pub mod limits;
pub mod linalg;
pub mod policy;
pub mod progress;
pub mod recon;
pub mod retarget;
pub mod rng;
pub mod robot;
pub mod run;
pub mod sim;
pub mod synth;
pub mod table;
pub mod task;
pub mod view;

#[cfg(feature = "learn")]
pub use burn;
pub use error::{Error, Result};
pub use glam;
pub use gpu::{Backend, BackendChoice, GpuContext};
