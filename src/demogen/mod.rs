//! DemoGen: one source manipulation → many demonstrations for new object placements, with
//! full SE(3) placements, point clouds edited rather than re-rendered, written as DP3 zarr.
//!
//! # The mechanism
//!
//! A manipulation is a chain of **segments**. In a *motion* segment the hand moves through free
//! space (the approach, or carrying the grasped object towards the target); in a *skill*
//! segment it is in contact with an object (grasping and lifting it; pouring into, hanging on,
//! pushing against the target). What happens in a skill depends only on where the hand is
//! *relative to that object*, so when the object is placed elsewhere by a rigid transform `X`,
//! the whole skill moves with it: every wrist pose of the skill becomes `X · world_T_wrist`,
//! fingers unchanged. Motion segments have no such anchor: they are re-planned from the end of
//! the segment before (the home pose for the first) to the start of the moved skill after,
//! keeping the source's frame count.
//!
//! With the edited wrist of each frame, every body's pose follows: a hand link `k` at frame `t`
//! moves with the wrist's edit `E_t = world_T_wrist'_t · world_T_wrist_t⁻¹` (the fingers are the
//! source's, so forward kinematics of the edited hand gives exactly `E_t · world_T_link_t`); the
//! grasped object sits at its new place (`X_object · world_T_object_t`) until the hand carries it
//! (from the first motion after its skill on it moves with the hand, `E_t · world_T_object_t`);
//! the target object stays at its new place. The point cloud of a frame is then every source
//! point moved with its body — object points with the object, hand points with their link —
//! which is one batched transform over demos × frames × points
//! ([`crate::kernels::posed_points`]).
//!
//! The released DemoGen does this for x–y translations only, with actions as end-effector
//! position deltas (which makes skills translation-invariant without touching their actions).
//! Here placements are any SE(3) transform (translations and turns about gravity by default),
//! so actions are recomputed from the edited poses: absolute (the next state) or deltas (the
//! position step and the rotation step as a world-frame rotation vector, fingers optional).
//!
//! Modules: [`source`] builds a [`Source`] from a reconstructed and retargeted video; [`task`]
//! holds the tasks' success tests as data; [`zarr`] writes and reads DP3's zarr layout.

pub mod record;
pub mod scenes;
pub mod source;
pub mod task;
#[cfg(test)]
pub(crate) mod tests;
pub mod zarr;

use std::ops::Range;

use glam::{DAffine3, DMat3, DQuat, DVec2, DVec3, Vec3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::kernels::posed_points::{self, BodyPoints};
use crate::robot::RobotModel;

/// What a segment of the source is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentKind {
    /// Free-space motion, re-planned in every demo.
    Motion,
    /// Contact with an object: moved rigidly with that object's placement.
    Skill,
}

/// The object a skill segment is anchored to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Anchor {
    /// The grasped object (the grasp and lift).
    Object,
    /// The target object (pour, hang, place, push, screw).
    Target,
}

/// One segment of the source: `frames` (half-open), its kind and, for a skill, its anchor.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    /// Motion or skill.
    pub kind: SegmentKind,
    /// Source frames, half-open.
    pub frames: Range<usize>,
    /// For a skill: the object it moves with (ignored for motions).
    pub anchor: Anchor,
}

impl Segment {
    /// A motion over `frames`.
    pub fn motion(frames: Range<usize>) -> Segment {
        Segment { kind: SegmentKind::Motion, frames, anchor: Anchor::Object }
    }

    /// A skill over `frames`, anchored to `anchor`.
    pub fn skill(frames: Range<usize>, anchor: Anchor) -> Segment {
        Segment { kind: SegmentKind::Skill, frames, anchor }
    }
}

/// Checks that `segments` cover frames `0..frames` in order without gaps or overlaps, that no
/// segment is empty and that no two motions or two skills follow each other.
pub fn check_segments(segments: &[Segment], frames: usize) -> Result<()> {
    let bad = |problem: String| Error::InvalidValue { what: "DemoGen segments".into(), problem };
    if segments.is_empty() {
        return Err(bad("none given".into()));
    }
    let mut next = 0;
    for (i, s) in segments.iter().enumerate() {
        if s.frames.start != next {
            return Err(bad(if s.frames.start < next {
                format!("segment {i} ({:?} {:?}) overlaps the one before, which ends at frame {next}", s.kind, s.frames)
            } else {
                format!("frames {next}..{} belong to no segment", s.frames.start)
            }));
        }
        if s.frames.is_empty() {
            return Err(bad(format!("segment {i} ({:?}) has no frames", s.frames)));
        }
        if i > 0 && segments[i - 1].kind == s.kind {
            return Err(bad(format!("segments {} and {i} are both {:?}: motions and skills alternate", i - 1, s.kind)));
        }
        next = s.frames.end;
    }
    if next != frames {
        return Err(bad(format!("the segments end at frame {next}, the source has {frames} frames")));
    }
    if !segments.iter().any(|s| s.kind == SegmentKind::Skill) {
        return Err(bad("no skill segment: nothing anchors the demos to the objects".into()));
    }
    Ok(())
}

/// The source manipulation: the robot hand's configuration per frame, the objects' poses and
/// clouds, and the segments. Built by [`Source::new`] (checked) or [`source::from_video`].
#[derive(Clone, Debug)]
pub struct Source {
    /// The robot model (with its floating wrist).
    pub model: RobotModel,
    /// Per frame the actuated configuration of `model` (wrist values included).
    pub q: Vec<Vec<f64>>,
    /// Per frame `world_T_wrist` (the floating root), from `q`.
    pub world_T_wrist: Vec<DAffine3>,
    /// Per frame every link's `world_T_link`, from `q`.
    pub world_T_link: Vec<Vec<DAffine3>>,
    /// Per frame the grasped object's `world_T_object`.
    pub world_T_object: Vec<DAffine3>,
    /// The target object's `world_T_target` (static), if the task has one.
    pub world_T_target: Option<DAffine3>,
    /// The grasped object's cloud in its own frame, m.
    pub object_cloud: Vec<Vec3>,
    /// The target's cloud in its own frame, m (empty without a target).
    pub target_cloud: Vec<Vec3>,
    /// Hand points: (link index, position in the link frame, m).
    pub hand_points: Vec<(usize, Vec3)>,
    /// The segments, covering every frame.
    pub segments: Vec<Segment>,
    /// Frames per second of the source.
    pub fps: f64,
}

