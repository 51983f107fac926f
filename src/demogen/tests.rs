//! DemoGen's invariants on a hand-made two-object source (LEAP: approach, grasp and lift,
//! carry, pour), the zarr round trip through an independent reader, and the input errors.

use glam::{DAffine3, DQuat, DVec3, Vec3};

use super::*;

const FRAMES: usize = 60;

fn source(with_target: bool) -> Source {
    example_source(FRAMES, [200, 100, 256], with_target).unwrap()
}

fn close_poses(a: &DAffine3, b: &DAffine3, tolerance: f64) -> bool {
    a.translation.distance(b.translation) <= tolerance
        && (a.matrix3 - b.matrix3).abs().to_cols_array().iter().all(|v| *v <= tolerance)
}

fn test_placement(source: &Source) -> Placement {
    let (object_pivot, target_pivot) = source.pivots();
    Placement {
        object: Placement::about(object_pivot, DVec3::new(0.07, -0.05, 0.0), 0.6),
        target: Placement::about(target_pivot.unwrap_or_default(), DVec3::new(-0.04, 0.09, 0.0), -0.8),
    }
}

#[test]
fn skills_keep_the_hand_object_relative_pose_and_motions_join_their_neighbours() {
    let source = source(true);
    let placement = test_placement(&source);
    for planner in [Planner::Linear, Planner::Stepped { vertical_step: 0.015 }] {
        let demo = synthesize(&source, &placement, planner);
        // Skill 1: the hand relative to the grasped object as in the source; skill 2: relative
        // to the target and to the held object.
        let target_src = source.world_T_target.unwrap();
        let target_new = demo.world_T_target.unwrap();
        for t in 15..30 {
            let src = source.world_T_wrist[t].inverse() * source.world_T_object[t];
            let new = demo.world_T_wrist[t].inverse() * demo.world_T_object[t];
            assert!(close_poses(&src, &new, 1e-9), "frame {t}: {src:?} vs {new:?}");
            assert!(close_poses(&demo.world_T_object[t], &(placement.object * source.world_T_object[t]), 1e-9));
        }
        for t in 30..60 {
            // Held from frame 20 on: the grasp never slips, in the carry either.
            let src = source.world_T_wrist[t].inverse() * source.world_T_object[t];
            let new = demo.world_T_wrist[t].inverse() * demo.world_T_object[t];
            assert!(close_poses(&src, &new, 1e-9), "frame {t}");
        }
        for t in 45..60 {
            let src = source.world_T_wrist[t].inverse() * target_src;
            let new = demo.world_T_wrist[t].inverse() * target_new;
            assert!(close_poses(&src, &new, 1e-9), "frame {t}");
        }
        // The first frame is the home pose; the approach ends one step from the skill.
        assert!(close_poses(&demo.world_T_wrist[0], &source.world_T_wrist[0], 1e-12));
        for (a, b) in [(0usize, 15usize), (29, 45)] {
            let span = demo.world_T_wrist[b].translation - demo.world_T_wrist[a].translation;
            let steps = (b - a) as f64;
            for t in a..b {
                let step = demo.world_T_wrist[t + 1].translation - demo.world_T_wrist[t].translation;
                match planner {
                    Planner::Linear => assert!((step - span / steps).length() < 1e-9, "{planner:?} frame {t}"),
                    Planner::Stepped { vertical_step } => {
                        // Steps of at most vertical_step, unless the segment has too few frames.
                        let limit = vertical_step.max(span.z.abs() / (steps - 1.0));
                        assert!(step.z.abs() <= limit + 1e-9, "{planner:?} frame {t}: {step}");
                        // A frame moves either across or vertically.
                        assert!(step.z.abs() < 1e-12 || step.truncate().length() < 1e-12, "frame {t}: {step}");
                    }
                }
            }
        }
        // The grasped object stands at its new place until it is picked up.
        for t in 0..20 {
            assert!(close_poses(&demo.world_T_object[t], &(placement.object * source.world_T_object[t]), 1e-9));
        }
        // The stepped approach moves across first and then down; the carry lifts first.
        if let Planner::Stepped { .. } = planner {
            let p = |t: usize| demo.world_T_wrist[t].translation;
            assert!((p(1).z - p(0).z).abs() < 1e-12, "the approach starts across");
            assert!((p(15).truncate() - p(14).truncate()).length() < 1e-12, "and ends vertically");
        }
    }
}

