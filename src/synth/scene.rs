//! Scene specifications: `datasets/scenes/*.toml`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::capture::{HandSource, Side};
use crate::error::{Error, Result};

/// A scene: what is filmed, from where, what the hand does, and how imperfect the perception is.
///
/// World frame: z up, the table top is the plane z = 0, metres. Angles in the file are degrees.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Short name (the output folder of `synth --all`).
    pub name: String,
    /// One line for people.
    #[serde(default)]
    pub description: String,
    /// Seed of every random draw (the CLI can override it).
    pub seed: u64,
    /// Frames per second.
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// The grasped object.
    pub object: SceneObject,
    /// A second, static object the task is about (the bowl poured into, the box the can goes
    /// in): rendered with its own mask and reconstructed from it.
    pub target: Option<SceneTarget>,
    /// The task and its success tests on the final state (manipulation scenes with a target).
    pub task: Option<SceneTask>,
    /// The camera.
    pub camera: SceneCamera,
    /// The hand and its script up to the grasp.
    pub hand: SceneHand,
    /// What the hand does with the object after the grasp (none: a grasp-only video).
    pub manipulation: Option<Manipulation>,
    /// Perception errors.
    #[serde(default)]
    pub noise: Noise,
}

fn default_fps() -> f64 {
    30.0
}

/// `[object]`: a bundled object on the table.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneObject {
    /// Bundled object name (`vm-engine objects` lists them).
    pub name: String,
    /// Position on the table, metres.
    #[serde(default)]
    pub xy: [f64; 2],
    /// Rotation about the vertical, degrees.
    #[serde(default)]
    pub yaw_deg: f64,
    /// Height of its base above the table top, metres (0: on the table; a drawer resting in
    /// its cabinet stands on the cabinet's floor).
    #[serde(default)]
    pub z: f64,
    /// The exported mesh is this many times the true size (0.5…2; drawn from the seed if absent).
    pub export_scale: Option<f64>,
    /// Write a size hint (largest extent, with a few per cent error) into the manifest.
    #[serde(default = "yes")]
    pub size_hint: bool,
}

fn yes() -> bool {
    true
}

impl SceneObject {
    /// `world_T_object` where the object rests on the table (before the hand moves it).
    pub fn world_T_rest(&self) -> glam::DAffine3 {
        glam::DAffine3::from_rotation_translation(
            glam::DQuat::from_rotation_z(self.yaw_deg.to_radians()),
            glam::DVec3::new(self.xy[0], self.xy[1], self.z),
        )
    }
}

/// `[target]`: the static object of a two-object task, standing on the table.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneTarget {
    /// Bundled object name.
    pub name: String,
    /// Position on the table, metres.
    #[serde(default)]
    pub xy: [f64; 2],
    /// Rotation about the vertical, degrees.
    #[serde(default)]
    pub yaw_deg: f64,
    /// The exported mesh is this many times the true size (0.5…2; drawn from the seed if absent).
    pub export_scale: Option<f64>,
}

impl SceneTarget {
    /// `world_T_target`: where it stands for the whole video.
    pub fn world_T_target(&self) -> glam::DAffine3 {
        glam::DAffine3::from_rotation_translation(
            glam::DQuat::from_rotation_z(self.yaw_deg.to_radians()),
            glam::DVec3::new(self.xy[0], self.xy[1], 0.0),
        )
    }
}

/// `[task]`: what the manipulation is for, and how success is judged on the final state (tests
/// in the bundled objects' own frames: the grasped object's and the target's).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneTask {
    /// Task name (`pour_tea`, `close_drawer`, …).
    pub name: String,
    /// Every test must pass ([`crate::task::check_all`]).
    pub success: Vec<crate::task::SuccessTest>,
}

/// How the video was filmed.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum CameraKind {
    /// Calibrated set-up: `world_T_cam` is in the manifest.
    InScene,
    /// A video from anywhere: extrinsics withheld, camera tilted and rolled.
    InTheWild,
}

/// `[camera]`: a static pinhole camera.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneCamera {
    /// In-scene or in-the-wild.
    pub kind: CameraKind,
    /// Focal length, pixels (square pixels, principal point at the image centre).
    pub focal: f64,
    /// Camera centre in the world, metres.
    pub position: [f64; 3],
    /// The point it looks at, metres.
    pub look_at: [f64; 3],
    /// Roll about the viewing direction, degrees.
    #[serde(default)]
    pub roll_deg: f64,
    /// Write the true gravity direction into the manifest (an in-the-wild video with a known
    /// gravity, e.g. from a phone's IMU).
    #[serde(default)]
    pub gravity: bool,
}

