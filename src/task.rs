//! Task success tests as data: what a task scene states about its final state, read by the
//! rollout evaluation and checked on source trajectories and synthesised demos (a foundation:
//! scenes state them, DemoGen and the policy's rollouts check them; [`crate::demogen::task`]
//! adds the frames they are stated in).
//!
//! A test looks at the grasped object's poses over an episode (world frame, one per frame) and
//! the target's pose, in the frames of their own meshes, and says whether the task was done and
//! what it measured. A task passes when every one of its tests does. In TOML (a scene's
//! `[[task.success]]` entries), for example the pour:
//!
//! ```toml
//! [[task.success]]
//! kind = "pour"
//! spout = [0.0, 0.0, 0.15]      # object frame, m
//! opening = [0.0, 0.0, 0.05]    # target frame, m
//! radius = 0.08
//! min_tilt_deg = 60.0
//! ```

use glam::{DAffine3, DVec3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// One success test of a task on its final state (or, for turning, its whole episode).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SuccessTest {
    /// Pouring: at the last frame the object's `spout` (object frame, m) is above the target's
    /// `opening` (target frame, m) — higher, and within `radius` (m) of it horizontally — and
    /// the object's up axis is tilted at least `min_tilt_deg` from vertical.
    Pour {
        /// The spout, object frame, m.
        spout: [f64; 3],
        /// The middle of the opening, target frame, m.
        opening: [f64; 3],
        /// Horizontal reach around the opening, m.
        radius: f64,
        /// Least tilt of the object's up axis, degrees.
        min_tilt_deg: f64,
    },
    /// Inside: at the last frame the object's `point` (object frame) lies in the box
    /// `centre ± half_extent` of the target's frame (a can in a box, a Jenga box on a shelf).
    Inside {
        /// The point of the object, object frame, m.
        point: [f64; 3],
        /// The box's centre, target frame, m.
        centre: [f64; 3],
        /// The box's half extents, target frame, m.
        half_extent: [f64; 3],
    },
    /// Near: at the last frame the object's `point` is within `distance` (m) of the target's
    /// `target_point` (the hat's rim on the rack's peg; the drawer within 1 cm of closed).
    Near {
        /// The point of the object, object frame, m.
        point: [f64; 3],
        /// The point of the target, target frame, m.
        target_point: [f64; 3],
        /// Largest distance, m.
        distance: f64,
    },
    /// Turned: over the episode the object turns at least `min_turns` full turns about the
    /// target's `axis` (target frame, unit after normalising), counted by unwrapping the
    /// object's angle about it frame by frame (the bulb screwed in).
    Turned {
        /// The axis, target frame.
        axis: [f64; 3],
        /// Least number of turns (either sense).
        min_turns: f64,
    },
}

/// What a test found.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Verdict {
    /// Whether the test passed.
    pub success: bool,
    /// What it measured, for people.
    pub measured: String,
}

impl SuccessTest {
    /// Checks the values: finite, positive distances and radii, a non-zero axis. Errors name
    /// the test and the value.
    pub fn validate(&self) -> Result<()> {
        let bad = |problem: String| Error::InvalidValue { what: format!("success test {self:?}"), problem };
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        match self {
            SuccessTest::Pour { spout, opening, radius, min_tilt_deg } => {
                if !(finite(spout) && finite(opening) && *radius > 0.0 && (0.0..=180.0).contains(min_tilt_deg)) {
                    return Err(bad("needs finite points, a positive radius and a tilt in 0…180°".into()));
                }
            }
            SuccessTest::Inside { point, centre, half_extent } => {
                if !(finite(point) && finite(centre) && half_extent.iter().all(|h| *h > 0.0 && h.is_finite())) {
                    return Err(bad("needs finite points and positive half extents".into()));
                }
            }
            SuccessTest::Near { point, target_point, distance } => {
                if !(finite(point) && finite(target_point) && *distance > 0.0 && distance.is_finite()) {
                    return Err(bad("needs finite points and a positive distance".into()));
                }
            }
            SuccessTest::Turned { axis, min_turns } => {
                if !(finite(axis)
                    && DVec3::from_array(*axis).length() > 1e-9
                    && *min_turns > 0.0
                    && min_turns.is_finite())
                {
                    return Err(bad("needs a non-zero axis and a positive number of turns".into()));
                }
            }
        }
        Ok(())
    }