impl Source {
    /// A checked source. `q` holds one actuated configuration of `model` per frame (the
    /// model must have a floating wrist); `world_T_object` one pose per frame. Errors: a model
    /// without a floating wrist, no frames, lengths that disagree, non-finite values, an empty
    /// object cloud or hand cloud, a target pose without a target cloud or the reverse, a hand
    /// point on a link the model lacks, segments that do not tile the frames ([`check_segments`])
    /// or a skill anchored to a target the source does not have.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: RobotModel,
        q: Vec<Vec<f64>>,
        world_T_object: Vec<DAffine3>,
        world_T_target: Option<DAffine3>,
        object_cloud: Vec<Vec3>,
        target_cloud: Vec<Vec3>,
        hand_points: Vec<(usize, Vec3)>,
        segments: Vec<Segment>,
        fps: f64,
    ) -> Result<Source> {
        let bad =
            |what: &str, problem: String| Error::InvalidValue { what: format!("DemoGen source: {what}"), problem };
        let wrist = model
            .wrist_indices()
            .ok_or_else(|| bad("hand", format!("{:?} has no floating wrist (load it with one)", model.name)))?;
        if q.is_empty() {
            return Err(Error::Empty { what: "DemoGen source: frames".into() });
        }
        if world_T_object.len() != q.len() {
            return Err(Error::ShapeMismatch {
                what: "DemoGen source: object poses (one per frame)".into(),
                expected: q.len(),
                got: world_T_object.len(),
            });
        }
        let dof = model.actuated_len();
        for (t, row) in q.iter().enumerate() {
            if row.len() != dof {
                return Err(Error::ShapeMismatch {
                    what: format!("DemoGen source: frame {t} joints"),
                    expected: dof,
                    got: row.len(),
                });
            }
            if let Some(i) = row.iter().position(|v| !v.is_finite()) {
                return Err(bad(&format!("frame {t} joint {}", model.actuated_names()[i]), "is not finite".into()));
            }
        }
        let finite_pose = |p: &DAffine3| p.matrix3.is_finite() && p.translation.is_finite();
        if let Some(t) = world_T_object.iter().position(|p| !finite_pose(p)) {
            return Err(bad(&format!("frame {t} object pose"), "is not finite".into()));
        }
        if world_T_target.is_some_and(|p| !finite_pose(&p)) {
            return Err(bad("target pose", "is not finite".into()));
        }
        for (what, cloud) in [("object cloud", &object_cloud), ("target cloud", &target_cloud)] {
            if let Some(i) = cloud.iter().position(|p| !p.is_finite()) {
                return Err(bad(&format!("{what} point {i}"), "is not finite".into()));
            }
        }
        if object_cloud.is_empty() {
            return Err(Error::Empty { what: "DemoGen source: object cloud".into() });
        }
        if hand_points.is_empty() {
            return Err(Error::Empty { what: "DemoGen source: hand points".into() });
        }
        if world_T_target.is_some() == target_cloud.is_empty() {
            return Err(bad("target", "a target needs both its pose and its cloud".into()));
        }
        if let Some((i, (link, _))) = hand_points.iter().enumerate().find(|(_, (l, _))| *l >= model.links.len()) {
            return Err(bad(&format!("hand point {i}"), format!("link {link}, the hand has {}", model.links.len())));
        }
        if let Some(i) = hand_points.iter().position(|(_, p)| !p.is_finite()) {
            return Err(bad(&format!("hand point {i}"), "is not finite".into()));
        }
        check_segments(&segments, q.len())?;
        if world_T_target.is_none()
            && segments.iter().any(|s| s.kind == SegmentKind::Skill && s.anchor == Anchor::Target)
        {
            return Err(bad("segments", "a skill is anchored to the target, but the source has no target".into()));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(bad("fps", format!("{fps} is not positive")));
        }
        let world_T_wrist = q.iter().map(|row| crate::robot::wrist_pose(wrist.map(|i| row[i]))).collect();
        let world_T_link = q.iter().map(|row| model.forward(row)).collect();
        Ok(Source {
            model,
            q,
            world_T_wrist,
            world_T_link,
            world_T_object,
            world_T_target,
            object_cloud,
            target_cloud,
            hand_points,
            segments,
            fps,
        })
    }

    /// Frames of the source.
    pub fn frames(&self) -> usize {
        self.q.len()
    }

    /// The finger joints' indices in the actuated configuration (every joint but the wrist's).
    pub fn finger_indices(&self) -> Vec<usize> {
        let wrist = self.model.wrist_indices().unwrap_or_default();
        (0..self.model.actuated_len()).filter(|i| !wrist.contains(i)).collect()
    }

    /// Bodies per cloud slot: 0 the grasped object, 1 the target (if any), then the links.
    pub fn body_points_bodies(&self) -> usize {
        self.first_link_body() + self.model.links.len()
    }

    /// The body index of link 0.
    fn first_link_body(&self) -> usize {
        1 + usize::from(self.world_T_target.is_some())
    }

    /// The cloud's points on their bodies: object points, target points, hand points, in that
    /// order (the order of every written cloud).
    pub fn body_points(&self) -> Result<BodyPoints> {
        let mut points: Vec<(u32, Vec3)> = self.object_cloud.iter().map(|p| (0, *p)).collect();
        points.extend(self.target_cloud.iter().map(|p| (1, *p)));
        points.extend(self.hand_points.iter().map(|(link, p)| ((self.first_link_body() + link) as u32, *p)));
        BodyPoints::new(&points, self.body_points_bodies())
    }

    /// Whether the grasped object moves with its target: with a target, when no skill is
    /// anchored to the object (it rests in the target until it is moved there, as a drawer in
    /// its cabinet). Its placement is then the target's.
    pub fn object_follows_target(&self) -> bool {
        self.world_T_target.is_some()
            && !self.segments.iter().any(|s| s.kind == SegmentKind::Skill && s.anchor == Anchor::Object)
    }

    /// Where the grasped and target objects' placements pivot: their positions at frame 0.
    pub fn pivots(&self) -> (DVec3, Option<DVec3>) {
        (self.world_T_object[0].translation, self.world_T_target.map(|t| t.translation))
    }

    /// The first frame of the first motion after the first skill anchored to the grasped
    /// object: from there on the hand carries the object.
    fn carried_from(&self) -> usize {
        let mut seen_skill = false;
        for s in &self.segments {
            if s.kind == SegmentKind::Skill && s.anchor == Anchor::Object {
                seen_skill = true;
            } else if seen_skill {
                // A motion (the carry) or a skill on the target: the object is in the hand.
                return s.frames.start;
            }
        }
        usize::MAX
    }
}

