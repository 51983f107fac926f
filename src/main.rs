//! The `vm-engine` command line: parse, call the library, print. No logic lives here.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use vm_engine::bench::{self, BenchConfig};
use vm_engine::{Backend, BackendChoice};

/// `print!` for a command's results: when stdout's reader has gone (`| head`), the process ends
/// quietly with 141 (a shell's status for SIGPIPE) after removing unfinished outputs, instead of
/// panicking as `print!` does.
macro_rules! out {
    ($($arg:tt)*) => { write_stdout(format_args!($($arg)*)) };
}

/// `println!` with [`out!`]'s handling of a closed stdout.
macro_rules! outln {
    () => { write_stdout(format_args!("\n")) };
    ($($arg:tt)*) => { write_stdout(format_args!("{}\n", format_args!($($arg)*))) };
}

fn write_stdout(text: std::fmt::Arguments) {
    use std::io::Write;
    if let Err(e) = std::io::stdout().lock().write_fmt(text) {
        if e.kind() != std::io::ErrorKind::BrokenPipe {
            eprintln!("vm-engine: writing to stdout: {e}");
        }
        vm_engine::interrupt::exit_cleanly(if e.kind() == std::io::ErrorKind::BrokenPipe { 141 } else { 74 });
    }
}

#[derive(Parser)]
#[command(
    name = "vm-engine",
    version,
    about = "Dexterous robot hands from human RGB videos: the VideoManip pipeline as a GPU-compute engine"
)]
struct Cli {
    /// Where kernels run: auto (hardware GPU, else software Vulkan, else CPU), gpu, or cpu.
    #[arg(long, global = true, env = "VM_BACKEND", default_value = "auto")]
    backend: String,
    /// More log lines on stderr: -v the backend choice and other notes, -vv debugging, -vvv
    /// everything (`VM_LOG`, a tracing filter such as `info,vm_engine=debug`, overrides).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Errors only on stderr: no warnings, no progress.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole pipeline: grasp videos → reconstruct → retarget → ContactOpt → grasps → DRO →
    /// disturbance checks, task videos → DemoGen → DP3 → rollouts, the paper's ablations, and a
    /// report (report.md, report.json, pictures/). Re-running on the same folder skips every
    /// stage whose inputs and settings are unchanged, so a stopped run resumes.
    Run {
        /// The run config (TOML; every key optional, defaults from --print-config) [default: the
        /// bundled default].
        config: Option<PathBuf>,
        /// The run folder.
        #[arg(long, required_unless_present = "print_config")]
        out: Option<PathBuf>,
        /// Print the documented default config and exit.
        #[arg(long)]
        print_config: bool,
    },
    /// Parameter sweeps: every combination of a grid of config keys, one run each; `--shard
    /// I/N` runs one part of it (a cluster job array), `sweep merge` gathers the parts.
    Sweep {
        #[command(subcommand)]
        command: SweepCommand,
    },
    /// DRO grasp synthesis: train a model on grasp sets, predict grasps for objects.
    #[cfg(feature = "learn")]
    Grasp {
        #[command(subcommand)]
        command: GraspCommand,
    },
    /// DP3 policies: train one on a DemoGen (or DP3) zarr dataset.
    #[cfg(feature = "learn")]
    Policy {
        #[command(subcommand)]
        command: PolicyCommand,
    },
    /// Grasp sets: generate a labelled test set.
    Grasps {
        #[command(subcommand)]
        command: GraspsCommand,
    },
    /// Run every grasp of a grasp-set file through a disturbance protocol (the hand holds the
    /// object, forces push it); print per-object success rates and trials per second.
    EvalGrasps {
        /// Bundled hand name or hand.toml [default: the hand the grasp file names].
        #[arg(long)]
        hand: Option<String>,
        /// Objects the grasps name: bundled names, YCB folders (model.urdf + collision_vhacd.obj)
        /// or mesh files; a grasp's `object` is the bundled name or the folder's or file's stem.
        /// Grasps that name their own `mesh` (grasps from videos) need none; bundled objects the
        /// grasps name are found without it too.
        #[arg(long, num_args = 1..)]
        objects: Vec<String>,
        /// The grasp-set file (format in the README).
        #[arg(long)]
        grasps: PathBuf,
        /// videomanip, dro, gendexgrasp, or a protocol TOML file.
        #[arg(long, default_value = "videomanip")]
        protocol: String,
        /// Contact points on the hand.
        #[arg(long, default_value_t = vm_engine::sim::CONTACT_POINTS)]
        points: usize,
        /// Write per-grasp results (and rates) as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Also record each trial's object path (one position per control step) in the JSON.
        #[arg(long, requires = "json")]
        curves: bool,
        /// Chart the success rate per object as a PNG here.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Write a PNG of one capture frame: depth colour map (or RGB), mask tints, hand keypoints.
    Render {
        /// The capture folder.
        dir: PathBuf,
        /// Frame number.
        #[arg(long, default_value_t = 0)]
        frame: usize,
        /// Show the RGB frame underneath instead of depth.
        #[arg(long)]
        rgb: bool,
        /// Output PNG.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Pictures: a grasp with its object, a simulated trial, a trajectory frame, a capture's
    /// contact sheet (PNG; hand points touching the object green, inside it red).
    View {
        #[command(subcommand)]
        command: ViewCommand,
    },
    /// The bundled objects: list them, or export one as OBJ.
    Objects {
        /// Export this object's mesh (metres, z up, resting on z = 0).
        #[arg(long, value_name = "NAME", requires = "output")]
        export: Option<String>,
        /// Output OBJ file for --export.
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// Print the list as a JSON array of records instead of a table.
        #[arg(long, conflicts_with = "export")]
        json: bool,
        /// Write this object (a bundled name or a closed mesh file, e.g. a reconstructed
        /// object.obj) as a URDF object folder in --output: model.urdf, textured.obj and its convex
        /// parts as collision_vhacd.obj, for pybullet or IsaacGym (and --objects here).
        #[arg(long, value_name = "NAME|MESH", requires = "output", conflicts_with_all = ["export", "json"])]
        urdf: Option<String>,
        /// With --urdf: the object's mass, kg [default: a bundled object's own; required for a mesh file].
        #[arg(long, requires = "urdf")]
        mass: Option<f64>,
    },
    /// DemoGen: one reconstructed, retargeted manipulation → N demonstrations for new object
    /// placements (translations and turns about gravity), written as a DP3 zarr dataset.
    Demogen {
        /// Trajectory folder (from reconstruct): the object's poses and mesh.
        trajectory: PathBuf,
        /// Retarget output folder (robot_q.npy): the hand per frame.
        #[arg(long)]
        robot: PathBuf,
        /// Bundled hand name or hand.toml (the one retargeted onto).
        #[arg(long, default_value = "leap")]
        hand: String,
        /// A target object (bundled name or mesh file) for two-object tasks (default: the
        /// trajectory's reconstructed target, if it has one).
        #[arg(long)]
        target: Option<String>,
        /// Where the target stands: x,y (m) and optionally its turn about gravity (degrees).
        #[arg(long, value_delimiter = ',', requires = "target", allow_hyphen_values = true)]
        target_at: Vec<f64>,
        /// Segment frames instead of finding them: skill-1 start (with a target also motion-2
        /// start and skill-2 start).
        #[arg(long, value_delimiter = ',')]
        segments: Vec<usize>,
        /// Demos to generate.
        #[arg(long, default_value_t = 1000)]
        n: usize,
        /// Half range of the object's placement in x and y, m.
        #[arg(long, default_value_t = 0.1)]
        range: f64,
        /// Half range of the object's turn about gravity, degrees.
        #[arg(long, default_value_t = 30.0)]
        yaw_range_deg: f64,
        /// Half ranges for the target (x–y m, turn degrees); default: as the object's.
        #[arg(long, value_delimiter = ',')]
        target_range: Vec<f64>,
        /// An even grid (n a square, a fourth power with a target) instead of random draws.
        #[arg(long)]
        grid: bool,
        /// Placements as any rigid transforms instead: a JSON array of {"object": 4×4 rows,
        /// "target": 4×4 rows (optional)}, world frame (--n, --range and --grid then unused).
        #[arg(long, conflicts_with = "grid")]
        placements: Option<PathBuf>,
        /// Seed of the placements and the clouds.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Motion re-planning: stepped (DemoGen's, 1.5 cm vertical steps) or linear.
        #[arg(long, default_value = "stepped")]
        planner: String,
        /// Actions: delta (6-D wrist step), delta-fingers (step + finger joints) or absolute.
        #[arg(long, default_value = "delta-fingers")]
        actions: String,
        /// Points per cloud: object, target, hand.
        #[arg(long, value_delimiter = ',', default_values_t = [384usize, 128, 512])]
        points: Vec<usize>,
        /// zstd level of the zarr chunks (1 to 9; DP3's own files use 3).
        #[arg(long, default_value_t = 1)]
        zstd_level: u8,
        /// Also write a PNG contact sheet of the first demos (rows) at a few frames (columns).
        #[arg(long)]
        strip: Option<PathBuf>,
        /// The task's success tests: a task TOML (in the trajectory's mesh frames) or the
        /// synthetic capture the trajectory was reconstructed from (its scene's task). Checked
        /// on the source and on every demo, and stored in the zarr's attributes.
        #[arg(long)]
        task: Option<PathBuf>,
        /// Output zarr folder.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Make a synthetic capture bundle with ground truth (truth/) from a scene.
    Synth {
        /// Scene file (datasets/scenes/*.toml) or bundled scene name.
        #[arg(required_unless_present = "all")]
        scene: Option<String>,
        /// Every bundled scene, each into OUTPUT/NAME. A scene whose bundle there is complete and
        /// was made from the same scene, seed, backend and engine version is kept, so an
        /// interrupted run finishes the rest.
        #[arg(long, conflicts_with = "scene")]
        all: bool,
        /// With --all: remake every bundle, also those that are up to date.
        #[arg(long, requires = "all")]
        force: bool,
        /// Output folder (replaced if it is a capture bundle).
        #[arg(short, long)]
        output: PathBuf,
        /// Seed instead of the scene's own.
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Reconstruct a capture: hand and object trajectory, scale, gravity frame, grasp segment.
    Reconstruct {
        /// The capture folder.
        capture: PathBuf,
        /// Output trajectory folder.
        #[arg(short, long)]
        output: PathBuf,
        /// t1: the hand's surface this close to the object, metres.
        #[arg(long, default_value_t = 0.008)]
        t1_distance: f64,
    },
    /// Retarget a trajectory's human hand onto a robot hand (position mode, or a dex-retargeting
    /// YAML config).
    Retarget {
        /// Trajectory folder (from reconstruct; reads hand_joints.npy).
        trajectory: PathBuf,
        /// Bundled hand name (leap, inspire) or a hand.toml.
        #[arg(long, default_value = "leap", conflicts_with = "config")]
        hand: String,
        /// A dex-retargeting YAML config instead of a hand.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the config's urdf_path is relative to (default: the config's folder).
        #[arg(long, requires = "config")]
        urdf_dir: Option<PathBuf>,
        /// Scale the human hand by this about its wrist (default: robot size / human size).
        #[arg(long)]
        scaling: Option<f64>,
        /// Output folder.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Refine the grasp of every frame of [t1, t2] of a trajectory with ContactOpt (on the fitted
    /// human hand, or with --robot on a retargeted robot hand's joints); print before/after
    /// penetration and contact gaps. On a hardware GPU (or with --backend gpu) all frames step in
    /// one lockstep batch.
    Contactopt {
        /// Trajectory folder (from reconstruct).
        trajectory: PathBuf,
        /// Output folder.
        #[arg(short, long)]
        output: PathBuf,
        /// A retargeted robot trajectory folder (from retarget on the same trajectory): refine
        /// the robot's joints instead of the human hand's.
        #[arg(long)]
        robot: Option<PathBuf>,
        /// The robot hand (bundled name or hand.toml), with --robot [default: the robot the
        /// robot trajectory names].
        #[arg(long, requires = "robot")]
        hand: Option<String>,
        /// Contact targets predicted elsewhere: a folder with object_points.npy, object_contact.npy
        /// and optionally hand_contact.npy (see the README); default: the built-in estimate.
        #[arg(long)]
        targets: Option<PathBuf>,
        /// Proximity (metres) the built-in estimate takes for contact.
        #[arg(long, default_value_t = 0.01)]
        reach: f64,
        /// Adam iterations per restart.
        #[arg(long, default_value_t = 250)]
        iterations: usize,
        /// Restarts.
        #[arg(long, default_value_t = 8)]
        restarts: usize,
    },
    /// Evaluate stages against ground truth.
    Eval {
        #[command(subcommand)]
        command: EvalCommand,
    },
    /// Capture bundles: check one.
    Capture {
        #[command(subcommand)]
        command: CaptureCommand,
    },
    /// Robot hands: inspect a URDF, place its surface points.
    Robot {
        #[command(subcommand)]
        command: RobotCommand,
    },
    /// Print the chosen backend, the adapter, and the limits and features the kernels use.
    Info,
    /// Time every kernel on the CPU twin and (if any) the GPU, side by side.
    Bench {
        /// Print the table as a JSON array of records instead.
        #[arg(long)]
        json: bool,
        /// Also write the JSON records to this file (atomically).
        #[arg(long, value_name = "FILE")]
        output: Option<PathBuf>,
        /// Run only kernels whose name contains this.
        #[arg(long, value_name = "NAME")]
        filter: Option<String>,
        /// A smoke run: every benchmark once, on its smallest shape (its figures are not
        /// measurements; for checking that the benchmarks work).
        #[arg(long)]
        quick: bool,
    },
}

#[derive(Subcommand)]
enum SweepCommand {
    /// Run the points of a sweep file (all, or one shard's) into OUT/points/.
    Run {
        /// The sweep file (TOML: base, [set], [grid]; see the README).
        sweep: PathBuf,
        /// The sweep folder (shards of one sweep share it; each writes only its points).
        #[arg(long)]
        out: PathBuf,
        /// Only this shard: I/N, I from 0 to N-1 (a Slurm array's task id and count).
        #[arg(long)]
        shard: Option<vm_engine::run::sweep::Shard>,
    },
    /// Gather every point's metrics into OUT/sweep.csv and a chart of one metric (OUT/sweep.png).
    Merge {
        /// The sweep folder.
        out: PathBuf,
        /// The metric charted [default: the first in the table].
        #[arg(long)]
        metric: Option<String>,
    },
}

#[derive(Subcommand)]
enum EvalCommand {
    /// The chain from a video to a robot grasp on synthesised scenes: per scene and seed,
    /// synth → reconstruct → retarget → (robot ContactOpt) → grasp at t2 → disturbance check;
    /// prints per object the success rate of the truth, raw, placed and contactopt grasps.
    Grasps {
        /// Only these scenes (bundled names or scene files; default: the bundled grasp-only
        /// scenes, one per object category).
        scenes: Vec<String>,
        /// Bundled hand name or hand.toml.
        #[arg(long, default_value = "inspire")]
        hand: String,
        /// Seeds per scene (independent sensor noise).
        #[arg(long, default_value_t = 1)]
        seeds: usize,
        /// videomanip, dro, gendexgrasp, or a protocol TOML file.
        #[arg(long, default_value = "videomanip")]
        protocol: String,
        /// Folder for every video's files (kept).
        #[arg(long, default_value = "target/eval-grasps")]
        work: PathBuf,
        /// Also write the report (rows, overall, every video) as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Reconstruction options as JSON (missing fields take their defaults).
        #[arg(long)]
        recon_options: Option<PathBuf>,
    },
    /// The seven task scenes (or those named) through synth → reconstruct → retarget →
    /// DemoGen source; prints per scene whether its task is done on the source and not done
    /// with the target moved 10 cm, and the target's reconstruction error.
    Tasks {
        /// Only these scenes (bundled names or scene files with a [task]).
        scenes: Vec<String>,
        /// Bundled hand name or hand.toml.
        #[arg(long, default_value = "leap")]
        hand: String,
        /// Folder for the captures, trajectories and robot trajectories (kept).
        #[arg(long, default_value = "target/eval-tasks")]
        work: PathBuf,
        /// Also write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Synthesize every bundled scene (or those named), reconstruct it and print errors
    /// against its truth, with medians over scenes.
    Recon {
        /// Only these scenes (bundled names or scene files).
        scenes: Vec<String>,
        /// Folder for the synthesized captures (kept).
        #[arg(long, default_value = "target/eval-recon")]
        work: PathBuf,
        /// Also write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Reconstruction options as JSON (the `options` of a trajectory.json; missing fields
        /// take their defaults).
        #[arg(long)]
        options: Option<PathBuf>,
    },
    /// Retarget smooth synthetic human motion (and the truth joints of synthesized captures in
    /// --captures) onto the bundled hands; print per-finger keypoint errors, limit violations and
    /// joint jumps.
    Retarget {
        /// Folders of synthesized captures (each with truth/hand_joints.npy).
        #[arg(long)]
        captures: Vec<PathBuf>,
        /// Scaling factor (default: each hand's robot / human size).
        #[arg(long)]
        scaling: Option<f64>,
        /// Temporal regulariser weight (default: the solver's).
        #[arg(long)]
        temporal_weight: Option<f64>,
        /// Cold starts per frame for the optimality gap (fast, varied motion; position, vector
        /// and DexPilot objectives); 0 leaves the gap table out.
        #[arg(long, default_value_t = 24)]
        gap_starts: u64,
        /// Also write the reports and gaps as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Damage every bundled scene's true grasp (1–2 cm wrist offsets; pushes 5–10 mm into the
    /// object), refine it with ContactOpt (true and estimated targets) and print before/after
    /// penetration and contact gaps.
    Contactopt {
        /// Only these scenes (bundled names or scene files).
        scenes: Vec<String>,
        /// Damaged grasps of each kind per scene.
        #[arg(long, default_value_t = 2)]
        cases: usize,
        /// Adam iterations per restart.
        #[arg(long, default_value_t = 250)]
        iterations: usize,
        /// Restarts.
        #[arg(long, default_value_t = 8)]
        restarts: usize,
        /// Also write the cases as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[cfg(feature = "learn")]
#[derive(Subcommand)]
enum PolicyCommand {
    /// Train DP3 on a zarr dataset (ours, DemoGen's or DP3's); resumes from the checkpoint in
    /// OUTPUT if there is one (same sizes), writing one every --checkpoint-every steps.
    Train {
        /// The zarr dataset.
        data: PathBuf,
        /// Network widths: small (the 2-core CPU default), simple (SimpleDP3) or dp3.
        #[arg(long, default_value = "small")]
        size: String,
        /// Steps to train to (counting a resumed run's).
        #[arg(long, default_value_t = 2000)]
        steps: u64,
        /// Windows per step.
        #[arg(long, default_value_t = 128)]
        batch: usize,
        /// Learning rate after warm-up.
        #[arg(long, default_value_t = 1e-4)]
        learning_rate: f64,
        /// Warm-up steps.
        #[arg(long, default_value_t = 500)]
        warmup: u64,
        /// Horizon, observation steps, action steps.
        #[arg(long, value_delimiter = ',', default_values_t = [8usize, 2, 5])]
        window: Vec<usize>,
        /// Steps between checkpoints.
        #[arg(long, default_value_t = 200)]
        checkpoint_every: u64,
        /// Seed of the weights, batches and noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output policy folder.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Roll a trained policy out in closed loop on its task from new placements, all episodes
    /// together, and print the success table (the scene is the DemoGen source the policy's
    /// dataset carried).
    Eval {
        /// The policy folder.
        policy: PathBuf,
        /// The task's success tests: a task TOML or the synthetic capture (default: the task
        /// the dataset was generated with).
        #[arg(long)]
        task: Option<PathBuf>,
        /// Evaluation placements.
        #[arg(long, default_value_t = 10)]
        placements: usize,
        /// Half range of the grasped object's placement in x and y, m (default: the dataset's).
        #[arg(long)]
        range: Option<f64>,
        /// Half range of the target's placement in x and y, m (default: the dataset's).
        #[arg(long)]
        target_range: Option<f64>,
        /// Half range of both objects' turn about gravity, degrees (default: the dataset's).
        #[arg(long)]
        yaw_range_deg: Option<f64>,
        /// Seed of the placements and the denoising noise. The placements come from another
        /// stream than DemoGen's, so they are not the training demos'.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also write a PNG of the rolled-out episodes seen from above.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Also write the rows as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[cfg(feature = "learn")]
#[derive(Subcommand)]
enum GraspCommand {
    /// Train a DRO model on grasp sets (grasps labelled "bad" left out); resumes from the
    /// checkpoint in OUTPUT if there is one, writing it after every epoch.
    Train {
        /// Grasp-set files (all of one hand).
        #[arg(required = true)]
        grasps: Vec<PathBuf>,
        /// The hand the grasps are of (bundled name or hand.toml), as the sets name it.
        #[arg(long, default_value = "inspire")]
        hand: String,
        /// Train only on grasps with these labels (comma-separated; default: every grasp not
        /// labelled bad). `eval grasps` labels each video's grasps by variant: contactopt, raw,
        /// placed, human_contactopt, truth.
        #[arg(long, value_delimiter = ',')]
        label: Vec<String>,
        /// The small network (256 + 256 points, 64-wide), which trains on a CPU in minutes,
        /// instead of DRO's (512 + 512 points, 512-wide).
        #[arg(long)]
        small: bool,
        /// How the network sees the robot's start: `wrist` (its rotation taken out, so that a
        /// random start at prediction is a cloud training has seen) or `centred` (DRO's: the
        /// start's rotation tells where to approach from; needs grasps from every side).
        #[arg(long, default_value = "wrist", value_parser = ["wrist", "centred"])]
        robot_input: String,
        /// Epochs in all (a resumed run continues to this many).
        #[arg(long, default_value_t = 200)]
        epochs: usize,
        /// Grasps per step.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Adam's learning rate (the peak of a cosine schedule).
        #[arg(long, default_value_t = 1e-4)]
        learning_rate: f64,
        /// `constant` (DRO's) or `cosine` (down to 1 % of the rate at the last epoch: for
        /// short runs at a higher rate).
        #[arg(long, default_value = "constant", value_parser = ["constant", "cosine"])]
        schedule: String,
        /// Seed of the weights and the draws.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Model folder.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Predict grasps for objects with a trained model; writes a grasp set eval-grasps reads.
    Predict {
        /// Model folder (from grasp train).
        model: PathBuf,
        /// Objects: bundled names or mesh files (metres, object frame).
        #[arg(long, required = true, value_delimiter = ',')]
        objects: Vec<String>,
        /// Grasps per object.
        #[arg(long, default_value_t = 100)]
        count: usize,
        /// Grasps per network batch.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Seed of the starts and latents.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output grasp-set file.
        #[arg(short, long)]
        output: PathBuf,
    },
}

#[derive(Subcommand)]
enum GraspsCommand {
    /// Grasp-set entries from a reconstructed video: the robot hand at the stable grasp frame
    /// (t2) with the reconstructed object mesh, its pose and mass; placed so that it starts
    /// clear of the object with the fingers closed onto it (unless --as-is).
    FromVideo {
        /// Trajectory folder (from reconstruct).
        trajectory: PathBuf,
        /// Joints from a retarget output folder (robot_q.npy).
        #[arg(long, required_unless_present = "contactopt")]
        robot: Option<PathBuf>,
        /// Joints from a `contactopt --robot` output folder (robot_q_opt.npy); with --robot too,
        /// ContactOpt's joints are placed first and the retargeted ones where the squeeze settles
        /// no placement of them.
        #[arg(long)]
        contactopt: Option<PathBuf>,
        /// Bundled hand name or hand.toml (the one retargeted onto).
        #[arg(long, default_value = "leap")]
        hand: String,
        /// Frames to take (default: t2).
        #[arg(long, value_delimiter = ',')]
        frames: Vec<usize>,
        /// Keep the joints as they are (no back-off, no closing onto the object).
        #[arg(long)]
        as_is: bool,
        /// Place only (back off, open, close onto the object): no squeeze check or search.
        #[arg(long, conflicts_with = "as_is")]
        no_settle: bool,
        /// The protocol whose squeeze settles the placement (videomanip, dro, gendexgrasp, or a
        /// protocol TOML file).
        #[arg(long, default_value = "videomanip")]
        protocol: String,
        /// The object's name in the set (default: the trajectory folder's name).
        #[arg(long)]
        name: Option<String>,
        /// A label for the entries.
        #[arg(long)]
        label: Option<String>,
        /// Add to this grasp-set file if it exists (same hand) instead of replacing it.
        #[arg(long)]
        append: bool,
        /// Output grasp-set file.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Place every grasp of a set on its object as video grasps are (back off out of the
    /// object, open the fingers clear, close them onto it; with --settle, also search nearby
    /// wrist poses until the protocol's squeeze settles): for predicted or imported grasps.
    Place {
        /// Bundled hand name or hand.toml, the set's hand or its mirror image [default: the hand
        /// the grasp file names].
        #[arg(long)]
        hand: Option<String>,
        /// The grasp-set file.
        #[arg(long)]
        grasps: PathBuf,
        /// Objects the grasps name (as eval-grasps takes them).
        #[arg(long, num_args = 1..)]
        objects: Vec<String>,
        /// Also search wrist poses near each grasp until this protocol's squeeze settles it
        /// (videomanip, dro, gendexgrasp or a protocol TOML file).
        #[arg(long)]
        settle: Option<String>,
        /// Write each grasp's placement report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Output grasp-set file.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// A labelled test set (good, marginal, bad) of palm approaches with fingers closed to
    /// contact, on each object.
    Generate {
        /// Bundled hand name or hand.toml.
        #[arg(long, default_value = "leap")]
        hand: String,
        /// Objects (as eval-grasps takes them).
        #[arg(long, num_args = 1.., required = true)]
        objects: Vec<String>,
        /// Grasps per object.
        #[arg(long, default_value_t = 40)]
        count: usize,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output grasp-set file.
        #[arg(short, long)]
        output: PathBuf,
    },
}

/// One grasp of a grasp set, as `view grasp` and `view trial` take it.
#[derive(clap::Args)]
struct GraspPick {
    /// The grasp-set file.
    grasps: PathBuf,
    /// Which grasp (0-based).
    #[arg(long, default_value_t = 0)]
    index: usize,
    /// Objects the grasps name, as eval-grasps takes them.
    #[arg(long, num_args = 1..)]
    objects: Vec<String>,
    /// Bundled hand name or hand.toml [default: the hand the grasp file names].
    #[arg(long)]
    hand: Option<String>,
}

impl GraspPick {
    /// The grasp: its record, the hand (on the side the set names), the object's mesh and mass,
    /// and the hand's configuration. Errors name the grasp file.
    fn load(
        &self,
    ) -> anyhow::Result<(
        vm_engine::sim::grasps::GraspRecord,
        vm_engine::robot::Hand,
        vm_engine::geom::TriMesh,
        Option<f64>,
        Vec<f64>,
    )> {
        let set = vm_engine::sim::grasps::GraspSet::read(&self.grasps)?;
        let (hand, _) = hand_for_set(self.hand.as_deref(), &set.hand, &self.grasps)?;
        let (mesh, mass) = vm_engine::view::grasp_object(&set, &self.grasps, self.index, &self.objects)?;
        let record = set.grasps[self.index].clone();
        let q = record.configuration(&hand.model, self.index, &self.grasps)?;
        Ok((record, hand, mesh, mass, q))
    }
}

#[derive(Subcommand)]
enum ViewCommand {
    /// One grasp of a grasp set: the hand and the object from several sides.
    Grasp {
        #[command(flatten)]
        pick: GraspPick,
        /// Views, 1 to 8 (the fourth from above).
        #[arg(long, default_value_t = 4)]
        views: usize,
        /// Pixels per view (square).
        #[arg(long, default_value_t = 360)]
        size: u32,
        /// Output PNG.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// One grasp of a grasp set simulated under a protocol: a sheet of the start, the squeeze and
    /// each push, and optionally an animated GIF of the whole trial.
    Trial {
        #[command(flatten)]
        pick: GraspPick,
        /// videomanip, dro, gendexgrasp, or a protocol TOML file.
        #[arg(long, default_value = "videomanip")]
        protocol: String,
        /// Contact points on the hand (as eval-grasps' --points: the same trial).
        #[arg(long, default_value_t = vm_engine::sim::CONTACT_POINTS)]
        points: usize,
        /// Camera azimuth about +z, degrees [default: the side that sees most of the object].
        #[arg(long, allow_negative_numbers = true)]
        azimuth: Option<f64>,
        /// Camera elevation, degrees.
        #[arg(long, default_value_t = 25.0, allow_negative_numbers = true)]
        elevation: f64,
        /// Pixels per picture (square).
        #[arg(long, default_value_t = 300)]
        size: u32,
        /// Also write an animated GIF of the trial here.
        #[arg(long)]
        gif: Option<PathBuf>,
        /// Also chart the object's path (mm from the squeezed pose per step) as a PNG here.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// GIF: one frame every this many control steps.
        #[arg(long, default_value_t = 10)]
        every: usize,
        /// Output PNG (the key frames).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// A reconstructed trajectory's frame (the object and the fitted human hand, and the robot
    /// hand with --robot) from several sides, or every k-th frame from one side.
    Frame {
        /// Trajectory folder (from reconstruct).
        trajectory: PathBuf,
        /// A retarget or ContactOpt output folder (robot_q.npy): draw the robot hand.
        #[arg(long)]
        robot: Option<PathBuf>,
        /// With --robot: also draw the human hand.
        #[arg(long)]
        human: bool,
        /// The frame [default: the grasp segment's last frame, t2].
        #[arg(long, conflicts_with = "every")]
        frame: Option<usize>,
        /// A contact sheet of every k-th frame from one side instead.
        #[arg(long)]
        every: Option<usize>,
        /// Views of the one frame, 1 to 8.
        #[arg(long, default_value_t = 4)]
        views: usize,
        /// Pixels per picture (square).
        #[arg(long, default_value_t = 300)]
        size: u32,
        /// Bundled hand name or hand.toml [default: the hand the robot trajectory names].
        #[arg(long)]
        hand: Option<String>,
        /// Output PNG.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// A chart of a retargeted hand's finger joints over the frames.
    Joints {
        /// A retarget or ContactOpt output folder (robot_q.npy).
        robot: PathBuf,
        /// The trajectory it came from: mark the grasp segment t1..t2.
        #[arg(long)]
        trajectory: Option<PathBuf>,
        /// Output PNG.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// A capture's contact sheet: every k-th frame as `render` draws it, in a grid.
    Capture {
        /// The capture folder.
        dir: PathBuf,
        /// One frame in this many.
        #[arg(long, default_value_t = 10)]
        every: usize,
        /// Pictures per row.
        #[arg(long, default_value_t = 4)]
        columns: usize,
        /// Show the RGB frames underneath instead of depth.
        #[arg(long)]
        rgb: bool,
        /// Output PNG.
        #[arg(short, long)]
        output: PathBuf,
    },
}

#[derive(Subcommand)]
enum CaptureCommand {
    /// Read every file of a capture bundle; print a summary or every problem (file, frame, what).
    Check {
        /// The capture folder (with capture.toml).
        dir: PathBuf,
    },
}

#[derive(Subcommand)]
enum RobotCommand {
    /// Print the kinematic tree, degrees of freedom, joints with limits and mimic relations,
    /// links with geometry counts, and mass.
    Info {
        /// The URDF file.
        urdf: PathBuf,
        /// Where `package://NAME/...` paths point: NAME=DIR (repeatable).
        #[arg(long = "package", value_name = "NAME=DIR")]
        packages: Vec<String>,
        /// Add the 6-DoF floating wrist in front of the root.
        #[arg(long)]
        floating_wrist: bool,
    },
    /// Sample the hand's surface points, place them at a configuration, write a PLY (x y z nx ny nz).
    Points {
        /// The URDF file.
        urdf: PathBuf,
        /// Joint values: name=value,... (radians, metres); joints not named are 0, clamped.
        #[arg(long, value_name = "NAME=VALUE,...", default_value = "")]
        q: String,
        /// Output PLY file.
        #[arg(short, long)]
        output: PathBuf,
        /// Number of points (farthest-point sampled).
        #[arg(long, default_value_t = 512)]
        count: usize,
        /// Sample collision geometry instead of visual geometry.
        #[arg(long)]
        collision: bool,
        /// Where `package://NAME/...` paths point: NAME=DIR (repeatable).
        #[arg(long = "package", value_name = "NAME=DIR")]
        packages: Vec<String>,
        /// Add the 6-DoF floating wrist in front of the root.
        #[arg(long)]
        floating_wrist: bool,
    },
}

fn parse_joint_values(text: &str) -> anyhow::Result<std::collections::BTreeMap<String, f64>> {
    let mut values = std::collections::BTreeMap::new();
    for entry in text.split(',').map(str::trim).filter(|e| !e.is_empty()) {
        let (name, value) = entry.split_once('=').with_context(|| format!("--q {entry:?}: expected NAME=VALUE"))?;
        let value: f64 = value.trim().parse().with_context(|| format!("--q {entry:?}: {value:?} is not a number"))?;
        let _ = values.insert(name.trim().to_string(), value);
    }
    Ok(values)
}

fn load_options(packages: &[String], floating_wrist: bool) -> anyhow::Result<vm_engine::robot::LoadOptions> {
    let mut options = vm_engine::robot::LoadOptions { floating_wrist, ..Default::default() };
    for entry in packages {
        let (name, dir) = entry.split_once('=').with_context(|| format!("--package {entry:?}: expected NAME=DIR"))?;
        let _ = options.packages.insert(name.to_string(), PathBuf::from(dir));
    }
    Ok(options)
}

/// The hand a file's data is run on: `flag` (a bundled name or hand.toml) if given, else the hand
/// the file names (`file_hand`: a grasp set's `hand`, a robot trajectory's `robot`).
///
/// A flag naming another bundled hand than the file's bundled hand contradicts the file: an error
/// naming both, where running on would fail on the first joint the hands do not share.
fn hand_spec_for_file(flag: Option<&str>, file_hand: &str, file: &std::path::Path) -> anyhow::Result<String> {
    let base = vm_engine::robot::Hand::bundled_base;
    match flag {
        None => Ok(file_hand.to_string()),
        Some(flag) => {
            if let (Some(wanted), Some(given)) = (base(file_hand), base(flag)) {
                anyhow::ensure!(
                    wanted == given,
                    "--hand {flag} contradicts {}: it is for hand {file_hand:?}",
                    file.display()
                );
            }
            Ok(flag.to_string())
        }
    }
}

/// The hand to run a grasp set on ([`hand_spec_for_file`]), on the side the set names (a
/// `leap_left` set runs on the mirrored LEAP); and whether it was mirrored.
fn hand_for_set(
    flag: Option<&str>,
    file_hand: &str,
    file: &std::path::Path,
) -> anyhow::Result<(vm_engine::robot::Hand, bool)> {
    let spec = hand_spec_for_file(flag, file_hand, file)?;
    let hand = vm_engine::robot::Hand::find(&spec)
        .with_context(|| format!("{}: the grasps are for hand {file_hand:?}", file.display()))?;
    Ok(hand.for_hand_named(file_hand))
}

/// Log lines on stderr: warnings and errors by default, more with `-v`, errors only with `-q`;
/// `VM_LOG` (a tracing filter) overrides both. Colour and timestamps only on a terminal: a log
/// redirected to a file or a CI console stays plain text.
fn init_logging(verbose: u8, quiet: bool) {
    use std::io::IsTerminal;
    let level = match (quiet, verbose) {
        (true, _) => "error",
        (false, 0) => "warn",
        (false, 1) => "info",
        (false, 2) => "debug",
        (false, _) => "trace",
    };
    // wgpu's own layers are loud at info and below; they join only at -vvv.
    let filter =
        if verbose >= 3 { level.to_string() } else { format!("{level},wgpu_hal=off,wgpu_core=warn,naga=warn") };
    let filter = tracing_subscriber::EnvFilter::try_from_env("VM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter));
    let terminal = std::io::stderr().is_terminal();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(terminal);
    if terminal {
        builder.init();
    } else {
        builder.without_time().init();
    }
}

fn main() -> anyhow::Result<()> {
    // First, before any thread starts: SIGINT and SIGTERM then stop the process cleanly.
    vm_engine::interrupt::install().context("installing the SIGINT / SIGTERM handling")?;
    let cli = Cli::parse();
    init_logging(cli.verbose, cli.quiet);
    vm_engine::progress::enable(!cli.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()));
    let choice: BackendChoice = cli.backend.parse()?;
    match cli.command {
        #[cfg(feature = "learn")]
        Command::Grasp { command } => run_grasp(command, choice),
        #[cfg(feature = "learn")]
        Command::Policy { command } => run_policy(command, choice),
        Command::Robot { command } => run_robot(&command, choice),
        Command::Objects { urdf: Some(spec), output: Some(output), mass, .. } => {
            let (mesh, own_mass, name) = vm_engine::sim::objects::read_object(&spec)?;
            let mass = mass.or(own_mass).with_context(|| format!("--urdf {spec}: give its mass with --mass KG"))?;
            let stem = std::path::Path::new(&spec).file_stem().and_then(|s| s.to_str()).unwrap_or(&spec);
            let parts = vm_engine::sim::objects::write_object_folder(&mesh, mass, stem, &output)?;
            outln!("{name}: {mass} kg, {parts} convex collision parts -> {}", output.display());
            Ok(())
        }
        Command::Objects { export, output, json, .. } => run_objects(export.as_deref(), output.as_deref(), json),
        Command::Render { dir, frame, rgb, output } => {
            use vm_engine::capture::render::{Base, render_frame};
            let image = render_frame(&dir, frame, if rgb { Base::Rgb } else { Base::Depth })?;
            vm_engine::io::write_png(&output, image.width, image.height, 3, &image.data)?;
            outln!("wrote frame {frame} of {} to {}", dir.display(), output.display());
            Ok(())
        }
        Command::Capture { command: CaptureCommand::Check { dir } } => run_capture_check(&dir),
        Command::View { command } => run_view(command, choice),
        Command::Reconstruct { capture, output, t1_distance } => {
            let backend = Backend::select(choice)?.backend;
            let options = vm_engine::recon::ReconOptions { t1_distance, ..Default::default() };
            let started = std::time::Instant::now();
            let trajectory = vm_engine::recon::reconstruct(&backend, &capture, &options)?;
            trajectory.write(&output)?;
            let flagged = trajectory.per_frame.iter().filter(|r| !r.flags.is_empty()).count();
            outln!(
                "{}: {} frames, scale {:.4} m/unit, t1 {} t2 {}, world from {}, {} frames flagged, {:.1} s -> {}",
                capture.display(),
                trajectory.frames,
                trajectory.scale,
                trajectory.t1,
                trajectory.t2,
                trajectory.world_source,
                flagged,
                started.elapsed().as_secs_f64(),
                output.display()
            );
            if let Some(target) = &trajectory.target {
                let at = target.world_T_target().translation;
                outln!(
                    "target {}: scale {:.4} m/unit, at {:.3}, {:.3}, {:.3} m, IoU {:.2}, depth residual {:.1} mm",
                    target.mesh_file,
                    target.scale,
                    at.x,
                    at.y,
                    at.z,
                    target.iou,
                    1e3 * target.depth_residual
                );
            }
            Ok(())
        }
        Command::Eval { command: EvalCommand::Tasks { scenes, hand, work, json } } => {
            let backend = Backend::select(choice)?.backend;
            let scenes = vm_engine::synth::Scene::find_each(&scenes, vm_engine::synth::Scene::bundled_tasks)?;
            let progress = vm_engine::progress::Progress::new("eval tasks", scenes.len() as u64, "scenes");
            let rows = vm_engine::demogen::scenes::evaluate_all(
                &backend,
                &scenes,
                &hand,
                &work,
                &Default::default(),
                |row| {
                    progress.inc(1);
                    progress.println(format!(
                        "{}: source {} ({}), {:.1} s",
                        row.scene,
                        if row.source_done { "done" } else { "NOT done" },
                        row.measured.join("; "),
                        row.seconds
                    ))
                },
            )?;
            drop(progress);
            out!("{}", vm_engine::demogen::scenes::table(&rows));
            if let Some(path) = json {
                vm_engine::io::write_json(&path, &rows)?;
            }
            Ok(())
        }
        Command::Eval { command: EvalCommand::Recon { scenes, work, json, options } } => {
            let backend = Backend::select(choice)?.backend;
            let scenes = vm_engine::synth::Scene::find_each(&scenes, vm_engine::synth::Scene::bundled)?;
            let options = vm_engine::recon::ReconOptions::load(options.as_deref())?;
            let (rows, reused) = vm_engine::recon::eval::eval_scenes(&backend, &scenes, &work, &options)?;
            if reused > 0 {
                eprintln!(
                    "{reused} of {} scenes kept from an earlier run of this build in {}",
                    rows.len(),
                    work.display()
                );
            }
            out!("{}", vm_engine::recon::eval::format_table(&rows));
            if let Some(path) = json {
                vm_engine::io::write_json(&path, &rows)?;
            }
            Ok(())
        }
        Command::Eval { command: EvalCommand::Grasps { scenes, hand, seeds, protocol, work, json, recon_options } } => {
            let backend = Backend::select(choice)?.backend;
            let scenes = vm_engine::synth::Scene::find_each(&scenes, vm_engine::synth::Scene::bundled_grasps)?;
            let hand_file = vm_engine::robot::Hand::find(&hand)?;
            let options = vm_engine::sim::chain::ChainOptions {
                seeds,
                protocol: vm_engine::sim::Protocol::find(&protocol)?,
                contactopt: vm_engine::contactopt::ContactOptOptions::default(),
                work,
                recon: vm_engine::recon::ReconOptions::load(recon_options.as_deref())?,
            };
            let total = scenes.len() * seeds;
            let mut done = 0;
            let progress = vm_engine::progress::Progress::new("eval grasps", total as u64, "videos");
            let report =
                vm_engine::sim::chain::evaluate_chain(&backend, &hand_file, &hand, &scenes, &options, &mut |video| {
                    done += 1;
                    progress.inc(1);
                    let verdicts: Vec<String> = video
                        .variants
                        .iter()
                        .map(|(k, v)| match v {
                            Ok(r) => format!("{k} {}", r.verdict.as_str()),
                            Err(e) => format!("{k} error ({e})"),
                        })
                        .collect();
                    progress.println(format!(
                        "[{done}/{total}] {} seed {}: {} ({:.1} s)",
                        video.scene,
                        video.seed,
                        verdicts.join(", "),
                        video.seconds
                    ));
                })?;
            drop(progress);
            out!("{}", vm_engine::sim::chain::table(&report));
            if let Some(path) = json {
                vm_engine::io::write_json(&path, &report)?;
            }
            Ok(())
        }
        Command::Eval { command: EvalCommand::Contactopt { scenes, cases, iterations, restarts, json } } => {
            let scenes = vm_engine::synth::Scene::find_each(&scenes, vm_engine::synth::Scene::bundled)?;
            let options = vm_engine::contactopt::ContactOptOptions { iterations, restarts, ..Default::default() };
            let started = std::time::Instant::now();
            let rows = vm_engine::contactopt::eval::eval_grasps(&scenes, &options, cases, 17)?;
            out!("{}", vm_engine::contactopt::eval::table(&rows));
            outln!("{} refinements in {:.1} s", rows.len(), started.elapsed().as_secs_f64());
            if let Some(path) = json {
                vm_engine::io::write_json(&path, &rows)?;
            }
            Ok(())
        }
        Command::Retarget { trajectory, hand, config, urdf_dir, scaling, output } => {
            run_retarget(&trajectory, &hand, config.as_deref(), urdf_dir.as_deref(), scaling, &output)
        }
        Command::Eval { command: EvalCommand::Retarget { captures, scaling, temporal_weight, gap_starts, json } } => {
            run_eval_retarget(&captures, scaling, temporal_weight, gap_starts, json.as_deref())
        }
        Command::Contactopt { trajectory, output, robot, hand, targets, reach, iterations, restarts } => {
            use vm_engine::contactopt::{ContactOptOptions, TargetSource, TrajectoryHand, refine_trajectory};
            let options = ContactOptOptions { iterations, restarts, ..Default::default() };
            let targets = match targets {
                Some(dir) => TargetSource::File(dir),
                None => TargetSource::Estimate { reach },
            };
            let video = vm_engine::recon::Trajectory::read(&trajectory)?;
            let (side_hand, joints) = match &robot {
                Some(dir) => {
                    let joints = vm_engine::retarget::RobotTrajectory::read(dir)?;
                    let spec = hand_spec_for_file(hand.as_deref(), &joints.robot, dir)?;
                    (Some(side_hand_for(&spec, &video, &trajectory)?), Some(joints))
                }
                None => (None, None),
            };
            let hand = match (&side_hand, &joints) {
                (Some(side_hand), Some(joints)) => TrajectoryHand::Robot { model: &side_hand.hand.model, joints },
                _ => TrajectoryHand::Human,
            };
            let (backend, reason) = Backend::select_for_lockstep(choice)?;
            outln!("refining on: {reason}");
            let started = std::time::Instant::now();
            let refined = refine_trajectory(&backend, &video, hand, &options, &targets)?;
            refined.write(&output)?;
            let (before, after) = refined.medians();
            outln!(
                "{} frames refined in {:.1} s; median over frames: max penetration {:.1} -> {:.1} mm, median penetration {:.1} -> {:.1} mm, contact gap {:.1} -> {:.1} mm -> {}",
                refined.frames.len(),
                started.elapsed().as_secs_f64(),
                before.max_penetration_mm,
                after.max_penetration_mm,
                before.median_penetration_mm,
                after.median_penetration_mm,
                before.median_contact_gap_mm,
                after.median_contact_gap_mm,
                output.display()
            );
            Ok(())
        }
        Command::Grasps { command: GraspsCommand::Place { hand, grasps, objects, settle, json, output } } => {
            use vm_engine::sim::video::{VideoPlacement, place_set};
            let set = vm_engine::sim::grasps::GraspSet::read(&grasps)?;
            let (hand_file, mirrored) = hand_for_set(hand.as_deref(), &set.hand, &grasps)?;
            if mirrored {
                eprintln!("{}: hand {:?}: placing with {:?}", grasps.display(), set.hand, hand_file.model.name);
            }
            let sim_hand =
                vm_engine::sim::SimHand::new(&hand_file.model, &hand_file.closing, vm_engine::sim::CONTACT_POINTS)?;
            let loaded = vm_engine::sim::eval::resolve_objects(&set, &grasps, &objects)?;
            let placement = match &settle {
                Some(protocol) => VideoPlacement::Settle(vm_engine::sim::Protocol::find(protocol)?),
                None => VideoPlacement::Place,
            };
            let started = std::time::Instant::now();
            let (placed, reports) = place_set(&sim_hand, &loaded, &set, &grasps, &placement, &output)?;
            placed.write(&output)?;
            if let Some(path) = &json {
                vm_engine::io::write_json(path, &reports)?;
            }
            let ok: Vec<&vm_engine::sim::video::PlacementReport> =
                reports.iter().filter_map(|r| r.outcome.as_ref().ok()).collect();
            let mean = |f: &dyn Fn(&vm_engine::sim::video::PlacementReport) -> f64| {
                ok.iter().map(|r| f(r)).sum::<f64>() / ok.len().max(1) as f64
            };
            let settled = ok.iter().filter(|r| r.settled == Some(true)).count();
            outln!(
                "{} of {} grasps placed in {:.1} s ({} kept as they were: palm not backed out); mean depth before {:.1} mm, after {:.2} mm; wrist backed off {:.1} mm; fingers touching {:.1}{} -> {}",
                ok.len(),
                reports.len(),
                started.elapsed().as_secs_f64(),
                reports.len() - ok.len(),
                1e3 * mean(&|r| r.penetration_before),
                1e3 * mean(&|r| r.penetration_after),
                1e3 * mean(&|r| r.wrist_back_off),
                mean(&|r| r.fingers_touching as f64),
                if settle.is_some() { format!("; {settled} settled") } else { String::new() },
                output.display()
            );
            Ok(())
        }
        Command::Grasps { command: GraspsCommand::Generate { hand, objects, count, seed, output } } => {
            let hand_file = vm_engine::robot::Hand::find(&hand)?;
            let sim_hand =
                vm_engine::sim::SimHand::new(&hand_file.model, &hand_file.closing, vm_engine::sim::CONTACT_POINTS)?;
            let loaded = vm_engine::sim::objects::load_objects(&objects)?;
            let named: Vec<(String, &vm_engine::sim::SimObject)> = loaded.iter().map(|(k, o)| (k.clone(), o)).collect();
            let closed = hand_file.model.configuration(&hand_file.closing)?;
            let set = vm_engine::sim::generate::grasp_set(&sim_hand, &hand, &closed, &named, count, seed)?;
            set.write(&output)?;
            outln!("{} grasps on {} objects -> {}", set.grasps.len(), named.len(), output.display());
            Ok(())
        }
        Command::Grasps {
            command:
                GraspsCommand::FromVideo {
                    trajectory,
                    robot,
                    contactopt,
                    hand,
                    frames,
                    as_is,
                    no_settle,
                    protocol,
                    name,
                    label,
                    append,
                    output,
                },
        } => {
            use vm_engine::sim::video::{JointSource, VideoPlacement, grasps_from_video};
            let side_hand = side_hand_for(&hand, &vm_engine::recon::Trajectory::read(&trajectory)?, &trajectory)?;
            let (hand_file, hand) = (side_hand.hand, side_hand.name);
            let sim_hand =
                vm_engine::sim::SimHand::new(&hand_file.model, &hand_file.closing, vm_engine::sim::CONTACT_POINTS)?;
            let mut joints: Vec<JointSource> = Vec::new();
            if let Some(dir) = &contactopt {
                joints.push(JointSource::read_contactopt(dir)?);
            }
            if let Some(dir) = &robot {
                joints.push(JointSource::read_retargeted(dir)?);
            }
            let name = match name {
                Some(n) => n,
                None => std::path::absolute(&trajectory)?
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or("video")
                    .to_string(),
            };
            let frames = (!frames.is_empty()).then_some(frames.as_slice());
            let placement = match (as_is, no_settle) {
                (true, _) => VideoPlacement::AsIs,
                (false, true) => VideoPlacement::Place,
                (false, false) => VideoPlacement::Settle(vm_engine::sim::Protocol::find(&protocol)?),
            };
            let entries = grasps_from_video(&sim_hand, &trajectory, &joints, frames, &placement, &name, &output)?;
            let source_names = ["contactopt", "robot"];
            let mut set = vm_engine::sim::grasps::GraspSet::for_appending(&output, &hand, append)?;
            for entry in &entries {
                let mut record = entry.record.clone();
                record.label.clone_from(&label);
                set.grasps.push(record);
                match &entry.placement {
                    Some(p) => outln!(
                        "frame {} ({} joints): {}deepest point {:.1} -> {:.1} mm inside, wrist backed off {:.1} mm, {} of {} fingers opened, {} touching, enclosure {:.3}",
                        entry.frame,
                        if joints.len() == 2 { source_names[entry.source] } else { "given" },
                        match (p.settled, p.search_offset) {
                            (Some(true), Some((d, a))) => format!(
                                "settled (wrist moved {:.0} mm, turned {:.0} deg; {} placements tried), ",
                                1e3 * d,
                                a.to_degrees(),
                                p.candidates_tried
                            ),
                            (Some(false), _) => format!("not settled by any of {} placements, ", p.candidates_tried),
                            _ => String::new(),
                        },
                        1e3 * p.penetration_before,
                        1e3 * p.penetration_after,
                        1e3 * p.wrist_back_off,
                        p.fingers_opened,
                        p.fingers,
                        p.fingers_touching,
                        p.enclosure
                    ),
                    None => outln!("frame {}: joints as they are", entry.frame),
                }
            }
            set.write(&output)?;
            outln!("{} grasps ({} in all) -> {}", entries.len(), set.grasps.len(), output.display());
            Ok(())
        }
        Command::EvalGrasps { hand, objects, grasps, protocol, points, json, curves, plot } => {
            let set = vm_engine::sim::grasps::GraspSet::read(&grasps)?;
            // A set of the other hand (`leap_left` for `--hand leap`) runs on the mirror image.
            let (hand_file, mirrored) = hand_for_set(hand.as_deref(), &set.hand, &grasps)?;
            if mirrored {
                eprintln!("{}: hand {:?}: simulating {:?}", grasps.display(), set.hand, hand_file.model.name);
            }
            let sim_hand = vm_engine::sim::SimHand::new(&hand_file.model, &hand_file.closing, points)?;
            let protocol = vm_engine::sim::Protocol::find(&protocol)?;
            let loaded = vm_engine::sim::eval::resolve_objects(&set, &grasps, &objects)?;
            let (backend, reason) = Backend::select_for_lockstep(choice)?;
            outln!("simulating on: {reason}");
            let started = std::time::Instant::now();
            let (outcomes, rates) =
                vm_engine::sim::eval::evaluate(&backend, &sim_hand, &loaded, &set, &grasps, &protocol, curves)?;
            let seconds = started.elapsed().as_secs_f64();
            out!("{}", vm_engine::sim::eval::table(&rates));
            let (total, _, rate) = vm_engine::sim::eval::overall(&rates);
            outln!(
                "{total} trials ({} protocol, {} steps each), {:.1} % success, {:.1} s, {:.1} trials/s",
                protocol.name,
                protocol.total_steps(),
                100.0 * rate,
                seconds,
                total as f64 / seconds
            );
            if let Some(path) = &plot {
                let bars: Vec<(String, f64)> = rates.iter().map(|r| (r.object.clone(), 100.0 * r.rate)).collect();
                let title = format!(
                    "{}: {} protocol, {:.1} % of {total} trials held",
                    grasps.display(),
                    protocol.name,
                    100.0 * rate
                );
                let chart = vm_engine::view::plot::bar_chart(&title, "success %", &bars, 100.0, 640)?;
                vm_engine::io::write_png(path, chart.width, chart.height, 3, &chart.data)?;
            }
            if let Some(path) = json {
                let value = serde_json::json!({ "protocol": protocol, "rates": rates, "grasps": outcomes });
                vm_engine::io::write_json(&path, &value)?;
            }
            Ok(())
        }
        Command::Synth { scene, all, output, seed, force } => {
            run_synth(choice, scene.as_deref(), all, &output, seed, force)
        }
        Command::Info => print_info(&Backend::select(choice)?),
        Command::Demogen {
            trajectory,
            robot,
            hand,
            target,
            target_at,
            segments,
            n,
            range,
            yaw_range_deg,
            target_range,
            grid,
            placements,
            seed,
            planner,
            actions,
            points,
            zstd_level,
            strip,
            task,
            output,
        } => {
            use vm_engine::demogen::{self, ActionForm, PlacementRange, Planner, Sampling, source};
            let video = vm_engine::recon::Trajectory::read(&trajectory)?;
            let robot_trajectory = vm_engine::retarget::RobotTrajectory::read(&robot)?;
            let side_hand = side_hand_for(&hand, &video, &trajectory)?;
            let target = match &target {
                Some(spec) => {
                    let at = match target_at.as_slice() {
                        [x, y] => [*x, *y, 0.0],
                        [x, y, yaw] => [*x, *y, *yaw],
                        _ => anyhow::bail!("--target-at takes x,y or x,y,yaw_deg (got {} values)", target_at.len()),
                    };
                    Some(source::TargetObject {
                        mesh: vm_engine::sim::objects::load_mesh(spec)?,
                        world_T_target: vm_engine::glam::DAffine3::from_translation(vm_engine::glam::DVec3::new(
                            at[0], at[1], 0.0,
                        )) * vm_engine::glam::DAffine3::from_rotation_z(at[2].to_radians()),
                    })
                }
                None => video
                    .target
                    .as_ref()
                    .map(|t| source::TargetObject { mesh: t.mesh.clone(), world_T_target: t.world_T_target() }),
            };
            let task = match &task {
                Some(path) if path.is_dir() => Some(demogen::task::Task::for_capture(path, &video)?),
                Some(path) => Some(demogen::task::Task::load(path)?),
                None => None,
            };
            let [object_points, target_points, hand_points] = points[..] else {
                anyhow::bail!("--points takes object,target,hand counts (got {} values)", points.len());
            };
            let options = source::SourceOptions {
                object_points,
                target_points,
                hand_points,
                seed,
                segmentation: if segments.is_empty() {
                    source::Segmentation::default()
                } else {
                    source::Segmentation::Frames(segments)
                },
            };
            let (source, filled) =
                source::from_video(&side_hand.hand.model, &video, &robot_trajectory, target.as_ref(), &options)?;
            if filled > 0 {
                eprintln!(
                    "{}: {filled} frames without a retargeted hand take the nearest solved frame's",
                    robot.display()
                );
            }
            let object_range = PlacementRange::square(range, yaw_range_deg.to_radians());
            let target_range = match target_range.as_slice() {
                [] => object_range,
                [xy, yaw] => PlacementRange::square(*xy, yaw.to_radians()),
                _ => anyhow::bail!("--target-range takes xy_m,yaw_deg"),
            };
            let sampling = if grid { Sampling::Grid } else { Sampling::Random { seed } };
            let table = demogen::Table::default();
            let placements = match &placements {
                Some(path) => demogen::read_placements(path, &source, &table)?,
                None => demogen::placements(&source, &object_range, &target_range, n, sampling, &table)?,
            };
            let planner = match planner.as_str() {
                "linear" => Planner::Linear,
                "stepped" => Planner::Stepped { vertical_step: 0.015 },
                other => anyhow::bail!("--planner {other:?}: linear or stepped"),
            };
            let actions = match actions.as_str() {
                "delta" => ActionForm::Delta { fingers: false },
                "delta-fingers" => ActionForm::Delta { fingers: true },
                "absolute" => ActionForm::Absolute,
                other => anyhow::bail!("--actions {other:?}: delta, delta-fingers or absolute"),
            };
            let segments_text: Vec<String> =
                source.segments.iter().map(|s| format!("{:?} {}..{}", s.kind, s.frames.start, s.frames.end)).collect();
            eprintln!("{}: segments {}", trajectory.display(), segments_text.join(", "));
            if let (Some(task), Some(target_pose)) = (&task, source.world_T_target) {
                let (done, verdicts) = task.check(&source.world_T_object, &target_pose)?;
                let measured: Vec<&str> = verdicts.iter().map(|v| v.measured.as_str()).collect();
                eprintln!(
                    "task {:?} on the source: {} ({})",
                    task.name,
                    if done { "done" } else { "NOT done" },
                    measured.join("; ")
                );
            }
            let (backend, reason) = Backend::select_for_lockstep(choice)?;
            let started = std::time::Instant::now();
            let setup =
                demogen::record::DemoSetup { hand: hand.clone(), side: video.hand_side, object_range, target_range };
            let options = demogen::GenerateOptions { planner, actions, zstd_level, task, setup: Some(setup) };
            let progress = vm_engine::progress::Progress::new("demogen", placements.len() as u64, "demos");
            let report = demogen::generate(&backend, &source, &placements, &options, &output, |done, _| {
                progress.set_position(done as u64)
            })?;
            drop(progress);
            if let Some(path) = &strip {
                let shown: Vec<demogen::Demo> =
                    placements.iter().take(4).map(|p| demogen::synthesize(&source, p, planner)).collect();
                demogen::strip_png(&source, &shown, 5, path)?;
                eprintln!("strip of {} demos -> {}", shown.len(), path.display());
            }
            if let Some(successes) = report.task_successes {
                outln!("task done in {successes} of {} demos", report.demos);
            }
            outln!(
                "{} demos × {} frames, {} points, state {} / action {} wide in {:.2} s (poses {:.2} s, clouds {:.2} s on {reason}, zarr {:.2} s) -> {}",
                report.demos,
                report.frames,
                report.points,
                report.state_width,
                report.action_width,
                started.elapsed().as_secs_f64(),
                report.seconds[0],
                report.seconds[1],
                report.seconds[2],
                output.display()
            );
            Ok(())
        }
        Command::Bench { json, output, filter, quick } => run_bench(choice, json, output.as_deref(), filter, quick),
        Command::Run { print_config: true, .. } => {
            out!("{}", vm_engine::run::config::DEFAULT_TOML);
            Ok(())
        }
        Command::Run { config, out: Some(out), .. } => {
            let config = match &config {
                Some(path) => vm_engine::run::RunConfig::read(path)?,
                None => vm_engine::run::RunConfig::default(),
            };
            run_pipeline(choice, &config, &out, Vec::new())
        }
        Command::Run { out: None, .. } => anyhow::bail!("run: give the run folder with --out DIR"),
        Command::Sweep { command: SweepCommand::Run { sweep, out, shard } } => {
            let sweep = vm_engine::run::sweep::Sweep::read(&sweep)?;
            let points = sweep.shard_points(shard);
            outln!("{} of {} points of {} -> {}", points.len(), sweep.points(), sweep.path.display(), out.display());
            let mut failed = Vec::new();
            for p in points {
                let point = sweep.point(p);
                let values: Vec<String> = point.values.iter().map(|(k, v)| format!("{k} = {v}")).collect();
                outln!("point {p}: {}", values.join(", "));
                let dir = vm_engine::run::sweep::write_point(&out, &point)?;
                let shared = vm_engine::run::sweep::other_points(&out, p);
                // A point whose stages fail still has its report; the others run on.
                if let Err(e) = run_pipeline(choice, &sweep.config(p)?, &dir, shared) {
                    eprintln!("point {p}: {e:#}");
                    failed.push(p);
                }
            }
            anyhow::ensure!(failed.is_empty(), "points {failed:?} had failed stages (see their report.md)");
            Ok(())
        }
        Command::Sweep { command: SweepCommand::Merge { out, metric } } => {
            let merged = vm_engine::run::sweep::merge(&out)?;
            out!("{}", merged.table());
            vm_engine::io::write_atomically(&out.join("sweep.csv"), merged.csv().as_bytes())?;
            let metric = metric.or_else(|| merged.metrics.first().cloned());
            if let Some(metric) = metric {
                let chart = merged.chart(&metric)?;
                vm_engine::io::write_png(&out.join("sweep.png"), chart.width, chart.height, 3, &chart.data)?;
            }
            outln!("{} points -> {}", merged.rows.len(), out.join("sweep.csv").display());
            Ok(())
        }
    }
}

/// `vm-engine run` on `config` into `out` (`shared`: earlier sweep points whose stages may be
/// taken): the stages, then the report; prints the stage table and where the report is. Fails
/// (after writing the report) when a stage failed.
fn run_pipeline(
    choice: BackendChoice,
    config: &vm_engine::run::RunConfig,
    out: &std::path::Path,
    shared: Vec<PathBuf>,
) -> anyhow::Result<()> {
    let (backend, reason) = Backend::select_for_lockstep(choice)?;
    outln!("run -> {} (kernels: {reason})", out.display());
    let started = std::time::Instant::now();
    let (results, stages) =
        vm_engine::run::run(&backend, config, out, shared, Box::new(|line| eprintln!("[run] {line}")))?;
    let report = vm_engine::run::report::write(&backend, out, config, stages, results)?;
    let failed: Vec<&str> = report
        .stages
        .iter()
        .filter(|s| s.status == vm_engine::run::stages::StageStatus::Failed)
        .map(|s| s.name.as_str())
        .collect();
    outln!(
        "{} stages in {:.0} s; report -> {}",
        report.stages.len(),
        started.elapsed().as_secs_f64(),
        out.join("report.md").display()
    );
    for (name, value) in &report.metrics {
        outln!("  {name}: {value:.3}");
    }
    if !failed.is_empty() {
        anyhow::bail!("stages failed: {} (errors in {})", failed.join(", "), out.join("report.md").display());
    }
    Ok(())
}

#[cfg(feature = "learn")]
fn run_policy(command: PolicyCommand, choice: BackendChoice) -> anyhow::Result<()> {
    use vm_engine::policy::net::UnetConfig;
    use vm_engine::policy::train::{PolicyData, TrainOptions};
    use vm_engine::policy::windows::Steps;
    let (backend, _) = Backend::select_for_lockstep(choice)?;
    let (device, reason) = vm_engine::dro::model::burn_device(&backend);
    match command {
        PolicyCommand::Train {
            data,
            size,
            steps,
            batch,
            learning_rate,
            warmup,
            window,
            checkpoint_every,
            seed,
            output,
        } => {
            let [horizon, n_obs_steps, n_action_steps] = window[..] else {
                anyhow::bail!("--window takes horizon,observations,actions (got {} values)", window.len());
            };
            let window = Steps { horizon, n_obs_steps, n_action_steps };
            let dataset = vm_engine::demogen::zarr::read_dp3(&data)?;
            let prepared = PolicyData::new(&dataset, &window)?;
            let (a, d) = (prepared.action_dim, prepared.state_dim);
            let mut config = match size.as_str() {
                "small" => UnetConfig::small(a, d),
                "simple" => UnetConfig::simple(a, d),
                "dp3" => UnetConfig::dp3(a, d),
                other => anyhow::bail!("--size {other:?}: small, simple or dp3"),
            };
            config.n_obs_steps = n_obs_steps;
            outln!(
                "training DP3 ({size}: {:?}) on {} episodes, {} windows, {} points, state {d}, action {a} ({reason}) -> {}",
                config.down_dims,
                dataset.episode_ends.len(),
                prepared.windows.len(),
                prepared.points,
                output.display()
            );
            let options = TrainOptions { batch, learning_rate, warmup, seed };
            let record = if data.join(vm_engine::demogen::record::FILE).exists() {
                Some(vm_engine::demogen::record::SourceRecord::read(&data)?)
            } else {
                None
            };
            let started = std::time::Instant::now();
            let progress = vm_engine::progress::Progress::new("policy train", steps, "steps");
            let info = vm_engine::policy::model::train(
                &prepared,
                &data.display().to_string(),
                config,
                options,
                steps,
                checkpoint_every,
                &output,
                record.as_ref(),
                &device,
                |step, _, loss| {
                    progress.set_position(step);
                    progress.set_message(format!("loss {loss:.5}"));
                },
            )?;
            drop(progress);
            let last = info.history.last().map_or(f64::NAN, |h| h.1);
            outln!(
                "{} steps in {:.0} s; mean loss of the last {} steps {last:.5} -> {}",
                info.step,
                started.elapsed().as_secs_f64(),
                checkpoint_every.min(info.step),
                output.display()
            );
            Ok(())
        }
        PolicyCommand::Eval { policy, task, placements, range, target_range, yaw_range_deg, seed, png, json } => {
            use vm_engine::demogen;
            let loaded = vm_engine::policy::model::Policy::read(&policy, &device)?;
            let Some(record) = &loaded.source else {
                anyhow::bail!(
                    "{}: no {} (the policy's dataset carried no DemoGen source, so there is no scene to roll it out in)",
                    policy.display(),
                    demogen::record::FILE
                );
            };
            let source = record.source()?;
            let task = match &task {
                Some(path) if path.is_dir() => {
                    anyhow::bail!(
                        "--task {}: a capture's task is stated in its reconstruction's mesh frames; give the task the dataset was made with (the default) or a task TOML",
                        path.display()
                    )
                }
                Some(path) => demogen::task::Task::load(path)?,
                None => record.task.clone().ok_or_else(|| {
                    anyhow::anyhow!(
                        "{}: the dataset was generated without a task; give --task FILE.toml",
                        policy.display()
                    )
                })?,
            };
            let mut object_box = record.setup.object_range;
            let mut target_box = record.setup.target_range;
            if let Some(half) = range {
                object_box =
                    demogen::PlacementRange { yaw: object_box.yaw, ..demogen::PlacementRange::square(half, 0.0) };
            }
            if let Some(half) = target_range {
                target_box =
                    demogen::PlacementRange { yaw: target_box.yaw, ..demogen::PlacementRange::square(half, 0.0) };
            }
            if let Some(degrees) = yaw_range_deg {
                let half = degrees.to_radians();
                (object_box.yaw, target_box.yaw) = ([-half, half], [-half, half]);
            }
            let chosen =
                vm_engine::policy::eval::evaluation_placements(&source, &object_box, &target_box, placements, seed)?;
            outln!(
                "rolling out {} ({} steps trained) on {:?}: {placements} placements, chunks on the engine's DP3 kernels ({})",
                policy.display(),
                loaded.info.step,
                task.name,
                match vm_engine::policy::eval::predictor_backend(&backend) {
                    Backend::Gpu(ctx) => ctx.info.name.clone(),
                    Backend::Cpu => "CPU twin".to_string(),
                }
            );
            let evaluation = vm_engine::policy::eval::evaluate(
                &loaded,
                &source,
                record.actions,
                record.planner,
                &task,
                &chosen,
                seed,
                &backend,
            )?;
            out!("{}", vm_engine::policy::eval::table(&evaluation));
            if let Some(path) = &png {
                let done: Vec<bool> = evaluation.rows.iter().map(|r| r.done).collect();
                vm_engine::policy::rollout::rollout_png(&source, &evaluation.episodes, &done, path)?;
                outln!("picture -> {}", path.display());
            }
            if let Some(path) = &json {
                vm_engine::io::write_json(path, &evaluation.rows)?;
            }
            Ok(())
        }
    }
}

#[cfg(feature = "learn")]
fn run_grasp(command: GraspCommand, choice: BackendChoice) -> anyhow::Result<()> {
    use vm_engine::dro::model::{
        DroModel, Schedule, TrainOptions, burn_device, objects_for_prediction, predict, train,
    };
    use vm_engine::dro::net::{DroConfig, RobotInput};
    // Software Vulkan only where asked for (`--backend gpu`): the network and the
    // multilateration run far faster on the CPU than on lavapipe.
    let (backend, _) = Backend::select_for_lockstep(choice)?;
    let (device, reason) = burn_device(&backend);
    match command {
        GraspCommand::Train {
            grasps,
            hand,
            label,
            small,
            robot_input,
            epochs,
            batch,
            learning_rate,
            schedule,
            seed,
            output,
        } => {
            let mut config = if small { DroConfig::small() } else { DroConfig::full() };
            config.robot_input = if robot_input == "centred" { RobotInput::Centred } else { RobotInput::Wrist };
            let dataset = vm_engine::dro::data::GraspDataset::from_files(&grasps, &hand, config.points, seed, &label)?;
            outln!(
                "training on {} grasps of {} objects ({reason}); model -> {}",
                dataset.grasps.len(),
                dataset.objects.len(),
                output.display()
            );
            let schedule = if schedule == "cosine" { Schedule::Cosine } else { Schedule::Constant };
            let options = TrainOptions { config, epochs, batch, learning_rate, schedule, seed };
            let started = std::time::Instant::now();
            let progress = vm_engine::progress::Progress::new("grasp train", epochs as u64, "epochs");
            let info = train(&dataset, &grasps, &output, &options, &device, |epoch, step, steps, loss| {
                if step == steps {
                    progress.set_position(epoch as u64);
                }
                progress.set_message(format!(
                    "step {step}/{steps}: loss {:.4} (matrix L1 {:.1} mm, penetration {:.1} mm)",
                    loss.total,
                    1e3 * loss.distance,
                    1e3 * loss.penetration
                ));
            })?;
            drop(progress);
            let last = info.history.last().copied().unwrap_or([f64::NAN; 2]);
            outln!(
                "{} epochs, {} steps ({} dropped) in {:.0} s; last epoch: loss {:.4}, matrix L1 {:.1} mm -> {}",
                info.epochs,
                info.steps,
                info.dropped_steps,
                started.elapsed().as_secs_f64(),
                last[0],
                1e3 * last[1],
                output.display()
            );
            Ok(())
        }
        GraspCommand::Predict { model, objects, count, batch, seed, output } => {
            let loaded = DroModel::read(&model, &device)?;
            let surfaces = objects_for_prediction(&objects, seed)?;
            let started = std::time::Instant::now();
            let (set, timing) = predict(&loaded, &backend, &surfaces, count, batch, seed)?;
            set.write(&output)?;
            let seconds = started.elapsed().as_secs_f64();
            outln!(
                "{} grasps of {} objects in {seconds:.1} s ({:.1} per second; network {:.1} s, multilateration {:.2} s, fit {:.1} s; {reason}) -> {}",
                set.grasps.len(),
                surfaces.len(),
                timing.grasps as f64 / seconds,
                timing.network,
                timing.multilateration,
                timing.fit,
                output.display()
            );
            Ok(())
        }
    }
}

fn run_objects(export: Option<&str>, output: Option<&std::path::Path>, json: bool) -> anyhow::Result<()> {
    if let (Some(name), Some(path)) = (export, output) {
        let object = vm_engine::geom::objects::bundled_object(name)?;
        vm_engine::io::write_obj(path, &object.mesh)?;
        outln!("wrote {} ({} triangles) to {}", object.name, object.mesh.triangles.len(), path.display());
        return Ok(());
    }
    let mut table = vm_engine::table::Table::new(["name", "category", "mass kg", "size m (x y z)", "triangles"]);
    let mut records = Vec::new();
    for object in vm_engine::geom::objects::bundled_objects()? {
        let (lo, hi) = object.mesh.bounds();
        let size = hi - lo;
        table.row([
            object.name.clone(),
            object.category.clone(),
            format!("{:.3}", object.mass),
            format!("{:.3} {:.3} {:.3}", size.x, size.y, size.z),
            object.mesh.triangles.len().to_string(),
        ]);
        records.push(serde_json::json!({
            "name": object.name,
            "category": object.category,
            "mass_kg": object.mass,
            "size_m": [size.x, size.y, size.z],
            "triangles": object.mesh.triangles.len(),
        }));
    }
    if json {
        outln!("{}", serde_json::to_string_pretty(&records)?);
    } else {
        out!("{table}");
    }
    Ok(())
}

/// The robot hand `spec` for the human hand of `video` (read from `dir`), its note on stderr.
fn side_hand_for(
    spec: &str,
    video: &vm_engine::recon::Trajectory,
    dir: &std::path::Path,
) -> anyhow::Result<vm_engine::retarget::SideHand> {
    let side_hand = vm_engine::retarget::hand_for_trajectory(spec, video.hand_side)?;
    if let Some(note) = &side_hand.note {
        eprintln!("{}: {note}", dir.display());
    }
    Ok(side_hand)
}

fn run_retarget(
    trajectory: &std::path::Path,
    hand: &str,
    config: Option<&std::path::Path>,
    urdf_dir: Option<&std::path::Path>,
    scaling: Option<f64>,
    output: &std::path::Path,
) -> anyhow::Result<()> {
    use vm_engine::retarget::{RetargetSetup, RobotSpec};
    let video = vm_engine::recon::Trajectory::read(trajectory)?;
    let spec = match config {
        Some(path) => RobotSpec::Config { path, urdf_dir },
        None => RobotSpec::Hand(hand),
    };
    let setup = RetargetSetup::new(spec, video.hand_side, scaling)?;
    for note in &setup.notes {
        eprintln!("{}: {note}", trajectory.display());
    }
    let solver = setup.retargeter()?;
    let started = std::time::Instant::now();
    let robot = vm_engine::retarget::retarget_trajectory(&solver, &video)?;
    let seconds = started.elapsed().as_secs_f64();
    robot.write(output)?;
    outln!(
        "{}: {} of {} frames onto {:?} (scaling {:.3}), mean residual {:.1} mm, {:.0} frames/s -> {}",
        trajectory.display(),
        robot.solved(),
        video.frames,
        solver.model().name,
        solver.options.scaling_factor,
        1e3 * robot.mean_residual(),
        robot.solved() as f64 / seconds,
        output.display()
    );
    Ok(())
}

fn run_eval_retarget(
    captures: &[PathBuf],
    scaling: Option<f64>,
    temporal_weight: Option<f64>,
    gap_starts: u64,
    json: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    use vm_engine::retarget::eval;
    let (reports, gaps, scalings) = eval::evaluate_bundled(captures, scaling, temporal_weight, gap_starts)?;
    for (name, scale) in &scalings {
        outln!("{name}: scaling {scale:.3}");
    }
    if let Some(path) = json {
        let scalings: std::collections::BTreeMap<&String, f64> = scalings.iter().map(|(n, s)| (n, *s)).collect();
        let value = serde_json::json!({ "scalings": scalings, "reports": reports, "gaps": gaps });
        vm_engine::io::write_json(path, &value)?;
    }
    out!("{}", eval::format_reports(&reports));
    if gap_starts > 0 {
        outln!("\noptimality gap on fast, varied motion (4 x 240 frames, {gap_starts} cold starts per frame):\n");
        out!("{}", eval::format_gaps(&gaps));
    }
    Ok(())
}

fn run_synth(
    choice: BackendChoice,
    scene: Option<&str>,
    all: bool,
    output: &std::path::Path,
    seed: Option<u64>,
    force: bool,
) -> anyhow::Result<()> {
    use vm_engine::synth::{Scene, synthesize};
    let backend = Backend::select(choice)?.backend;
    let jobs: Vec<(Scene, PathBuf)> = match scene {
        Some(name) if !all => vec![(Scene::find(name)?, output.to_path_buf())],
        _ => Scene::bundled()?
            .into_iter()
            .map(|s| {
                let dir = output.join(&s.name);
                (s, dir)
            })
            .collect(),
    };
    if all {
        std::fs::create_dir_all(output).with_context(|| format!("creating {}", output.display()))?;
    }
    for (scene, dir) in jobs {
        let started = std::time::Instant::now();
        let (s, note) = match vm_engine::synth::up_to_date(&backend, &scene, &dir, seed) {
            Some(kept) if all && !force => (kept, " (kept: complete, made from the same scene and seed)"),
            _ => (synthesize(&backend, &scene, &dir, seed)?, ""),
        };
        outln!(
            "{}: {} frames (t1 {}, t2 {}), mesh exported at {:.2}x, depth scale {:.3}, fingers touching: {}, least clearance {:.1} mm, {:.1} s -> {}{note}",
            s.scene,
            s.frames,
            s.t1,
            s.t2,
            s.export_scale,
            s.depth_scale,
            s.fingers_in_contact.join(" "),
            1e3 * s.least_clearance,
            started.elapsed().as_secs_f64(),
            dir.display()
        );
    }
    Ok(())
}

fn run_capture_check(dir: &std::path::Path) -> anyhow::Result<()> {
    let report = vm_engine::capture::check(dir)?;
    outln!("{}: {}", dir.display(), report.summary());
    if !report.empty_mask_frames.is_empty() {
        outln!("flagged: empty object mask in frames {:?}", report.empty_mask_frames);
    }
    for problem in &report.problems {
        outln!("problem: {problem}");
    }
    if !report.problems.is_empty() {
        anyhow::bail!("{} problems in {}", report.problems.len(), dir.display());
    }
    Ok(())
}

fn run_bench(
    choice: BackendChoice,
    json: bool,
    output: Option<&std::path::Path>,
    filter: Option<String>,
    quick: bool,
) -> anyhow::Result<()> {
    let selection = Backend::select(choice)?;
    let config = BenchConfig { filter, ..if quick { BenchConfig::smoke() } else { BenchConfig::default() } };
    // The CPU twin is always measured; the GPU beside it when one was chosen.
    let mut backends = vec![Backend::Cpu];
    if selection.backend.gpu().is_some() {
        backends.push(selection.backend.clone());
    }
    let rows = bench::run(&backends, &config)?;
    let records = serde_json::to_string_pretty(&rows)?;
    if json {
        outln!("{records}");
    } else {
        outln!("backend: {}", selection.reason);
        out!("{}", bench::format_table(&rows));
    }
    if let Some(path) = output {
        vm_engine::io::write_atomically(path, records.as_bytes())?;
    }
    Ok(())
}

fn run_robot(command: &RobotCommand, choice: BackendChoice) -> anyhow::Result<()> {
    use vm_engine::kernels::kinematics::{KinematicTable, hand_points};
    use vm_engine::robot::{RobotModel, SurfaceOptions, SurfaceSource};
    match command {
        RobotCommand::Info { urdf, packages, floating_wrist } => {
            let model = RobotModel::load(urdf, &load_options(packages, *floating_wrist)?)?;
            out!("{}", model.describe());
            Ok(())
        }
        RobotCommand::Points { urdf, q, output, count, collision, packages, floating_wrist } => {
            let model = RobotModel::load(urdf, &load_options(packages, *floating_wrist)?)?;
            let mut config = model.configuration(&parse_joint_values(q)?)?;
            model.clamp(&mut config);
            let source = if *collision { SurfaceSource::Collision } else { SurfaceSource::Visual };
            let points = model
                .surface_points(&SurfaceOptions { count: *count, source, seed: 0 })
                .with_context(|| format!("robot points --count {count}"))?;
            let backend = Backend::select(choice)?.backend;
            let values: Vec<f32> = config.iter().map(|&v| v as f32).collect();
            let placed = hand_points(&backend, &KinematicTable::new(&model), &values, &points)?;
            vm_engine::io::write_points_ply(output, &placed.positions, &placed.normals)?;
            outln!("wrote {} points of {:?} to {}", points.len(), model.name, output.display());
            Ok(())
        }
    }
}

fn print_info(selection: &vm_engine::gpu::Selection) -> anyhow::Result<()> {
    outln!("backend: {}", selection.reason);
    outln!("cpu threads: {}", rayon::current_num_threads());
    let Some(ctx) = selection.backend.gpu() else {
        outln!("kernels run as CPU twins (no GPU adapter in use)");
        return Ok(());
    };
    let info = &ctx.info;
    outln!("adapter: {}", info.name);
    outln!("  type: {:?}{}", info.device_type, if ctx.is_software() { " (software: correct, not fast)" } else { "" });
    outln!("  backend: {:?}", info.backend);
    outln!("  driver: {} {}", info.driver, info.driver_info);
    outln!("  vendor/device: {:#06x}/{:#06x}", info.vendor, info.device);
    let l = &ctx.limits;
    outln!("limits granted:");
    outln!("  max_storage_buffer_binding_size: {} MiB", l.max_storage_buffer_binding_size >> 20);
    outln!("  max_buffer_size: {} MiB", l.max_buffer_size >> 20);
    outln!("  max_storage_buffers_per_shader_stage: {}", l.max_storage_buffers_per_shader_stage);
    outln!("  max_compute_invocations_per_workgroup: {}", l.max_compute_invocations_per_workgroup);
    outln!("  max_compute_workgroup_storage_size: {} bytes", l.max_compute_workgroup_storage_size);
    outln!("  max_compute_workgroups_per_dimension: {}", l.max_compute_workgroups_per_dimension);
    let adapter_limits = ctx.adapter.limits();
    outln!(
        "adapter offers: max_storage_buffer_binding_size {} MiB, max_buffer_size {} MiB",
        adapter_limits.max_storage_buffer_binding_size >> 20,
        adapter_limits.max_buffer_size >> 20
    );
    let features = ctx.adapter.features();
    let has = |f: wgpu::Features| if features.contains(f) { "yes" } else { "no" };
    outln!(
        "features: timestamp_query {} (in use: {}), shader_f16 {}, subgroup {}, shader_f64 {}",
        has(wgpu::Features::TIMESTAMP_QUERY),
        if ctx.has_timestamps() { "yes" } else { "no" },
        has(wgpu::Features::SHADER_F16),
        has(wgpu::Features::SUBGROUP),
        has(wgpu::Features::SHADER_F64)
    );
    outln!("subgroup size: {}..{}", info.subgroup_min_size, info.subgroup_max_size);
    Ok(())
}

/// `vm-engine view …`: pictures of grasps, trials, trajectory frames and captures.
fn run_view(command: ViewCommand, choice: BackendChoice) -> anyhow::Result<()> {
    use vm_engine::view;
    let save = |image: &vm_engine::io::Image8, path: &std::path::Path| -> anyhow::Result<()> {
        vm_engine::io::write_png(path, image.width, image.height, 3, &image.data)?;
        Ok(())
    };
    match command {
        ViewCommand::Grasp { pick, views, size, output } => {
            let (record, hand_file, mesh, _, q) = pick.load()?;
            let index = pick.index;
            let backend = Backend::select(choice)?.backend;
            let label = record.label.as_deref().map(|l| format!(" ({l})")).unwrap_or_default();
            let title = format!("grasp {index}{label}: {} on {}", hand_file.model.name, record.object);
            let (sheet, contacts) =
                view::grasp_sheet(&backend, &hand_file.model, &q, &mesh, record.world_T_object(), views, size, &title)?;
            save(&sheet, &output)?;
            outln!("{title}: {} -> {}", contacts.caption(), output.display());
            Ok(())
        }
        ViewCommand::Trial { pick, protocol, points, azimuth, elevation, size, gif, plot, every, output } => {
            let (record, hand_file, mesh, mass, q) = pick.load()?;
            let index = pick.index;
            let protocol = vm_engine::sim::Protocol::find(&protocol)?;
            let sim_hand = vm_engine::sim::SimHand::new(&hand_file.model, &hand_file.closing, points)?;
            let object = vm_engine::sim::SimObject::from_mesh(&mesh, mass, &record.object)?;
            let trial = vm_engine::sim::Trial { q, world_T_object: record.world_T_object() };
            anyhow::ensure!(every >= 1, "--every {every}: must be at least 1");
            // Every step for a chart, else every GIF frame; each phase's end for the sheet.
            let record_every = if plot.is_some() {
                1
            } else if gif.is_some() {
                every
            } else {
                usize::MAX
            };
            let (result, frames) =
                vm_engine::sim::simulate_frames(&sim_hand, &object, &trial, &protocol, record_every)?;
            let camera =
                azimuth.map(|azimuth_deg| view::View { azimuth_deg, elevation_deg: elevation, label: String::new() });
            let backend = Backend::select(choice)?.backend;
            let keys = view::trial_key_frames(&frames, &result, &protocol);
            let key_frames: Vec<vm_engine::sim::TrialFrame> = keys.iter().map(|(f, _)| (*f).clone()).collect();
            let pictures = view::trial_pictures(&backend, &hand_file.model, &mesh, &key_frames, camera.as_ref(), size)?;
            let captioned: Vec<(vm_engine::io::Image8, String)> =
                pictures.into_iter().zip(keys.iter().map(|(_, c)| c.clone())).map(|((p, _), c)| (p, c)).collect();
            let verdict = match result.verdict {
                vm_engine::sim::Verdict::Held => format!("held, moved {:.1} mm", 1e3 * result.displacement),
                vm_engine::sim::Verdict::Dropped => format!("dropped, moved {:.1} mm", 1e3 * result.displacement),
                vm_engine::sim::Verdict::StartTooDeep => {
                    format!("started {:.1} mm deep: not simulated", 1e3 * result.start.max_penetration)
                }
            };
            let title = format!(
                "grasp {index}: {} on {} under {} ({} mm): {verdict}",
                hand_file.model.name,
                record.object,
                protocol.name,
                1e3 * protocol.threshold
            );
            save(&view::contact_sheet(&captioned, 4, &title)?, &output)?;
            if let Some(path) = &plot {
                let chart = view::trial_chart(&frames, object.centre, &protocol, &title)?;
                save(&chart, path)?;
                outln!("wrote the object's path to {}", path.display());
            }
            if let Some(path) = &gif {
                // Every `every`-th step and each phase's last.
                let phase_ends: Vec<usize> = std::iter::once(protocol.squeeze.steps)
                    .chain(protocol.pushes.iter().scan(protocol.squeeze.steps, |at, p| {
                        *at += p.steps;
                        Some(*at)
                    }))
                    .collect();
                let shown: Vec<vm_engine::sim::TrialFrame> =
                    frames.iter().filter(|f| f.step % every == 0 || phase_ends.contains(&f.step)).cloned().collect();
                let pictures = view::trial_pictures(&backend, &hand_file.model, &mesh, &shown, camera.as_ref(), size)?;
                let images: Vec<vm_engine::io::Image8> = pictures.into_iter().map(|(p, _)| p).collect();
                let delay = (100.0 * protocol.dt * every as f64).round().clamp(2.0, 100.0) as u16;
                vm_engine::io::write_gif(path, &images, delay)?;
                outln!("wrote {} frames to {}", images.len(), path.display());
            }
            outln!("{title} -> {}", output.display());
            Ok(())
        }
        ViewCommand::Frame { trajectory: dir, robot, human, frame, every, views, size, hand, output } => {
            let trajectory = vm_engine::recon::Trajectory::read(&dir)?;
            let robot_trajectory = robot.as_deref().map(vm_engine::retarget::RobotTrajectory::read).transpose()?;
            let hand_file = match (&robot_trajectory, &robot) {
                (Some(r), Some(path)) => Some(hand_for_set(hand.as_deref(), &r.robot, path)?.0),
                _ => None,
            };
            if let (Some(r), Some(h)) = (&robot_trajectory, &hand_file) {
                let names = h.model.actuated_names();
                anyhow::ensure!(
                    r.joint_names.iter().map(String::as_str).eq(names.iter().copied()),
                    "{}: the robot trajectory's joints are not those of hand {:?}",
                    robot.as_deref().unwrap_or(&dir).display(),
                    h.model.name
                );
            }
            // One distance grid for the contacts of every frame drawn.
            let object_sdf = robot_trajectory
                .as_ref()
                .map(|_| view::object_distance_grid(&trajectory.object_mesh, "trajectory object"))
                .transpose()?;
            let hands = view::FrameHands {
                human: robot.is_none() || human,
                robot: hand_file.as_ref().zip(robot_trajectory.as_ref()).map(|(h, r)| (&h.model, r.q.as_slice())),
                object_sdf: object_sdf.as_ref(),
            };
            let backend = Backend::select(choice)?.backend;
            let image = match every {
                None => {
                    let f = frame.unwrap_or(trajectory.t2);
                    let (scene, contacts) = view::trajectory_scene(&trajectory, f, &hands)?;
                    let framing = scene.framing().context("nothing to draw")?;
                    let views = view::View::around(views)?;
                    let pictures = scene.render(&backend, &views, &framing, size)?;
                    let captioned: Vec<_> = pictures.into_iter().zip(views.iter().map(|v| v.label.clone())).collect();
                    let mut title = format!("{} frame {f} (grasp {}..{})", dir.display(), trajectory.t1, trajectory.t2);
                    if hands.robot.is_some() {
                        title += &format!(" | {}", contacts.caption());
                    }
                    view::contact_sheet(&captioned, views.len().min(4), &title)?
                }
                Some(k) => {
                    anyhow::ensure!(k >= 1, "--every {k}: must be at least 1");
                    let chosen: Vec<usize> = (0..trajectory.frames).step_by(k).collect();
                    anyhow::ensure!(
                        chosen.len() <= 64,
                        "--every {k}: {} pictures; at most 64 on a sheet",
                        chosen.len()
                    );
                    let scenes: Vec<(usize, view::Scene)> = chosen
                        .iter()
                        .map(|&f| Ok((f, view::trajectory_scene(&trajectory, f, &hands)?.0)))
                        .collect::<anyhow::Result<_>>()?;
                    let framings: Vec<view::Framing> = scenes.iter().filter_map(|(_, s)| s.framing()).collect();
                    let framing = view::framing_union(&framings).context("nothing to draw")?;
                    let camera = view::View { azimuth_deg: -60.0, elevation_deg: 25.0, label: String::new() };
                    let mut captioned = Vec::new();
                    for (f, scene) in &scenes {
                        let picture = scene.render(&backend, std::slice::from_ref(&camera), &framing, size)?.remove(0);
                        let phase = if (trajectory.t1..=trajectory.t2).contains(f) { " grasp" } else { "" };
                        captioned.push((picture, format!("frame {f}{phase}")));
                    }
                    view::contact_sheet(&captioned, 4, &format!("{}: every {k}th frame", dir.display()))?
                }
            };
            save(&image, &output)?;
            outln!("wrote {} -> {}", dir.display(), output.display());
            Ok(())
        }
        ViewCommand::Joints { robot, trajectory, output } => {
            let robot_trajectory = vm_engine::retarget::RobotTrajectory::read(&robot)?;
            let segment =
                trajectory.as_deref().map(vm_engine::recon::Trajectory::read).transpose()?.map(|t| (t.t1, t.t2));
            let title = format!("{}: {} joints", robot.display(), robot_trajectory.robot);
            let chart = view::joint_chart(&robot_trajectory.joint_names, &robot_trajectory.q, segment, &title)?;
            save(&chart, &output)?;
            outln!("wrote {} -> {}", title, output.display());
            Ok(())
        }
        ViewCommand::Capture { dir, every, columns, rgb, output } => {
            use vm_engine::capture::render::{Base, render_frame};
            anyhow::ensure!(every >= 1, "--every {every}: must be at least 1");
            let frames = vm_engine::capture::read_manifest(&dir)?.frames;
            let chosen: Vec<usize> = (0..frames).step_by(every).collect();
            anyhow::ensure!(chosen.len() <= 64, "--every {every}: {} pictures; at most 64 on a sheet", chosen.len());
            let mut captioned = Vec::new();
            for f in chosen {
                let image = render_frame(&dir, f, if rgb { Base::Rgb } else { Base::Depth })?;
                // Tiles at most 320 pixels wide.
                let factor = image.width.div_ceil(320).max(1);
                captioned.push((view::shrink(&image, factor), format!("frame {f}")));
            }
            let sheet = view::contact_sheet(&captioned, columns, &format!("{}: every {every}th frame", dir.display()))?;
            save(&sheet, &output)?;
            outln!("wrote {} frames of {} -> {}", captioned.len(), dir.display(), output.display());
            Ok(())
        }
    }
}
