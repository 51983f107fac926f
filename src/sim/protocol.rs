//! Disturbance-test protocols as data: the published IsaacGym protocols (components.md §6) and
//! VideoManip's, each reproducible from its parameters, and loadable from TOML for new ones.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How the fingers are driven before the pushes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Squeeze {
    /// Control steps of the squeeze phase (the pushes start after it).
    pub steps: usize,
    /// Start each squeezed joint this fraction of the way from the grasp towards its opening
    /// limit (DRO's "outer" configuration: 0.25; 0 starts at the grasp).
    #[serde(default)]
    pub start_open_fraction: f64,
    /// PD target: this fraction of the way from the grasp towards the closing limit (DRO's
    /// "inner" configuration: 0.15) …
    #[serde(default)]
    pub target_close_fraction: f64,
    /// … plus this many radians (metres for prismatic joints) towards closing (GenDexGrasp's
    /// Adam step closes touching joints by about 0.5 rad).
    #[serde(default)]
    pub target_close_offset: f64,
}

/// One push: a constant force on the object's centre of mass.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Push {
    /// Unit direction, world frame.
    pub direction: [f64; 3],
    /// Control steps.
    pub steps: usize,
}

/// What counts as the object staying put.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Criterion {
    /// ‖position after the last push − position before the first‖ within the threshold (DRO).
    Final,
    /// Every push's own displacement (end of push − its start) within the threshold (GenDexGrasp).
    EachPush,
    /// The largest distance from the position before the first push, reached at any step of the
    /// pushes, within the threshold (the strictest reading; VideoManip).
    Max,
}

/// A disturbance-test protocol. Lengths m, times s, forces N; joint gains N·m/rad (N/m for
/// prismatic joints).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    /// Name.
    pub name: String,
    /// Control step.
    pub dt: f64,
    /// Physics substeps per control step.
    pub substeps: usize,
    /// Gravity on the object, m/s² (world frame).
    #[serde(default)]
    pub gravity: [f64; 3],
    /// Coulomb friction coefficient between hand and object.
    pub friction: f64,
    /// Finger joint PD stiffness.
    pub stiffness: f64,
    /// Finger joint PD damping.
    pub damping: f64,
    /// The wrist held by PD drives (the same stiffness and damping, no effort limit) at the
    /// grasp's pose, as DRO's validator drives its six virtual root joints; `false`: fixed.
    /// Like the fingers' drives these are massless and solved with the object, so the wrist gives
    /// under a push with the drives' time constant `d/k`; the rapier cross-check supports only a
    /// fixed wrist.
    #[serde(default)]
    pub wrist_pd: bool,
    /// Most torque a finger drive gives; `None`: each joint's URDF effort (unlimited where the
    /// URDF gives none).
    #[serde(default)]
    pub effort: Option<f64>,
    /// Object density where the object has no mass of its own, kg/m³.
    pub density: f64,
    /// Object linear velocity damping, 1/s (GenDexGrasp: 10).
    #[serde(default)]
    pub object_linear_damping: f64,
    /// Object angular velocity damping, 1/s (GenDexGrasp: 100).
    #[serde(default)]
    pub object_angular_damping: f64,
    /// Contact stiffness per unit of hand surface in contact, N/m per m² (the protocols' PhysX
    /// contacts are rigid; this is ours: 10 N on a 1 cm² pad sinks 3 µm, and a 1 cm² contact on
    /// a 0.3 kg object rings near 500 Hz, like the rapier cross-check's 600 Hz contacts; 100×
    /// softer contacts let the fingers sink, kick objects late and hold more than rapier does).
    #[serde(default = "default_contact_stiffness")]
    pub contact_stiffness: f64,
    /// Contact damping per unit of hand surface, N·s/m per m² (1 ms of the stiffness: a 1 cm²
    /// contact on a 0.3 kg object is overdamped, as the protocols' contacts do not bounce).
    #[serde(default = "default_contact_damping")]
    pub contact_damping: f64,
    /// The squeeze before the pushes.
    pub squeeze: Squeeze,
    /// The pushes, in order.
    pub pushes: Vec<Push>,
    /// Push force over object mass, m/s² (0.5: a force of 0.5 × mass newtons).
    pub force_per_mass: f64,
    /// Success threshold on the displacement, m.
    pub threshold: f64,
    /// Deepest a hand point may start inside the object, m: a trial that starts deeper is
    /// reported as [`super::Verdict::StartTooDeep`] and not simulated. The protocols' PhysX
    /// contacts are rigid and push a penetrating body out at the solver's depenetration speed,
    /// so their validators eject such grasps in the first steps; our contacts are stiff enough
    /// to do the same (a millimetre on one point of a LEAP fingertip pad is ~10³ N).
    #[serde(default = "default_start_tolerance")]
    pub start_tolerance: f64,
    /// How the displacement is measured.
    pub criterion: Criterion,
}

fn default_contact_stiffness() -> f64 {
    3.3e10
}

fn default_start_tolerance() -> f64 {
    START_TOLERANCE
}

/// The built-in protocols' [`Protocol::start_tolerance`], m: what [`crate::sim::video`]'s
/// placement leaves at most, and about the sampling error of the object's distance grid and the
/// hand's points near an edge.
pub const START_TOLERANCE: f64 = 0.003;

fn default_contact_damping() -> f64 {
    3.3e7
}

const SIX: [[f64; 3]; 6] =
    [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];

