//! A DemoGen source from a reconstructed and retargeted video: the robot hand's configuration
//! per frame, the object's poses and cloud (sampled from the reconstructed mesh), an optional
//! target object, and the segments — given as frames or found from hand–object distances.

use glam::{DAffine3, Vec3};

use super::{Anchor, Segment, Source};
use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::robot::{RobotModel, SurfaceOptions};

/// The target object of a two-object task: its mesh (own frame, m) and `world_T_target`.
#[derive(Clone, Debug)]
pub struct TargetObject {
    /// Closed mesh in the target's frame, m.
    pub mesh: TriMesh,
    /// Where it stands, world.
    pub world_T_target: DAffine3,
}

/// How the source's segments are found.
#[derive(Clone, Debug, PartialEq)]
pub enum Segmentation {
    /// DemoGen's parsing frames: `[skill-1 start]` for one object, `[skill-1 start, motion-2
    /// start, skill-2 start]` with a target, or `[skill start]` with a target for an object that
    /// moves with its target (one skill anchored to the target: a drawer in its cabinet).
    Frames(Vec<usize>),
    /// From distances, as DemoGen's automatic parsing: skill 1 starts when a hand point comes
    /// within `contact` (m) of the object's cloud; with a target, motion 2 (the carry) starts
    /// when the object has moved `carry` (m) from where it stood, and skill 2 when the object's
    /// cloud comes (back) within `near_target` (m) of the target's. An object within
    /// `near_target` of the target from its rest until the carry (it rests in it) moves with
    /// the target: one skill, anchored to the target, from the contact on.
    Distances {
        /// Hand–object distance that starts the first skill, m.
        contact: f64,
        /// Object displacement that starts the carry, m.
        carry: f64,
        /// Object–target distance that starts the second skill, m.
        near_target: f64,
    },
}

impl Default for Segmentation {
    fn default() -> Segmentation {
        Segmentation::Distances { contact: 0.02, carry: 0.03, near_target: 0.05 }
    }
}

/// Cloud sizes and seed of a source built from a video. Automatic segmentation measures its
/// distances on clouds of at least the default sizes, whatever sizes are written.
#[derive(Clone, Debug, PartialEq)]
pub struct SourceOptions {
    /// Points sampled on the grasped object's surface.
    pub object_points: usize,
    /// Points sampled on the target's surface (with a target).
    pub target_points: usize,
    /// Points on the hand's surface (farthest-point sampled, [`RobotModel::surface_points`]).
    pub hand_points: usize,
    /// Seed of the surface samples.
    pub seed: u64,
    /// How the segments are found.
    pub segmentation: Segmentation,
}

impl Default for SourceOptions {
    /// 1024 points a frame (DP3's size): 384 object, 128 target, 512 hand.
    fn default() -> SourceOptions {
        SourceOptions {
            object_points: 384,
            target_points: 128,
            hand_points: 512,
            seed: 0,
            segmentation: Segmentation::default(),
        }
    }
}

/// The source of a reconstructed `video` retargeted onto `model` (with its floating wrist) as
/// `robot`, with an optional `target`. Frames without a retargeted hand take the nearest solved
/// frame's joints (the count is returned). Errors name the problem: joint names that differ
/// from `model`'s, a video without any solved frame, empty clouds, segments not found or that
/// do not tile the frames.
pub fn from_video(
    model: &RobotModel,
    video: &crate::recon::Trajectory,
    robot: &crate::retarget::RobotTrajectory,
    target: Option<&TargetObject>,
    options: &SourceOptions,
) -> Result<(Source, usize)> {
    let names = model.actuated_names();
    if robot.joint_names.len() != names.len() || robot.joint_names.iter().zip(&names).any(|(a, b)| a != b) {
        return Err(Error::InvalidValue {
            what: format!("retargeted joints of {:?}", robot.robot),
            problem: format!("joints {:?}, the hand {:?} has {names:?}", robot.joint_names, model.name),
        });
    }
    if robot.q.len() != video.frames {
        return Err(Error::ShapeMismatch {
            what: "retargeted frames (one per video frame)".into(),
            expected: video.frames,
            got: robot.q.len(),
        });
    }
    let solved: Vec<usize> = (0..robot.q.len()).filter(|&t| robot.q[t].is_some()).collect();
    if solved.is_empty() {
        return Err(Error::InvalidValue { what: "retargeted video".into(), problem: "no frame has a hand".into() });
    }
    let mut filled = 0;
    let q: Vec<Vec<f64>> = (0..robot.q.len())
        .map(|t| match &robot.q[t] {
            Some(row) => row.clone(),
            None => {
                filled += 1;
                let nearest = *solved.iter().min_by_key(|&&s| s.abs_diff(t)).expect("not empty");
                robot.q[nearest].clone().expect("solved")
            }
        })
        .collect();
    // Segments need the hand posed: the source is built (and its FK computed) with one
    // placeholder skill, then given the segments found (checked by segments_of).
    let build = |[object_points, target_points, hand_points]: [usize; 3]| -> Result<Source> {
        let mut rng = crate::rng::Rng::new(options.seed);
        let sample = |mesh: &TriMesh, count: usize, rng: &mut crate::rng::Rng| -> Vec<Vec3> {
            crate::geom::sampling::sample_surface(mesh, count, rng).into_iter().map(|p| p.position).collect()
        };
        let object_cloud = sample(&video.object_mesh, object_points, &mut rng);
        let (world_T_target, target_cloud) = match target {
            Some(t) => (Some(t.world_T_target), sample(&t.mesh, target_points, &mut rng)),
            None => (None, Vec::new()),
        };
        let surface =
            model.surface_points(&SurfaceOptions { count: hand_points, seed: options.seed, ..Default::default() })?;
        let hand_points = surface.iter().map(|p| (p.link as usize, Vec3::from_array(p.position))).collect();
        Source::new(
            model.clone(),
            q.clone(),
            video.world_T_object.clone(),
            world_T_target,
            object_cloud,
            target_cloud,
            hand_points,
            vec![Segment::skill(0..video.frames, Anchor::Object)],
            video.fps,
        )
    };
    let counts = [options.object_points, options.target_points, options.hand_points];
    let mut source = build(counts)?;
    // Distances are measured on clouds at least as dense as the default ones: sparse written
    // clouds (a few dozen target points) would otherwise hide a contact or an approach.
    let defaults = SourceOptions::default();
    let dense = [defaults.object_points, defaults.target_points, defaults.hand_points];
    let measured = match options.segmentation {
        Segmentation::Distances { .. } if counts.iter().zip(&dense).any(|(c, d)| c < d) => {
            Some(build([0, 1, 2].map(|i| counts[i].max(dense[i])))?)
        }
        _ => None,
    };
    source.segments = segments_of(measured.as_ref().unwrap_or(&source), &options.segmentation)?;
    Ok((source, filled))
}

