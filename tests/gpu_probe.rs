//! `--device auto` asks a child process whether the preferred adapter is hardware before it
//! loads any Vulkan driver (src/gpu/probe.rs): on a machine whose only adapter is a software
//! one (lavapipe, as in CI) or none, the bake's own process never loads the Vulkan loader,
//! which costs it about 60 MB. The loader is seen through glibc's `LD_DEBUG=files`, which
//! names every library a process loads, with the process's id.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_aobake");

/// Bakes the bunny sampled to enough points for `auto` to consider the GPU, with `device`,
/// and says whether the bake's own process (not its children) loaded the Vulkan loader.
fn loads_vulkan(device: &str) -> bool {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.glb");
    let child = Command::new(BIN)
        .args(["bake", "assets/bunny.ply", "-o"])
        .arg(&out)
        .args(["--points", "60000", "--device", device, "--quiet"])
        .env("LD_DEBUG", "files")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let done = child.wait_with_output().unwrap();
    assert!(done.status.success(), "bake --device {device} failed");
    assert!(out.exists());
    let log = String::from_utf8_lossy(&done.stderr);
    log.lines().any(|line| {
        let mut fields = line.trim_start().splitn(2, ':');
        let of_bake = fields.next().and_then(|p| p.trim().parse::<u32>().ok()) == Some(pid);
        of_bake
            && fields
                .next()
                .is_some_and(|rest| rest.contains("file=libvulkan"))
    })
}

#[test]
fn auto_loads_no_vulkan_driver_where_the_adapter_is_not_hardware() {
    let probe = Command::new(BIN).arg("gpu-probe").output().unwrap();
    assert!(probe.status.success());
    let found = String::from_utf8_lossy(&probe.stdout).trim().to_string();
    assert!(
        ["hardware", "software", "none"].contains(&found.as_str()),
        "the probe said {found:?}"
    );
    if found == "hardware" {
        eprintln!("skipped: a hardware GPU is here, which auto opens by design");
        return;
    }
    assert!(
        !loads_vulkan("auto"),
        "auto loaded Vulkan with a {found} adapter"
    );
    if found == "software" {
        // The check can see the loader: `gpu` opens the software adapter in the process.
        assert!(loads_vulkan("gpu"));
    } else {
        eprintln!("no adapter at all: the check that the loader is seen did not run");
    }
}