/// Where the objects of one demo go: rigid transforms in the world frame applied to the
/// grasped object's and the target's source poses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// Applied to the grasped object (and the skills anchored to it).
    pub object: DAffine3,
    /// Applied to the target (and the skills anchored to it).
    pub target: DAffine3,
}

impl Placement {
    /// The rigid transform that moves by `translation` (m) and turns by `yaw` (rad) about the
    /// vertical axis through `pivot` (world).
    pub fn about(pivot: DVec3, translation: DVec3, yaw: f64) -> DAffine3 {
        DAffine3::from_translation(pivot + translation)
            * DAffine3::from_rotation_z(yaw)
            * DAffine3::from_translation(-pivot)
    }
}

/// A box of placements for one object: translations (m, world) and turns about gravity (rad)
/// between `min` and `max`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlacementRange {
    /// Lowest translation x, y, z, m.
    pub translation_min: [f64; 3],
    /// Highest translation x, y, z, m.
    pub translation_max: [f64; 3],
    /// Lowest and highest turn about gravity, rad.
    pub yaw: [f64; 2],
}

impl PlacementRange {
    /// ±`half_xy` m in x and y, no height change, ±`half_yaw` rad.
    pub fn square(half_xy: f64, half_yaw: f64) -> PlacementRange {
        PlacementRange {
            translation_min: [-half_xy, -half_xy, 0.0],
            translation_max: [half_xy, half_xy, 0.0],
            yaw: [-half_yaw, half_yaw],
        }
    }

    /// No change.
    pub fn fixed() -> PlacementRange {
        PlacementRange { translation_min: [0.0; 3], translation_max: [0.0; 3], yaw: [0.0; 2] }
    }

    fn check(&self, what: &str) -> Result<()> {
        let lo = self.translation_min.iter().chain([&self.yaw[0]]);
        let hi = self.translation_max.iter().chain([&self.yaw[1]]);
        for (a, b) in lo.zip(hi) {
            if !(a.is_finite() && b.is_finite() && a <= b) {
                return Err(Error::InvalidValue {
                    what: format!("{what} placement range"),
                    problem: format!("{a} … {b} is not an ordered finite interval"),
                });
            }
        }
        Ok(())
    }
}

/// How placements are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sampling {
    /// An even x–y grid over the translation range (DemoGen's `grid`): `n` must be a square
    /// (one object) or a fourth power (object and target); heights and turns take the range's
    /// middle.
    Grid,
    /// Uniform in the ranges (DemoGen's `random`), from `seed`.
    Random {
        /// Seed.
        seed: u64,
    },
}

/// The table top the objects must stay on: a rectangle in x–y (world, m) around `centre`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Table {
    /// Centre, m.
    pub centre: DVec2,
    /// Half extents in x and y, m.
    pub half_extent: DVec2,
}

impl Default for Table {
    /// The synthetic scenes' table: 1.2 × 0.8 m around the origin.
    fn default() -> Table {
        Table { centre: DVec2::ZERO, half_extent: DVec2::new(0.6, 0.4) }
    }
}

impl PlacementRange {
    /// Translations of up to `half_xy` m either way in x and y and turns of up to `half_yaw` rad,
    /// narrowed on each side so that `pivot` (world, m) stays at least 1 cm inside `table`'s
    /// edge (a side the pivot is already past allows no move that way).
    pub fn on_table(pivot: DVec3, half_xy: f64, half_yaw: f64, table: &Table) -> PlacementRange {
        const MARGIN: f64 = 0.01;
        let mut range = PlacementRange::square(half_xy, half_yaw);
        for axis in 0..2 {
            let (centre, half, at) = (table.centre[axis], table.half_extent[axis] - MARGIN, pivot[axis]);
            range.translation_min[axis] = range.translation_min[axis].max(centre - half - at).min(0.0);
            range.translation_max[axis] = range.translation_max[axis].min(centre + half - at).max(0.0);
        }
        range
    }
}

impl Table {
    /// Whether `p` (world, m) stands over the table top.
    pub fn holds(&self, p: DVec3) -> bool {
        let d = (p.truncate() - self.centre).abs();
        d.x <= self.half_extent.x && d.y <= self.half_extent.y
    }
}