/// How the hand takes the object.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum GraspKind {
    /// Palm against the side, thumb up, fingers wrapping horizontally.
    Side,
    /// Palm down on top, fingers curling over the far side.
    Top,
}

/// `[hand]`: the person's hand and its approach and grasp.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneHand {
    /// Which perception output the capture holds.
    pub source: HandSource,
    /// Which hand.
    pub side: Side,
    /// Hand size relative to the default adult hand (19 cm wrist to middle fingertip).
    #[serde(default = "one")]
    pub scale: f64,
    /// Side or top grasp.
    pub grasp: GraspKind,
    /// World yaw of the approach direction (from the hand towards the object), degrees.
    pub approach_yaw_deg: f64,
    /// Side grasps: height of the palm centre as a fraction of the object's height.
    #[serde(default = "half")]
    pub height: f64,
    /// Grasp point in the object frame, metres, instead of the axis point at `height` (handles).
    pub target: Option<[f64; 3]>,
    /// Finger closure while approaching (0 open … 1 fist).
    #[serde(default = "preshape")]
    pub preshape: f64,
    /// Most closure a finger reaches if it touches nothing.
    #[serde(default = "one")]
    pub max_closure: f64,
    /// How far away the approach starts, metres.
    #[serde(default = "approach_distance")]
    pub approach_distance: f64,
    /// Frames of approach (the video starts with the hand this far away).
    #[serde(default = "approach_frames")]
    pub approach_frames: usize,
    /// Frames over which the fingers close.
    #[serde(default = "close_frames")]
    pub close_frames: usize,
    /// Frames the closed grasp is held before anything moves.
    #[serde(default = "hold_frames")]
    pub hold_frames: usize,
}

fn one() -> f64 {
    1.0
}
fn half() -> f64 {
    0.5
}
fn preshape() -> f64 {
    0.15
}
fn approach_distance() -> f64 {
    0.2
}
fn approach_frames() -> usize {
    24
}
fn close_frames() -> usize {
    10
}
fn hold_frames() -> usize {
    3
}

/// `[manipulation]`: the held object moves with the hand (min-jerk timing).
///
/// Either the one-move form (`frames`, `lift`, `move`, `tilt_deg`: lifting and moving run over
/// all `frames`, tilting over the second half) or a sequence of `[[manipulation.steps]]` run one
/// after the other (carry over, lower into, turn); then optionally a release (the fingers open
/// and the hand withdraws, the object stays where it was put) and `tail_frames` held still.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manipulation {
    /// Frames of motion of the one-move form (0 with steps).
    #[serde(default)]
    pub frames: usize,
    /// Rise, metres (0 for a push along the table).
    #[serde(default)]
    pub lift: f64,
    /// Horizontal displacement, metres, world x and y.
    #[serde(default, rename = "move")]
    pub displacement: [f64; 2],
    /// Rotation about the approach direction through the grasp point, degrees (pouring).
    #[serde(default)]
    pub tilt_deg: f64,
    /// Steps in turn, instead of the one-move form.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<ManipulationStep>,
    /// Let go at the end.
    pub release: Option<Release>,
    /// Frames held still at the end.
    #[serde(default = "hold_frames")]
    pub tail_frames: usize,
}

/// `[[manipulation.steps]]`: one move of the held object, min-jerk over its frames, starting
/// where the previous step ended. Rotations are about axes through the grasp point.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ManipulationStep {
    /// Frames of the step.
    pub frames: usize,
    /// Displacement of the grasp point, world x, y, z, metres.
    #[serde(default, rename = "move")]
    pub displacement: [f64; 3],
    /// Rotation about the approach direction, degrees (tipping, pouring).
    #[serde(default)]
    pub tilt_deg: f64,
    /// Rotation about the vertical, degrees (screwing, turning).
    #[serde(default)]
    pub turn_deg: f64,
}

/// `[manipulation.release]`: the fingers open back to the pre-shape while the hand withdraws.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Release {
    /// Frames of the release.
    pub frames: usize,
    /// How far the hand withdraws (back along the approach and up), metres.
    #[serde(default = "retreat")]
    pub retreat: f64,
}

fn retreat() -> f64 {
    0.08
}

