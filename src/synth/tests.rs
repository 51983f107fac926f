use super::*;
use crate::capture::{HamerHand, MediapipeHand, frame_path, read_manifest};
use crate::geom::pose_from_rows;
use crate::io::{read_npy_f32, read_png};

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("vm-engine-synth-{}-{name}", std::process::id()))
}

fn pose(value: &serde_json::Value) -> DAffine3 {
    let rows: [[f64; 4]; 4] = serde_json::from_value(value.clone()).unwrap();
    pose_from_rows(&rows)
}

/// A small, short version of a bundled scene (for tests that synthesize it several times).
fn small(name: &str) -> Scene {
    Scene::find(name).unwrap().shortened(120)
}

fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                out.push((path.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&path).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_gives_byte_identical_bundles_and_another_seed_does_not() {
    let scene = small("mug_move_wild");
    let (a, b, c) = (temp("det-a"), temp("det-b"), temp("det-c"));
    synthesize(&Backend::Cpu, &scene, &a, None).unwrap();
    synthesize(&Backend::Cpu, &scene, &b, None).unwrap();
    synthesize(&Backend::Cpu, &scene, &c, Some(scene.seed + 1)).unwrap();
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert!(fa.len() > 5 * scene.frames(), "{} files", fa.len());
    assert_eq!(fa.len(), fb.len());
    for ((pa, da), (pb, db)) in fa.iter().zip(&fb) {
        assert_eq!(pa, pb);
        assert!(da == db, "{} differs between runs with the same seed", pa.display());
    }
    let depth = |f: &[(PathBuf, Vec<u8>)]| f.iter().find(|(p, _)| p.ends_with("depth/00003.npy")).unwrap().1.clone();
    assert_ne!(depth(&fa), depth(&fc), "another seed, other noise");
    // A complete bundle knows what it was made from: kept for the same inputs only.
    let kept = up_to_date(&Backend::Cpu, &scene, &a, None).expect("a is complete and made from these inputs");
    assert_eq!(kept.frames, scene.frames());
    assert!(up_to_date(&Backend::Cpu, &scene, &a, Some(scene.seed + 1)).is_none(), "another seed");
    let mut moved = scene.clone();
    moved.hand.hold_frames += 1;
    assert!(up_to_date(&Backend::Cpu, &moved, &a, None).is_none(), "another scene");
    std::fs::remove_file(b.join("capture.toml")).unwrap();
    assert!(up_to_date(&Backend::Cpu, &scene, &b, None).is_none(), "incomplete");
    // Synthesizing again over a bundle replaces it; nothing is left half-written beside it.
    synthesize(&Backend::Cpu, &scene, &a, Some(7)).unwrap();
    assert!(!a.with_file_name(format!("{}.partial", a.file_name().unwrap().to_string_lossy())).exists());
    for d in [a, b, c] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn bad_scenes_and_outputs_give_clear_errors() {
    let dir = temp("bad");
    std::fs::create_dir_all(&dir).unwrap();
    let text = include_str!("../../datasets/scenes/bottle_lift.toml");
    let file = dir.join("scale.toml");
    std::fs::write(&file, text.replace("yaw_deg = 15.0", "yaw_deg = 15.0\nexport_scale = 3.0")).unwrap();
    let err = Scene::load(&file).unwrap_err().to_string();
    assert!(err.contains("scale.toml") && err.contains("object.export_scale 3"), "{err}");
    std::fs::write(&file, text.replace("water_bottle", "teapot")).unwrap();
    let scene = Scene::load(&file).unwrap();
    let err = synthesize(&Backend::Cpu, &scene, &dir.join("out"), None).unwrap_err().to_string();
    assert!(err.contains("teapot"), "{err}");
    assert!(!dir.join("out").exists() && !dir.join("out.partial").exists(), "no half-written bundle");
    std::fs::write(&file, text.replace("focal = 430.0", "focal = \"wide\"")).unwrap();
    assert!(Scene::load(&file).unwrap_err().to_string().contains("focal"));
    // A folder that is not a capture bundle is never replaced.
    let precious = dir.join("precious");
    std::fs::create_dir_all(&precious).unwrap();
    std::fs::write(precious.join("notes.txt"), "mine").unwrap();
    let err = synthesize(&Backend::Cpu, &small("bottle_lift"), &precious, None).unwrap_err().to_string();
    assert!(err.contains("not one of ours (no capture.toml)"), "{err}");
    assert!(precious.join("notes.txt").exists());
    let err = Scene::find("no_such_scene").unwrap_err().to_string();
    assert!(err.contains("bottle_lift"), "lists the bundled scenes: {err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Reads back one synthesized bundle and checks it against its truth.
fn check_against_truth(dir: &Path) {
    let report = capture::check(dir).unwrap();
    assert!(report.problems.is_empty(), "{}: {:?}", dir.display(), report.problems);
    let manifest = read_manifest(dir).unwrap();
    let frames = manifest.frames;
    assert!(report.hand_frames * 10 >= frames * 7, "hand in {} of {frames} frames", report.hand_frames);
    assert!(report.valid_depth > 0.9 && report.valid_depth < 0.999, "valid depth {}", report.valid_depth);
    assert!(report.empty_mask_frames.len() * 10 <= frames);
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("truth/truth.json")).unwrap()).unwrap();
    let (t1, t2) = (truth["t1"].as_u64().unwrap() as usize, truth["t2"].as_u64().unwrap() as usize);
    assert!(0 < t1 && t1 < t2 && t2 < frames);
    assert!(truth["fingers_in_contact"].as_array().unwrap().len() >= 2, "{}", truth["fingers_in_contact"]);
    let per_frame = truth["frames"].as_array().unwrap();
    assert_eq!(per_frame.len(), frames);
    let clearance: Vec<f64> = per_frame.iter().map(|f| f["clearance"].as_f64().unwrap()).collect();
    assert!(clearance.iter().all(|&c| c > -5e-4), "hand penetrates the object: {clearance:?}");
    assert!(clearance[t2] < 2e-3, "hand touches at t2: {}", clearance[t2]);
    assert!(clearance[0] > 0.02, "hand starts away from the object: {}", clearance[0]);
    let in_the_wild = truth["in_the_wild"].as_bool().unwrap();
    assert_eq!(manifest.world_t_cam.is_none(), in_the_wild);
    let world_T_cam = pose(&truth["world_T_cam"]);
    let k = manifest.intrinsics.unwrap();
    let gravity = DVec3::from_array(serde_json::from_value(truth["gravity_cam"].clone()).unwrap());
    assert!((world_T_cam.transform_vector3(gravity) - DVec3::NEG_Z).length() < 1e-9);

    // The exported mesh, scaled by mesh_scale and placed by world_T_mesh, is the object.
    let mesh = TriMesh::load(&dir.join("object.obj")).unwrap();
    let object = objects::bundled_object(truth["object"].as_str().unwrap()).unwrap();
    let mesh_scale = truth["mesh_scale"].as_f64().unwrap();
    let export_scale = 1.0 / mesh_scale;
    assert!((0.5..=2.0).contains(&export_scale) && (export_scale - 1.0).abs() > 0.1, "{export_scale}");
    let world_T_mesh = pose(&per_frame[t2]["world_T_mesh"]);
    let placed = mesh.transformed(Vec3::splat(mesh_scale as f32), &world_T_mesh);
    let (lo, hi) = placed.bounds();
    let (olo, ohi) = object.mesh.bounds();
    assert!(((hi - lo).length() - (ohi - olo).length()).abs() < 2e-3, "{:?} vs {:?}", hi - lo, ohi - olo);
    assert!(lo.z.abs() < 1e-3, "the object rests on the table at t2: {lo}");

    let joints = read_npy_f32(&dir.join("truth/hand_joints.npy")).unwrap();
    assert_eq!(joints.0, vec![frames, 21, 3]);
    let cam_T_world = world_T_cam.inverse();
    let depth_scale = truth["depth_scale"].as_f64().unwrap();
    let ratio = truth["hand_size_ratio"].as_f64().unwrap();
    let mut pixel_errors = Vec::new();
    let mut depth_ratios = Vec::new();
    let mut hamer_depth = Vec::new();
    for frame in (0..frames).step_by(3) {
        let joint = |j: usize| {
            let o = (frame * 21 + j) * 3;
            cam_T_world.transform_point3(DVec3::new(joints.1[o].into(), joints.1[o + 1].into(), joints.1[o + 2].into()))
        };
        let truth_px: Vec<[f64; 2]> = (0..21).map(|j| sensors::project(&k, joint(j))).collect();
        let text = std::fs::read_to_string(frame_path(dir, &manifest.files.hand, frame)).unwrap();
        let observed: Option<Vec<[f64; 2]>> = match manifest.hand.source {
            HandSource::Hamer => {
                let file: capture::HandFile<HamerHand> = serde_json::from_str(&text).unwrap();
                file.hands.first().map(|h| {
                    // Weak perspective → depth with the true focal: the hand's size error shows as
                    // a depth error of the same ratio.
                    let tz = 2.0 * k.fx / (h.box_size * h.pred_cam[0]);
                    let origin_z = joint(0).z; // within 2 cm of the model origin
                    hamer_depth.push(tz / origin_z / ratio);
                    h.keypoints_pixels()
                })
            }
            HandSource::Mediapipe => {
                let file: capture::HandFile<MediapipeHand> = serde_json::from_str(&text).unwrap();
                file.hands.first().map(|h| {
                    assert_eq!(h.side(manifest.hand.mediapipe_mirrored), Some(manifest.hand.side));
                    h.image_landmarks.iter().map(|l| [l[0] * k.cx * 2.0, l[1] * k.cy * 2.0]).collect()
                })
            }
        };
        if let Some(observed) = observed {
            pixel_errors.extend(
                observed.iter().zip(&truth_px).map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()),
            );
        }
        // Observed depth on the object mask against the true object depth there.
        let (_, depth) = read_npy_f32(&frame_path(dir, &manifest.files.depth, frame)).unwrap();
        let mask = read_png(&frame_path(dir, &manifest.files.object_mask, frame)).unwrap();
        let cam_T_mesh = pose(&per_frame[frame]["cam_T_mesh"]);
        let centre = cam_T_mesh.translation.z;
        let mut on_mask: Vec<f64> = depth
            .iter()
            .zip(&mask.data)
            .filter(|(d, m)| **m > 0 && d.is_finite() && **d > 0.0)
            .map(|(d, _)| f64::from(*d))
            .collect();
        if on_mask.len() > 50 {
            on_mask.sort_by(f64::total_cmp);
            depth_ratios.push(on_mask[on_mask.len() / 2] / centre / depth_scale);
        }
    }
    let mean_px = pixel_errors.iter().sum::<f64>() / pixel_errors.len() as f64;
    assert!(mean_px > 0.5 && mean_px < 4.0, "keypoint pixel error {mean_px}");
    // The visible surface is nearer than the mesh-frame origin by up to the object's radius.
    assert!(depth_ratios.iter().all(|r| (0.75..1.05).contains(r)), "{depth_ratios:?}");
    for r in hamer_depth {
        assert!((0.85..1.15).contains(&r), "HaMeR depth / (true depth × size ratio) = {r}");
    }
}

#[test]
fn every_bundled_scene_synthesizes_passes_check_and_matches_its_truth() {
    let scenes = Scene::bundled().unwrap();
    assert!(scenes.len() >= 12);
    let wild = scenes.iter().filter(|s| s.camera.kind == scene::CameraKind::InTheWild).count();
    let manipulation = scenes.iter().filter(|s| s.manipulation.is_some()).count();
    assert!(wild >= 4 && scenes.len() - wild >= 4, "in-scene and in-the-wild");
    assert!(manipulation >= 6 && scenes.len() - manipulation >= 3, "grasp-only and manipulation");
    for scene in &scenes {
        let dir = temp(&scene.name);
        let summary = synthesize(&Backend::Cpu, scene, &dir, None).unwrap();
        assert_eq!(summary.frames, scene.frames());
        check_against_truth(&dir);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn grasp_scenes_cover_the_categories_and_each_grasp_touches_with_the_thumb_and_a_finger() {
    let scenes = Scene::bundled_grasps().unwrap();
    assert!(scenes.len() >= 20, "{} grasp scenes", scenes.len());
    let categories: std::collections::BTreeSet<String> =
        scenes.iter().map(|s| objects::bundled_object(&s.object.name).unwrap().category).collect();
    assert!(categories.len() >= 20, "{categories:?}");
    assert!(scenes.iter().all(|s| s.manipulation.is_none()), "grasp-only");
    let count = |f: &dyn Fn(&Scene) -> bool| scenes.iter().filter(|s| f(s)).count();
    assert!(count(&|s| s.camera.kind == scene::CameraKind::InTheWild) >= 6);
    assert!(count(&|s| s.camera.kind == scene::CameraKind::InScene) >= 6);
    assert!(count(&|s| s.hand.source == HandSource::Mediapipe) >= 6);
    assert!(count(&|s| s.hand.source == HandSource::Hamer) >= 6);
    assert!(count(&|s| s.hand.side == crate::capture::Side::Left) >= 3);
    assert!(count(&|s| s.hand.grasp == scene::GraspKind::Top) >= 6);
    assert!(count(&|s| s.hand.grasp == scene::GraspKind::Side) >= 6);
    // Names are unique across both bundled lists, and each is found by name.
    let mut names: Vec<String> = Scene::bundled().unwrap().into_iter().chain(scenes.clone()).map(|s| s.name).collect();
    let all = names.len();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), all);
    for scene in &scenes {
        assert_eq!(Scene::find(&scene.name).unwrap(), *scene);
        let mut short = scene.clone();
        (short.width, short.height, short.camera.focal) = (120, 90, scene.camera.focal / 4.0);
        (short.hand.approach_frames, short.hand.close_frames, short.hand.hold_frames) = (4, 3, 1);
        let dir = temp(&scene.name);
        let summary = synthesize(&Backend::Cpu, &short, &dir, None).unwrap();
        let touching = &summary.fingers_in_contact;
        assert!(touching.iter().any(|f| f == "thumb") && touching.len() >= 2, "{}: {touching:?}", scene.name);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn task_scenes_do_their_task_in_the_script_and_not_with_the_target_moved_10_cm() {
    let scenes = Scene::bundled_tasks().unwrap();
    let names: Vec<&str> = scenes.iter().map(|s| s.task.as_ref().unwrap().name.as_str()).collect();
    for task in ["pour_tea", "close_drawer", "pick_place_can", "hang_hat", "move_jenga_box", "screw_bulb"] {
        assert!(names.contains(&task), "{task} missing from {names:?}");
    }
    let pours: Vec<&Scene> = scenes.iter().filter(|s| s.task.as_ref().unwrap().name == "pour_tea").collect();
    assert!(pours.iter().any(|s| s.camera.kind == scene::CameraKind::InScene));
    assert!(pours.iter().any(|s| s.camera.kind == scene::CameraKind::InTheWild));
    for scene in &scenes {
        let scripted = Scripted::new(scene, scene.seed).unwrap();
        let (done, verdicts) = scripted.task_verdict(scene, DVec3::ZERO).unwrap();
        assert!(done, "{}: {verdicts:?}", scene.name);
        for shift in [DVec3::X, DVec3::Y, -DVec3::X, -DVec3::Y] {
            let (done, verdicts) = scripted.task_verdict(scene, 0.1 * shift).unwrap();
            assert!(!done, "{} with the target moved 10 cm along {shift}: {verdicts:?}", scene.name);
        }
        // A grasp that lifts the object holds it: the thumb and another finger touch (a push
        // needs only the palm).
        let rest_z = scripted.motion.world_T_object[0].translation.z;
        if scripted.motion.world_T_object.iter().all(|p| p.translation.z < rest_z + 0.01) {
            continue;
        }
        let touching = scripted.motion.finger_contact.iter().filter(|c| **c).count();
        assert!(
            scripted.motion.finger_contact[0] && touching >= 2,
            "{}: {:?}",
            scene.name,
            scripted.motion.finger_contact
        );
    }
}