/// `n` placements of the source's objects drawn from the ranges (`target` ignored without a
/// target). Errors: `n` = 0, a grid count that is not a square (fourth power with a target), a
/// range that is not ordered, a placement that puts an object's pivot off `table` (named with
/// the placement and the position).
pub fn placements(
    source: &Source,
    object: &PlacementRange,
    target: &PlacementRange,
    n: usize,
    sampling: Sampling,
    table: &Table,
) -> Result<Vec<Placement>> {
    object.check("object")?;
    target.check("target")?;
    if n == 0 {
        return Err(Error::InvalidValue {
            what: "demos to generate".into(),
            problem: "0; ask for at least one".into(),
        });
    }
    let with_target = source.world_T_target.is_some();
    let (object_pivot, target_pivot) = source.pivots();
    let target_pivot = target_pivot.unwrap_or(DVec3::ZERO);
    let lerp = |range: &PlacementRange, f: [f64; 4]| -> (DVec3, f64) {
        let t = DVec3::from_array(std::array::from_fn(|i| {
            range.translation_min[i] + f[i] * (range.translation_max[i] - range.translation_min[i])
        }));
        (t, range.yaw[0] + f[3] * (range.yaw[1] - range.yaw[0]))
    };
    let mut fractions: Vec<([f64; 4], [f64; 4])> = Vec::with_capacity(n);
    match sampling {
        Sampling::Grid => {
            let axes = if with_target { 4 } else { 2 };
            let side = (n as f64).powf(1.0 / axes as f64).round() as usize;
            if side.pow(axes as u32) != n {
                return Err(Error::InvalidValue {
                    what: "grid placements".into(),
                    problem: format!(
                        "{n} is not a {} (the grid has {axes} axes: x and y of {})",
                        if with_target { "fourth power" } else { "square" },
                        if with_target { "the object and the target" } else { "the object" }
                    ),
                });
            }
            let at = |k: usize| if side == 1 { 0.5 } else { k as f64 / (side - 1) as f64 };
            for i in 0..n {
                let digit = |d: u32| at(i / side.pow(d) % side);
                let o = [digit(0), digit(1), 0.5, 0.5];
                let t = if with_target { [digit(2), digit(3), 0.5, 0.5] } else { [0.5; 4] };
                fractions.push((o, t));
            }
        }
        Sampling::Random { seed } => {
            let mut rng = crate::rng::Rng::new(seed);
            for _ in 0..n {
                let o = std::array::from_fn(|_| rng.next_f64());
                let t = std::array::from_fn(|_| rng.next_f64());
                fractions.push((o, t));
            }
        }
    }
    let on_table = |what: &str, i: usize, p: DVec3| -> Result<()> {
        if !table.holds(p) {
            return Err(Error::InvalidValue {
                what: format!("placement {i} of the {what}"),
                problem: format!(
                    "puts it at ({:.3}, {:.3}) m, off the table ({:.2} × {:.2} m around ({:.2}, {:.2})): narrow the range",
                    p.x,
                    p.y,
                    2.0 * table.half_extent.x,
                    2.0 * table.half_extent.y,
                    table.centre.x,
                    table.centre.y
                ),
            });
        }
        Ok(())
    };
    let follows = source.object_follows_target();
    fractions
        .into_iter()
        .enumerate()
        .map(|(i, (fo, ft))| {
            let placed_target = if with_target {
                let (tt, yt) = lerp(target, ft);
                let t = Placement::about(target_pivot, tt, yt);
                on_table("target", i, t.transform_point3(target_pivot))?;
                t
            } else {
                DAffine3::IDENTITY
            };
            let placed_object = if follows {
                placed_target
            } else {
                let (to, yo) = lerp(object, fo);
                Placement::about(object_pivot, to, yo)
            };
            on_table("object", i, placed_object.transform_point3(object_pivot))?;
            Ok(Placement { object: placed_object, target: placed_target })
        })
        .collect()
}

/// One entry of a placements file ([`read_placements`]): row-major 4 × 4 rigid transforms
/// (world frame, m), the target's optional.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlacementRecord {
    /// Applied to the grasped object.
    pub object: [[f64; 4]; 4],
    /// Applied to the target (identity when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<[[f64; 4]; 4]>,
}

/// Placements given as any SE(3) transforms: a JSON array of [`PlacementRecord`]s in `path`,
/// each checked rigid (a rotation to 1e-6, bottom row 0 0 0 1) and, moving the source's pivots,
/// on `table`. Errors name the file and the entry.
pub fn read_placements(path: &std::path::Path, source: &Source, table: &Table) -> Result<Vec<Placement>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let records: Vec<PlacementRecord> =
        serde_json::from_str(&text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
    if records.is_empty() {
        return Err(Error::Format { path: path.to_path_buf(), message: "no placements".into() });
    }
    let (object_pivot, target_pivot) = source.pivots();
    let rigid = |i: usize, what: &str, rows: &[[f64; 4]; 4]| -> Result<DAffine3> {
        let fail = |problem: &str| Error::Format {
            path: path.to_path_buf(),
            message: format!("placement {i}: {what} {problem}"),
        };
        if let Some(problem) = crate::geom::rigid_problem(rows, 1e-6) {
            return Err(fail(problem));
        }
        Ok(crate::geom::affine_from_rows(rows))
    };
    records
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let object = rigid(i, "object", &r.object)?;
            let target = match &r.target {
                Some(rows) => rigid(i, "target", rows)?,
                None => DAffine3::IDENTITY,
            };
            if source.object_follows_target() && !object.abs_diff_eq(target, 1e-9) {
                return Err(Error::Format {
                    path: path.to_path_buf(),
                    message: format!(
                        "placement {i}: the object moves with its target in this source; give both the same transform"
                    ),
                });
            }
            for (what, pose, pivot) in [("object", &object, Some(object_pivot)), ("target", &target, target_pivot)] {
                let Some(pivot) = pivot else { continue };
                let p = pose.transform_point3(pivot);
                if !table.holds(p) {
                    return Err(Error::Format {
                        path: path.to_path_buf(),
                        message: format!("placement {i} puts the {what} at ({:.3}, {:.3}) m, off the table", p.x, p.y),
                    });
                }
            }
            Ok(Placement { object, target })
        })
        .collect()
}

/// How motion segments are re-planned.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Planner {
    /// Position and rotation interpolated evenly over the segment's frames.
    Linear,
    /// DemoGen's default: height changed in steps of at most `vertical_step` (m), the approach
    /// moving across first and then vertically, later motions lifting (or lowering) first and
    /// then moving across; rotation interpolated evenly. Unlike the released code, the last
    /// vertical step takes the remainder, so the segment ends where the next begins; a segment
    /// with too few frames for such steps moves vertically on all its frames but one (larger
    /// steps) rather than leave the height short.
    Stepped {
        /// Largest height change per frame, m (DemoGen: 0.015).
        vertical_step: f64,
    },
}