impl Manipulation {
    /// Frames of motion with the object held (the one-move form's or the steps' sum).
    pub fn moving_frames(&self) -> usize {
        if self.steps.is_empty() { self.frames } else { self.steps.iter().map(|s| s.frames).sum() }
    }

    /// Frames after the grasp's hold: motion, release and tail.
    pub fn total_frames(&self) -> usize {
        self.moving_frames() + self.release.as_ref().map_or(0, |r| r.frames) + self.tail_frames
    }
}

/// `[noise]`: how far the perception outputs are from the truth. Defaults are typical of MoGe-2,
/// SAM2, HaMeR and MediaPipe on real videos.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Noise {
    /// Global depth scale (1 = exact); drawn in 0.97…1.03 if absent.
    pub depth_scale: Option<f64>,
    /// Per-pixel relative depth noise (standard deviation).
    pub depth_noise: f64,
    /// Smooth relative depth distortion over the image (standard deviation at coarse nodes).
    pub depth_warp: f64,
    /// Fraction of pixels in holes (0 or NaN).
    pub depth_holes: f64,
    /// Probability that a pixel at a depth edge is a flying pixel between the two surfaces.
    pub depth_edges: f64,
    /// Probability of flipping a mask pixel on the mask boundary.
    pub mask_boundary: f64,
    /// 2-D keypoint noise, pixels (standard deviation).
    pub keypoint_px: f64,
    /// 3-D joint noise of HaMeR / MediaPipe world landmarks, metres.
    pub joints_3d: f64,
    /// Per-frame relative noise of HaMeR's weak-perspective scale.
    pub hamer_scale_noise: f64,
    /// Probability that the hand detector misses a frame.
    pub hand_dropout: f64,
}

impl Default for Noise {
    fn default() -> Self {
        Noise {
            depth_scale: None,
            depth_noise: 0.003,
            depth_warp: 0.004,
            depth_holes: 0.01,
            depth_edges: 0.5,
            mask_boundary: 0.3,
            keypoint_px: 1.5,
            joints_3d: 0.003,
            hamer_scale_noise: 0.03,
            hand_dropout: 0.02,
        }
    }
}

impl Scene {
    /// Reads and checks a scene file; errors name the file and the field.
    pub fn load(path: &Path) -> Result<Scene> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let scene: Scene =
            toml::from_str(&text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
        scene.validate().map_err(|message| Error::Format { path: path.to_path_buf(), message })?;
        Ok(scene)
    }

    /// Every bundled scene (`datasets/scenes/*.toml`, compiled in), by name.
    pub fn bundled() -> Result<Vec<Scene>> {
        Scene::parse_bundled(BUNDLED)
    }

    /// The bundled grasp-only scenes (`datasets/scenes/grasps/*.toml`, compiled in): one per
    /// object category, in-scene and in-the-wild, HaMeR and MediaPipe, side and top grasps,
    /// left and right hands.
    pub fn bundled_grasps() -> Result<Vec<Scene>> {
        Scene::parse_bundled(BUNDLED_GRASPS)
    }

    /// The bundled task scenes (`datasets/scenes/tasks/*.toml`, compiled in): the paper's seven
    /// manipulation tasks, each with its target object and success tests (DemoGen's sources).
    pub fn bundled_tasks() -> Result<Vec<Scene>> {
        Scene::parse_bundled(BUNDLED_TASKS)
    }

    fn parse_bundled(files: &[(&str, &str)]) -> Result<Vec<Scene>> {
        files
            .iter()
            .map(|(file, text)| {
                let path = Path::new("datasets/scenes").join(file);
                let scene: Scene =
                    toml::from_str(text).map_err(|e| Error::Format { path: path.clone(), message: e.to_string() })?;
                scene.validate().map_err(|message| Error::Format { path, message })?;
                Ok(scene)
            })
            .collect()
    }

    /// The scenes `names` names ([`Scene::find`] each), or `default` when none is named.
    pub fn find_each(names: &[String], default: fn() -> Result<Vec<Scene>>) -> Result<Vec<Scene>> {
        if names.is_empty() { default() } else { names.iter().map(|n| Scene::find(n)).collect() }
    }