/// Smallest distance between two point sets, m (brute force: a few hundred points each).
fn closest(a: &[Vec3], b: &[Vec3]) -> f32 {
    a.iter().flat_map(|p| b.iter().map(move |q| p.distance_squared(*q))).fold(f32::INFINITY, f32::min).sqrt()
}

/// The segments of `source` (its own segments ignored) by `segmentation`.
pub fn segments_of(source: &Source, segmentation: &Segmentation) -> Result<Vec<Segment>> {
    let frames = source.frames();
    let with_target = source.world_T_target.is_some();
    let boundaries = match segmentation {
        Segmentation::Frames(b) => b.clone(),
        Segmentation::Distances { contact, carry, near_target } => {
            let object_at = |t: usize| -> Vec<Vec3> {
                let pose = source.world_T_object[t];
                source.object_cloud.iter().map(|p| pose.transform_point3(p.as_dvec3()).as_vec3()).collect()
            };
            let hand_at = |t: usize| -> Vec<Vec3> {
                source
                    .hand_points
                    .iter()
                    .map(|(l, p)| source.world_T_link[t][*l].transform_point3(p.as_dvec3()).as_vec3())
                    .collect()
            };
            let not_found =
                |what: String| Error::InvalidValue { what: "DemoGen automatic segmentation".into(), problem: what };
            let s1 =
                (0..frames).find(|&t| f64::from(closest(&hand_at(t), &object_at(t))) < *contact).ok_or_else(|| {
                    not_found(format!("the hand never comes within {:.0} mm of the object", 1e3 * contact))
                })?;
            if with_target {
                let rest = source.world_T_object[0].translation;
                let m2 = (s1..frames)
                    .find(|&t| source.world_T_object[t].translation.distance(rest) > *carry)
                    .ok_or_else(|| not_found(format!("the object never moves {:.0} mm (no carry)", 1e3 * carry)))?;
                let target_pose = source.world_T_target.expect("with a target");
                let target: Vec<Vec3> =
                    source.target_cloud.iter().map(|p| target_pose.transform_point3(p.as_dvec3()).as_vec3()).collect();
                let near = |t: usize| f64::from(closest(&object_at(t), &target)) < *near_target;
                if (0..=m2).all(near) {
                    // The object rests at its target until it moves there (a drawer pushed
                    // into its cabinet): one skill on the target from the contact on.
                    vec![s1]
                } else {
                    // The carry ends where the object comes (back) near the target.
                    let s2 = (m2 + 1..frames)
                        .find(|&t| near(t) && !near(t - 1))
                        .or_else(|| (m2 + 1..frames).find(|&t| near(t)))
                        .ok_or_else(|| {
                            not_found(format!(
                                "the object never comes within {:.0} mm of the target",
                                1e3 * near_target
                            ))
                        })?;
                    vec![s1, m2, s2]
                }
            } else {
                vec![s1]
            }
        }
    };
    let expected = if with_target { [1, 3].contains(&boundaries.len()) } else { boundaries.len() == 1 };
    if !expected {
        return Err(Error::InvalidValue {
            what: "DemoGen segment frames".into(),
            problem: format!(
                "{} given; expected {}",
                boundaries.len(),
                if with_target {
                    "skill-1 start, motion-2 start, skill-2 start (or a skill start alone: the object moves with its target)"
                } else {
                    "skill-1 start"
                }
            ),
        });
    }
    if let Some(w) = boundaries.windows(2).find(|w| w[0] >= w[1]) {
        return Err(Error::InvalidValue {
            what: "DemoGen segment frames".into(),
            problem: format!("{} then {}: the segments would overlap or be empty (frames must increase)", w[0], w[1]),
        });
    }
    if let Some(&b) = boundaries.iter().find(|&&b| b >= frames) {
        return Err(Error::InvalidValue {
            what: "DemoGen segment frames".into(),
            problem: format!("frame {b} is past the source's {frames} frames"),
        });
    }
    let mut segments = Vec::new();
    if boundaries[0] > 0 {
        segments.push(Segment::motion(0..boundaries[0]));
    }
    if with_target && boundaries.len() == 3 {
        segments.push(Segment::skill(boundaries[0]..boundaries[1], Anchor::Object));
        segments.push(Segment::motion(boundaries[1]..boundaries[2]));
        segments.push(Segment::skill(boundaries[2]..frames, Anchor::Target));
    } else if with_target {
        segments.push(Segment::skill(boundaries[0]..frames, Anchor::Target));
    } else {
        segments.push(Segment::skill(boundaries[0]..frames, Anchor::Object));
    }
    super::check_segments(&segments, frames)?;
    Ok(segments)
}
