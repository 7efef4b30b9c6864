//! The kernels' WGSL, composed once, and their pipelines.
//!
//! Every kernel's source is `shaders/common.wgsl` (what several kernels share: the 2-D
//! dispatch index, the cell hash of the grid and normals kernels, the paper and horizon
//! kernels' `CellRuns`) followed by its own file. [`shader_source`] is that text: what
//! [`Pipeline::new`] compiles and what the tests validate with naga, so the two cannot drift.

use super::{Cause, GpuContext, GpuError};

/// One WGSL kernel and the driver in src/gpu/ that runs it (same name).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    Grid,
    Normals,
    Paper,
    Horizon,
    Raycast,
}

impl Kernel {
    pub const ALL: [Kernel; 5] = [
        Kernel::Grid,
        Kernel::Normals,
        Kernel::Paper,
        Kernel::Horizon,
        Kernel::Raycast,
    ];

    /// Its own file in `shaders/`.
    pub fn file(self) -> &'static str {
        match self {
            Kernel::Grid => "grid.wgsl",
            Kernel::Normals => "normals.wgsl",
            Kernel::Paper => "paper.wgsl",
            Kernel::Horizon => "horizon.wgsl",
            Kernel::Raycast => "raycast.wgsl",
        }
    }

    /// Its entry points, in the order [`Pipeline::new`] compiles them.
    pub fn entry_points(self) -> &'static [&'static str] {
        match self {
            Kernel::Grid => &[
                "cell_coords",
                "insert",
                "scan_blocks",
                "add_block_sums",
                "scatter",
            ],
            Kernel::Normals => &["pca_normals"],
            Kernel::Paper => &["smallest", "k_smallest"],
            Kernel::Horizon => &["horizon"],
            Kernel::Raycast => &["raycast"],
        }
    }

    /// Invocations per workgroup: `WORKGROUP` of its file.
    pub const fn workgroup(self) -> u32 {
        match self {
            Kernel::Grid => 256,
            Kernel::Normals | Kernel::Paper | Kernel::Horizon | Kernel::Raycast => 64,
        }
    }

    /// Its storage bindings after the params (binding 0), from binding 1: read-only or not.
    fn storage_read_only(self) -> &'static [bool] {
        match self {
            // positions; cells, owners, counts, placement, scan_data, scan_sums, sorted.
            Kernel::Grid => &[true, false, false, false, false, false, false, false],
            // sorted, cells, owners, counts, starts; normals, neighbours.
            Kernel::Normals => &[true, true, true, true, true, false, false],
            // window, normals, cells; best.
            Kernel::Paper => &[true, true, true, false],
            // window, tiers, points, runs; ao.
            Kernel::Horizon => &[true, true, true, true, false],
            // nodes, order, prims, points, base; open.
            Kernel::Raycast => &[true, true, true, true, true, false],
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

macro_rules! composed {
    ($file:literal) => {
        concat!(
            include_str!("../../shaders/common.wgsl"),
            include_str!(concat!("../../shaders/", $file))
        )
    };
}

/// The WGSL the driver of `kernel` compiles: `shaders/common.wgsl`, then the kernel's own file.
pub fn shader_source(kernel: Kernel) -> &'static str {
    match kernel {
        Kernel::Grid => composed!("grid.wgsl"),
        Kernel::Normals => composed!("normals.wgsl"),
        Kernel::Paper => composed!("paper.wgsl"),
        Kernel::Horizon => composed!("horizon.wgsl"),
        Kernel::Raycast => composed!("raycast.wgsl"),
    }
}

/// A kernel compiled for one device: its bind group layout (params at binding 0, then the
/// storage buffers) and a compute pipeline per entry point. Made once per [`GpuContext`]
/// ([`GpuContext::pipeline`]), shared by every job.
pub(crate) struct Pipeline {
    pub(crate) kernel: Kernel,
    pub(crate) layout: wgpu::BindGroupLayout,
    entries: Vec<wgpu::ComputePipeline>,
}

impl Pipeline {
    pub(crate) fn new(ctx: &GpuContext, kernel: Kernel) -> Result<Pipeline, GpuError> {
        let device = ctx.device();
        let label = kernel.file();
        ctx.scoped(|| {
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(shader_source(kernel).into()),
            });
            let entry = |binding, ty| wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            };
            let mut layout_entries = vec![entry(0, wgpu::BufferBindingType::Uniform)];
            for (b, &read_only) in kernel.storage_read_only().iter().enumerate() {
                layout_entries.push(entry(
                    b as u32 + 1,
                    wgpu::BufferBindingType::Storage { read_only },
                ));
            }
            let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(label),
                entries: &layout_entries,
            });
            let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(label),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let entries = kernel
                .entry_points()
                .iter()
                .map(|entry| {
                    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some(entry),
                        layout: Some(&pipeline_layout),
                        module: &module,
                        entry_point: Some(entry),
                        compilation_options: Default::default(),
                        cache: None,
                    })
                })
                .collect();
            Ok(Pipeline {
                kernel,
                layout,
                entries,
            })
        })
    }

    /// The pipeline of entry point `name`.
    pub(crate) fn entry(&self, name: &str) -> Result<&wgpu::ComputePipeline, GpuError> {
        self.kernel
            .entry_points()
            .iter()
            .position(|e| *e == name)
            .and_then(|at| self.entries.get(at))
            .ok_or_else(|| {
                GpuError::Internal(Cause::from(format!(
                    "no entry point {name} in {}",
                    self.kernel.file()
                )))
            })
    }
}

/// The pipelines of a [`GpuContext`], each compiled on first use; a failure is kept (and
/// handed to every later job) like a success.
pub(crate) struct Pipelines([std::sync::OnceLock<Result<Pipeline, GpuError>>; Kernel::ALL.len()]);

impl Pipelines {
    pub(crate) fn new() -> Pipelines {
        Pipelines(Default::default())
    }

    pub(crate) fn get(&self, ctx: &GpuContext, kernel: Kernel) -> Result<&Pipeline, GpuError> {
        self.0[kernel.index()]
            .get_or_init(|| Pipeline::new(ctx, kernel))
            .as_ref()
            .map_err(Clone::clone)
    }
}
