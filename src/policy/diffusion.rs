//! DDIM as DP3 configures diffusers' `DDIMScheduler`: `squaredcos_cap_v2` betas over 100
//! training steps, `set_alpha_to_one`, `steps_offset` 0, `clip_sample` to [−1, 1], the network
//! predicting the clean sample (`prediction_type = "sample"`), and deterministic sampling
//! (η = 0) over 10 inference steps: timesteps 90, 80, …, 0.
//!
//! Training noises a clean sample `x₀` to step `t` as `√ᾱₜ x₀ + √(1 − ᾱₜ) ε`; the network
//! learns to give `x₀` back. Sampling starts from pure noise and, at every inference step,
//! takes the network's `x₀`, the noise it implies `ε = (xₜ − √ᾱₜ x₀) / √(1 − ᾱₜ)` (from the
//! unclipped `x₀`, as diffusers does), clips `x₀`, and moves to the previous step:
//! `x_prev = √ᾱ_prev x₀ + √(1 − ᾱ_prev) ε`, with `ᾱ` of "before the first step" taken as 1.

use crate::error::{Error, Result};
use crate::kernels::dp3::{DenoiseStep, Schedule, denoise_update};

/// A DDIM noise schedule and its inference timesteps.
#[derive(Clone, Debug, PartialEq)]
pub struct Ddim {
    /// `ᾱₜ` for t = 0 … training_steps − 1.
    pub alphas_cumprod: Vec<f64>,
    /// Inference timesteps, descending (90, 80, …, 0 for 100 / 10).
    pub timesteps: Vec<usize>,
    /// Clip the predicted clean sample to [−1, 1].
    pub clip_sample: bool,
}

impl Ddim {
    /// The squared-cosine schedule of `training_steps` with `inference_steps` evenly spaced
    /// (diffusers' `set_timesteps`: step ratio = training ÷ inference, integer). Errors: no
    /// steps, more inference steps than training steps.
    pub fn squared_cosine(training_steps: usize, inference_steps: usize) -> Result<Ddim> {
        if training_steps == 0 || inference_steps == 0 || inference_steps > training_steps {
            return Err(Error::InvalidValue {
                what: "DDIM steps".into(),
                problem: format!(
                    "{inference_steps} inference steps over {training_steps} training steps (need 1 ≤ inference ≤ training)"
                ),
            });
        }
        let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let n = training_steps as f64;
        let mut product = 1.0;
        let alphas_cumprod = (0..training_steps)
            .map(|i| {
                let beta = (1.0 - alpha_bar((i + 1) as f64 / n) / alpha_bar(i as f64 / n)).min(0.999);
                product *= 1.0 - beta;
                product
            })
            .collect();
        let ratio = training_steps / inference_steps;
        let timesteps = (0..inference_steps).rev().map(|k| k * ratio).collect();
        Ok(Ddim { alphas_cumprod, timesteps, clip_sample: true })
    }

    /// DP3's: 100 training steps, 10 inference steps.
    pub fn dp3() -> Ddim {
        Ddim::squared_cosine(100, 10).expect("valid steps")
    }

    /// Training steps.
    pub fn training_steps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// `x₀` noised to step `t` with `noise`: `√ᾱₜ x₀ + √(1 − ᾱₜ) noise`, element by element
    /// (equal lengths; `t` below the training steps).
    pub fn add_noise(&self, clean: &[f32], noise: &[f32], t: usize, out: &mut Vec<f32>) {
        let a = self.alphas_cumprod[t];
        let (s, n) = (a.sqrt() as f32, (1.0 - a).sqrt() as f32);
        out.clear();
        out.extend(clean.iter().zip(noise).map(|(x, e)| s * x + n * e));
    }

    /// The inference steps' coefficients, for the engine's denoising kernels.
    pub fn schedule(&self) -> Schedule {
        let steps = (0..self.timesteps.len()).map(|index| self.denoise_step(index)).collect();
        Schedule { steps, clip_sample: self.clip_sample }
    }

    fn denoise_step(&self, index: usize) -> DenoiseStep {
        let t = self.timesteps[index];
        let a_t = self.alphas_cumprod[t];
        // Before the first step ᾱ is 1 (set_alpha_to_one): the last step returns x₀ itself.
        let a_prev = self.timesteps.get(index + 1).map_or(1.0, |&p| self.alphas_cumprod[p]);
        DenoiseStep {
            timestep: t,
            sqrt_alpha: a_t.sqrt(),
            sqrt_one_minus_alpha: (1.0 - a_t).sqrt(),
            sqrt_alpha_prev: a_prev.sqrt(),
            sqrt_one_minus_alpha_prev: (1.0 - a_prev).sqrt(),
        }
    }

    /// One deterministic DDIM step from `sample` at timestep `timesteps[index]` given the
    /// network's clean-sample prediction, in place: `sample` becomes the sample at the next
    /// (lower) timestep.
    pub fn step(&self, index: usize, predicted_clean: &[f32], sample: &mut [f32]) {
        denoise_update(&self.denoise_step(index), self.clip_sample, predicted_clean, sample);
    }
}
