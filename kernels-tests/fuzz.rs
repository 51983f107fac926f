//! Fuzzing every loader on stable Rust: real inputs (the repository's hands and scenes, and
//! files the engine writes itself) mutated many ways, each read by the loader a user's file
//! would meet. A loader may refuse any input with an error; it must never panic, and no input
//! may take longer than [`SLOW`].
//!
//! * Bounded run (every `cargo test`): [`DEFAULT_INPUTS`] mutated inputs per loader, seconds.
//! * Long run: `VM_FUZZ_INPUTS=1000000 cargo test --test kernels fuzz -- --nocapture`
//!   (each loader prints its input count, rate and slowest input).
//! * `VM_FUZZ_TRACE=1` names every input before it runs (to find one that hangs).
//! * Every input that ever broke a loader is kept in `kernels-tests/fuzz-regressions/<loader>/`
//!   and read first on every run. A new failure is written to
//!   `target/fuzz-failures/<loader>/` with the panic message printed; copy it into the
//!   regressions folder with the fix.
//!
//! Mutations, one to three stacked: bit flips, bytes set to delimiters and extremes,
//! truncation, a range deleted or repeated, a number replaced by NaN, infinities, huge or
//! negative values (huge dimensions in headers), and deep nesting inserted.

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use vm_engine::rng::Rng;

/// Mutated inputs per loader in the bounded run.
const DEFAULT_INPUTS: usize = 150;

/// The longest any one input may take. The slowest real work here is a mesh's distance grid
/// (up to 2²³ nodes: about 4 s on this 2-core VM under load), so this flags runaway inputs, not
/// a busy machine.
const SLOW: Duration = Duration::from_secs(30);

fn inputs_per_loader() -> usize {
    std::env::var("VM_FUZZ_INPUTS").ok().and_then(|v| v.parse().ok()).unwrap_or(DEFAULT_INPUTS)
}

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// Values that break naive number handling.
const NUMBERS: &[&str] = &[
    "NaN",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e999",
    "-0",
    "4294967296",
    "18446744073709551616",
    "9223372036854775807",
    "-1",
    "0",
    "99999999999",
];

/// One to three mutations of `seed`.
fn mutate(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut data = seed.to_vec();
    let below = |rng: &mut Rng, n: usize| if n == 0 { 0 } else { (rng.next_f64() * n as f64) as usize % n };
    for _ in 0..1 + below(rng, 3) {
        let len = data.len();
        match below(rng, 8) {
            0 if len > 0 => {
                for _ in 0..1 + below(rng, 8) {
                    let at = below(rng, len);
                    data[at] ^= 1 << below(rng, 8);
                }
            }
            1 if len > 0 => {
                let at = below(rng, len);
                data[at] = *b"\0\xff\n\"[]{}<>=,:-.0e".get(below(rng, 17)).unwrap_or(&0);
            }
            2 => data.truncate(below(rng, len + 1)),
            3 if len > 0 => {
                let start = below(rng, len);
                let end = (start + 1 + below(rng, 64)).min(len);
                data.drain(start..end);
            }
            4 if len > 0 => {
                let start = below(rng, len);
                let end = (start + 1 + below(rng, 256)).min(len);
                let piece = data[start..end].to_vec();
                for _ in 0..1 + below(rng, 4) {
                    data.splice(start..start, piece.iter().copied());
                }
            }
            5 | 6 => {
                // A number (digits, maybe signed or fractional) replaced.
                let digits: Vec<usize> = (0..len).filter(|&i| data[i].is_ascii_digit()).collect();
                if let Some(&at) = digits.get(below(rng, digits.len())) {
                    let mut start = at;
                    while start > 0 && (data[start - 1].is_ascii_digit() || b"-.".contains(&data[start - 1])) {
                        start -= 1;
                    }
                    let mut end = at;
                    while end < len && (data[end].is_ascii_digit() || b".eE".contains(&data[end])) {
                        end += 1;
                    }
                    let value = NUMBERS[below(rng, NUMBERS.len())];
                    data.splice(start..end, value.bytes());
                }
            }
            _ => {
                let at = below(rng, len + 1);
                let open = [b"[".as_slice(), b"{\"a\":", b"<a>", b"- "][below(rng, 4)];
                let depth = 1 + below(rng, 5000);
                let nested: Vec<u8> = open.iter().copied().cycle().take(open.len() * depth).collect();
                data.splice(at..at, nested);
            }
        }
    }
    data
}

