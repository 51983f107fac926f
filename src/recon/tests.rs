use std::path::PathBuf;
use std::sync::OnceLock;

use super::*;
use crate::synth::{Scene, synthesize};

/// Bundled scenes synthesized once per test run (in-scene and in-the-wild).
fn capture(name: &str) -> PathBuf {
    static MADE: OnceLock<std::sync::Mutex<Vec<String>>> = OnceLock::new();
    let dir = std::env::temp_dir().join(format!("vm-engine-recon-{}-{name}", std::process::id()));
    let made = MADE.get_or_init(Default::default);
    let mut made = made.lock().unwrap();
    if !made.iter().any(|m| m == name) {
        synthesize(&Backend::Cpu, &Scene::find(name).unwrap(), &dir, None).unwrap();
        made.push(name.to_string());
    }
    dir
}

/// A copy of a synthesized capture to damage.
fn copy_of(name: &str, tag: &str) -> PathBuf {
    let source = capture(name);
    let dir = std::env::temp_dir().join(format!("vm-engine-recon-{}-{name}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut stack = vec![PathBuf::new()];
    while let Some(rel) = stack.pop() {
        std::fs::create_dir_all(dir.join(&rel)).unwrap();
        for entry in std::fs::read_dir(source.join(&rel)).unwrap() {
            let entry = entry.unwrap();
            let path = rel.join(entry.file_name());
            if entry.file_type().unwrap().is_dir() {
                stack.push(path);
            } else {
                std::fs::copy(source.join(&path), dir.join(&path)).unwrap();
            }
        }
    }
    dir
}

#[test]
fn in_scene_and_in_the_wild_captures_reconstruct_within_the_targets() {
    for name in ["bottle_lift", "jar_pour_wild"] {
        let errors = eval::eval_capture(&Backend::Cpu, &capture(name), &ReconOptions::default()).unwrap();
        // In-the-wild depth keeps its few-per-cent scale error (nothing in view calibrates it).
        let wild = errors.in_the_wild;
        assert!(errors.scale_error < if wild { 0.05 } else { 0.03 }, "{errors:?}");
        assert!(errors.translation_error < if wild { 0.03 } else { 0.01 }, "{errors:?}");
        assert!(errors.rotation_error_deg < 5.0, "{errors:?}");
        assert!(
            errors.hand_depth_after < 0.015 && errors.hand_depth_after * 3.0 < errors.hand_depth_before,
            "{errors:?}"
        );
        assert!(errors.t1_error.abs() <= 3 && errors.t2_error.abs() <= 3, "{errors:?}");
        assert_eq!(errors.gravity_error_deg.is_some(), wild);
        assert!(errors.gravity_error_deg.is_none_or(|g| g < 2.0), "{errors:?}");
    }
}

#[test]
fn without_gravity_alignment_a_wild_video_is_reconstructed_in_the_levelled_camera_frame() {
    let off = ReconOptions { gravity_align: false, ..Default::default() };
    let errors = eval::eval_capture(&Backend::Cpu, &capture("jar_pour_wild"), &off).unwrap();
    // The scene's camera looks down at the table: its tilt becomes the world's.
    assert!(errors.gravity_error_deg.is_some_and(|g| g > 10.0), "{errors:?}");
    let trajectory = reconstruct(&Backend::Cpu, &capture("jar_pour_wild"), &off).unwrap();
    assert!(trajectory.world_source.contains("gravity alignment off"), "{}", trajectory.world_source);
    let up_in_camera = trajectory.world_T_cam.inverse().transform_vector3(DVec3::Z);
    assert!((up_in_camera - DVec3::NEG_Y).length() < 1e-9, "{up_in_camera}");
    // A calibrated camera keeps the manifest's world: there is nothing to align.
    let in_scene = reconstruct(&Backend::Cpu, &capture("bottle_lift"), &off).unwrap();
    assert_eq!(in_scene.world_source, "manifest world_T_cam");
}

#[test]
fn trajectory_files_have_their_documented_shapes_and_replace_only_trajectories() {
    let trajectory = reconstruct(&Backend::Cpu, &capture("bottle_lift"), &ReconOptions::default()).unwrap();
    let out = std::env::temp_dir().join(format!("vm-engine-traj-{}", std::process::id()));
    trajectory.write(&out).unwrap();
    trajectory.write(&out).unwrap();
    let (shape, joints) = crate::io::read_npy_f32(&out.join("hand_joints.npy")).unwrap();
    assert_eq!(shape, vec![trajectory.frames, 21, 3]);
    assert!(joints.iter().filter(|v| v.is_finite()).count() > joints.len() / 2);
    let (shape, poses) = crate::io::read_npy_f32(&out.join("object_poses.npy")).unwrap();
    assert_eq!(shape, vec![trajectory.frames, 4, 4]);
    assert_eq!(&poses[12..16], &[0.0, 0.0, 0.0, 1.0]);
    let (shape, _) = crate::io::read_npy_f32(&out.join("hand_q.npy")).unwrap();
    assert_eq!(shape, vec![trajectory.frames, 26]);
    let (shape, surface) = crate::io::read_npy_f32(&out.join("hand_surface.npy")).unwrap();
    assert_eq!(shape, vec![trajectory.frames, 800, 6]);
    // The fitted hand model follows the reconstructed joints closely.
    let fit: Vec<f64> = trajectory.per_frame.iter().filter_map(|r| r.hand_fit_error).collect();
    assert!(fit.len() > trajectory.frames / 2 && fit.iter().all(|e| *e < 0.01), "{fit:?}");
    // At t2 the fitted surface touches the reconstructed object: within 1.5 cm of its mesh.
    let t2 = trajectory.t2;
    let object = TriMesh::load(&out.join("object.obj")).unwrap();
    let world_T_mesh = trajectory.world_T_object[t2];
    let object_points: Vec<DVec3> =
        object.vertices.iter().map(|v| world_T_mesh.transform_point3(v.as_dvec3())).collect();
    let nearest = (0..800)
        .map(|i| {
            DVec3::new(
                surface[(t2 * 800 + i) * 6].into(),
                surface[(t2 * 800 + i) * 6 + 1].into(),
                surface[(t2 * 800 + i) * 6 + 2].into(),
            )
        })
        .map(|p| object_points.iter().map(|q| q.distance(p)).fold(f64::INFINITY, f64::min))
        .fold(f64::INFINITY, f64::min);
    assert!(nearest < 0.015, "hand surface {nearest} m from the object at t2");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("trajectory.json")).unwrap()).unwrap();
    assert_eq!(summary["t1"].as_u64().unwrap() as usize, trajectory.t1);
    assert_eq!(summary["per_frame"].as_array().unwrap().len(), trajectory.frames);
    assert!(summary["world_source"].as_str().unwrap().contains("manifest"));
    // The mesh is written in metres: its size matches the bundled bottle's.
    let mesh = TriMesh::load(&out.join("object.obj")).unwrap();
    let diameter =
        mesh.vertices.iter().flat_map(|a| mesh.vertices.iter().map(move |b| a.distance(*b))).fold(0.0, f32::max);
    // Bottle: 7.2 cm across, 22.5 cm tall.
    assert!((diameter - 0.2362).abs() < 0.01, "{diameter}");
    let precious = out.with_file_name(format!("vm-engine-precious-{}", std::process::id()));
    std::fs::create_dir_all(&precious).unwrap();
    std::fs::write(precious.join("a.txt"), "mine").unwrap();
    assert!(trajectory.write(&precious).unwrap_err().to_string().contains("no trajectory.json"));
    assert!(precious.join("a.txt").exists());
    // Read back: the same trajectory at the files' f32 precision, and writing it again gives the
    // same arrays.
    let read = Trajectory::read(&out).unwrap();
    assert_eq!(
        (read.frames, read.t1, read.t2, read.hand_side),
        (trajectory.frames, trajectory.t1, trajectory.t2, trajectory.hand_side)
    );
    assert_eq!(read.per_frame.len(), trajectory.frames);
    assert_eq!(read.per_frame[t2].flags, trajectory.per_frame[t2].flags);
    assert_eq!(read.world_T_cam, trajectory.world_T_cam);
    let close = |a: &DVec3, b: &DVec3| a.distance(*b) < 1e-6;
    for (r, t) in read.hand_world.iter().zip(&trajectory.hand_world) {
        assert_eq!(r.is_some(), t.is_some());
        if let (Some(r), Some(t)) = (r, t) {
            assert!(r.iter().zip(t).all(|(a, b)| close(a, b)));
        }
    }
    assert!(
        read.world_T_object.iter().zip(&trajectory.world_T_object).all(|(a, b)| close(&a.translation, &b.translation))
    );
    assert_eq!(read.object_mesh.triangles, trajectory.object_mesh.triangles);
    let again = out.with_file_name(format!("vm-engine-traj-again-{}", std::process::id()));
    read.write(&again).unwrap();
    for file in
        ["trajectory.json", "hand_joints.npy", "hand_joints_cam.npy", "object_poses.npy", "hand_q.npy", "object.obj"]
    {
        assert_eq!(std::fs::read(out.join(file)).unwrap(), std::fs::read(again.join(file)).unwrap(), "{file}");
    }
    // Broken folders are clear errors naming the file.
    let summary_text = std::fs::read_to_string(again.join("trajectory.json")).unwrap();
    let bad_segment =
        summary_text.replacen(&format!("\"t1\": {}", trajectory.t1), &format!("\"t1\": {}", trajectory.frames + 5), 1);
    std::fs::write(again.join("trajectory.json"), bad_segment).unwrap();
    let err = Trajectory::read(&again).unwrap_err().to_string();
    assert!(err.contains("trajectory.json") && err.contains("no grasp segment"), "{err}");
    std::fs::write(
        again.join("trajectory.json"),
        summary_text.replacen("vm-engine trajectory 1", "vm-engine trajectory 9", 1),
    )
    .unwrap();
    assert!(Trajectory::read(&again).unwrap_err().to_string().contains("this engine reads"));
    std::fs::write(again.join("trajectory.json"), &summary_text).unwrap();
    crate::io::write_npy_f32(&again.join("object_poses.npy"), &[2, 4, 4], &[0.0; 32]).unwrap();
    let err = Trajectory::read(&again).unwrap_err().to_string();
    assert!(err.contains("object_poses.npy") && err.contains("shape"), "{err}");
    std::fs::copy(out.join("object_poses.npy"), again.join("object_poses.npy")).unwrap();
    std::fs::remove_file(again.join("hand_q.npy")).unwrap();
    assert!(Trajectory::read(&again).unwrap_err().to_string().contains("hand_q.npy"));
    let _ = std::fs::remove_dir_all(&again);
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(&precious);
}

