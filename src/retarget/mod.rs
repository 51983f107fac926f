//! Retargeting: human hand keypoints → a robot hand's joint trajectory, per frame.
//!
//! The solver is [`crate::robot::ik`] (position, vector and DexPilot objectives, Levenberg–
//! Marquardt with limits), shared with reconstruction's human-hand fit; this stage adds what a
//! robot hand needs: the suggested scaling, the hand of the person's side (mirrored robot hands),
//! dex-retargeting's YAML configs ([`config`]), the [`RobotTrajectory`] hand-off
//! ([`trajectory`]) and the evaluation ([`eval`]).

pub mod config;
pub mod eval;
pub mod trajectory;

use crate::error::Result;
use crate::human::HumanHand;
use crate::robot::Hand;
pub use crate::robot::ik::{Mode, PilotState, RetargetOptions, Retargeter, Solution};
pub use trajectory::{RobotFrame, RobotTrajectory};

impl Retargeter<'_> {
    /// Robot hand size over human hand size for position mode: the mean wrist-to-keypoint
    /// distance of the mapped fingertips at rest, robot over the default human hand.
    pub fn suggested_scaling(hand: &Hand) -> Result<f64> {
        let human = HumanHand::new(&crate::human::HandShape::default(), crate::human::Side::Right)?;
        let human_points = human.keypoints(&human.model.configuration(&Default::default())?);
        let robot_points = hand.keypoint_positions(&hand.model.configuration(&Default::default())?);
        let Some(robot_wrist) = robot_points[0] else { return Ok(1.0) };
        let (mut robot, mut person) = (0.0, 0.0);
        for tip in [4, 8, 12, 16, 20] {
            if let Some(p) = robot_points[tip] {
                robot += (p - robot_wrist).length();
                person += (human_points[tip] - human_points[0]).length();
            }
        }
        Ok(if person > 0.0 { robot / person } else { 1.0 })
    }
}

/// The robot hand a human hand of side `left` is retargeted onto: `hand` itself when it is of
/// that side, else its mirror image ([`Hand::mirrored`]: a left robot hand for a left human
/// hand, as the maker's left URDF would be). The second value says what was done, for the user
/// (`None` when `hand` was taken as it is and its name says its side).
pub fn hand_for_side(hand: &Hand, left: bool) -> (Hand, Option<String>) {
    let side = if left { "left" } else { "right" };
    match hand.is_left() {
        None => (
            hand.clone(),
            Some(format!(
                "robot {:?} does not say which hand it is (no left/right in its name); a {side} human hand is retargeted onto it as it is",
                hand.model.name
            )),
        ),
        Some(_) => {
            let (chosen, mirrored) = hand.for_side(left);
            let note = mirrored.then(|| {
                format!("{side} human hand: onto {:?}, the mirror image of {:?}", chosen.model.name, hand.model.name)
            });
            (chosen, note)
        }
    }
}

/// A robot hand chosen for a human hand of one side ([`hand_for_trajectory`]).
#[derive(Clone, Debug)]
pub struct SideHand {
    /// The hand (the mirror image of the one named, for the other side).
    pub hand: Hand,
    /// Its name in grasp sets: the one given, `NAME_left` / `NAME_right` for a mirrored bundled
    /// hand, the mirrored model's name for a mirrored hand file.
    pub name: String,
    /// What was done, for the user (mirrored, or a hand that does not say its side).
    pub note: Option<String>,
}

/// The robot hand `spec` names ([`Hand::find`]: a bundled name or a `hand.toml`) for a human
/// hand of side `side`: [`hand_for_side`], named for grasp sets. Errors as [`Hand::find`].
pub fn hand_for_trajectory(spec: &str, side: crate::human::Side) -> Result<SideHand> {
    let left = side == crate::human::Side::Left;
    let loaded = Hand::find(spec)?;
    let mirrored = loaded.is_left().is_some_and(|is_left| is_left != left);
    let (hand, note) = hand_for_side(&loaded, left);
    let name = match (mirrored, Hand::bundled_names().contains(&spec)) {
        (false, _) => spec.to_string(),
        (true, true) => format!("{spec}_{}", side.as_str()),
        (true, false) => hand.model.name.clone(),
    };
    Ok(SideHand { hand, name, note })
}

