//! Which backend a job gets: the one policy that turns `--device` and the job's size into a
//! device (the fallback after a failure is [`super::Backends::run`]'s).

use std::sync::{Arc, OnceLock};

use super::{Backends, Gpu};
use crate::ao::Method;
use crate::gpu::probe::Found;
use crate::gpu::GpuAccess;
use crate::options::DeviceChoice;

/// Smallest job `--device auto` sends to a hardware GPU: below it the fixed cost of a job
/// (buffers, upload, one submit and readback: a few milliseconds) is a large share of the CPU's
/// whole time. Not measured on a hardware GPU yet (scripts/device_bench.sh does); software
/// adapters (lavapipe) are never chosen by `auto`, see [`select`].
/// `AOBAKE_GPU_AUTO_MIN_POINTS` overrides it (see [`auto_min_points`]).
pub const AUTO_MIN_POINTS: usize = 50_000;

/// The smallest job `--device auto` sends to a hardware GPU: `AOBAKE_GPU_AUTO_MIN_POINTS` when
/// set to a count (an operator who has run scripts/device_bench.sh on their GPU sets the size
/// where its paper table shows the GPU ahead), else [`AUTO_MIN_POINTS`]. Read once.
pub fn auto_min_points() -> usize {
    static MIN: OnceLock<usize> = OnceLock::new();
    *MIN.get_or_init(|| match std::env::var("AOBAKE_GPU_AUTO_MIN_POINTS") {
        Err(_) => AUTO_MIN_POINTS,
        Ok(v) => v.trim().parse().unwrap_or_else(|_| {
            tracing::warn!(
                value = v,
                default = AUTO_MIN_POINTS,
                "AOBAKE_GPU_AUTO_MIN_POINTS is not a count; using the default"
            );
            AUTO_MIN_POINTS
        }),
    })
}

/// Whether `method` has a GPU kernel (a new estimator may start without one).
pub fn has_kernel(method: Method) -> bool {
    matches!(method, Method::Paper | Method::Horizon | Method::Raycast)
}

/// The backends of a job of `points` points, among the GPUs `access` allows.
///
/// - `cpu`: the CPU.
/// - `gpu`: the GPU wherever the method has a kernel (all three have one) and an adapter
///   opens (a software one included: that is how CI tests the path); else the CPU, with a note.
/// - `auto`: the GPU only when the method has a kernel, the job has at least
///   [`auto_min_points`] points and the adapter is a hardware GPU. On a software adapter
///   (lavapipe: Vulkan on the same CPU cores) the kernel was slower than the CPU path at every
///   size measured (docs/gpu.md), so `auto` keeps the CPU there.
pub fn select(choice: DeviceChoice, method: Method, points: usize, access: GpuAccess) -> Backends {
    let gpu = |ctx| Backends::new(Arc::new(Gpu::new(ctx)));
    match choice {
        DeviceChoice::Cpu => Backends::cpu_only(None),
        DeviceChoice::Gpu if !has_kernel(method) => Backends::cpu_only(Some(format!(
            "no GPU kernel for {} yet: ran on the CPU",
            method.name()
        ))),
        DeviceChoice::Gpu => match access.context() {
            Ok(ctx) => gpu(ctx),
            Err(e) => {
                tracing::warn!(error = %e, "device gpu asked for, none usable: running on the CPU");
                Backends::cpu_only(Some(format!("{e}: ran on the CPU")))
            }
        },
        DeviceChoice::Auto
            if !has_kernel(method) || points < auto_min_points() || access == GpuAccess::None =>
        {
            Backends::cpu_only(None)
        }
        // A child process tells the CLI beforehand whether the adapter is hardware, so that a
        // software one is never loaded here (crate::gpu::probe).
        DeviceChoice::Auto
            if access == GpuAccess::Preferred
                && matches!(
                    crate::gpu::probe::preferred(),
                    Some(Found::Software | Found::NoAdapter)
                ) =>
        {
            Backends::cpu_only(None)
        }
        DeviceChoice::Auto => match access.context() {
            Ok(ctx) if ctx.is_hardware() => gpu(ctx),
            _ => Backends::cpu_only(None),
        },
    }
}
