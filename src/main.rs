//! The `vm-engine` command line: parse, call the library, print. No logic lives here.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand};
use vm_engine::bench::{self, BenchConfig};
use vm_engine::{Backend, BackendChoice};

#[derive(Parser)]
#[command(name = "vm-engine", version, about = "Dexterous robot hands from human RGB videos: the VideoManip pipeline as a GPU-compute engine")]
struct Cli {
    /// Where kernels run: auto (hardware GPU, else software Vulkan, else CPU), gpu, or cpu.
    #[arg(long, global = true, env = "VM_BACKEND", default_value = "auto")]
    backend: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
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
        /// Shorter measurement (fewer repetitions), for smoke tests.
        #[arg(long)]
        quick: bool,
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
}

fn load_options(packages: &[String], floating_wrist: bool) -> anyhow::Result<vm_engine::robot::LoadOptions> {
    let mut options = vm_engine::robot::LoadOptions { floating_wrist, ..Default::default() };
    for entry in packages {
        let (name, dir) = entry.split_once('=').with_context(|| format!("--package {entry:?}: expected NAME=DIR"))?;
        let _ = options.packages.insert(name.to_string(), PathBuf::from(dir));
    }
    Ok(options)
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("VM_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,wgpu_hal=off,wgpu_core=warn,naga=warn")),
        )
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    let cli = Cli::parse();
    if let Command::Robot { command } = &cli.command {
        return run_robot(command);
    }
    let choice: BackendChoice = cli.backend.parse()?;
    let selection = Backend::select(choice)?;
    match cli.command {
        Command::Robot { .. } => unreachable!("handled before backend selection"),
        Command::Info => print_info(&selection),
        Command::Bench { json, output, filter, quick } => {
            let mut config = BenchConfig { filter, ..BenchConfig::default() };
            if quick {
                config = BenchConfig { warmup: 1, min_runs: 3, target_seconds: 0.05, max_runs: 5, ..config };
            }
            // The CPU twin is always measured; the GPU beside it when one was chosen.
            let mut backends = vec![Backend::Cpu];
            if selection.backend.gpu().is_some() {
                backends.push(selection.backend.clone());
            }
            let rows = bench::run(&backends, &config)?;
            let records = serde_json::to_string_pretty(&rows)?;
            if json {
                println!("{records}");
            } else {
                println!("backend: {}", selection.reason);
                print!("{}", bench::format_table(&rows));
            }
            if let Some(path) = output {
                write_atomically(&path, records.as_bytes())?;
            }
            Ok(())
        }
    }
}

fn run_robot(command: &RobotCommand) -> anyhow::Result<()> {
    match command {
        RobotCommand::Info { urdf, packages, floating_wrist } => {
            let model = vm_engine::robot::RobotModel::load(urdf, &load_options(packages, *floating_wrist)?)?;
            print!("{}", model.describe());
            Ok(())
        }
    }
}

fn print_info(selection: &vm_engine::gpu::Selection) -> anyhow::Result<()> {
    println!("backend: {}", selection.reason);
    println!("cpu threads: {}", rayon::current_num_threads());
    let Some(ctx) = selection.backend.gpu() else {
        println!("kernels run as CPU twins (no GPU adapter in use)");
        return Ok(());
    };
    let info = &ctx.info;
    println!("adapter: {}", info.name);
    println!("  type: {:?}{}", info.device_type, if ctx.is_software() { " (software: correct, not fast)" } else { "" });
    println!("  backend: {:?}", info.backend);
    println!("  driver: {} {}", info.driver, info.driver_info);
    println!("  vendor/device: {:#06x}/{:#06x}", info.vendor, info.device);
    let l = &ctx.limits;
    println!("limits granted:");
    println!("  max_storage_buffer_binding_size: {} MiB", l.max_storage_buffer_binding_size >> 20);
    println!("  max_buffer_size: {} MiB", l.max_buffer_size >> 20);
    println!("  max_storage_buffers_per_shader_stage: {}", l.max_storage_buffers_per_shader_stage);
    println!("  max_compute_invocations_per_workgroup: {}", l.max_compute_invocations_per_workgroup);
    println!("  max_compute_workgroup_storage_size: {} bytes", l.max_compute_workgroup_storage_size);
    println!("  max_compute_workgroups_per_dimension: {}", l.max_compute_workgroups_per_dimension);
    let adapter_limits = ctx.adapter.limits();
    println!("adapter offers: max_storage_buffer_binding_size {} MiB, max_buffer_size {} MiB",
        adapter_limits.max_storage_buffer_binding_size >> 20, adapter_limits.max_buffer_size >> 20);
    let features = ctx.adapter.features();
    let has = |f: wgpu::Features| if features.contains(f) { "yes" } else { "no" };
    println!("features: timestamp_query {} (in use: {}), shader_f16 {}, subgroup {}, shader_f64 {}",
        has(wgpu::Features::TIMESTAMP_QUERY),
        if ctx.has_timestamps() { "yes" } else { "no" },
        has(wgpu::Features::SHADER_F16),
        has(wgpu::Features::SUBGROUP),
        has(wgpu::Features::SHADER_F64));
    println!("subgroup size: {}..{}", info.subgroup_min_size, info.subgroup_max_size);
    Ok(())
}

/// Writes `bytes` to a temporary file beside `path` and renames it, so `path` is never half-written.
fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let file_name = path.file_name().with_context(|| format!("{}: not a file path", path.display()))?;
    let tmp = path.with_file_name(format!(".{}.tmp", file_name.to_string_lossy()));
    let mut file = std::fs::File::create(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
    file.write_all(bytes).and_then(|()| file.sync_all()).with_context(|| format!("{}: cannot write", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("{}: cannot rename into place", path.display()))?;
    Ok(())
}