#[test]
fn every_edited_point_is_its_transformed_source_point_and_the_hand_is_forward_kinematics() {
    let source = source(true);
    let placement = test_placement(&source);
    let demo = synthesize(&source, &placement, Planner::Stepped { vertical_step: 0.015 });
    let points = source.body_points().unwrap();
    let cloud = posed_points::place(&crate::Backend::Cpu, &points, &demo.body_poses(&source)).unwrap();
    let n = points.len();
    assert_eq!(n, 200 + 100 + 256);
    for t in [0, 14, 20, 37, 59] {
        // Independently: the edited configuration's own forward kinematics.
        let links = source.model.forward(&demo.q[t]);
        let at = |p: usize| {
            let i = (t * n + p) * 3;
            DVec3::new(cloud[i].into(), cloud[i + 1].into(), cloud[i + 2].into())
        };
        for (i, local) in source.object_cloud.iter().enumerate() {
            assert!(at(i).distance(demo.world_T_object[t].transform_point3(local.as_dvec3())) < 1e-5);
        }
        for (i, local) in source.target_cloud.iter().enumerate() {
            assert!(at(200 + i).distance(demo.world_T_target.unwrap().transform_point3(local.as_dvec3())) < 1e-5);
        }
        for (i, (link, local)) in source.hand_points.iter().enumerate() {
            let want = links[*link].transform_point3(local.as_dvec3());
            assert!(at(300 + i).distance(want) < 1e-5, "frame {t} hand point {i}: {} vs {want}", at(300 + i));
        }
    }
}

#[test]
fn actions_integrate_to_the_states() {
    let source = source(true);
    let demo = synthesize(&source, &test_placement(&source), Planner::Linear);
    let states = demo.states(&source);
    let width = state_width(&source);
    assert_eq!(width, 9 + 16);
    let absolute = demo.actions(&source, ActionForm::Absolute);
    assert_eq!(&absolute[..(FRAMES - 1) * width], &states[width..]);
    let form = ActionForm::Delta { fingers: true };
    let delta = demo.actions(&source, form);
    let a_width = action_width(&source, form);
    assert_eq!(a_width, 22, "DemoGen's 22-D with LEAP's 16 fingers");
    for t in 0..FRAMES - 1 {
        let a = &delta[t * a_width..(t + 1) * a_width];
        let p = DVec3::new(states[t * width].into(), states[t * width + 1].into(), states[t * width + 2].into());
        let next = DVec3::new(
            states[(t + 1) * width].into(),
            states[(t + 1) * width + 1].into(),
            states[(t + 1) * width + 2].into(),
        );
        assert!((p + DVec3::new(a[0].into(), a[1].into(), a[2].into()) - next).length() < 1e-6, "frame {t}");
        let step = DQuat::from_scaled_axis(DVec3::new(a[3].into(), a[4].into(), a[5].into()));
        let rotated = DMat3::from_quat(step) * demo.world_T_wrist[t].matrix3;
        let r6 = rotation_6d(&rotated);
        for k in 0..6 {
            assert!((r6[k] - f64::from(states[(t + 1) * width + 3 + k])).abs() < 1e-5, "frame {t} rotation {k}");
        }
        assert_eq!(&a[6..], &states[(t + 1) * width + 9..(t + 2) * width]);
    }
}