/// A loader under test: reads the file at the given path (written with the mutated bytes).
type Loader = Box<dyn Fn(&Path)>;

/// Runs `loader` on the kept regressions, then on `inputs_per_loader()` mutations of `seeds`,
/// each written to `work/<file_name>`. Panics (after all inputs) if any input panicked or was
/// slow, naming the saved inputs.
fn fuzz(name: &str, seeds: &[Vec<u8>], file_name: &str, work: &Path, loader: Loader) {
    assert!(!seeds.is_empty() && seeds.iter().all(|s| !s.is_empty()), "{name}: no seeds");
    std::fs::create_dir_all(work).unwrap();
    let target = work.join(file_name);
    let failures_dir = repo("target/fuzz-failures").join(name);
    let mut failures = Vec::new();
    let mut slowest = (Duration::ZERO, 0usize);
    let trace = std::env::var_os("VM_FUZZ_TRACE").is_some();
    let mut run = |bytes: &[u8], label: String, failures: &mut Vec<String>| {
        if trace {
            eprintln!("fuzz {name}: {label} ({} bytes)", bytes.len());
        }
        std::fs::write(&target, bytes).unwrap();
        let started = Instant::now();
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| loader(&target)));
        let took = started.elapsed();
        if took > slowest.0 {
            slowest = (took, bytes.len());
        }
        if outcome.is_err() || took > SLOW {
            std::fs::create_dir_all(&failures_dir).unwrap();
            let saved = failures_dir.join(format!("{label}-{file_name}"));
            std::fs::write(&saved, bytes).unwrap();
            let why = if outcome.is_err() { "panicked".to_string() } else { format!("took {took:?}") };
            failures.push(format!("{name}: {label} {why}; input saved to {}", saved.display()));
        }
    };
    let regressions = repo("kernels-tests/fuzz-regressions").join(name);
    if let Ok(entries) = std::fs::read_dir(&regressions) {
        for entry in entries.flatten() {
            let bytes = std::fs::read(entry.path()).unwrap();
            run(&bytes, format!("regression {}", entry.file_name().to_string_lossy()), &mut failures);
        }
    }
    let count = inputs_per_loader();
    // Seeded by the loader's name: the same inputs every run.
    let mut rng = Rng::new(name.bytes().fold(17u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b))));
    let started = Instant::now();
    for i in 0..count {
        let seed = &seeds[i % seeds.len()];
        let input = mutate(seed, &mut rng);
        run(&input, format!("input{i}"), &mut failures);
        // A long run says how far it got, so that one stopped part way still has figures.
        if (i + 1) % 100_000 == 0 {
            eprintln!(
                "fuzz {name}: {} inputs in {:.0} s so far, {} failures",
                i + 1,
                started.elapsed().as_secs_f64(),
                failures.len()
            );
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    eprintln!(
        "fuzz {name}: {count} inputs in {seconds:.1} s ({:.0}/s), slowest {:?} ({} bytes), {} failures",
        count as f64 / seconds.max(1e-9),
        slowest.0,
        slowest.1,
        failures.len()
    );
    let _ = std::fs::remove_dir_all(work);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

fn work(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("vm-engine-fuzz-{}-{name}", std::process::id()))
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn fuzz_urdf() {
    use vm_engine::robot::{LoadOptions, RobotModel};
    let seeds = vec![
        read(&repo("datasets/hands/leap/leap_right.urdf")),
        read(&repo("datasets/hands/inspire/inspire_right.urdf")),
    ];
    let base = repo("datasets/hands/leap");
    fuzz(
        "urdf",
        &seeds,
        "hand.urdf",
        &work("urdf"),
        Box::new(move |path| {
            for floating_wrist in [false, true] {
                let _ = RobotModel::load(path, &LoadOptions { floating_wrist, ..Default::default() });
            }
            let text = String::from_utf8_lossy(&std::fs::read(path).unwrap()).into_owned();
            let _ = RobotModel::from_urdf_str(&text, path, &base, &LoadOptions::default());
        }),
    );
}

#[test]
fn fuzz_hand_toml() {
    use vm_engine::robot::{Hand, LoadOptions};
    let dir = work("hand-toml");
    std::fs::create_dir_all(&dir).unwrap();
    // The hand file names its URDF beside it.
    std::fs::copy(repo("datasets/hands/leap/leap_right.urdf"), dir.join("leap_right.urdf")).unwrap();
    let seeds = vec![read(&repo("datasets/hands/leap/hand.toml"))];
    fuzz(
        "hand_toml",
        &seeds,
        "hand.toml",
        &dir,
        Box::new(|path| {
            let _ = Hand::load(path, &LoadOptions::default());
        }),
    );
}

/// A closed mesh in every format the loader reads (OBJ as the engine writes it; binary and ASCII
/// STL and ASCII PLY written here).
fn mesh_seeds(mesh: &vm_engine::geom::TriMesh, label: &str) -> (Vec<u8>, Vec<u8>, Vec<u8>, Vec<u8>) {
    let dir = work(&format!("mesh-seed-{label}"));
    std::fs::create_dir_all(&dir).unwrap();
    vm_engine::io::write_obj(&dir.join("m.obj"), mesh).unwrap();
    let obj = read(&dir.join("m.obj"));
    let _ = std::fs::remove_dir_all(&dir);
    let corners = |t: &[u32; 3]| t.map(|i| mesh.vertices[i as usize]);
    let mut stl = vec![0u8; 80];
    stl.extend((mesh.triangles.len() as u32).to_le_bytes());
    let mut ascii = String::from("solid m\n");
    for t in &mesh.triangles {
        let [a, b, c] = corners(t);
        let n = (b - a).cross(c - a).normalize_or_zero();
        for v in [n, a, b, c] {
            for x in v.to_array() {
                stl.extend(x.to_le_bytes());
            }
        }
        stl.extend([0, 0]);
        ascii.push_str(&format!(
            "facet normal {} {} {}\nouter loop\nvertex {} {} {}\nvertex {} {} {}\nvertex {} {} {}\nendloop\nendfacet\n",
            n.x, n.y, n.z, a.x, a.y, a.z, b.x, b.y, b.z, c.x, c.y, c.z
        ));
    }
    ascii.push_str("endsolid m\n");
    let mut ply = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.vertices.len(),
        mesh.triangles.len()
    );
    for v in &mesh.vertices {
        ply.push_str(&format!("{} {} {}\n", v.x, v.y, v.z));
    }
    for t in &mesh.triangles {
        ply.push_str(&format!("3 {} {} {}\n", t[0], t[1], t[2]));
    }
    (obj, stl, ascii.into_bytes(), ply.into_bytes())
}

#[test]
fn fuzz_meshes() {
    use vm_engine::geom::TriMesh;
    // Two closed meshes: the bundled tennis ball (its real size: 80 KB of OBJ, a distance grid of
    // tens of thousands of nodes) and a 2 cm, 24-triangle sphere. Each loaded mesh gets the
    // simulator's distance grid, which costs most of an input's time, so the small sphere is
    // seven seeds in eight: the parsers see the same syntax at ten times the rate, and the long
    // run reaches its million inputs per format in minutes rather than hours.
    let ball = vm_engine::geom::objects::bundled_object("tennis_ball").unwrap().mesh;
    let small = vm_engine::geom::TriMesh::sphere(0.01, 6);
    let (ball_obj, ball_stl, ball_ascii, ball_ply) = mesh_seeds(&ball, "ball");
    let (small_obj, small_stl, small_ascii, small_ply) = mesh_seeds(&small, "small");
    let weighted = |small: Vec<u8>, big: Vec<u8>| {
        let mut seeds = vec![small; 7];
        seeds.push(big);
        seeds
    };
    let obj = weighted(small_obj, ball_obj);
    let stl: Vec<Vec<u8>> =
        weighted(small_stl, ball_stl).into_iter().zip(weighted(small_ascii, ball_ascii)).flat_map(|(b, a)| [b, a]).collect();
    let ply = weighted(small_ply, ball_ply);
    let load = || {
        Box::new(|path: &Path| {
            if let Ok(mesh) = TriMesh::load(path) {
                // What the engine does next with a loaded mesh.
                let _ = mesh.bounds();
                let _ = vm_engine::sim::SimObject::from_mesh(&mesh, None, "fuzzed");
            }
        }) as Loader
    };
    fuzz("obj", &obj, "mesh.obj", &work("obj"), load());
    fuzz("stl", &stl, "mesh.stl", &work("stl"), load());
    fuzz("ply", &ply, "mesh.ply", &work("ply"), load());
}

/// Two `.npy` arrays and two PNGs (a mask and a colour image) as the engine writes them.
fn npy_and_png_seeds(label: &str) -> ([Vec<u8>; 2], [Vec<u8>; 2]) {
    let dir = work(&format!("{label}-seed"));
    std::fs::create_dir_all(&dir).unwrap();
    let values: Vec<f32> = (0..6 * 5 * 3).map(|i| i as f32 * 0.25).collect();
    vm_engine::io::write_npy_f32(&dir.join("a.npy"), &[6, 5, 3], &values).unwrap();
    vm_engine::io::write_npy_f32(&dir.join("b.npy"), &[90], &values[..90]).unwrap();
    let pixels: Vec<u8> = (0..16 * 12).map(|i| if i % 7 < 3 { 255 } else { 0 }).collect();
    vm_engine::io::write_png(&dir.join("m.png"), 16, 12, 1, &pixels).unwrap();
    let rgb: Vec<u8> = (0..16 * 12 * 3).map(|i| (i * 37 % 256) as u8).collect();
    vm_engine::io::write_png(&dir.join("c.png"), 16, 12, 3, &rgb).unwrap();
    let (npy, png) =
        ([read(&dir.join("a.npy")), read(&dir.join("b.npy"))], [read(&dir.join("m.png")), read(&dir.join("c.png"))]);
    let _ = std::fs::remove_dir_all(&dir);
    (npy, png)
}

#[test]
fn fuzz_npy() {
    let (npy, _) = npy_and_png_seeds("npy");
    fuzz(
        "npy",
        &npy,
        "a.npy",
        &work("npy"),
        Box::new(|path| {
            let _ = vm_engine::io::read_npy_f32(path);
            let _ = vm_engine::io::read_npy_f32_shaped(path, &[None, Some(5), Some(3)]);
        }),
    );
}

#[test]
fn fuzz_png() {
    let (_, png) = npy_and_png_seeds("png");
    fuzz(
        "png",
        &png,
        "m.png",
        &work("png"),
        Box::new(|path| {
            let _ = vm_engine::io::read_png(path);
        }),
    );
}

#[test]
fn fuzz_scene_toml() {
    use vm_engine::synth::Scene;
    let seeds: Vec<Vec<u8>> = ["can_grasp", "bottle_lift", "pour_tea"]
        .iter()
        .filter_map(|n| {
            let path = repo(&format!("datasets/scenes/{n}.toml"));
            path.exists().then(|| read(&path))
        })
        .collect();
    fuzz(
        "scene_toml",
        &seeds,
        "scene.toml",
        &work("scene"),
        Box::new(|path| {
            let _ = Scene::load(path);
        }),
    );
}

#[test]
fn fuzz_grasp_sets() {
    use vm_engine::robot::{Hand, LoadOptions};
    use vm_engine::sim::grasps::GraspSet;
    let seed = br#"{
  "format": "vm-engine grasps 1",
  "hand": "leap",
  "grasps": [
    { "object": "mustard_bottle",
      "object_pose": [[1,0,0,0.01],[0,1,0,0],[0,0,1,0],[0,0,0,1]],
      "joints": { "wrist_tx": -0.09, "wrist_ty": 0.0, "wrist_tz": 0.05,
                  "wrist_rx": 0.0, "wrist_ry": 1.57, "wrist_rz": 0.0, "1": 0.6 },
      "label": "good" },
    { "object": "cube", "mesh": "cube.obj", "mass": 0.2,
      "joints": { "wrist_tx": 0.1, "2": 0.3 } }
  ]
}"#
    .to_vec();
    let hand = Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
    fuzz(
        "grasp_sets",
        &[seed],
        "grasps.json",
        &work("grasps"),
        Box::new(move |path| {
            if let Ok(set) = GraspSet::read(path) {
                let _ = set.trials(&hand.model, path);
                let _ = set.mesh_objects(path);
            }
        }),
    );
}