    /// The scene in file `name_or_path`, or else the bundled scene of that name.
    pub fn find(name_or_path: &str) -> Result<Scene> {
        let path = Path::new(name_or_path);
        if path.exists() {
            return Scene::load(path);
        }
        let mut bundled = Scene::bundled()?;
        bundled.extend(Scene::bundled_grasps()?);
        bundled.extend(Scene::bundled_tasks()?);
        let names: Vec<&str> = bundled.iter().map(|s| s.name.as_str()).collect();
        let names = names.join(", ");
        bundled.iter().find(|s| s.name == name_or_path).cloned().ok_or_else(|| Error::InvalidValue {
            what: format!("scene {name_or_path:?}"),
            problem: format!("is neither a file nor a bundled scene ({names})"),
        })
    }

    /// Total frames of the video.
    pub fn frames(&self) -> usize {
        let h = &self.hand;
        h.approach_frames
            + h.close_frames
            + h.hold_frames
            + self.manipulation.as_ref().map_or(0, Manipulation::total_frames)
            + 1
    }

    /// The scene at `width` pixels across (the height and the focal length scaled with it, so
    /// the view stays the same) with the shortest script that still approaches, closes, holds
    /// and manipulates (4, 3, 1 and 4 + 1 frames): a capture made in a second or two, for smoke
    /// tests, fuzzing and previews.
    pub fn shortened(&self, width: u32) -> Scene {
        let mut scene = self.clone();
        let factor = f64::from(width) / f64::from(self.width);
        scene.width = width;
        scene.height = ((f64::from(self.height) * factor).round() as u32).max(1);
        scene.camera.focal *= factor;
        scene.hand.approach_frames = 4;
        scene.hand.close_frames = 3;
        scene.hand.hold_frames = 1;
        if let Some(m) = scene.manipulation.as_mut() {
            m.frames = 4;
            m.tail_frames = 1;
        }
        scene
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let finite = |name: &str, v: f64| if v.is_finite() { Ok(()) } else { Err(format!("{name} {v} is not finite")) };
        let range = |name: &str, v: f64, lo: f64, hi: f64| {
            if (lo..=hi).contains(&v) { Ok(()) } else { Err(format!("{name} {v} is outside {lo}..{hi}")) }
        };
        range("fps", self.fps, 1.0, 1000.0)?;
        if !(16..=4096).contains(&self.width) || !(16..=4096).contains(&self.height) {
            return Err(format!("image {} x {} must be 16..4096 pixels each way", self.width, self.height));
        }
        if let Some(k) = self.object.export_scale {
            range("object.export_scale", k, 0.5, 2.0)?;
        }
        finite("object.yaw_deg", self.object.yaw_deg)?;
        let c = &self.camera;
        range("camera.focal", c.focal, 10.0, 1e5)?;
        let direction: f64 = (0..3).map(|a| (c.look_at[a] - c.position[a]).powi(2)).sum::<f64>().sqrt();
        if !(direction > 1e-3) {
            return Err("camera.look_at must differ from camera.position".into());
        }
        let h = &self.hand;
        range("hand.scale", h.scale, 0.6, 1.5)?;
        range("hand.height", h.height, 0.0, 1.0)?;
        range("hand.preshape", h.preshape, 0.0, 0.8)?;
        range("hand.max_closure", h.max_closure, h.preshape, 1.0)?;
        range("hand.approach_distance", h.approach_distance, 0.0, 1.0)?;
        finite("hand.approach_yaw_deg", h.approach_yaw_deg)?;
        if h.approach_frames == 0 || h.close_frames == 0 {
            return Err("hand.approach_frames and hand.close_frames must be positive".into());
        }
        range("object.z", self.object.z, 0.0, 1.0)?;
        if let Some(m) = &self.manipulation {
            if m.steps.is_empty() {
                if m.frames == 0 {
                    return Err("manipulation.frames must be positive (or give manipulation.steps)".into());
                }
            } else if m.frames != 0 || m.lift != 0.0 || m.displacement != [0.0; 2] || m.tilt_deg != 0.0 {
                return Err("manipulation: give either frames/lift/move/tilt_deg or steps, not both".into());
            }
            range("manipulation.lift", m.lift, 0.0, 1.0)?;
            range("manipulation.tilt_deg", m.tilt_deg, -180.0, 180.0)?;
            finite("manipulation.move", m.displacement[0] + m.displacement[1])?;
            for (i, step) in m.steps.iter().enumerate() {
                if step.frames == 0 {
                    return Err(format!("manipulation.steps[{i}].frames must be positive"));
                }
                if step.displacement.iter().any(|v| v.is_nan() || v.abs() > 1.0) {
                    return Err(format!("manipulation.steps[{i}].move must be within 1 m each way"));
                }
                range(&format!("manipulation.steps[{i}].tilt_deg"), step.tilt_deg, -180.0, 180.0)?;
                range(&format!("manipulation.steps[{i}].turn_deg"), step.turn_deg, -1080.0, 1080.0)?;
            }
            if let Some(r) = &m.release {
                if r.frames == 0 {
                    return Err("manipulation.release.frames must be positive".into());
                }
                range("manipulation.release.retreat", r.retreat, 0.0, 0.5)?;
            }
        }
        if let Some(t) = &self.target {
            if let Some(k) = t.export_scale {
                range("target.export_scale", k, 0.5, 2.0)?;
            }
            finite("target.yaw_deg", t.yaw_deg + t.xy[0] + t.xy[1])?;
        }
        if let Some(task) = &self.task {
            if self.target.is_none() {
                return Err(format!("task {:?} needs a [target]", task.name));
            }
            if task.success.is_empty() {
                return Err(format!("task {:?} has no [[task.success]] test", task.name));
            }
            for test in &task.success {
                test.validate().map_err(|e| e.to_string())?;
            }
        }
        let n = &self.noise;
        if let Some(s) = n.depth_scale {
            range("noise.depth_scale", s, 0.5, 2.0)?;
        }
        for (name, v) in [
            ("depth_noise", n.depth_noise),
            ("depth_warp", n.depth_warp),
            ("depth_holes", n.depth_holes),
            ("depth_edges", n.depth_edges),
            ("mask_boundary", n.mask_boundary),
            ("hand_dropout", n.hand_dropout),
            ("hamer_scale_noise", n.hamer_scale_noise),
        ] {
            range(&format!("noise.{name}"), v, 0.0, 1.0)?;
        }
        range("noise.keypoint_px", n.keypoint_px, 0.0, 100.0)?;
        range("noise.joints_3d", n.joints_3d, 0.0, 0.1)?;
        Ok(())
    }
}