/// What a trajectory is retargeted onto (the CLI's `--hand` or `--config`).
#[derive(Clone, Copy, Debug)]
pub enum RobotSpec<'a> {
    /// A bundled hand name or a `hand.toml` ([`hand_for_trajectory`]: mirrored for the other side).
    Hand(&'a str),
    /// A dex-retargeting YAML config, taken as it is: a config is not mirrored.
    Config {
        /// The YAML file.
        path: &'a std::path::Path,
        /// What its `urdf_path` is relative to (default: the config's folder).
        urdf_dir: Option<&'a std::path::Path>,
    },
}

/// The robot a trajectory's human hand goes onto, owned so that a [`Retargeter`] can borrow it:
/// [`RetargetSetup::new`] chooses it, [`RetargetSetup::retargeter`] makes the solver.
#[derive(Clone, Debug)]
pub struct RetargetSetup {
    robot: SetupRobot,
    /// The scaling factor: the one asked for, else (for a hand) [`Retargeter::suggested_scaling`]
    /// and (for a config) the config's own.
    scaling: Option<f64>,
    /// What the user should know: a mirrored hand, a robot whose name does not say its side, a
    /// config whose robot is of the other side than the person's hand.
    pub notes: Vec<String>,
}

#[derive(Clone, Debug)]
enum SetupRobot {
    Hand(SideHand),
    Config(config::LoadedConfig),
}

impl RetargetSetup {
    /// The robot `spec` names for a human hand of side `side`, with `scaling` if given. Errors
    /// as [`hand_for_trajectory`] and [`config::LoadedConfig::load`].
    pub fn new(spec: RobotSpec, side: crate::human::Side, scaling: Option<f64>) -> Result<RetargetSetup> {
        match spec {
            RobotSpec::Hand(name) => {
                let side_hand = hand_for_trajectory(name, side)?;
                let scaling = Some(match scaling {
                    Some(s) => s,
                    None => Retargeter::suggested_scaling(&side_hand.hand)?,
                });
                let notes = side_hand.note.iter().cloned().collect();
                Ok(RetargetSetup { robot: SetupRobot::Hand(side_hand), scaling, notes })
            }
            RobotSpec::Config { path, urdf_dir } => {
                let loaded = config::LoadedConfig::load(path, urdf_dir)?;
                let mut notes = Vec::new();
                if crate::robot::model::name_is_left(&loaded.model.name) != Some(side == crate::human::Side::Left) {
                    notes.push(format!(
                        "warning: a {side} human hand onto {:?}, whose name does not say it is a {side} hand",
                        loaded.model.name,
                        side = side.as_str(),
                    ));
                }
                Ok(RetargetSetup { robot: SetupRobot::Config(loaded), scaling, notes })
            }
        }
    }

    /// The chosen hand, for a hand spec (`None` for a config).
    pub fn side_hand(&self) -> Option<&SideHand> {
        match &self.robot {
            SetupRobot::Hand(side_hand) => Some(side_hand),
            SetupRobot::Config(_) => None,
        }
    }

    /// The solver: position mode on the hand, or what the config describes; the scaling as
    /// `RetargetSetup::scaling`'s field says. Errors as [`config::LoadedConfig::retargeter`].
    pub fn retargeter(&self) -> Result<Retargeter<'_>> {
        let mut solver = match &self.robot {
            SetupRobot::Hand(side_hand) => Retargeter::for_hand(&side_hand.hand, RetargetOptions::default())?,
            SetupRobot::Config(loaded) => loaded.retargeter()?,
        };
        if let Some(s) = self.scaling {
            solver.options.scaling_factor = s;
        }
        Ok(solver)
    }
}

/// Retargets the human hand of `trajectory` (its world-frame joints, every frame) with
/// `solver`, from the model's rest configuration: [`Retargeter::solve_sequence`] as a robot
/// trajectory. Errors as `solve_sequence`.
pub fn retarget_trajectory(solver: &Retargeter, trajectory: &crate::recon::Trajectory) -> Result<RobotTrajectory> {
    let rest = solver.model().configuration(&Default::default())?;
    let solutions = solver.solve_sequence(&trajectory.hand_world, &rest)?;
    Ok(RobotTrajectory::from_solutions(solver, &solutions))
}

#[cfg(test)]
mod tests;
