//! The `vm-engine` commands (robot, synth, capture check, render), as a user runs them.

use std::path::Path;
use std::process::Command;

fn vm_engine(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vm-engine"))
        .args(args)
        .env("XDG_RUNTIME_DIR", "/tmp")
        .env("VM_BACKEND", "cpu")
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("run vm-engine");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn bundled(file: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/hands").join(file).display().to_string()
}

#[test]
fn cli_robot_info_prints_tree_dof_and_mimics() {
    let (ok, stdout, stderr) =
        vm_engine(&["robot", "info", &bundled("inspire/inspire_right.urdf"), "--floating-wrist"]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("dof 18 (12 actuated, 6 mimic)"), "{stdout}");
    assert!(stdout.contains("mimic of \"R_TH_J3\" (source \"R_TH_J2\""), "{stdout}");
    assert!(stdout.contains("wrist_rz"), "{stdout}");
}

#[test]
fn cli_robot_points_writes_a_ply_atomically() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ply = dir.join("leap.ply");
    let (ok, stdout, stderr) = vm_engine(&[
        "robot",
        "points",
        &bundled("leap/leap_right.urdf"),
        "--q",
        "1=0.5, 2=0.7",
        "--count",
        "100",
        "-o",
        ply.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("wrote 100 points"), "{stdout}");
    let text = std::fs::read_to_string(&ply).unwrap();
    assert!(text.starts_with("ply\nformat ascii 1.0\n"));
    assert!(text.contains("element vertex 100\n"));
    let body = text.split("end_header\n").nth(1).unwrap();
    assert_eq!(body.lines().count(), 100);
    assert!(
        body.lines()
            .all(|l| l.split_whitespace().count() == 6 && l.split_whitespace().all(|v| v.parse::<f32>().is_ok()))
    );
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary file left behind");

    let (ok, _, stderr) = vm_engine(&[
        "robot",
        "points",
        &bundled("leap/leap_right.urdf"),
        "--q",
        "thumb=1",
        "-o",
        ply.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(stderr.contains("joint \"thumb\"") && stderr.contains("no such joint"), "{stderr}");
    let (ok, _, stderr) = vm_engine(&["robot", "info", "/nonexistent/hand.urdf"]);
    assert!(!ok);
    assert!(stderr.contains("/nonexistent/hand.urdf"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cli_synth_then_capture_check_and_render() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-synth-{}", std::process::id()));
    let cap = dir.join("can");
    let (ok, stdout, stderr) = vm_engine(&["synth", "can_grasp", "-o", cap.to_str().unwrap(), "--seed", "3"]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("can_grasp: 47 frames (t1 24, t2 34)"), "{stdout}");
    let (ok, stdout, stderr) = vm_engine(&["capture", "check", cap.to_str().unwrap()]);
    assert!(ok, "{stdout}{stderr}");
    assert!(stdout.contains("0 problems") && stdout.contains("hand Right (Mediapipe)"), "{stdout}");
    let png = dir.join("frame.png");
    let (ok, _, stderr) = vm_engine(&["render", cap.to_str().unwrap(), "--frame", "30", "-o", png.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    // The chain: reconstruct, then retarget onto LEAP.
    let traj = dir.join("traj");
    let (ok, stdout, stderr) = vm_engine(&["reconstruct", cap.to_str().unwrap(), "-o", traj.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("47 frames") && stdout.contains("world from manifest world_T_cam"), "{stdout}");
    let robot = dir.join("robot");
    let (ok, stdout, stderr) =
        vm_engine(&["retarget", traj.to_str().unwrap(), "--hand", "leap", "-o", robot.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("onto \"leap_right\""), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(robot.join("robot_trajectory.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"].as_array().unwrap().len(), 47);
    assert!(summary["joint_names"].as_array().unwrap().iter().any(|n| n == "wrist_rz"));
    // Pictures of the capture, the trajectory's grasp frame with the robot, and every 10th frame.
    let sheet = dir.join("sheet.png");
    let (ok, stdout, stderr) =
        vm_engine(&["view", "capture", cap.to_str().unwrap(), "--every", "10", "-o", sheet.to_str().unwrap()]);
    assert!(ok && stdout.contains("wrote 5 frames"), "{stdout}{stderr}");
    let frame = dir.join("grasp_frame.png");
    let args = ["view", "frame", traj.to_str().unwrap(), "--robot", robot.to_str().unwrap(), "--views", "2"];
    let (ok, _, stderr) = vm_engine(&[&args[..], &["--size", "120", "-o", frame.to_str().unwrap()]].concat());
    assert!(ok, "{stderr}");
    let picture = vm_engine::io::read_png(&frame).unwrap();
    assert_eq!((picture.width, picture.height), (2 * 120 + 3 * 4, 26 + 120 + 2 * 4));
    let joints = dir.join("joints.png");
    let (ok, _, stderr) = vm_engine(&[
        "view",
        "joints",
        robot.to_str().unwrap(),
        "--trajectory",
        traj.to_str().unwrap(),
        "-o",
        joints.to_str().unwrap(),
    ]);
    assert!(ok && vm_engine::io::read_png(&joints).unwrap().width == 820, "{stderr}");
    let (ok, _, stderr) = vm_engine(&[&args[..], &["--frame", "99", "-o", frame.to_str().unwrap()]].concat());
    assert!(!ok && stderr.contains("frame 99") && stderr.contains("47 frames"), "{stderr}");
    let (ok, _, stderr) = vm_engine(&[
        "view",
        "frame",
        traj.to_str().unwrap(),
        "--every",
        "10",
        "--size",
        "96",
        "-o",
        frame.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    // DemoGen on the reconstructed, retargeted video: 16 placements on a grid.
    let demos = dir.join("demos.zarr");
    let demogen = |extra: &[&str]| {
        let mut args = vec![
            "demogen",
            traj.to_str().unwrap(),
            "--robot",
            robot.to_str().unwrap(),
            "--hand",
            "leap",
            "-o",
            demos.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        vm_engine(&args)
    };
    let strip = dir.join("strip.png");
    let (ok, stdout, stderr) =
        demogen(&["--n", "16", "--grid", "--points", "300,0,200", "--strip", strip.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(std::fs::read(&strip).unwrap().starts_with(b"\x89PNG"), "a PNG contact sheet");
    assert!(stdout.contains("16 demos × 47 frames, 500 points"), "{stdout}");
    assert!(stderr.contains("segments Motion 0.."), "{stderr}");
    let read = vm_engine::demogen::zarr::read_dp3(&demos).unwrap();
    assert_eq!(read.episode_ends.len(), 16);
    assert_eq!((read.points, read.channels, read.action_width), (500, 3, 6 + 16));
    // With a target (a bundled bowl standing beside the can) and segments given by frame.
    let (ok, stdout, stderr) = demogen(&[
        "--target",
        "bowl",
        "--target-at",
        "0.25,0.1,30",
        "--segments",
        "20,30,40",
        "--n",
        "4",
        "--points",
        "100,50,100",
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("4 demos × 47 frames, 250 points"), "{stdout}");
    assert!(stderr.contains("Skill 40..47"), "{stderr}");
    let (ok, _, stderr) = demogen(&["--target", "bowl", "--target-at", "0.25", "--n", "4"]);
    assert!(!ok && stderr.contains("--target-at"), "{stderr}");
    // Any rigid placement from a file: the object raised 2 cm and tipped 10° about x.
    let file = dir.join("placements.json");
    let (c, s) = (10f64.to_radians().cos(), 10f64.to_radians().sin());
    let tipped = format!("[[1,0,0,0.05],[0,{c},{},0],[0,{s},{c},0.02],[0,0,0,1]]", -s);
    std::fs::write(
        &file,
        format!("[{{\"object\": {tipped}}}, {{\"object\": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}]"),
    )
    .unwrap();
    let (ok, stdout, stderr) = demogen(&["--placements", file.to_str().unwrap(), "--points", "100,0,100"]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("2 demos × 47 frames"), "{stdout}");
    std::fs::write(&file, "[{\"object\": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]").unwrap();
    let (ok, _, stderr) = demogen(&["--placements", file.to_str().unwrap()]);
    assert!(!ok && stderr.contains("placement 0: object is not a rotation"), "{stderr}");
    let (ok, _, stderr) = demogen(&["--n", "10", "--grid"]);
    assert!(!ok && stderr.contains("square"), "{stderr}");
    let (ok, _, stderr) = demogen(&["--n", "10", "--range", "0.9"]);
    assert!(!ok && stderr.contains("off the table"), "{stderr}");
    let (ok, _, stderr) = demogen(&["--n", "4", "--segments", "50"]);
    assert!(!ok && stderr.contains("past the source"), "{stderr}");
    assert_eq!(vm_engine::demogen::zarr::read_dp3(&demos).unwrap().episode_ends.len(), 2, "failed runs leave the last");
    let (ok, _, stderr) = vm_engine(&["retarget", cap.to_str().unwrap(), "-o", robot.to_str().unwrap()]);
    assert!(!ok && stderr.contains("trajectory.json"), "not a trajectory: {stderr}");
    let (ok, _, stderr) = vm_engine(&["synth", "teapot_pour", "-o", cap.to_str().unwrap()]);
    assert!(!ok && stderr.contains("teapot_pour") && stderr.contains("bottle_lift"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `vm-engine args` started, stdout discarded, stderr piped.
fn spawn(args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_vm-engine"))
        .args(args)
        .env("XDG_RUNTIME_DIR", "/tmp")
        .env("VM_BACKEND", "cpu")
        .env("RUST_BACKTRACE", "0")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start vm-engine")
}

#[test]
fn cli_a_closed_stdout_ends_quietly_with_141() {
    // The reader is gone before the command writes its first line.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_vm-engine"))
        .arg("objects")
        .env("RUST_BACKTRACE", "1")
        .stdout(writer)
        .output()
        .expect("run vm-engine");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(141), "{stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("Broken pipe"), "{stderr}");
}

#[cfg(unix)]
#[test]
fn cli_sigint_and_sigterm_stop_a_long_command_without_partial_outputs() {
    for (signal, name, code) in [(libc::SIGINT, "SIGINT", 130), (libc::SIGTERM, "SIGTERM", 143)] {
        let dir = std::env::temp_dir().join(format!("vm-engine-cli-signal-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut child = spawn(&["synth", "--all", "-o", dir.to_str().unwrap()]);
        // Wait until the first bundle is being staged: mid-run, with an unfinished output.
        let staging = |dir: &Path| {
            std::fs::read_dir(dir)
                .into_iter()
                .flatten()
                .flatten()
                .any(|e| e.file_name().to_string_lossy().ends_with(".partial"))
        };
        let started = std::time::Instant::now();
        while !staging(&dir) {
            assert!(started.elapsed().as_secs() < 120, "no staging folder appeared in {}", dir.display());
            assert!(child.try_wait().unwrap().is_none(), "synth --all ended before it was stopped");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        // SAFETY: a plain kill(2) of our own child.
        assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, signal) }, 0);
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{name}: {stderr}");
        assert!(stderr.contains(&format!("stopped by {name}; removed 1 unfinished output")), "{stderr}");
        assert!(!staging(&dir), "{name}: a staging folder was left in {}", dir.display());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn cli_over_large_counts_and_implausible_grasps_are_refused() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-limits-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ply = dir.join("huge.ply");
    let urdf = bundled("leap/leap_right.urdf");
    let (ok, _, stderr) = vm_engine(&["robot", "points", &urdf, "--count", "50000000", "-o", ply.to_str().unwrap()]);
    assert!(!ok);
    assert!(stderr.contains("--count 50000000") && stderr.contains("half the memory available now"), "{stderr}");
    assert!(!stderr.contains("memory allocation") && !ply.exists(), "{stderr}");
    let generated = dir.join("generated.json");
    let (ok, _, stderr) = vm_engine(&[
        "grasps",
        "generate",
        "--objects",
        "mustard_bottle",
        "--count",
        "1000000000000000",
        "-o",
        generated.to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("(--count × objects) = 1000000000000000"), "{stderr}");
    assert!(!stderr.contains("memory allocation") && !generated.exists(), "{stderr}");

    let grasps = dir.join("grasps.json");
    let run = |wrist_tx: &str, finger: &str| {
        let text = format!(
            r#"{{"format": "vm-engine grasps 1", "hand": "leap", "grasps": [{{"object": "mustard_bottle",
            "joints": {{"wrist_tx": {wrist_tx}, "wrist_ty": 0, "wrist_tz": 0.05, "wrist_rx": 0, "wrist_ry": 1.57,
            "wrist_rz": 0, "1": {finger}}}}}]}}"#
        );
        std::fs::write(&grasps, text).unwrap();
        vm_engine(&["eval-grasps", "--hand", "leap", "--grasps", grasps.to_str().unwrap()])
    };
    let (ok, _, stderr) = run("1e300", "0.5");
    assert!(!ok && stderr.contains("grasp 0: joint \"wrist_tx\" = 1e300 is outside its limits"), "{stderr}");
    let (ok, _, stderr) = run("-0.09", "1e308");
    assert!(!ok && stderr.contains("joint \"1\" = 1e308 is outside its limits"), "{stderr}");
    let (ok, _, stderr) = run("5.0", "0.5");
    assert!(!ok && stderr.contains("wrist is 5.000 m from the object"), "{stderr}");
    // The same grasp within reach and limits is simulated (a test that could not fail otherwise).
    let (ok, stdout, stderr) = run("-0.09", "0.5");
    assert!(ok && stdout.contains("1 trials"), "{stdout}{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Long commands draw progress only on a terminal: with stderr piped (as in CI) their stderr holds
/// no bar, no carriage returns and no colour codes; on a terminal (`script` gives the command
/// one, where util-linux has it) the bar is drawn and then cleared.
#[test]
fn cli_progress_only_on_a_terminal() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-progress-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let grasps = dir.join("grasps.json");
    let grasps_arg = grasps.display().to_string();
    let generate = ["grasps", "generate", "--objects", "mustard_bottle", "--count", "6", "-o", &grasps_arg];
    let (ok, _, stderr) = vm_engine(&generate);
    assert!(ok, "{stderr}");
    let (ok, stdout, eval_stderr) =
        vm_engine(&["eval-grasps", "--grasps", &grasps_arg, "--protocol", "dro", "--points", "256"]);
    assert!(ok && stdout.contains("trials"), "{eval_stderr}");
    // The grasp file names its hand: a flag naming another is an error naming both.
    let (ok, _, wrong_hand) = vm_engine(&["eval-grasps", "--grasps", &grasps_arg, "--hand", "inspire"]);
    assert!(
        !ok && wrong_hand.contains("--hand inspire contradicts") && wrong_hand.contains("\"leap\""),
        "{wrong_hand}"
    );
    for text in [&stderr, &eval_stderr] {
        assert!(!text.contains('\r') && !text.contains('\x1b') && !text.contains("left"), "{text:?}");
    }

    let has_script = Command::new("script").arg("--version").output().is_ok_and(|o| o.status.success());
    if !has_script {
        eprintln!("skipped the terminal half: no `script` (util-linux)");
        return;
    }
    let command = format!(
        "{} --backend cpu eval-grasps --grasps {grasps_arg} --protocol dro --points 256",
        env!("CARGO_BIN_EXE_vm-engine")
    );
    let out = Command::new("script")
        .args(["-qec", &command, "/dev/null"])
        .env("XDG_RUNTIME_DIR", "/tmp")
        .env("TERM", "xterm")
        .output()
        .expect("run script");
    let terminal = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{terminal}");
    assert!(terminal.contains("eval-grasps") && terminal.contains("trials"), "no bar on a terminal: {terminal:?}");
    let (ok, _, _) = vm_engine(&["--quiet", "eval-grasps", "--grasps", &grasps_arg, "--protocol", "dro"]);
    assert!(ok);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `view grasp` and `view trial` on generated grasps: the pictures are there and show the object
/// and the hand; `--gif` writes an animation; a grasp index past the end is a clear error.
#[test]
fn cli_view_grasp_and_trial_pictures() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-view-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let grasps = dir.join("grasps.json");
    let grasps_arg = grasps.display().to_string();
    let (ok, _, stderr) =
        vm_engine(&["grasps", "generate", "--objects", "mustard_bottle", "--count", "2", "-o", &grasps_arg]);
    assert!(ok, "{stderr}");
    let png = dir.join("grasp.png");
    let (ok, stdout, stderr) =
        vm_engine(&["view", "grasp", &grasps_arg, "--index", "1", "--size", "160", "-o", png.to_str().unwrap()]);
    assert!(ok && stdout.contains("on mustard_bottle") && stdout.contains("touching"), "{stdout}{stderr}");
    let picture = vm_engine::io::read_png(&png).unwrap();
    assert_eq!((picture.width, picture.height), (4 * 160 + 5 * 4, 26 + 160 + 2 * 4));
    // Wood-toned object pixels and bluish link pixels are both there.
    let object = picture.data.chunks(3).filter(|p| u16::from(p[0]) > u16::from(p[2]) + 40 && p[1] > p[2]).count();
    let links = picture.data.chunks(3).filter(|p| u16::from(p[2]) > u16::from(p[0]) + 30).count();
    assert!(object > 500 && links > 500, "object {object} px, links {links} px");
    let sheet = dir.join("trial.png");
    let gif = dir.join("trial.gif");
    let (ok, stdout, stderr) = vm_engine(&[
        "view",
        "trial",
        &grasps_arg,
        "--index",
        "0",
        "--size",
        "120",
        "--gif",
        gif.to_str().unwrap(),
        "--every",
        "30",
        "--plot",
        dir.join("path.png").to_str().unwrap(),
        "-o",
        sheet.to_str().unwrap(),
    ]);
    assert!(
        ok && stdout.contains("under videomanip") && (stdout.contains("held") || stdout.contains("dropped")),
        "{stdout}{stderr}"
    );
    // Start, squeeze and six pushes: two rows of four.
    let picture = vm_engine::io::read_png(&sheet).unwrap();
    assert_eq!((picture.width, picture.height), (4 * 120 + 5 * 4, 26 + 2 * 120 + 3 * 4));
    assert!(std::fs::read(&gif).unwrap().starts_with(b"GIF89a"));
    let chart = vm_engine::io::read_png(&dir.join("path.png")).unwrap();
    assert_eq!((chart.width, chart.height), (720, 320));
    let bars = dir.join("bars.png");
    let (ok, _, stderr) = vm_engine(&["eval-grasps", "--grasps", &grasps_arg, "--plot", bars.to_str().unwrap()]);
    assert!(ok && vm_engine::io::read_png(&bars).unwrap().width == 640, "{stderr}");
    let (ok, _, stderr) = vm_engine(&["view", "grasp", &grasps_arg, "--index", "5", "-o", png.to_str().unwrap()]);
    assert!(!ok && stderr.contains("grasp 5") && stderr.contains("has 2 grasps"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `eval recon` run again into the same work folder keeps the scenes it finished (nothing redone)
/// and prints the same table.
#[test]
fn cli_eval_recon_resumes_what_it_finished() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-resume-{}", std::process::id()));
    let work = dir.join("work");
    let args = ["eval", "recon", "can_grasp", "--work", work.to_str().unwrap()];
    let (ok, first, stderr) = vm_engine(&args);
    assert!(ok && first.contains("can_grasp"), "{first}{stderr}");
    assert!(!stderr.contains("kept"), "nothing to keep on a first run: {stderr}");
    let modified = |file: &str| std::fs::metadata(work.join("can_grasp").join(file)).unwrap().modified().unwrap();
    let before = (modified("capture.toml"), modified("eval_recon.json"));
    let (ok, second, stderr) = vm_engine(&args);
    assert!(ok && stderr.contains("1 of 1 scenes kept"), "{stderr}");
    assert_eq!(first, second, "the kept scene reads the same");
    assert_eq!(
        before,
        (modified("capture.toml"), modified("eval_recon.json")),
        "kept, not synthesized or evaluated again"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `objects --urdf` writes a URDF object folder with convex collision parts, which `--objects`
/// reads back; a mesh file needs its mass.
#[test]
fn cli_objects_urdf_folder() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-urdf-{}", std::process::id()));
    let folder = dir.join("mug");
    let (ok, stdout, stderr) = vm_engine(&["objects", "--urdf", "mug", "-o", folder.to_str().unwrap()]);
    assert!(ok && stdout.contains("convex collision parts"), "{stdout}{stderr}");
    for file in ["model.urdf", "textured.obj", "collision_vhacd.obj"] {
        assert!(folder.join(file).is_file(), "{file}");
    }
    let obj = dir.join("mug.obj");
    let (ok, _, stderr) = vm_engine(&["objects", "--export", "mug", "-o", obj.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    let (ok, _, stderr) =
        vm_engine(&["objects", "--urdf", obj.to_str().unwrap(), "-o", dir.join("x").to_str().unwrap()]);
    assert!(!ok && stderr.contains("--mass"), "{stderr}");
    let grasps = dir.join("grasps.json");
    let generate =
        ["grasps", "generate", "--objects", folder.to_str().unwrap(), "--count", "1", "-o", grasps.to_str().unwrap()];
    let (ok, _, stderr) = vm_engine(&generate);
    assert!(ok, "{stderr}");
    let (ok, stdout, stderr) =
        vm_engine(&["eval-grasps", "--grasps", grasps.to_str().unwrap(), "--objects", folder.to_str().unwrap()]);
    assert!(ok && stdout.contains("| mug "), "{stdout}{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every file under `dir` whose name marks an unfinished output (`.NAME.tmp`, `NAME.partial`).
fn unfinished_outputs(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(at) = stack.pop() {
        for entry in std::fs::read_dir(&at).into_iter().flatten().flatten() {
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.ends_with(".tmp") || name.ends_with(".partial") {
                found.push(path.clone());
            }
            if path.is_dir() {
                stack.push(path);
            }
        }
    }
    found
}

/// `report.json` of a run folder with what differs between two runs of the same work taken out:
/// timings (every `seconds` field) and the run folder's own path; stage statuses (ran or kept)
/// are compared by name only.
fn run_results(dir: &Path) -> serde_json::Value {
    fn strip(value: &mut serde_json::Value) {
        match value {
            serde_json::Value::Object(map) => {
                map.retain(|k, _| !k.contains("seconds"));
                map.values_mut().for_each(strip);
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let text = std::fs::read_to_string(dir.join("report.json")).unwrap();
    let text = text.replace(&dir.display().to_string(), "RUN");
    let mut value: serde_json::Value = serde_json::from_str(&text).unwrap();
    let names: Vec<serde_json::Value> = value["stages"].as_array().unwrap().iter().map(|s| s["name"].clone()).collect();
    value["stages"] = serde_json::Value::Array(names);
    strip(&mut value);
    value
}

#[cfg(unix)]
#[test]
fn cli_run_stopped_mid_stage_resumes_to_the_uninterrupted_result() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("run.toml");
    std::fs::write(
        &config,
        "[grasps]\nscenes = []\ncaptures = [\"broken\"]\n[tasks]\nscenes = [\"can_place\"]\ndemos = 4\n\
         [policy]\nsteps = 3\nbatch = 4\nplacements = 2\n[ablations]\ndemo_counts = [2]\n[report]\npictures = false\n",
    )
    .unwrap();
    // The user's capture is broken (no capture.toml): its stages fail or are blocked, the task
    // stages still run, the report says so and the command fails.
    std::fs::create_dir_all(dir.join("broken")).unwrap();
    let (whole, stopped) = (dir.join("whole"), dir.join("stopped"));
    let (ok, stdout, stderr) = vm_engine(&["run", config.to_str().unwrap(), "--out", whole.to_str().unwrap()]);
    assert!(!ok && stderr.contains("stages failed: capture_check"), "{stdout}{stderr}");
    assert!(stdout.contains("tasks.passing: 1.000") && stdout.contains("policy.can_place"), "{stdout}");
    let report = std::fs::read_to_string(whole.join("report.md")).unwrap();
    assert!(
        report.contains("FAILED") && report.contains("broken") && report.contains("needs stage capture_check"),
        "{report}"
    );

    // Stopped while the tasks stage reconstructs (its capture is synthesised by then).
    let mut child = spawn(&["run", config.to_str().unwrap(), "--out", stopped.to_str().unwrap()]);
    let manifest = stopped.join("tasks/scenes/can_place/capture/capture.toml");
    let started = std::time::Instant::now();
    while !manifest.exists() {
        assert!(started.elapsed().as_secs() < 300, "no capture appeared at {}", manifest.display());
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it was stopped");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // SAFETY: a plain kill(2) of our own child.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) }, 0);
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(143), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(unfinished_outputs(&stopped), Vec::<std::path::PathBuf>::new());
    assert!(!stopped.join("stages/tasks.json").exists(), "a stopped stage has no record");
    assert!(!stopped.join("report.json").exists());

    let (ok, stdout, stderr) = vm_engine(&["run", config.to_str().unwrap(), "--out", stopped.to_str().unwrap()]);
    assert!(!ok && stderr.contains("stages failed: capture_check"), "{stdout}{stderr}");
    assert_eq!(run_results(&stopped), run_results(&whole));
    // Once more: every stage that finished is kept (the failed check runs again), the same results.
    let (_, _, stderr) = vm_engine(&["run", config.to_str().unwrap(), "--out", stopped.to_str().unwrap()]);
    let running: Vec<&str> = stderr.lines().filter(|l| l.ends_with(": running")).collect();
    assert_eq!(running, vec!["[run] capture_check: running"], "{stderr}");
    assert!(stderr.contains("tasks: kept"), "{stderr}");
    assert_eq!(run_results(&stopped), run_results(&whole));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cli_a_sweep_in_three_shards_merges_to_the_unsplit_table() {
    let dir = std::env::temp_dir().join(format!("vm-engine-cli-sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // The user's capture: a synthesised one, through the chain as any capture folder.
    let (ok, _, stderr) = vm_engine(&["synth", "can_top_grasp", "-o", dir.join("can").to_str().unwrap()]);
    assert!(ok, "{stderr}");
    std::fs::write(
        dir.join("base.toml"),
        "[grasps]\nscenes = []\ncaptures = [\"can\"]\ncontactopt_iterations = 30\ncontactopt_restarts = 1\n\
         [dro]\nepochs = 1\n[tasks]\nenabled = false\n[ablations]\nmore_videos = 0\n[report]\npictures = false\n",
    )
    .unwrap();
    let sweep = dir.join("sweep.toml");
    std::fs::write(&sweep, "base = \"base.toml\"\n[grid]\n\"dro.grasps_per_object\" = [1, 2, 3]\n").unwrap();
    let (whole, split) = (dir.join("whole"), dir.join("split"));
    let (ok, stdout, stderr) = vm_engine(&["sweep", "run", sweep.to_str().unwrap(), "--out", whole.to_str().unwrap()]);
    assert!(ok, "{stdout}{stderr}");
    for shard in ["0/3", "1/3"] {
        let (ok, stdout, stderr) =
            vm_engine(&["sweep", "run", sweep.to_str().unwrap(), "--out", split.to_str().unwrap(), "--shard", shard]);
        assert!(ok && stdout.contains("1 of 3 points"), "{shard}: {stdout}{stderr}");
    }
    // The last shard as a Slurm array task runs it (the script the README gives for clusters).
    let out = Command::new("bash")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/sweep.slurm"))
        .args([sweep.to_str().unwrap(), split.to_str().unwrap()])
        .env("SLURM_ARRAY_TASK_ID", "2")
        .env("SLURM_ARRAY_TASK_COUNT", "3")
        .env("VM_ENGINE", env!("CARGO_BIN_EXE_vm-engine"))
        .env("VM_BACKEND", "cpu")
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("1 of 3 points"),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The capture's chain ran once per sweep folder: the other points took its stage.
    let chains = (0..3)
        .filter(|p| {
            let report = std::fs::read_to_string(split.join(format!("points/p{p:04}/report.json"))).unwrap();
            let report: serde_json::Value = serde_json::from_str(&report).unwrap();
            let stages = report["stages"].as_array().unwrap();
            stages.iter().any(|s| s["name"] == "capture_chain" && s["status"] == "ran")
        })
        .count();
    assert_eq!(chains, 1);
    for out in [&whole, &split] {
        let (ok, stdout, stderr) = vm_engine(&["sweep", "merge", out.to_str().unwrap(), "--metric", "dro.success"]);
        assert!(ok && stdout.contains("3 points"), "{stdout}{stderr}");
        assert!(out.join("sweep.png").exists());
    }
    let (a, b) = (
        std::fs::read_to_string(whole.join("sweep.csv")).unwrap(),
        std::fs::read_to_string(split.join("sweep.csv")).unwrap(),
    );
    assert_eq!(a, b);
    let header = a.lines().next().unwrap();
    assert!(header.starts_with("point,dro.grasps_per_object,") && header.contains("captures.contactopt"), "{a}");
    assert_eq!(a.lines().count(), 4, "{a}");
    // A shard index out of range is refused before anything runs.
    let (ok, _, stderr) =
        vm_engine(&["sweep", "run", sweep.to_str().unwrap(), "--out", split.to_str().unwrap(), "--shard", "3/3"]);
    assert!(!ok && stderr.contains("I/N"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