/// How actions are written.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionForm {
    /// The next frame's state (position, 6-D rotation, fingers).
    Absolute,
    /// The wrist's step to the next frame: position delta (3) and rotation delta as a
    /// world-frame rotation vector (3), so `p_{t+1} = p_t + Δp` and `R_{t+1} = exp(Δr) · R_t`;
    /// with `fingers`, the next frame's finger joints follow (DemoGen's 22-D for LEAP).
    Delta {
        /// Append the next frame's finger joints.
        fingers: bool,
    },
}

/// One synthesised demonstration: the edited wrist, fingers and object poses per frame.
#[derive(Clone, Debug)]
pub struct Demo {
    /// Per frame `world_T_wrist`.
    pub world_T_wrist: Vec<DAffine3>,
    /// Per frame the actuated configuration (wrist values from `world_T_wrist`).
    pub q: Vec<Vec<f64>>,
    /// Per frame the grasped object's `world_T_object`.
    pub world_T_object: Vec<DAffine3>,
    /// The target's `world_T_target`.
    pub world_T_target: Option<DAffine3>,
    /// Per frame the wrist's edit `E_t = world_T_wrist'_t · world_T_wrist_t⁻¹`.
    pub wrist_edit: Vec<DAffine3>,
}

/// Rotation `a → b` at fraction `f` (slerp) and position linear: the plain interpolation.
fn interpolate(a: &DAffine3, b: &DAffine3, f_position: DVec3, f_rotation: f64) -> DAffine3 {
    let qa = DQuat::from_mat3(&a.matrix3).normalize();
    let mut qb = DQuat::from_mat3(&b.matrix3).normalize();
    if qa.dot(qb) < 0.0 {
        qb = -qb;
    }
    let rotation = qa.slerp(qb, f_rotation);
    let position = a.translation + (b.translation - a.translation) * f_position;
    DAffine3::from_rotation_translation(rotation, position)
}

/// Synthesises the demo of `placement` from `source`, as the module doc describes. Motion
/// segments are re-planned with `planner`.
pub fn synthesize(source: &Source, placement: &Placement, planner: Planner) -> Demo {
    let frames = source.frames();
    let anchor = |a: Anchor| if a == Anchor::Object { placement.object } else { placement.target };
    let mut wrist: Vec<DAffine3> = vec![DAffine3::IDENTITY; frames];
    // Skills first: they fix the ends every motion must join.
    for s in source.segments.iter().filter(|s| s.kind == SegmentKind::Skill) {
        let x = anchor(s.anchor);
        for t in s.frames.clone() {
            wrist[t] = x * source.world_T_wrist[t];
        }
    }
    for (i, s) in source.segments.iter().enumerate().filter(|(_, s)| s.kind == SegmentKind::Motion) {
        let (start, end) = (s.frames.start, s.frames.end);
        // From the frame before (the home pose, unedited, for the first) to the frame after.
        let (a_frame, from) = if start == 0 { (0, source.world_T_wrist[0]) } else { (start - 1, wrist[start - 1]) };
        let Some(to) = (end < frames).then(|| wrist[end]) else {
            // A trailing motion (a retreat) keeps its place relative to the skill before.
            let x = anchor(source.segments[i - 1].anchor);
            for t in s.frames.clone() {
                wrist[t] = x * source.world_T_wrist[t];
            }
            continue;
        };
        let steps = end - a_frame;
        let dz = to.translation.z - from.translation.z;
        // Vertical steps (Stepped): how many of the segment's transitions change the height.
        let vertical = match planner {
            Planner::Linear => 0,
            Planner::Stepped { vertical_step } => {
                ((dz.abs() / vertical_step.max(1e-6)).ceil() as usize).min(steps.saturating_sub(1))
            }
        };
        let across = steps - vertical;
        // Only the first segment (a motion at index 0) is an approach: across, then down.
        let vertical_first = i != 0;
        for (t, pose) in wrist.iter_mut().enumerate().take(end).skip(start) {
            let k = t - a_frame; // transitions done at frame t
            let f = k as f64 / steps as f64;
            let f_position = if vertical == 0 {
                DVec3::splat(f)
            } else {
                let (kv, ka) = if vertical_first {
                    (k.min(vertical), k.saturating_sub(vertical))
                } else {
                    (k.saturating_sub(across), k.min(across))
                };
                let fa = ka as f64 / across.max(1) as f64;
                DVec3::new(fa, fa, kv as f64 / vertical as f64)
            };
            *pose = interpolate(&from, &to, f_position, f);
        }
        if start == 0 {
            wrist[0] = from;
        }
    }
    let wrist_edit: Vec<DAffine3> = wrist.iter().zip(&source.world_T_wrist).map(|(w, s)| *w * s.inverse()).collect();
    let carried = source.carried_from();
    let world_T_object = (0..frames)
        .map(|t| if t < carried { placement.object } else { wrist_edit[t] } * source.world_T_object[t])
        .collect();
    let wrist_joints = source.model.wrist_indices().expect("Source::new checked the floating wrist");
    let q = (0..frames)
        .map(|t| {
            let mut row = source.q[t].clone();
            for (i, v) in wrist_joints.into_iter().zip(crate::robot::wrist_values(&wrist[t])) {
                row[i] = v;
            }
            row
        })
        .collect();
    Demo {
        world_T_wrist: wrist,
        q,
        world_T_object,
        world_T_target: source.world_T_target.map(|t| placement.target * t),
        wrist_edit,
    }
}

/// The first two columns of a rotation, the continuous 6-D rotation form.
pub fn rotation_6d(m: &DMat3) -> [f64; 6] {
    [m.x_axis.x, m.x_axis.y, m.x_axis.z, m.y_axis.x, m.y_axis.y, m.y_axis.z]
}