#[test]
fn empty_masks_and_missing_depth_are_flagged_and_bridged() {
    let dir = copy_of("bottle_lift", "damaged");
    let manifest = read_manifest(&dir).unwrap();
    let blank = vec![0u8; (manifest.width * manifest.height) as usize];
    for frame in [30, 31, 32] {
        crate::io::write_png(
            &crate::capture::frame_path(&dir, &manifest.files.object_mask, frame),
            manifest.width,
            manifest.height,
            1,
            &blank,
        )
        .unwrap();
    }
    std::fs::remove_file(crate::capture::frame_path(&dir, &manifest.files.depth, 45)).unwrap();
    let trajectory = reconstruct(&Backend::Cpu, &dir, &ReconOptions::default()).unwrap();
    for frame in [30, 31, 32] {
        let r = &trajectory.per_frame[frame];
        assert!(r.flags.iter().any(|f| f == "object mask empty"), "{:?}", r.flags);
        assert_ne!(r.object_source, "icp");
    }
    assert!(trajectory.per_frame[45].flags.iter().any(|f| f == "depth missing"));
    // The bridged frames stay near the truth.
    let errors = eval::eval_capture(&Backend::Cpu, &dir, &ReconOptions::default()).unwrap();
    assert!(errors.translation_error < 0.01, "{errors:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_hand_that_never_reaches_the_object_and_malformed_files_give_clear_errors() {
    let dir = copy_of("bottle_lift", "far");
    let text = std::fs::read_to_string(dir.join("capture.toml")).unwrap();
    std::fs::write(dir.join("capture.toml"), text.replace("frames = 65", "frames = 14")).unwrap();
    let err = reconstruct(&Backend::Cpu, &dir, &ReconOptions::default()).unwrap_err().to_string();
    assert!(err.contains("never comes within 8 mm of the object"), "{err}");
    std::fs::write(dir.join("capture.toml"), text.clone()).unwrap();
    crate::io::write_png(&dir.join("mask/00003.png"), 10, 10, 1, &[0; 100]).unwrap();
    let err = reconstruct(&Backend::Cpu, &dir, &ReconOptions::default()).unwrap_err().to_string();
    assert!(err.contains("00003.png") && err.contains("expected 480 x 360"), "{err}");
    std::fs::write(
        dir.join("capture.toml"),
        text.replace("[intrinsics]", "[ignored]")
            .lines()
            .filter(|l| !l.starts_with("fx") && !l.starts_with("fy") && !l.starts_with("cx") && !l.starts_with("cy"))
            .collect::<Vec<_>>()
            .join("\n"),
    )
    .unwrap();
    let err = reconstruct(&Backend::Cpu, &dir, &ReconOptions::default()).unwrap_err().to_string();
    assert!(err.contains("capture.toml"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn rigid_fit_recovers_a_motion() {
    let motion = DAffine3::from_rotation_translation(
        DQuat::from_euler(glam::EulerRot::XYZ, 0.3, -1.2, 2.5),
        DVec3::new(0.1, 0.2, -0.3),
    );
    let a: Vec<DVec3> =
        (0..6).map(|i| DVec3::new(i as f64 * 0.01, (i * i) as f64 * 0.003, (i % 3) as f64 * 0.02)).collect();
    let b: Vec<DVec3> = a.iter().map(|p| motion.transform_point3(*p)).collect();
    assert!(crate::geom::rigid_fit(&a, &b).abs_diff_eq(motion, 1e-9));
}

/// An object that starts moving on the frame right after t1 leaves no frame between them: t2
/// is that frame, not a panic (a `marker_grasp` seed did this: onset at t1 + 1).
#[test]
fn grasp_end_with_an_onset_right_after_t1() {
    let model = object::ObjectModel::new(crate::geom::TriMesh::cuboid(glam::Vec3::splat(0.05))).unwrap();
    let t1 = 5;
    let poses: Vec<DAffine3> = (0..12)
        .map(|f| DAffine3::from_translation(DVec3::new(0.0, 0.0, if f > t1 { 0.01 * (f - t1) as f64 } else { 0.0 })))
        .collect();
    let hands = vec![None; poses.len()];
    let t2 = grasp_end(&model, 1.0, &poses, &hands, t1, &ReconOptions::default());
    assert_eq!(t2, t1 + 1);
}

#[test]
fn bodies_of_revolution_are_told_from_boxes_and_square_prisms() {
    let axis_of = |name: &str| {
        let mesh = crate::geom::objects::bundled_object(name).unwrap().mesh;
        // Turned and offset as an exported mesh is: the axis is found wherever it points.
        let turn = glam::DQuat::from_euler(glam::EulerRot::XYZ, 0.4, -1.1, 0.3);
        let mesh =
            mesh.transformed(Vec3::splat(2.0), &DAffine3::from_rotation_translation(turn, DVec3::new(0.1, 0.0, -0.2)));
        (object::ObjectModel::new(mesh).unwrap().revolution_axis, turn * DVec3::Z)
    };
    for name in ["water_bottle", "light_bulb", "soda_can", "hat", "bowl"] {
        let (axis, up) = axis_of(name);
        let axis = axis.unwrap_or_else(|| panic!("{name}: no revolution axis found"));
        assert!(axis.dot(up).abs() > 0.999, "{name}: axis {axis} vs {up}");
    }
    for name in ["cracker_box", "jenga_box", "drawer", "mug", "storage_box"] {
        assert_eq!(axis_of(name).0, None, "{name} is no body of revolution");
    }
}