#[test]
fn fuzz_dex_retargeting_yaml() {
    use vm_engine::retarget::config::LoadedConfig;
    let seeds = vec![
        b"retargeting:\n  urdf_path: leap_right.urdf\n  type: vector\n  target_joint_names: null\n  target_origin_link_names: [base, base, base, base]\n  target_task_link_names: [thumb_tip, index_tip, middle_tip, ring_tip]\n  scaling_factor: 1.0\n  target_link_human_indices: [[0, 0, 0, 0], [4, 8, 12, 16]]\n  low_pass_alpha: 1.0\n".to_vec(),
        b"retargeting:\n  urdf_path: leap_right.urdf\n  type: position\n  add_dummy_free_joint: true\n  target_link_names: [thumb_tip, index_tip, middle_tip, ring_tip, thumb_dip, dip, dip_2, dip_3]\n  target_link_human_indices: [4, 8, 12, 16, 2, 6, 10, 14]\n".to_vec(),
    ];
    let urdf_dir = repo("datasets/hands/leap");
    fuzz(
        "dex_yaml",
        &seeds,
        "config.yml",
        &work("dex-yaml"),
        Box::new(move |path| {
            if let Ok(loaded) = LoadedConfig::load(path, Some(&urdf_dir)) {
                let _ = loaded.retargeter();
            }
        }),
    );
}

