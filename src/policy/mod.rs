//! `policy`: the 3D Diffusion Policy (DP3) trained on DemoGen's demonstrations and rolled out on
//! the task scenes.
//!
//! DP3 predicts a short sequence of actions from the last few observations (a point cloud and
//! the robot's state): a PointNet-style encoder turns each observation into 128 numbers, and a
//! conditional 1-D U-Net denoises an action sequence of `horizon` steps, conditioned on them,
//! from Gaussian noise in a few DDIM steps. Everything the network sees is normalised to
//! [−1, 1] per channel with the training set's limits.
//!
//! This module holds the pieces that do not depend on the network, each matching DP3's released
//! behaviour (`../shared/specs/components.md` §8):
//!
//! * [`diffusion`]: the DDIM scheduler (squared-cosine betas, 100 training steps, 10 inference
//!   steps, the net predicting the clean sample, clipping), noising for training and the
//!   deterministic denoising step;
//! * [`normalize`]: DP3's "limits" normaliser, fitted on a dataset, applied and inverted;
//! * [`windows`]: the training windows over episodes (`horizon` frames, padded at the start by
//!   `n_obs_steps − 1` and at the end by `n_action_steps − 1` frames by repeating the first and
//!   last frame), as DP3's sequence sampler cuts them;
//! * [`net`] (feature `learn`): the network in burn, the observation encoder and the
//!   conditional 1-D U-Net;
//! * [`train`] (feature `learn`): datasets normalised and windowed, AdamW steps with DP3's EMA,
//!   and batched DDIM prediction;
//! * [`model`] (feature `learn`): a policy folder (checkpoints, resuming) and training into one;
//! * [`rollout`]: closed-loop episodes on a DemoGen source's scene, the hand moved by the
//!   actions and the grasped object with it, clouds made as DemoGen made them;
//! * [`eval`] (feature `learn`): a trained policy rolled out from new placements, batched, its
//!   chunks predicted on the engine's DP3 kernels ([`crate::kernels::dp3`], loaded from the
//!   trained weights), and the task's success tests on every episode.

pub mod diffusion;
#[cfg(feature = "learn")]
pub mod eval;
#[cfg(feature = "learn")]
pub mod model;
#[cfg(feature = "learn")]
pub mod net;
pub mod normalize;
pub mod rollout;
#[cfg(feature = "learn")]
pub mod train;
pub mod windows;

#[cfg(test)]
mod tests;