    /// The test on an episode: `world_T_object` per frame (at least one) and the target's
    /// `world_T_target`. Errors: no frames, an invalid test.
    pub fn check(&self, world_T_object: &[DAffine3], world_T_target: &DAffine3) -> Result<Verdict> {
        self.validate()?;
        let last = world_T_object.last().ok_or_else(|| Error::Empty { what: "episode for a success test".into() })?;
        let target_T_world = world_T_target.inverse();
        let verdict = |success: bool, measured: String| Ok(Verdict { success, measured });
        match self {
            SuccessTest::Pour { spout, opening, radius, min_tilt_deg } => {
                let spout = last.transform_point3(DVec3::from_array(*spout));
                let opening = world_T_target.transform_point3(DVec3::from_array(*opening));
                let across = (spout - opening).truncate().length();
                let above = spout.z - opening.z;
                let tilt = last.matrix3.z_axis.normalize().dot(DVec3::Z).clamp(-1.0, 1.0).acos().to_degrees();
                verdict(
                    across <= *radius && above > 0.0 && tilt >= *min_tilt_deg,
                    format!(
                        "spout {:.1} mm across and {:.1} mm above the opening, tilted {tilt:.1}°",
                        1e3 * across,
                        1e3 * above
                    ),
                )
            }
            SuccessTest::Inside { point, centre, half_extent } => {
                let p = target_T_world.transform_point3(last.transform_point3(DVec3::from_array(*point)));
                let offset = (p - DVec3::from_array(*centre)).abs();
                let half = DVec3::from_array(*half_extent);
                verdict(
                    offset.cmple(half).all(),
                    format!(
                        "{:.1}, {:.1}, {:.1} mm from the box's centre",
                        1e3 * offset.x,
                        1e3 * offset.y,
                        1e3 * offset.z
                    ),
                )
            }
            SuccessTest::Near { point, target_point, distance } => {
                let p = last.transform_point3(DVec3::from_array(*point));
                let q = world_T_target.transform_point3(DVec3::from_array(*target_point));
                let d = p.distance(q);
                verdict(d <= *distance, format!("{:.1} mm apart", 1e3 * d))
            }
            SuccessTest::Turned { axis, min_turns } => {
                let axis_world = world_T_target.transform_vector3(DVec3::from_array(*axis)).normalize();
                // A reference direction across the axis, carried by the object: its angle about
                // the axis, unwrapped frame by frame.
                let across = axis_world.any_orthonormal_vector();
                let reference = world_T_object[0].matrix3.inverse() * across;
                let (u, v) = axis_world.any_orthonormal_pair();
                let angle = |pose: &DAffine3| {
                    let d = pose.matrix3 * reference;
                    d.dot(v).atan2(d.dot(u))
                };
                let mut total = 0.0f64;
                let mut previous = angle(&world_T_object[0]);
                for pose in &world_T_object[1..] {
                    let a = angle(pose);
                    let mut step = a - previous;
                    step -= (step / std::f64::consts::TAU).round() * std::f64::consts::TAU;
                    total += step;
                    previous = a;
                }
                let turns = total.abs() / std::f64::consts::TAU;
                verdict(turns >= *min_turns, format!("{turns:.2} turns about the axis"))
            }
        }
    }
}

/// Every test of a task on one episode: passes when all do. Errors as [`SuccessTest::check`];
/// no tests at all is an error (a task must say what success is).
pub fn check_all(
    tests: &[SuccessTest],
    world_T_object: &[DAffine3],
    world_T_target: &DAffine3,
) -> Result<(bool, Vec<Verdict>)> {
    if tests.is_empty() {
        return Err(Error::Empty { what: "task success tests".into() });
    }
    let verdicts: Vec<Verdict> =
        tests.iter().map(|t| t.check(world_T_object, world_T_target)).collect::<Result<_>>()?;
    Ok((verdicts.iter().all(|v| v.success), verdicts))
}
