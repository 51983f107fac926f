//! Backend choice: settings, the CPU fallback, and the binary's behaviour without any driver.

use std::process::Command;

use vm_engine::{Backend, BackendChoice, Error};

#[test]
fn backend_choice_parses_and_rejects() {
    assert_eq!("auto".parse::<BackendChoice>().unwrap(), BackendChoice::Auto);
    assert_eq!(" GPU ".parse::<BackendChoice>().unwrap(), BackendChoice::Gpu);
    assert_eq!("cpu".parse::<BackendChoice>().unwrap(), BackendChoice::Cpu);
    let err = "cuda".parse::<BackendChoice>().unwrap_err();
    assert!(matches!(err, Error::InvalidSetting { .. }));
    assert_eq!(err.to_string(), "invalid setting VM_BACKEND=\"cuda\": one of auto, gpu, cpu");
}

#[test]
fn backend_cpu_is_selected_when_asked() {
    let selection = Backend::select(BackendChoice::Cpu).unwrap();
    assert_eq!(selection.backend.kind(), "cpu");
    assert!(selection.reason.starts_with("cpu: requested"));
}

fn vm_engine(args: &[&str], hide_drivers: bool) -> (bool, String, String) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_vm-engine"));
    command.args(args).env("XDG_RUNTIME_DIR", "/tmp").env_remove("VM_BACKEND");
    if hide_drivers {
        // No Vulkan driver at all, as on a machine without mesa-vulkan-drivers.
        command.env("VK_ICD_FILENAMES", "/nonexistent.json").env("VK_DRIVER_FILES", "/nonexistent.json");
    }
    let out = command.output().expect("run vm-engine");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn backend_without_any_vulkan_driver_info_and_bench_use_the_cpu() {
    let (ok, stdout, stderr) = vm_engine(&["info"], true);
    assert!(ok, "info failed: {stderr}");
    assert!(stdout.contains("auto: no GPU adapter available"), "{stdout}");
    assert!(stdout.contains("using the CPU backend"), "{stdout}");
    // Quiet by default: no log line, and nothing on a piped stderr is coloured.
    assert!(!stderr.contains("using the CPU backend") && !stderr.contains('\x1b'), "{stderr}");
    // With -v, one log line says the same, plain text (stderr is a pipe here).
    let (ok, _, stderr) = vm_engine(&["-v", "info"], true);
    assert!(ok, "info -v failed: {stderr}");
    assert_eq!(stderr.lines().filter(|l| l.contains("using the CPU backend")).count(), 1, "{stderr}");
    assert!(!stderr.contains('\x1b'), "colour codes on a pipe: {stderr:?}");
    let (ok, _, stderr) = vm_engine(&["--quiet", "-v", "info"], true);
    assert!(!ok && stderr.contains("--quiet"), "{stderr}");

    let (ok, stdout, stderr) = vm_engine(&["bench", "--quick", "--filter", "memcopy", "--json"], true);
    assert!(ok, "bench failed: {stderr}");
    let rows: serde_json::Value = serde_json::from_str(&stdout).expect("bench --json prints JSON");
    let rows = rows.as_array().unwrap();
    assert!(!rows.is_empty());
    assert!(rows.iter().all(|r| r["backend"] == "cpu" && r["kernel"] == "memcopy"));
}

#[test]
fn backend_gpu_required_without_driver_is_a_clear_error() {
    let (ok, _, stderr) = vm_engine(&["--backend", "gpu", "info"], true);
    assert!(!ok);
    assert!(stderr.contains("no GPU adapter available"), "{stderr}");
    let (ok, _, stderr) = vm_engine(&["--backend", "tpu", "info"], false);
    assert!(!ok);
    assert!(stderr.contains("VM_BACKEND"), "{stderr}");
}

#[test]
fn bench_json_has_the_documented_fields() {
    let (ok, stdout, stderr) = vm_engine(&["--backend", "cpu", "bench", "--quick", "--json"], false);
    assert!(ok, "{stderr}");
    let rows: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let rows = rows.as_array().unwrap();
    for kernel in ["distance_matrix", "nearest_neighbors", "memcopy"] {
        assert!(rows.iter().any(|r| r["kernel"] == kernel), "no {kernel} row");
    }
    for row in rows {
        for field in [
            "kernel",
            "shape",
            "backend",
            "adapter",
            "median_ms",
            "gbps",
            "floor_ratio",
            "baseline_ratio",
            "items_per_s",
            "unit",
            "host_waits_per_item",
            "bytes_per_item",
        ] {
            assert!(row.get(field).is_some(), "row lacks {field}: {row}");
        }
        assert!(row["median_ms"].as_f64().unwrap() > 0.0);
    }
    let matrix = rows.iter().find(|r| r["kernel"] == "distance_matrix").unwrap();
    assert!(matrix["baseline_ratio"].as_f64().is_some(), "CPU rows carry the plain-loop ratio");
}