/// Appends the state row of `world_T_wrist` and configuration `q`: wrist position (m, world),
/// 6-D rotation, the joints at `fingers`.
pub fn push_state(world_T_wrist: &DAffine3, q: &[f64], fingers: &[usize], out: &mut Vec<f32>) {
    out.extend(world_T_wrist.translation.to_array().map(|v| v as f32));
    out.extend(rotation_6d(&world_T_wrist.matrix3).map(|v| v as f32));
    out.extend(fingers.iter().map(|&i| q[i] as f32));
}

/// Width of a state row: position (3) + 6-D rotation (6) + finger joints.
pub fn state_width(source: &Source) -> usize {
    9 + source.finger_indices().len()
}

/// Width of an action row of `form`.
pub fn action_width(source: &Source, form: ActionForm) -> usize {
    match form {
        ActionForm::Absolute => state_width(source),
        ActionForm::Delta { fingers } => 6 + if fingers { source.finger_indices().len() } else { 0 },
    }
}

impl Demo {
    /// Per frame the state row: wrist position (m, world), 6-D rotation, finger joints.
    pub fn states(&self, source: &Source) -> Vec<f32> {
        let fingers = source.finger_indices();
        let mut out = Vec::with_capacity(self.q.len() * state_width(source));
        for (w, q) in self.world_T_wrist.iter().zip(&self.q) {
            push_state(w, q, &fingers, &mut out);
        }
        out
    }

    /// Per frame the action row of `form` (the last frame's action holds still: its own state,
    /// or a zero step).
    pub fn actions(&self, source: &Source, form: ActionForm) -> Vec<f32> {
        self.actions_of_states(source, form, &self.states(source))
    }

    /// [`Demo::actions`] from this demo's `states` ([`Demo::states`]) already computed.
    fn actions_of_states(&self, source: &Source, form: ActionForm, states: &[f32]) -> Vec<f32> {
        let fingers = source.finger_indices();
        let frames = self.q.len();
        let width = state_width(source);
        let mut out = Vec::with_capacity(frames * action_width(source, form));
        for t in 0..frames {
            let next = (t + 1).min(frames - 1);
            match form {
                ActionForm::Absolute => out.extend_from_slice(&states[next * width..(next + 1) * width]),
                ActionForm::Delta { fingers: with_fingers } => {
                    let (a, b) = (&self.world_T_wrist[t], &self.world_T_wrist[next]);
                    out.extend((b.translation - a.translation).to_array().map(|v| v as f32));
                    let step = DQuat::from_mat3(&(b.matrix3 * a.matrix3.transpose())).normalize();
                    out.extend(step.to_scaled_axis().to_array().map(|v| v as f32));
                    if with_fingers {
                        out.extend(fingers.iter().map(|&i| self.q[next][i] as f32));
                    }
                }
            }
        }
        out
    }

    /// Per frame the pose of every body of [`Source::body_points`] in the kernel's layout
    /// (frames × bodies).
    pub fn body_poses(&self, source: &Source) -> Vec<[[f32; 4]; 3]> {
        let mut out = Vec::with_capacity(self.q.len() * source.body_points_bodies());
        for t in 0..self.q.len() {
            out.push(posed_points::pose_rows(&self.world_T_object[t]));
            if let Some(target) = &self.world_T_target {
                out.push(posed_points::pose_rows(target));
            }
            for link in &source.world_T_link[t] {
                out.push(posed_points::pose_rows(&(self.wrist_edit[t] * *link)));
            }
        }
        out
    }
}

/// What [`generate`] did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GenerateReport {
    /// Demos written.
    pub demos: usize,
    /// Frames per demo.
    pub frames: usize,
    /// Points per cloud.
    pub points: usize,
    /// State and action widths.
    pub state_width: usize,
    /// Action width.
    pub action_width: usize,
    /// Seconds synthesising poses, placing points (the kernel) and writing.
    pub seconds: [f64; 3],
    /// Demos whose final state passes the task's success tests (with a task).
    pub task_successes: Option<usize>,
}

/// Cloud bytes per kernel call: demos are synthesised and placed in batches of this much output.
const BATCH_BYTES: usize = 48 << 20;

/// How [`generate`] synthesises and writes.
#[derive(Clone, Debug, PartialEq)]
pub struct GenerateOptions {
    /// Motion re-planning.
    pub planner: Planner,
    /// Action form.
    pub actions: ActionForm,
    /// zstd level of the zarr chunks (see [`zarr::Dp3Shape::zstd_level`]).
    pub zstd_level: u8,
    /// The task: checked on every demo (counted in the report) and written into the zarr
    /// root's attributes (`.zattrs`, key `vm_engine_task`) for the rollout evaluation.
    pub task: Option<task::Task>,
    /// How the source's hand is loaded again and where placements were drawn: with it, the
    /// source is written beside the arrays ([`record::FILE`]) for policy rollouts.
    pub setup: Option<record::DemoSetup>,
}

impl Default for GenerateOptions {
    /// DemoGen's stepped planner, 6-D wrist deltas with the fingers, zstd level 1.
    fn default() -> GenerateOptions {
        GenerateOptions {
            planner: Planner::Stepped { vertical_step: 0.015 },
            actions: ActionForm::Delta { fingers: true },
            zstd_level: 1,
            task: None,
            setup: None,
        }
    }
}