#[test]
fn placements_stay_on_the_table_and_grids_need_square_counts() {
    let source = source(false);
    let range = PlacementRange::square(0.1, 0.5);
    let table = Table::default();
    let grid = placements(&source, &range, &PlacementRange::fixed(), 9, Sampling::Grid, &table).unwrap();
    assert_eq!(grid.len(), 9);
    let (pivot, _) = source.pivots();
    let moved: Vec<DVec3> = grid.iter().map(|p| p.object.transform_point3(pivot) - pivot).collect();
    assert!(
        moved.contains(&DVec3::new(-0.1, -0.1, 0.0))
            || moved.iter().any(|m| (*m - DVec3::new(-0.1, -0.1, 0.0)).length() < 1e-12)
    );
    assert!(moved.iter().any(|m| (*m - DVec3::new(0.1, 0.1, 0.0)).length() < 1e-12));
    assert!(
        placements(&source, &range, &PlacementRange::fixed(), 10, Sampling::Grid, &table)
            .unwrap_err()
            .to_string()
            .contains("square")
    );
    let random =
        placements(&source, &range, &PlacementRange::fixed(), 50, Sampling::Random { seed: 4 }, &table).unwrap();
    for p in &random {
        let d = p.object.transform_point3(pivot) - pivot;
        assert!(d.x.abs() <= 0.1 + 1e-12 && d.y.abs() <= 0.1 + 1e-12 && d.z == 0.0);
        // A turn about gravity through the pivot: the pivot's height and the up axis are kept.
        assert!((p.object.matrix3.z_axis - DVec3::Z).length() < 1e-12);
    }
    // A range that reaches off the table.
    let far = PlacementRange::square(0.9, 0.0);
    let e = placements(&source, &far, &PlacementRange::fixed(), 20, Sampling::Random { seed: 1 }, &table).unwrap_err();
    assert!(e.to_string().contains("off the table"), "{e}");
    let backwards =
        PlacementRange { translation_min: [0.1, 0.0, 0.0], translation_max: [0.0, 0.0, 0.0], yaw: [0.0; 2] };
    assert!(placements(&source, &backwards, &PlacementRange::fixed(), 4, Sampling::Grid, &table).is_err());
    let two = self::source(true);
    assert!(
        placements(&two, &range, &range, 9, Sampling::Grid, &table).unwrap_err().to_string().contains("fourth power")
    );
    assert_eq!(placements(&two, &range, &range, 16, Sampling::Grid, &table).unwrap().len(), 16);
}

#[test]
fn bad_sources_are_refused_with_the_reason() {
    let good = source(true);
    let rebuild = |segments: Vec<Segment>, object_cloud: Vec<Vec3>| {
        Source::new(
            good.model.clone(),
            good.q.clone(),
            good.world_T_object.clone(),
            good.world_T_target,
            object_cloud,
            good.target_cloud.clone(),
            good.hand_points.clone(),
            segments,
            30.0,
        )
    };
    let overlapping = vec![Segment::motion(0..20), Segment::skill(15..60, Anchor::Object)];
    assert!(rebuild(overlapping, good.object_cloud.clone()).unwrap_err().to_string().contains("overlaps"));
    let gap = vec![Segment::motion(0..10), Segment::skill(15..60, Anchor::Object)];
    assert!(rebuild(gap, good.object_cloud.clone()).unwrap_err().to_string().contains("no segment"));
    let short = vec![Segment::motion(0..10), Segment::skill(10..50, Anchor::Object)];
    assert!(rebuild(short, good.object_cloud.clone()).unwrap_err().to_string().contains("60 frames"));
    let two_skills = vec![Segment::skill(0..10, Anchor::Object), Segment::skill(10..60, Anchor::Target)];
    assert!(rebuild(two_skills, good.object_cloud.clone()).unwrap_err().to_string().contains("alternate"));
    let e = rebuild(good.segments.clone(), Vec::new()).unwrap_err();
    assert!(e.to_string().contains("object cloud"), "{e}");
    let mut nan = good.object_cloud.clone();
    nan[3].y = f32::NAN;
    assert!(rebuild(good.segments.clone(), nan).unwrap_err().to_string().contains("not finite"));
    // Segment frames by hand: increasing, inside the source.
    assert!(
        source::segments_of(&good, &source::Segmentation::Frames(vec![15, 15, 45]))
            .unwrap_err()
            .to_string()
            .contains("overlap")
    );
    assert!(
        source::segments_of(&good, &source::Segmentation::Frames(vec![15, 30, 70]))
            .unwrap_err()
            .to_string()
            .contains("past")
    );
    assert_eq!(source::segments_of(&good, &source::Segmentation::Frames(vec![15, 30, 45])).unwrap(), good.segments);
}

