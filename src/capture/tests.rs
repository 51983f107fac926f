//! Capture fixtures in the real layouts: HaMeR and MediaPipe outputs, MoGe-style depth, SAM2
//! masks, an image-to-mesh OBJ; then the malformed cases.

use std::path::{Path, PathBuf};

use super::*;
use crate::io::{write_npy_f32, write_png};

const W: u32 = 8;
const H: u32 = 6;

fn manifest(source: &str, extra: &str) -> String {
    format!(
        "fps = 30.0\nframes = 3\nwidth = {W}\nheight = {H}\nintrinsics = {{ fx = 10.0, fy = 10.0, cx = 4.0, cy = 3.0 }}\n{extra}\n\
         [hand]\nsource = \"{source}\"\nside = \"right\"\n\n[object]\nmesh = \"object.obj\"\nsize_hint = 0.2\nmass = 0.3\n\n\
         [files]\ndepth = \"depth/{{frame}}.npy\"\nobject_mask = \"mask/{{frame}}.png\"\nhand = \"hand/{{frame}}.json\"\n"
    )
}

fn hamer_hand(is_right: bool) -> String {
    hamer_hand_with(is_right, 15)
}

fn hamer_hand_with(is_right: bool, rotations: usize) -> String {
    let rot = "[[1,0,0],[0,1,0],[0,0,1]]";
    let pose = vec![rot; rotations].join(",");
    let kp3: Vec<String> = (0..21).map(|i| format!("[{},0.01,0.5]", i as f64 * 0.005)).collect();
    let kp2: Vec<String> = (0..21).map(|i| format!("[{},-0.1]", -0.4 + i as f64 * 0.03)).collect();
    format!(
        r#"{{"is_right": {is_right}, "global_orient": {rot}, "hand_pose": [{pose}], "betas": [0,0,0,0,0,0,0,0,0,0],
        "pred_cam": [9.5, 0.01, -0.02], "box_center": [4.0, 3.0], "box_size": 5.0,
        "keypoints_3d": [{}], "keypoints_2d": [{}]}}"#,
        kp3.join(","),
        kp2.join(",")
    )
}

fn mediapipe_hand(label: &str) -> String {
    let lm: Vec<String> = (0..21).map(|i| format!("[{},0.5,0.0]", 0.3 + i as f64 * 0.01)).collect();
    format!(
        r#"{{"handedness": "{label}", "score": 0.97, "image_landmarks": [{0}], "world_landmarks": [{0}]}}"#,
        lm.join(",")
    )
}