/// Synthesises one demo per placement, places their clouds on `backend` in batches and writes
/// them as a DP3 zarr dataset at `output` (built in `OUTPUT.partial` and renamed; an existing
/// zarr folder is replaced, any other folder refused). `progress(done, total)` is
/// called after every batch. Errors: no placements, a failing kernel or write (naming the file).
pub fn generate(
    backend: &crate::Backend,
    source: &Source,
    placements: &[Placement],
    options: &GenerateOptions,
    output: &std::path::Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<GenerateReport> {
    use rayon::prelude::*;
    if placements.is_empty() {
        return Err(Error::Empty { what: "DemoGen placements".into() });
    }
    let GenerateOptions { planner, actions, zstd_level, ref task, ref setup } = *options;
    if let (Some(task), None) = (task, source.world_T_target) {
        return Err(Error::InvalidValue {
            what: format!("task {:?}", task.name),
            problem: "the source has no target object to check it against".into(),
        });
    }
    let mut successes = 0usize;
    let points = source.body_points()?;
    let frames = source.frames();
    let shape = zarr::Dp3Shape {
        zstd_level,
        frames: frames * placements.len(),
        points: points.len(),
        state: state_width(source),
        action: action_width(source, actions),
    };
    let per_demo = frames * points.len() * 12;
    let batch = (BATCH_BYTES / per_demo.max(1)).max(1);
    let mut seconds = [0.0f64; 3];
    // `.zgroup` marks a zarr folder: another folder of that name is never replaced.
    crate::io::write_dir_atomically(output, ".zgroup", |folder| {
        let mut writer = zarr::Dp3Writer::create(folder, shape)?;
        let mut clouds = Vec::new();
        for (b, chunk) in placements.chunks(batch).enumerate() {
            let started = std::time::Instant::now();
            // Per demo: body poses (frames × bodies), states, actions.
            type Synthesised = (Vec<[[f32; 4]; 3]>, Vec<f32>, Vec<f32>, bool);
            let synthesised: Vec<Synthesised> = chunk
                .par_iter()
                .map(|p| {
                    let demo = synthesize(source, p, planner);
                    let states = demo.states(source);
                    let acts = demo.actions_of_states(source, actions, &states);
                    let done = match (task, demo.world_T_target) {
                        (Some(task), Some(target)) => task.check(&demo.world_T_object, &target)?.0,
                        _ => false,
                    };
                    Ok((demo.body_poses(source), states, acts, done))
                })
                .collect::<Result<_>>()?;
            successes += synthesised.iter().filter(|s| s.3).count();
            let poses: Vec<[[f32; 4]; 3]> = synthesised.iter().flat_map(|s| s.0.iter().copied()).collect();
            seconds[0] += started.elapsed().as_secs_f64();
            let started = std::time::Instant::now();
            posed_points::place_into(backend, &points, &poses, &mut clouds)?;
            seconds[1] += started.elapsed().as_secs_f64();
            let started = std::time::Instant::now();
            let cloud_len = frames * points.len() * 3;
            for (d, (_, states, acts, _)) in synthesised.iter().enumerate() {
                writer.push_episode(&clouds[d * cloud_len..(d + 1) * cloud_len], states, acts)?;
            }
            seconds[2] += started.elapsed().as_secs_f64();
            progress((b * batch + chunk.len()).min(placements.len()), placements.len());
        }
        let started = std::time::Instant::now();
        writer.finish()?;
        if let Some(task) = task {
            let attributes = serde_json::json!({ "vm_engine_task": task });
            let path = folder.join(".zattrs");
            crate::io::write_json(&path, &attributes)?;
        }
        if let Some(setup) = setup {
            record::SourceRecord::new(source, setup.clone(), planner, actions, task.clone()).write(folder)?;
        }
        seconds[2] += started.elapsed().as_secs_f64();
        Ok(())
    })?;
    Ok(GenerateReport {
        demos: placements.len(),
        frames,
        points: points.len(),
        state_width: shape.state,
        action_width: shape.action,
        seconds,
        task_successes: task.as_ref().map(|_| successes),
    })
}

/// A hand-made source with known segments, for benchmarks and tests: LEAP (floating wrist)
/// approaches a 15 cm object along a curved path (frames `0..F/4`), closes on it and lifts it
/// 10 cm (`F/4..F/2`; held from `F/3`), carries it over a target (`F/2..3F/4`) and turns it to
/// pour (`3F/4..F`). `points` = object, target, hand cloud sizes; without a target the last two
/// phases are one skill on the object. Errors: fewer than 12 frames.
pub fn example_source(frames: usize, points: [usize; 3], with_target: bool) -> Result<Source> {
    use crate::robot::{Hand, LoadOptions};
    if frames < 12 {
        return Err(Error::InvalidValue {
            what: "example DemoGen source".into(),
            problem: format!("{frames} frames; at least 12"),
        });
    }
    let (approach, hold, carry, pour) = (frames / 4, frames / 3, frames / 2, 3 * frames / 4);
    let hand = Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() })?;
    let model = hand.model.clone();
    let closed = model.configuration(&hand.closing)?;
    let open = model.configuration(&Default::default())?;
    let wrist = model.wrist_indices().expect("loaded with a floating wrist");
    let object_rest = DAffine3::from_translation(DVec3::new(0.05, 0.0, 0.0));
    let target = DAffine3::from_rotation_translation(DQuat::from_rotation_z(0.4), DVec3::new(0.25, 0.12, 0.0));
    let palm = DQuat::from_rotation_y(std::f64::consts::FRAC_PI_2);
    let at_object = DAffine3::from_rotation_translation(palm, DVec3::new(-0.03, 0.0, 0.08));
    let home = DAffine3::from_rotation_translation(DQuat::from_rotation_z(-0.3) * palm, DVec3::new(-0.25, -0.1, 0.3));
    let mut q = Vec::new();
    let mut world_T_wrist = Vec::new();
    let lift_step = 0.1 / (carry - hold) as f64;
    for t in 0..frames {
        let w = if t < approach {
            // A curved approach (the re-planning replaces it).
            let f = t as f64 / approach as f64;
            let mut p = home.translation.lerp(at_object.translation, f);
            p.z += 0.05 * (std::f64::consts::PI * f).sin();
            DAffine3::from_rotation_translation(DQuat::from_mat3(&home.matrix3).slerp(palm, f), p)
        } else if t < hold {
            at_object
        } else if t < carry {
            DAffine3::from_translation(DVec3::new(0.0, 0.0, lift_step * (t + 1 - hold) as f64)) * at_object
        } else if t < pour {
            let f = (t + 1 - carry) as f64 / (pour - carry + 1) as f64;
            DAffine3::from_translation(DVec3::new(0.12 * f, 0.06 * f, 0.1 + 0.04 * (std::f64::consts::PI * f).sin()))
                * at_object
        } else {
            // Pour: turn about the wrist's z (world x here), tilting the object 69° over the
            // target.
            let f = (t + 1 - pour) as f64 / (frames - pour) as f64;
            DAffine3::from_translation(DVec3::new(0.12, 0.06, 0.1)) * at_object * DAffine3::from_rotation_z(1.2 * f)
        };
        let mut row = if t + 3 < hold { open.clone() } else { closed.clone() };
        for (i, v) in wrist.into_iter().zip(crate::robot::wrist_values(&w)) {
            row[i] = v;
        }
        q.push(row);
        world_T_wrist.push(w);
    }
    // The object stands until frame 20, then moves rigidly with the wrist.
    let held = world_T_wrist[hold - 1].inverse() * object_rest;
    let world_T_object: Vec<DAffine3> =
        (0..frames).map(|t| if t < hold { object_rest } else { world_T_wrist[t] * held }).collect();
    let mut rng = crate::rng::Rng::new(3);
    let object_cloud: Vec<Vec3> = (0..points[0])
        .map(|_| Vec3::new(rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.0, 0.15)))
        .collect();
    let target_cloud: Vec<Vec3> = (0..points[1])
        .map(|_| Vec3::new(rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), rng.uniform(0.0, 0.05)))
        .collect();
    let surface = model.surface_points(&crate::robot::SurfaceOptions { count: points[2], ..Default::default() })?;
    let hand_points = surface.iter().map(|p| (p.link as usize, Vec3::from_array(p.position))).collect();
    let segments = if with_target {
        vec![
            Segment::motion(0..approach),
            Segment::skill(approach..carry, Anchor::Object),
            Segment::motion(carry..pour),
            Segment::skill(pour..frames, Anchor::Target),
        ]
    } else {
        vec![Segment::motion(0..approach), Segment::skill(approach..frames, Anchor::Object)]
    };
    let (target_pose, target_cloud) = if with_target { (Some(target), target_cloud) } else { (None, Vec::new()) };
    Source::new(model, q, world_T_object, target_pose, object_cloud, target_cloud, hand_points, segments, 30.0)
}

