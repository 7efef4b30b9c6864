//! The runners: a whole job from bytes or a file to bytes or a file, as the service and the
//! CLI run it. They add the `decode` stage before the plan and `encode` after it.

use std::path::Path;

use super::report::{DecodeReport, EncodeReport, Report, Stage, StageName};
use super::{bake_stages, run_stage, stages, BakeError};
use crate::ao::AoError;
use crate::io::{self, DecodeLimits, InputData, IoError, PointAsset};
use crate::options::{BakeOptions, DEFAULT_MESH_POINTS};
use crate::progress::Observer;
use crate::sandbox::{DecodeError, DecodeJob, Decoder, Input};
use crate::scene::Scene;

/// How the decode stage runs: in this process or in an isolated child ([`Decoder`]), within
/// which limits. The service isolates every job; the CLI isolates unless told not to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Decoding {
    pub decoder: Decoder,
    pub limits: DecodeLimits,
}

impl Decoding {
    /// In this process, without limits: for embedding and benchmarks of the bake itself.
    pub fn in_process() -> Decoding {
        Decoding {
            decoder: Decoder::InProcess,
            limits: DecodeLimits::UNLIMITED,
        }
    }
}

/// Decodes `bytes`, bakes them and encodes the asset: the whole job of the service, with the
/// report of every stage (`decode` to `encode`). `base_dir` resolves external buffers of a
/// `.gltf` (the service passes `None`: a request holds one file). A job of more points than
/// `decoding.limits` allows (the input's, or the samples asked of a mesh) is refused right after
/// decoding, before any per-point stage allocates.
pub fn bake_bytes(
    bytes: &[u8],
    in_format: io::InputFormat,
    base_dir: Option<&Path>,
    out_format: io::OutputFormat,
    opts: &BakeOptions,
    decoding: &Decoding,
    observer: &dyn Observer,
) -> Result<(Vec<u8>, Report), BakeError> {
    let input = Input::Bytes(bytes);
    bake_to_bytes(
        input, in_format, base_dir, out_format, opts, decoding, observer,
    )
}

/// [`bake_bytes`] for bytes in memory or in a file (which an isolated decoder opens itself,
/// so that this process never holds them).
pub fn bake_to_bytes(
    input: Input<'_>,
    in_format: io::InputFormat,
    base_dir: Option<&Path>,
    out_format: io::OutputFormat,
    opts: &BakeOptions,
    decoding: &Decoding,
    observer: &dyn Observer,
) -> Result<(Vec<u8>, Report), BakeError> {
    let job = DecodeJob {
        input,
        format: in_format,
        base_dir,
        limits: decoding.limits,
    };
    bake_and_encode(&job, &decoding.decoder, opts, observer, |asset, input| {
        let out = io::write_bytes_with(asset, input, out_format)?;
        let len = out.len();
        Ok((out, len))
    })
}

/// Reads `input`, bakes it and writes `output` atomically (a temporary file renamed into
/// place, so a failed bake leaves no partial file). The decode stage's time includes the read,
/// the encode stage's the write. A `.gltf` output is JSON with its buffer in a separate `.bin`
/// beside it (same stem), both written in full before either is renamed into place. A `.json`
/// output is a 3D Tiles tileset whose tiles go into a new folder beside it
/// ([`io::tiles_out::write_tileset`]).
pub fn bake_file(
    input: &Path,
    output: &Path,
    opts: &BakeOptions,
    decoding: &Decoding,
    observer: &dyn Observer,
) -> Result<Report, BakeError> {
    opts.validate()?;
    io::check_output_path(output)?;
    let target = io::OutputTarget::from_path(output)?;
    let in_format = io::InputFormat::from_path(input)?;
    let job = DecodeJob {
        input: Input::File(input),
        format: in_format,
        base_dir: input.parent(),
        limits: decoding.limits,
    };
    let decoder = &decoding.decoder;
    let ((), report) = match target {
        io::OutputTarget::Tileset => bake_and_encode(&job, decoder, opts, observer, |asset, _| {
            let opts = io::tiles_out::TileOptions::default();
            let written = io::tiles_out::write_tileset(asset, output, &opts)?;
            Ok(((), written.bytes))
        })?,
        io::OutputTarget::File(io::OutputFormat::Gltf) => {
            bake_gltf(&job, decoder, opts, output, observer)?
        }
        // Streamed into the file: the GLB (or PLY) is never whole in memory beside the baked
        // points.
        io::OutputTarget::File(io::OutputFormat::Glb) => {
            bake_and_encode(&job, decoder, opts, observer, |asset, _| {
                let glb = io::gltf_out::Glb::new(asset)?;
                io::write_atomic_with(output, |w| glb.write_to(w))?;
                Ok(((), glb.file_len()))
            })?
        }
        io::OutputTarget::File(io::OutputFormat::Ply) => {
            bake_and_encode(&job, decoder, opts, observer, |asset, _| {
                let ply = io::ply_out::BakedPly::new(asset)?;
                io::write_atomic_with(output, |w| ply.write_to(w))?;
                Ok(((), ply.file_len()))
            })?
        }
        io::OutputTarget::File(out_format) => {
            bake_and_encode(&job, decoder, opts, observer, |asset, input| {
                let out = io::write_bytes_with(asset, input, out_format)?;
                io::write_atomic(output, &out)?;
                Ok(((), out.len()))
            })?
        }
    };
    Ok(report)
}