impl Protocol {
    /// Names of the built-in protocols.
    pub const NAMES: [&'static str; 3] = ["videomanip", "dro", "gendexgrasp"];

    /// VideoManip's test as the paper states it: 300 steps of sequential ±x, ±y, ±z pushes of
    /// 0.5 × mass, success if the object stays within 3 cm. The paper gives no more; the rest is
    /// DRO's (friction 3, gains 1000/200, density 500, no gravity) at GenDexGrasp's 60 Hz, after a
    /// 1 s squeeze towards 15 % of the closing range from the grasp.
    pub fn videomanip() -> Protocol {
        Protocol {
            name: "videomanip".into(),
            dt: 1.0 / 60.0,
            substeps: 2,
            gravity: [0.0; 3],
            friction: 3.0,
            stiffness: 1000.0,
            damping: 200.0,
            effort: None,
            wrist_pd: false,
            density: 500.0,
            object_linear_damping: 0.0,
            object_angular_damping: 0.0,
            contact_stiffness: default_contact_stiffness(),
            contact_damping: default_contact_damping(),
            squeeze: Squeeze {
                steps: 60,
                start_open_fraction: 0.0,
                target_close_fraction: 0.15,
                target_close_offset: 0.0,
            },
            pushes: SIX.iter().map(|d| Push { direction: *d, steps: 50 }).collect(),
            force_per_mass: 0.5,
            threshold: 0.03,
            start_tolerance: START_TOLERANCE,
            criterion: Criterion::Max,
        }
    }

    /// DRO-Grasp's validator: 100 Hz, 2 substeps, no gravity, friction 3, PD 1000/200, density 500;
    /// 100 steps squeezing from "outer" (25 % towards opening) to "inner" (15 % towards closing),
    /// then 100 steps each of 0.5 × mass in +x, +y, +z, −x, −y, −z; success if the final
    /// displacement is ≤ 2 cm.
    pub fn dro() -> Protocol {
        let order =
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        Protocol {
            name: "dro".into(),
            dt: 0.01,
            substeps: 2,
            squeeze: Squeeze {
                steps: 100,
                start_open_fraction: 0.25,
                target_close_fraction: 0.15,
                target_close_offset: 0.0,
            },
            pushes: order.iter().map(|d| Push { direction: *d, steps: 100 }).collect(),
            threshold: 0.02,
            criterion: Criterion::Final,
            wrist_pd: true,
            ..Protocol::videomanip()
        }
    }

    /// GenDexGrasp's force test: 60 Hz, friction 10, PD 400/400, density 10 000, object damping
    /// 10 / 100; the touching joints closed by about 0.5 rad and held 200 steps; then 50 steps each
    /// of 0.5 × mass in +x, −x, +y, −y, +z, −z; success if every push moves the object < 2 cm.
    pub fn gendexgrasp() -> Protocol {
        Protocol {
            name: "gendexgrasp".into(),
            friction: 10.0,
            stiffness: 400.0,
            damping: 400.0,
            density: 10_000.0,
            object_linear_damping: 10.0,
            object_angular_damping: 100.0,
            squeeze: Squeeze {
                steps: 200,
                start_open_fraction: 0.0,
                target_close_fraction: 0.0,
                target_close_offset: 0.5,
            },
            threshold: 0.02,
            criterion: Criterion::EachPush,
            ..Protocol::videomanip()
        }
    }

    /// A built-in protocol by name, or a TOML file of [`Protocol`] fields.
    pub fn find(name_or_path: &str) -> Result<Protocol> {
        let protocol = match name_or_path {
            "videomanip" => Protocol::videomanip(),
            "dro" => Protocol::dro(),
            "gendexgrasp" => Protocol::gendexgrasp(),
            path if std::path::Path::new(path).exists() => {
                let path = std::path::Path::new(path);
                let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
                let protocol: Protocol = toml::from_str(&text)
                    .map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
                protocol.validate().map_err(|message| Error::Format { path: path.to_path_buf(), message })?;
                return Ok(protocol);
            }
            other => {
                return Err(Error::InvalidSetting {
                    name: "protocol".into(),
                    value: other.into(),
                    expected: format!("one of {} or a protocol TOML file", Protocol::NAMES.join(", ")),
                });
            }
        };
        Ok(protocol)
    }

    /// Checks the fields; the message names the first bad one.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("dt", self.dt),
            ("friction", self.friction),
            ("stiffness", self.stiffness),
            ("damping", self.damping),
            ("density", self.density),
            ("contact_stiffness", self.contact_stiffness),
            ("threshold", self.threshold),
            ("start_tolerance", self.start_tolerance),
        ];
        if let Some((name, v)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("{name} = {v} must be positive"));
        }
        if self.substeps == 0 {
            return Err("substeps must be at least 1".into());
        }
        if self.pushes.is_empty() {
            return Err("no pushes".into());
        }
        if let Some(p) = self.pushes.iter().find(|p| (glam::DVec3::from_array(p.direction).length() - 1.0).abs() > 1e-6)
        {
            return Err(format!("push direction {:?} is not a unit vector", p.direction));
        }
        if self.effort.is_some_and(|e| !(e > 0.0)) {
            return Err("effort must be positive".into());
        }
        Ok(())
    }

    /// Control steps in all.
    pub fn total_steps(&self) -> usize {
        self.squeeze.steps + self.pushes.iter().map(|p| p.steps).sum::<usize>()
    }
}