macro_rules! bundled_scenes {
    ($($file:literal),* $(,)?) => {
        &[$(($file, include_str!(concat!("../../datasets/scenes/", $file)))),*]
    };
}

/// The bundled scene files, compiled in (file name, text).
const BUNDLED: &[(&str, &str)] = bundled_scenes!(
    "bottle_lift.toml",
    "mug_move_wild.toml",
    "spray_pour.toml",
    "can_grasp.toml",
    "bowl_lift_wild.toml",
    "box_push.toml",
    "apple_grasp_wild.toml",
    "soap_lift_left.toml",
    "jar_pour_wild.toml",
    "mustard_move.toml",
    "ball_grasp_left_wild.toml",
    "cup_lift_wild_gravity.toml",
);

/// The bundled task scenes (`datasets/scenes/tasks/`), the paper's seven manipulation tasks.
const BUNDLED_TASKS: &[(&str, &str)] = bundled_scenes!(
    "tasks/pour_tea.toml",
    "tasks/pour_tea_wild.toml",
    "tasks/close_drawer.toml",
    "tasks/can_place.toml",
    "tasks/hang_hat.toml",
    "tasks/jenga_shelf.toml",
    "tasks/screw_bulb.toml",
);

/// The bundled grasp-only scenes (`datasets/scenes/grasps/`), one per object category of the
/// paper's, for the grasp chain's evaluation (`vm-engine eval grasps`).
const BUNDLED_GRASPS: &[(&str, &str)] = bundled_scenes!(
    "grasps/apple_top_grasp.toml",
    "grasps/bag_handle_grasp.toml",
    "grasps/ball_top_grasp_wild.toml",
    "grasps/bottle_grasp_wild.toml",
    "grasps/bowl_rim_grasp.toml",
    "grasps/box_grasp.toml",
    "grasps/bulb_grasp.toml",
    "grasps/can_top_grasp.toml",
    "grasps/cup_grasp_left_wild.toml",
    "grasps/drawer_edge_grasp.toml",
    "grasps/glasses_case_grasp_wild.toml",
    "grasps/hat_crown_grasp.toml",
    "grasps/jar_lid_grasp_left.toml",
    "grasps/marker_grasp.toml",
    "grasps/mug_grasp_left_wild.toml",
    "grasps/mustard_grasp.toml",
    "grasps/pan_handle_grasp.toml",
    "grasps/plate_rim_grasp.toml",
    "grasps/soap_grasp_wild.toml",
    "grasps/spray_grasp_left.toml",
    "grasps/vase_grasp_wild.toml",
);