/// [`bake_file`] to a `.gltf` and the `.bin` of the same stem beside it.
fn bake_gltf(
    job: &DecodeJob<'_>,
    decoder: &Decoder,
    opts: &BakeOptions,
    output: &Path,
    observer: &dyn Observer,
) -> Result<((), Report), BakeError> {
    let stem = output
        .file_stem()
        .and_then(|s| s.to_str())
        .filter(|s| !s.is_empty())
        .unwrap_or("asset");
    let bin_name = format!("{stem}.bin");
    let bin_path = output.with_file_name(&bin_name);
    bake_and_encode(job, decoder, opts, observer, |asset, _| {
        let (json, bin) = io::gltf_out::write_gltf_external(asset, &bin_name)?;
        io::write_atomic_all(&[(output, &json), (&bin_path, &bin)])?;
        Ok(((), json.len() + bin.len()))
    })
}

/// The decode stage: the scene, refused when it has more points than the limits allow.
fn decode(
    job: &DecodeJob<'_>,
    decoder: &Decoder,
    opts: &BakeOptions,
    observer: &dyn Observer,
) -> Result<(Scene, Stage), BakeError> {
    let s = decoder.decode(job, observer).map_err(|e| match e {
        DecodeError::Io(e) => BakeError::Io(e),
        DecodeError::Cancelled => BakeError::Ao(AoError::Cancelled),
        e => BakeError::Decode(e),
    })?;
    let points = if s.is_mesh() {
        opts.points.unwrap_or(DEFAULT_MESH_POINTS)
    } else {
        s.len()
    };
    // A point input beyond what a bake can index is refused here; a mesh's sample count is
    // refused by the sampler, which names --points.
    let limit = match s.is_mesh() {
        true => job.limits.max_points,
        false => job.limits.max_points.min(crate::geometry::MAX_POINTS),
    };
    if points > limit {
        return Err(BakeError::TooManyPoints { points, limit });
    }
    let report = DecodeReport {
        isolated: decoder.is_isolated(),
        vertices: s.len(),
        triangles: s.triangles.len(),
    };
    Ok((s, Stage::Decode(report)))
}

/// Decodes, bakes and hands the asset to `encode`, with what of the input a writer may keep
/// (its colours, a LAS/LAZ input's records), which returns what it made and its size in bytes. The asset's own copy of the report (glTF `extras`) lists the stages up to the last
/// effect: the encode stage's time cannot be inside the file it writes.
fn bake_and_encode<T>(
    job: &DecodeJob<'_>,
    decoder: &Decoder,
    opts: &BakeOptions,
    observer: &dyn Observer,
    encode: impl FnOnce(&PointAsset<'_>, &InputData<'_>) -> Result<(T, usize), IoError>,
) -> Result<(T, Report), BakeError> {
    opts.validate()?;
    let mut report = Report::new(opts);
    let scene = run_stage(&mut report, StageName::Decode, observer, || {
        decode(job, decoder, opts, observer)
    })?;
    let bake = bake_stages(scene, opts, stages::Devices::Select, observer, &mut report)?;
    let extras = serde_json::to_value(&report)
        .map_err(|e| BakeError::Internal(format!("the report is not JSON: {e}")))?;
    let out = run_stage(&mut report, StageName::Encode, observer, || {
        let baked = bake.finish(Report::new(opts));
        let (out, bytes) = encode(&baked.asset(&extras), &baked.input())?;
        Ok((out, Stage::Encode(EncodeReport { bytes })))
    })?;
    Ok((out, report))
}