/// A small synthetic capture (HaMeR or MediaPipe hands per the scene) to mutate files of.
fn small_capture(scene: &str, dir: &Path) -> vm_engine::capture::Manifest {
    let scene = vm_engine::synth::Scene::find(scene).unwrap().shortened(96);
    vm_engine::synth::synthesize(&vm_engine::Backend::Cpu, &scene, dir, None).unwrap();
    vm_engine::capture::read_manifest(dir).unwrap()
}

#[test]
fn fuzz_captures() {
    use vm_engine::capture::read_manifest;
    use vm_engine::recon::frames::read_frame;
    for scene in ["can_grasp", "bottle_lift"] {
        let dir = work(&format!("capture-{scene}"));
        let manifest = small_capture(scene, &dir);
        let manifest_seed = read(&dir.join("capture.toml"));
        fuzz(
            &format!("capture_toml_{scene}"),
            std::slice::from_ref(&manifest_seed),
            "capture.toml",
            &dir,
            Box::new(|path| {
                let dir = path.parent().unwrap();
                if let Ok(manifest) = read_manifest(dir) {
                    let _ = read_frame(dir, &manifest, 1);
                }
            }),
        );
        // `fuzz` removed its work folder: make the capture again for its per-frame files.
        let _ = small_capture(scene, &dir);
        let frame = 1usize;
        let hand_file = std::fs::read_dir(dir.join("hand"))
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .find(|p| p.file_stem().is_some_and(|s| s.to_string_lossy().parse::<usize>() == Ok(frame)))
            .expect("frame 1's hand file");
        let hand_name = hand_file.file_name().unwrap().to_string_lossy().into_owned();
        let hand_dir = dir.join("hand");
        let manifest_for_hand = manifest.clone();
        fuzz(
            &format!("hand_json_{scene}"),
            &[read(&hand_file)],
            &hand_name,
            &hand_dir,
            Box::new(move |path| {
                let _ = read_frame(path.parent().unwrap().parent().unwrap(), &manifest_for_hand, frame);
            }),
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Base64 (standard alphabet, padded) for the glTF seed's data URI.
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::new();
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(ALPHABET[((n >> (18 - 6 * k)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// A cube as glTF: the JSON with its buffer embedded as a data URI, and the same as a binary GLB.
fn gltf_seeds() -> (Vec<u8>, Vec<u8>) {
    let cube = vm_engine::geom::TriMesh::cuboid(glam::Vec3::splat(0.05));
    let mut buffer: Vec<u8> = cube.vertices.iter().flat_map(|v| v.to_array()).flat_map(f32::to_le_bytes).collect();
    let positions = buffer.len();
    buffer.extend(cube.triangles.iter().flatten().flat_map(|&i| (i as u16).to_le_bytes()));
    let indices = buffer.len() - positions;
    while !buffer.len().is_multiple_of(4) {
        buffer.push(0);
    }
    let json = |uri: Option<String>| {
        let uri = uri.map(|u| format!(r#""uri": "{u}", "#)).unwrap_or_default();
        format!(
            r#"{{"asset": {{"version": "2.0"}}, "scene": 0, "scenes": [{{"nodes": [0]}}],
  "nodes": [{{"mesh": 0, "translation": [0.1, 0, 0], "scale": [1, 2, 1]}}],
  "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0}}, "indices": 1}}]}}],
  "buffers": [{{{uri}"byteLength": {}}}],
  "bufferViews": [{{"buffer": 0, "byteOffset": 0, "byteLength": {positions}}}, {{"buffer": 0, "byteOffset": {positions}, "byteLength": {indices}}}],
  "accessors": [{{"bufferView": 0, "componentType": 5126, "count": {}, "type": "VEC3", "min": [-0.025, -0.025, -0.025], "max": [0.025, 0.025, 0.025]}},
                {{"bufferView": 1, "componentType": 5123, "count": {}, "type": "SCALAR"}}]}}"#,
            buffer.len(),
            cube.vertices.len(),
            3 * cube.triangles.len()
        )
    };
    let embedded = json(Some(format!("data:application/octet-stream;base64,{}", base64(&buffer))));
    let mut chunk = json(None).into_bytes();
    while !chunk.len().is_multiple_of(4) {
        chunk.push(b' ');
    }
    let mut glb = Vec::new();
    glb.extend(b"glTF");
    glb.extend(2u32.to_le_bytes());
    glb.extend(((12 + 8 + chunk.len() + 8 + buffer.len()) as u32).to_le_bytes());
    glb.extend((chunk.len() as u32).to_le_bytes());
    glb.extend(b"JSON");
    glb.extend(&chunk);
    glb.extend((buffer.len() as u32).to_le_bytes());
    glb.extend(b"BIN\0");
    glb.extend(&buffer);
    (embedded.into_bytes(), glb)
}

#[test]
fn fuzz_gltf() {
    use vm_engine::geom::TriMesh;
    let (gltf, glb) = gltf_seeds();
    // The seeds themselves load: the cube, 2× tall, 10 cm along x.
    let dir = work("gltf-seed");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, bytes) in [("cube.gltf", &gltf), ("cube.glb", &glb)] {
        std::fs::write(dir.join(name), bytes).unwrap();
        let mesh = TriMesh::load(&dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let (lo, hi) = mesh.bounds();
        assert!((hi.y - lo.y - 0.1).abs() < 1e-6 && (lo.x - 0.075).abs() < 1e-6, "{name}: {lo} {hi}");
    }
    // What a 1M-input run found panicking inside the gltf crate, now refused first: an accessor
    // index past the list, float or vector indices, an empty accessor, a GLB length below its header.
    let text = String::from_utf8(gltf.clone()).unwrap();
    let broken = [
        ("accessor past the list", text.replace("\"indices\": 1", "\"indices\": 7")),
        ("float indices", text.replace("\"componentType\": 5123", "\"componentType\": 5126")),
        ("vector indices", text.replace("\"type\": \"SCALAR\"", "\"type\": \"VEC3\"")),
        ("no positions", text.replacen("\"count\": 8", "\"count\": 0", 1)),
    ];
    for (what, input) in broken {
        assert_ne!(input, text, "{what}: the seed changed");
        std::fs::write(dir.join("broken.gltf"), input).unwrap();
        assert!(TriMesh::load(&dir.join("broken.gltf")).is_err(), "{what}: refused");
    }
    let mut short = glb.clone();
    short[8..12].copy_from_slice(&4u32.to_le_bytes());
    std::fs::write(dir.join("broken.glb"), short).unwrap();
    assert!(TriMesh::load(&dir.join("broken.glb")).is_err(), "GLB length 4: refused");
    let _ = std::fs::remove_dir_all(&dir);
    for (name, seed, file) in [("gltf", gltf, "m.gltf"), ("glb", glb, "m.glb")] {
        fuzz(
            name,
            &[seed],
            file,
            &work(name),
            Box::new(|path| {
                if let Ok(mesh) = TriMesh::load(path) {
                    let _ = vm_engine::sim::SimObject::from_mesh(&mesh, None, "fuzzed");
                }
            }),
        );
    }
}

/// A trajectory folder as `reconstruct` writes it (the truth of a small synthetic capture), with
/// its `trajectory.json` mutated; reading it and using its poses and hand must not panic.
#[test]
fn fuzz_trajectory_json() {
    use vm_engine::recon::Trajectory;
    let capture = work("trajectory-capture");
    let _ = small_capture("can_grasp", &capture);
    let truth = vm_engine::recon::eval::truth_trajectory(&capture).unwrap();
    let dir = work("trajectory");
    truth.write(&dir).unwrap();
    let seed = read(&dir.join("trajectory.json"));
    let _ = std::fs::remove_dir_all(&capture);
    fuzz(
        "trajectory_json",
        &[seed],
        "trajectory.json",
        &dir,
        Box::new(|path| {
            if let Ok(trajectory) = Trajectory::read(path.parent().unwrap()) {
                let _ = trajectory.human();
                for f in [0, trajectory.t1, trajectory.t2, trajectory.frames.saturating_sub(1)] {
                    if f < trajectory.frames {
                        let _ = trajectory.object_pose(f);
                    }
                }
                let _ = trajectory.grasp_segment().count();
            }
        }),
    );
}

/// A DP3 zarr dataset as DemoGen writes it, with its `point_cloud` array's metadata or first chunk
/// mutated; reading it must not panic.
#[test]
fn fuzz_zarr() {
    use vm_engine::demogen::zarr::{Dp3Shape, Dp3Writer, read_dp3};
    let make = |dir: &Path| {
        let _ = std::fs::remove_dir_all(dir);
        std::fs::create_dir_all(dir).unwrap();
        let shape = Dp3Shape { zstd_level: 3, frames: 6, points: 8, state: 4, action: 4 };
        let mut writer = Dp3Writer::create(dir, shape).unwrap();
        let values = |n: usize| (0..n).map(|k| (k as f32 * 0.37).sin()).collect::<Vec<f32>>();
        for _ in 0..2 {
            writer.push_episode(&values(3 * 8 * 3), &values(3 * 4), &values(3 * 4)).unwrap();
        }
        writer.finish().unwrap();
    };
    for (name, file) in [("zarr_metadata", ".zarray"), ("zarr_chunk", "0.0.0")] {
        let dir = work(name);
        make(&dir);
        let array = dir.join("data/point_cloud");
        let seed_path = array.join(file);
        assert!(seed_path.is_file(), "{} (the layout the writer uses)", seed_path.display());
        assert_eq!(read_dp3(&dir).unwrap().episode_ends, vec![3, 6]);
        fuzz(
            name,
            &[read(&seed_path)],
            file,
            &array,
            Box::new(|path| {
                let _ = read_dp3(path.parent().unwrap().parent().unwrap().parent().unwrap());
            }),
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