/// Pixels of one cell of [`strip_png`].
const STRIP_CELL: [usize; 2] = [240, 180];

/// A PNG contact sheet of synthesised demos: one row per demo (at most 6), `columns` frames
/// spread evenly over the demo, each cell the frame's edited cloud seen from the front (world x
/// to the right, z up, nearer points drawn over farther ones): the grasped object orange, the
/// target blue, the hand grey. All cells share one scale, so placements can be compared by
/// eye. Errors: no demos, zero columns, an unwritable file.
pub fn strip_png(source: &Source, demos: &[Demo], columns: usize, path: &std::path::Path) -> Result<()> {
    if demos.is_empty() || columns == 0 {
        return Err(Error::InvalidValue {
            what: format!("strip {}", path.display()),
            problem: "no demos or no columns".into(),
        });
    }
    let points = source.body_points()?;
    let rows = demos.len().min(6);
    let frames = source.frames();
    let picked: Vec<usize> =
        (0..columns).map(|c| if columns == 1 { frames - 1 } else { c * (frames - 1) / (columns - 1) }).collect();
    let clouds: Vec<Vec<f32>> = demos[..rows]
        .iter()
        .map(|demo| {
            let poses = demo.body_poses(source);
            let bodies = source.body_points_bodies();
            let wanted: Vec<[[f32; 4]; 3]> =
                picked.iter().flat_map(|&t| poses[t * bodies..(t + 1) * bodies].iter().copied()).collect();
            posed_points::place(&crate::Backend::Cpu, &points, &wanted)
        })
        .collect::<Result<_>>()?;
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for cloud in &clouds {
        for p in cloud.chunks_exact(3) {
            for (k, v) in [p[0], p[2]].into_iter().enumerate() {
                lo[k] = lo[k].min(v);
                hi[k] = hi[k].max(v);
            }
        }
    }
    let [cw, ch] = STRIP_CELL;
    let scale = ((cw - 16) as f32 / (hi[0] - lo[0]).max(1e-3)).min((ch - 16) as f32 / (hi[1] - lo[1]).max(1e-3));
    let (width, height) = (cw * columns, ch * rows);
    let mut image = vec![255u8; width * height * 3];
    let colour = |p: usize| -> [u8; 3] {
        let target_points = source.target_cloud.len();
        if p < source.object_cloud.len() {
            [230, 120, 20]
        } else if p < source.object_cloud.len() + target_points {
            [40, 90, 220]
        } else {
            [110, 110, 110]
        }
    };
    for (r, cloud) in clouds.iter().enumerate() {
        for c in 0..columns {
            let slot = &cloud[c * points.len() * 3..(c + 1) * points.len() * 3];
            // Farther (larger y) first, so that nearer points end on top.
            let mut order: Vec<usize> = (0..points.len()).collect();
            order.sort_by(|&a, &b| slot[b * 3 + 1].total_cmp(&slot[a * 3 + 1]));
            for p in order {
                let u = 8.0 + (slot[p * 3] - lo[0]) * scale;
                let v = (ch - 8) as f32 - (slot[p * 3 + 2] - lo[1]) * scale;
                let (x0, y0) = (c * cw + u as usize, r * ch + v.max(0.0) as usize);
                for (x, y) in [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)] {
                    if x < width && y < height {
                        image[(y * width + x) * 3..(y * width + x) * 3 + 3].copy_from_slice(&colour(p));
                    }
                }
            }
            // Cell borders.
            for x in c * cw..(c + 1) * cw {
                image[((r * ch) * width + x) * 3..((r * ch) * width + x) * 3 + 3].copy_from_slice(&[200; 3]);
            }
            for y in r * ch..(r + 1) * ch {
                image[(y * width + c * cw) * 3..(y * width + c * cw) * 3 + 3].copy_from_slice(&[200; 3]);
            }
        }
    }
    crate::io::write_png(path, width as u32, height as u32, 3, &image)
}
