//! DRO grasp synthesis (Wei et al., "D(R,O) Grasp"): from an object's point cloud, a robot hand's
//! grasp, through the matrix of distances between the robot's points and the object's.
//!
//! The model predicts `D(R,O)`, the distance from every point of the robot's canonical cloud
//! (posed at the grasp) to every point of the object's cloud. Every robot point is then placed by
//! multilateration from its row ([`crate::kernels::multilateration`]), every link by a rigid fit
//! of its points, and the joints by an inverse-kinematics fit to the links ([`fit`]). VideoManip
//! trains one such model on the grasps reconstructed and refined from all its videos.
//!
//! [`net`] is the network (burn; feature `learn`), [`train`] its objective and steps, [`fit`]
//! the geometry after it, and [`initial_configuration`] DRO's starting hand.

pub mod data;
pub mod fit;
#[cfg(feature = "learn")]
pub mod model;
#[cfg(feature = "learn")]
pub mod net;
#[cfg(test)]
mod tests;
#[cfg(feature = "learn")]
pub mod train;

pub use fit::{
    JointFit, JointFitOptions, LinkTarget, RobotCloud, configuration_from_link_poses, fit_grasp, fit_joints,
    link_poses, link_targets,
};

use crate::rng::Rng;
use crate::robot::RobotModel;

/// DRO's initial configuration for inference: the floating wrist at the origin turned by random
/// Euler angles (x and y uniform in [−π, π], z in [−π/2, π/2]), every other joint at a random
/// 65–85 % of the way from its upper limit to its lower (a mostly open hand), unlimited joints
/// at 0. The robot cloud the network sees is posed here; the joint fit starts here.
pub fn initial_configuration(model: &RobotModel, rng: &mut Rng) -> Vec<f64> {
    use std::f64::consts::{FRAC_PI_2, PI};
    let limits = model.actuated_limits();
    let mut q: Vec<f64> = limits
        .iter()
        .map(|&(lower, upper)| {
            if lower.is_finite() && upper.is_finite() {
                let toward_lower = 0.65 + 0.2 * rng.next_f64();
                upper + toward_lower * (lower - upper)
            } else {
                0.0
            }
        })
        .collect();
    if let Some(wrist) = model.wrist_indices() {
        let ranges = [PI, PI, FRAC_PI_2];
        for (k, &index) in wrist.iter().enumerate() {
            q[index] = if k < 3 { 0.0 } else { ranges[k - 3] * (2.0 * rng.next_f64() - 1.0) };
        }
    }
    q
}