#[test]
fn automatic_segmentation_finds_the_contact_the_carry_and_the_target() {
    let good = source(true);
    let automatic = source::Segmentation::Distances { contact: 0.02, carry: 0.03, near_target: 0.08 };
    let found = source::segments_of(&good, &automatic).unwrap();
    assert_eq!(found.len(), 4, "{found:?}");
    // The carry starts once the object has moved 3 cm (the lift is 1 cm a frame from frame 20).
    assert!((22..=23).contains(&found[2].frames.start), "{found:?}");
    assert!(found[1].frames.start <= 17, "contact by the time the hand closes: {found:?}");
    assert!(found[3].frames.start > 23 && found[3].frames.start < 60, "{found:?}");
}

#[test]
fn the_zarr_has_dp3s_keys_shapes_and_dtypes_for_our_reader_and_for_python_zarr() {
    let source = source(true);
    let dir = std::env::temp_dir().join(format!("vm-demogen-zarr-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let output = dir.join("demos.zarr");
    let placements = placements(
        &source,
        &PlacementRange::square(0.05, 0.3),
        &PlacementRange::square(0.05, 0.3),
        3,
        Sampling::Random { seed: 2 },
        &Table::default(),
    )
    .unwrap();
    let form = ActionForm::Delta { fingers: false };
    let setup = record::DemoSetup {
        hand: "leap".into(),
        side: crate::human::Side::Right,
        object_range: PlacementRange::square(0.05, 0.3),
        target_range: PlacementRange::square(0.05, 0.3),
    };
    let options = GenerateOptions {
        planner: Planner::Linear,
        actions: form,
        zstd_level: 3,
        task: None,
        setup: Some(setup.clone()),
    };
    let report = generate(&crate::Backend::Cpu, &source, &placements, &options, &output, |_, _| {}).unwrap();
    assert_eq!((report.demos, report.frames, report.points), (3, FRAMES, 556));
    let read = zarr::read_dp3(&output).unwrap();
    assert_eq!(read.episode_ends, vec![60, 120, 180]);
    assert_eq!((read.points, read.channels, read.state_width, read.action_width), (556, 3, 25, 6));
    // The second demo's rows are exactly what synthesis gives.
    let demo = synthesize(&source, &placements[1], Planner::Linear);
    assert_eq!(&read.state[60 * 25..120 * 25], demo.states(&source).as_slice());
    assert_eq!(&read.action[60 * 6..120 * 6], demo.actions(&source, form).as_slice());
    let cloud =
        posed_points::place(&crate::Backend::Cpu, &source.body_points().unwrap(), &demo.body_poses(&source)).unwrap();
    assert_eq!(&read.point_cloud[60 * 556 * 3..120 * 556 * 3], cloud.as_slice());
    // The source beside the arrays comes back as it was, for rollouts.
    let written = record::SourceRecord::read(&output).unwrap();
    assert_eq!((&written.setup, written.planner, written.actions), (&setup, Planner::Linear, form));
    let again = written.source().unwrap();
    // JSON gives the values back to the last bit or nearly (serde_json's parser may round it).
    let close_q = again.q.iter().flatten().zip(source.q.iter().flatten()).all(|(a, b)| (a - b).abs() < 1e-12);
    let same_poses = again.world_T_object.iter().zip(&source.world_T_object).all(|(a, b)| close_poses(a, b, 1e-12));
    let same_target = close_poses(&again.world_T_target.unwrap(), &source.world_T_target.unwrap(), 1e-12);
    assert!(again.q.len() == source.q.len() && close_q && same_poses && same_target);
    assert!(again.hand_points == source.hand_points && again.object_cloud == source.object_cloud);
    assert_eq!(again.segments, source.segments);
    let other_hand =
        record::SourceRecord { setup: record::DemoSetup { hand: "inspire".into(), ..setup.clone() }, ..written };
    let e = other_hand.source().unwrap_err().to_string();
    assert!(e.contains("inspire") && e.contains("joints"), "{e}");
    // No temporary folder is left beside it; writing again replaces it whole.
    let names: Vec<String> =
        std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into()).collect();
    assert_eq!(names, vec!["demos.zarr".to_string()]);
    // Python's zarr below checks the level this set asked for.
    generate(&crate::Backend::Cpu, &source, &placements[..1], &options, &output, |_, _| {}).unwrap();
    assert_eq!(zarr::read_dp3(&output).unwrap().episode_ends, vec![60]);
    generate(&crate::Backend::Cpu, &source, &placements, &options, &output, |_, _| {}).unwrap();
    // A folder that is not a zarr is never replaced.
    let other = dir.join("notes");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("a.txt"), "mine").unwrap();
    let e = generate(&crate::Backend::Cpu, &source, &placements, &options, &other, |_, _| {}).unwrap_err();
    assert!(e.to_string().contains("not one of ours"), "{e}");
    std::fs::remove_dir_all(&other).unwrap();

    // An independent reader: Python's zarr (v2), as DP3's ReplayBuffer opens it.
    let script = r#"
import sys, zarr, numpy as np
root = zarr.open(sys.argv[1], mode="r")
for key, shape, dtype in [("data/point_cloud", (180, 556, 3), "float32"), ("data/state", (180, 25), "float32"),
                          ("data/agent_pos", (180, 25), "float32"), ("data/action", (180, 6), "float32"),
                          ("meta/episode_ends", (3,), "int64")]:
    a = root[key]
    assert a.shape == shape and str(a.dtype) == dtype, (key, a.shape, a.dtype)
    assert a.compressor.codec_id == "blosc" and a.compressor.cname == "zstd" and a.compressor.clevel == 3 and a.compressor.shuffle == 1, a.compressor
assert root["data/point_cloud"].chunks == (100, 556, 3), root["data/point_cloud"].chunks
assert list(root["meta/episode_ends"][:]) == [60, 120, 180]
assert np.array_equal(root["data/state"][:], root["data/agent_pos"][:])
print(float(root["data/point_cloud"][61, 7, 2]), float(root["data/action"][75, 1]))
"#;
    let python = |args: &[&str]| std::process::Command::new("python3").args(args).output();
    let has_zarr = python(&["-c", "import zarr, numcodecs, numpy"]).is_ok_and(|o| o.status.success());
    if !has_zarr {
        // The reader is a test dependency: install it (zarr 2, the format DP3 writes).
        let pip = python(&["-m", "pip", "install", "--quiet", "zarr<3", "numcodecs", "numpy"]).expect("python3 runs");
        assert!(pip.status.success(), "installing Python zarr failed: {}", String::from_utf8_lossy(&pip.stderr));
    }
    let out = python(&["-c", script, output.to_str().unwrap()]).expect("python3 runs");
    assert!(out.status.success(), "Python zarr: {}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8_lossy(&out.stdout);
    let values: Vec<f32> = printed.split_whitespace().map(|v| v.parse().unwrap()).collect();
    assert_eq!(values, vec![read.point_cloud[(61 * 556 + 7) * 3 + 2], read.action[75 * 6 + 1]]);

    // DemoGen's own source demos, as its recorder writes them: `state` (not `agent_pos`),
    // xyz + rgb clouds in float64, Blosc zstd; two episodes of 5 and 7 frames.
    let source_zarr = dir.join("source.zarr");
    let writer = r#"
import sys, zarr, numpy as np, numcodecs
root = zarr.open(sys.argv[1], mode="w")
c = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)
t = np.arange(12, dtype=np.float64)
cloud = np.stack([np.stack([t + i * 0.5 for i in range(6)], -1)] * 16, 1)
root.create_dataset("data/point_cloud", data=cloud, chunks=(100, 16, 6), compressor=c)
root.create_dataset("data/state", data=np.tile(t[:, None], (1, 7)).astype(np.float32), compressor=c)
root.create_dataset("data/action", data=np.tile(-t[:, None], (1, 7)).astype(np.float32), compressor=c)
root.create_dataset("meta/episode_ends", data=np.array([5, 12], dtype=np.int64), compressor=c)
"#;
    let out = python(&["-c", writer, source_zarr.to_str().unwrap()]).expect("python3 runs");
    assert!(out.status.success(), "Python zarr: {}", String::from_utf8_lossy(&out.stderr));
    let demogen_source = zarr::read_dp3(&source_zarr).unwrap();
    assert_eq!(demogen_source.episode_ends, vec![5, 12]);
    assert_eq!((demogen_source.points, demogen_source.channels, demogen_source.state_width), (16, 6, 7));
    // Frame 3, point 2, channel 4 (an rgb channel): 3 + 4 × 0.5.
    assert_eq!(demogen_source.point_cloud[(3 * 16 + 2) * 6 + 4], 5.0);
    assert_eq!(demogen_source.action[11 * 7], -11.0);
    // What is not a DP3 dataset is refused with the reason.
    let e = zarr::read_dp3(&dir).unwrap_err().to_string();
    assert!(e.contains("not a zarr"), "{e}");
    std::fs::remove_dir_all(source_zarr.join("data/action")).unwrap();
    let e = zarr::read_dp3(&source_zarr).unwrap_err().to_string();
    assert!(e.contains("data/action"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn success_tests_judge_final_states_and_parse_from_toml() {
    use task::{SuccessTest, check_all};
    let target = DAffine3::from_translation(DVec3::new(0.3, 0.1, 0.0));
    // A 15 cm bottle held over the target's opening, tilted about world x.
    let tilted = |deg: f64, at: DVec3| {
        DAffine3::from_translation(at)
            * DAffine3::from_rotation_x(deg.to_radians())
            * DAffine3::from_translation(DVec3::new(0.0, 0.0, -0.15))
    };
    let over = DVec3::new(0.3, 0.1, 0.2);
    let pour =
        SuccessTest::Pour { spout: [0.0, 0.0, 0.15], opening: [0.0, 0.0, 0.05], radius: 0.05, min_tilt_deg: 60.0 };
    assert!(pour.check(&[tilted(70.0, over)], &target).unwrap().success);
    assert!(!pour.check(&[tilted(30.0, over)], &target).unwrap().success, "not tilted enough");
    let moved = DAffine3::from_translation(DVec3::new(0.1, 0.0, 0.0)) * target;
    let verdict = pour.check(&[tilted(70.0, over)], &moved).unwrap();
    assert!(!verdict.success && verdict.measured.contains("100.0 mm across"), "{verdict:?}");
    // Inside a box, near a peg.
    let inside = SuccessTest::Inside { point: [0.0; 3], centre: [0.0, 0.0, 0.05], half_extent: [0.05, 0.05, 0.05] };
    assert!(inside.check(&[DAffine3::from_translation(DVec3::new(0.32, 0.09, 0.02))], &target).unwrap().success);
    assert!(!inside.check(&[DAffine3::from_translation(DVec3::new(0.4, 0.09, 0.02))], &target).unwrap().success);
    let near = SuccessTest::Near { point: [0.0; 3], target_point: [0.0, 0.0, 0.1], distance: 0.01 };
    assert!(near.check(&[DAffine3::from_translation(DVec3::new(0.305, 0.1, 0.1))], &target).unwrap().success);
    // Turning: one and a half turns about the target's vertical, whatever the wrap-around.
    let turning: Vec<DAffine3> =
        (0..=60).map(|t| DAffine3::from_rotation_z(1.5 * std::f64::consts::TAU * t as f64 / 60.0)).collect();
    let turned = |min_turns: f64| SuccessTest::Turned { axis: [0.0, 0.0, 1.0], min_turns };
    let verdict = turned(1.0).check(&turning, &target).unwrap();
    assert!(verdict.success && verdict.measured.starts_with("1.50 turns"), "{verdict:?}");
    assert!(!turned(2.0).check(&turning, &target).unwrap().success);
    // All must pass; none is an error; bad values are errors.
    assert!(!check_all(&[near.clone(), turned(2.0)], &turning, &target).unwrap().0);
    assert!(check_all(&[], &turning, &target).is_err());
    assert!(turned(1.0).check(&[], &target).is_err());
    assert!(SuccessTest::Turned { axis: [0.0; 3], min_turns: 1.0 }.validate().is_err());
    assert!(SuccessTest::Near { point: [0.0; 3], target_point: [f64::NAN; 3], distance: 0.01 }.validate().is_err());
    // As a scene states them.
    #[derive(serde::Deserialize)]
    struct Task {
        success: Vec<SuccessTest>,
    }
    let parsed: Task = toml::from_str(
        "[[success]]\nkind = \"pour\"\nspout = [0.0, 0.0, 0.15]\nopening = [0.0, 0.0, 0.05]\nradius = 0.05\nmin_tilt_deg = 60.0\n",
    )
    .unwrap();
    assert_eq!(parsed.success, vec![pour]);
    assert!(toml::from_str::<Task>("[[success]]\nkind = \"levitate\"\n").is_err());
}

/// Tests the example source's own end state passes: the object within 1 cm of where it ended
/// relative to the target, and its spout (the top of its 15 cm cloud) within 2 cm over the place
/// the source poured into, tilted past 60° (the example pours at 69°).
/// Tests the example source's own end state passes: the object within 1 cm of where it ends
/// relative to the target, poured over the target's opening.
pub(crate) fn example_end_tests(source: &Source) -> Vec<task::SuccessTest> {
    let target = source.world_T_target.unwrap();
    let last = *source.world_T_object.last().unwrap();
    let end = (target.inverse() * last).translation;
    let poured_at = target.inverse().transform_point3(last.transform_point3(DVec3::new(0.0, 0.0, 0.15)));
    vec![
        task::SuccessTest::Near { point: [0.0; 3], target_point: end.to_array(), distance: 0.01 },
        task::SuccessTest::Pour {
            spout: [0.0, 0.0, 0.15],
            opening: [poured_at.x, poured_at.y, 0.0],
            radius: 0.02,
            min_tilt_deg: 60.0,
        },
    ]
}

#[test]
fn a_task_done_in_the_source_is_done_in_every_synthesised_demo_and_not_with_the_target_moved() {
    let source = source(true);
    let target = source.world_T_target.unwrap();
    let tests = example_end_tests(&source);
    let (ok, verdicts) = task::check_all(&tests, &source.world_T_object, &target).unwrap();
    assert!(ok, "{verdicts:?}");
    let range = PlacementRange::square(0.08, 0.5);
    for placement in placements(&source, &range, &range, 20, Sampling::Random { seed: 9 }, &Table::default()).unwrap() {
        let demo = synthesize(&source, &placement, Planner::Stepped { vertical_step: 0.015 });
        let (ok, verdicts) = task::check_all(&tests, &demo.world_T_object, &demo.world_T_target.unwrap()).unwrap();
        assert!(ok, "{verdicts:?}");
    }
    let moved = DAffine3::from_translation(DVec3::new(0.1, 0.0, 0.0)) * target;
    assert!(!task::check_all(&tests, &source.world_T_object, &moved).unwrap().0);
}

#[test]
fn a_task_stated_in_other_frames_checks_the_same_and_travels_in_the_zarr() {
    use crate::geom::pose_rows;
    let source = source(true);
    let target = source.world_T_target.unwrap();
    let tests = example_end_tests(&source);
    // The tests' frames turned and offset from the meshes' whose poses an episode gives.
    let mesh_T_object = DAffine3::from_rotation_translation(DQuat::from_rotation_x(0.7), DVec3::new(0.01, -0.02, 0.03));
    let mesh_T_target = DAffine3::from_rotation_translation(DQuat::from_rotation_z(-1.1), DVec3::new(0.05, 0.0, -0.01));
    let task = task::Task {
        name: "pour".into(),
        success: tests.clone(),
        mesh_t_object: pose_rows(&mesh_T_object),
        mesh_t_target: pose_rows(&mesh_T_target),
    };
    let mesh_poses: Vec<DAffine3> = source.world_T_object.iter().map(|p| *p * mesh_T_object.inverse()).collect();
    let target_mesh = target * mesh_T_target.inverse();
    let (ok, verdicts) = task.check(&mesh_poses, &target_mesh).unwrap();
    assert!(ok, "{verdicts:?}");
    // The same tests taken in the meshes' frames judge another state.
    let plain = task::Task { mesh_t_object: pose_rows(&DAffine3::IDENTITY), ..task.clone() };
    assert!(!plain.check(&mesh_poses, &target_mesh).unwrap().0);
    let tilted = task::Task {
        mesh_t_object: [[1.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        ..task.clone()
    };
    assert!(tilted.validate().unwrap_err().to_string().contains("rigid"));

    // Generated with the task (in the source's frames): every demo does it, and the zarr keeps it.
    let dir = std::env::temp_dir().join(format!("vm-demogen-task-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let output = dir.join("demos.zarr");
    let range = PlacementRange::square(0.05, 0.3);
    let chosen = placements(&source, &range, &range, 4, Sampling::Random { seed: 5 }, &Table::default()).unwrap();
    let options = GenerateOptions {
        task: Some(task::Task {
            name: "pour".into(),
            success: tests,
            mesh_t_object: pose_rows(&DAffine3::IDENTITY),
            mesh_t_target: pose_rows(&DAffine3::IDENTITY),
        }),
        ..Default::default()
    };
    let report = generate(&crate::Backend::Cpu, &source, &chosen, &options, &output, |_, _| {}).unwrap();
    assert_eq!(report.task_successes, Some(4));
    assert_eq!(zarr::read_task(&output).unwrap(), options.task);
    // As a task file.
    let file = dir.join("task.toml");
    std::fs::write(&file, toml::to_string(options.task.as_ref().unwrap()).unwrap()).unwrap();
    assert_eq!(task::Task::load(&file).unwrap(), *options.task.as_ref().unwrap());
    std::fs::write(&file, "name = \"empty\"\nsuccess = []\n").unwrap();
    assert!(task::Task::load(&file).unwrap_err().to_string().contains("success tests"));
    // Without a target there is nothing to check it against.
    let alone = super::example_source(FRAMES, [64, 0, 64], false).unwrap();
    let one = placements(&alone, &range, &range, 1, Sampling::Random { seed: 5 }, &Table::default()).unwrap();
    let e = generate(&crate::Backend::Cpu, &alone, &one, &options, &dir.join("alone.zarr"), |_, _| {}).unwrap_err();
    assert!(e.to_string().contains("no target"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The seven task scenes through synth → reconstruct → retarget → source: each task is done on
/// the source from the reconstructed video and not done with its target moved 10 cm.
#[test]
fn every_task_scene_is_done_on_its_reconstructed_source_and_not_with_the_target_moved() {
    let scenes = crate::synth::Scene::bundled_tasks().unwrap();
    let work = std::env::temp_dir().join(format!("vm-task-scenes-{}", std::process::id()));
    let rows = scenes::evaluate_all(&crate::Backend::Cpu, &scenes, "leap", &work, &Default::default(), |row| {
        eprintln!("{} {:.1} s: {:?}", row.scene, row.seconds, row.measured)
    })
    .unwrap();
    let table = scenes::table(&rows);
    eprintln!("{table}");
    assert_eq!(rows.len(), 7);
    for row in &rows {
        assert!(row.passes(), "{}\n{table}", row.scene);
    }
    // Sparse written clouds find the same segments (distances are measured on dense ones).
    let pour = &rows[0];
    let folder = work.join(&pour.scene);
    let trajectory = crate::recon::Trajectory::read(&folder.join("trajectory")).unwrap();
    let robot = crate::retarget::RobotTrajectory::read(&folder.join("robot")).unwrap();
    let hand = crate::retarget::hand_for_trajectory("leap", trajectory.hand_side).unwrap().hand;
    let fitted = trajectory.target.as_ref().unwrap();
    let target = source::TargetObject { mesh: fitted.mesh.clone(), world_T_target: fitted.world_T_target() };
    let sparse = source::SourceOptions { object_points: 96, target_points: 32, hand_points: 128, ..Default::default() };
    let (sparse_source, _) = source::from_video(&hand.model, &trajectory, &robot, Some(&target), &sparse).unwrap();
    assert_eq!(sparse_source.body_points().unwrap().len(), 256);
    let segments: Vec<String> =
        sparse_source.segments.iter().map(|s| format!("{:?} {}..{}", s.kind, s.frames.start, s.frames.end)).collect();
    assert_eq!(segments, pour.segments);
    std::fs::remove_dir_all(&work).ok();
}