fn fixture(name: &str, source: &str, hand: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vm-engine-capture-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for sub in ["depth", "mask", "hand"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    std::fs::write(dir.join("capture.toml"), manifest(source, "")).unwrap();
    std::fs::write(dir.join("object.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
        .unwrap();
    for frame in 0..3 {
        let mut depth = vec![0.6f32; (W * H) as usize];
        depth[0] = 0.0; // invalid pixel
        depth[1] = f32::NAN; // invalid pixel
        write_npy_f32(&frame_path(&dir, "depth/{frame}.npy", frame), &[H as usize, W as usize], &depth).unwrap();
        let mut mask = vec![0u8; (W * H) as usize];
        if frame != 1 {
            mask[20] = 255;
        }
        write_png(&frame_path(&dir, "mask/{frame}.png", frame), W, H, 1, &mask).unwrap();
        std::fs::write(frame_path(&dir, "hand/{frame}.json", frame), format!(r#"{{"hands": [{hand}]}}"#)).unwrap();
    }
    dir
}

#[test]
fn hamer_capture_checks_clean_and_flags_the_empty_mask() {
    let dir = fixture("hamer", "hamer", &hamer_hand(true));
    let report = check(&dir).unwrap();
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert_eq!(report.hand_frames, 3);
    assert_eq!(report.empty_mask_frames, vec![1]);
    assert_eq!(report.mesh_size, (4, 4));
    assert!((report.valid_depth - 46.0 / 48.0).abs() < 1e-9);
    assert!(report.summary().contains("3 frames at 30 fps"));
    let text = std::fs::read_to_string(frame_path(&dir, "hand/{frame}.json", 0)).unwrap();
    let file: HandFile<HamerHand> = serde_json::from_str(&text).unwrap();
    // Full-image keypoints: box centre + box size · k.
    let px = file.hands[0].keypoints_pixels();
    assert!((px[0][0] - (4.0 + 5.0 * -0.4)).abs() < 1e-12 && (px[0][1] - (3.0 - 0.5)).abs() < 1e-12);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn mediapipe_handedness_is_mirrored() {
    // MediaPipe labels the person's right hand "Left" in a mirrored image (its default).
    let dir = fixture("mediapipe", "mediapipe", &mediapipe_hand("Left"));
    let report = check(&dir).unwrap();
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert_eq!(report.hand_frames, 3, "a mirrored \"Left\" is the right hand");
    let dir2 = fixture("mediapipe-right", "mediapipe", &mediapipe_hand("Right"));
    assert_eq!(check(&dir2).unwrap().hand_frames, 0);
    for d in [dir, dir2] {
        let _ = std::fs::remove_dir_all(&d);
    }
}

fn problems_of(dir: &Path) -> Vec<String> {
    check(dir).unwrap().problems.iter().map(ToString::to_string).collect()
}

#[test]
fn malformed_captures_are_reported_by_file_and_frame() {
    let dir = fixture("bad", "hamer", &hamer_hand(true));
    // Wrong depth shape in frame 0, a missing depth frame 2, a mask of the wrong size in frame 1.
    write_npy_f32(&frame_path(&dir, "depth/{frame}.npy", 0), &[H as usize, 3], &vec![0.5; 3 * H as usize]).unwrap();
    std::fs::remove_file(frame_path(&dir, "depth/{frame}.npy", 2)).unwrap();
    write_png(&frame_path(&dir, "mask/{frame}.png", 1), 4, 4, 1, &[0; 16]).unwrap();
    // A HaMeR file with 14 rotations in frame 2, and an empty mesh.
    let bad_hand = hamer_hand_with(true, 14);
    std::fs::write(frame_path(&dir, "hand/{frame}.json", 2), format!(r#"{{"hands": [{bad_hand}]}}"#)).unwrap();
    std::fs::write(dir.join("object.obj"), "v 0 0 0\n").unwrap();
    let problems = problems_of(&dir);
    let expect = |needle: &str| {
        assert!(problems.iter().any(|p| p.contains(needle)), "no problem containing {needle:?} in {problems:#?}")
    };
    expect("00000.npy (frame 0): depth shape [6, 3], expected [6, 8]");
    expect("00002.npy (frame 2): ");
    expect("00001.png (frame 1): image is 4 x 4, expected 8 x 6");
    expect("00002.json (frame 2): hand 0: hand_pose has 14 rotations, expected 15");
    expect("object.obj: ");
    // Manifest errors are errors, naming the file and field.
    std::fs::write(dir.join("capture.toml"), manifest("hamer", "").replace("fx = 10.0", "fx = nan")).unwrap();
    let err = check(&dir).unwrap_err().to_string();
    assert!(err.contains("capture.toml") && err.contains("intrinsics"), "{err}");
    std::fs::write(dir.join("capture.toml"), manifest("openpose", "")).unwrap();
    let err = check(&dir).unwrap_err().to_string();
    assert!(err.contains("capture.toml") && err.contains("openpose"), "{err}");
    std::fs::write(dir.join("capture.toml"), manifest("hamer", "gravity_cam = [0.0, 2.0, 0.0]")).unwrap();
    assert!(check(&dir).unwrap_err().to_string().contains("gravity_cam"));
    let _ = std::fs::remove_dir_all(&dir);
    let err = check(Path::new("/nonexistent/capture")).unwrap_err().to_string();
    assert!(err.starts_with("/nonexistent/capture/capture.toml"), "{err}");
}

#[test]
fn render_shows_depth_mask_and_keypoints() {
    let dir = fixture("render", "hamer", &hamer_hand(true));
    let image = render::render_frame(&dir, 0, render::Base::Depth).unwrap();
    assert_eq!((image.width, image.height, image.channels), (W, H, 3));
    let at = |x: u32, y: u32| &image.data[3 * (y * W + x) as usize..3 * (y * W + x) as usize + 3];
    // Pixel 0 has invalid depth and no overlay: black.
    assert_eq!(at(0, 0), &[0, 0, 0]);
    // Mask pixel 20 = (4, 2) is tinted green (unless a keypoint dot covers it).
    let masked = at(4, 2);
    assert!(masked[1] >= 127 || masked == [255, 0, 0] || masked == [255, 255, 255], "{masked:?}");
    // Keypoint 0 lands at box_center + box_size * (-0.4, -0.1) = (2, 2.5): a red dot.
    assert_eq!(at(2, 2), &[255, 0, 0]);
    let err = render::render_frame(&dir, 7, render::Base::Depth).unwrap_err();
    assert!(err.to_string().contains("the capture has 3 frames"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
