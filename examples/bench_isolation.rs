//! What the isolated decoder costs per job (docs/benchmarks.md, "Decoder isolation"): the bunny
//! sampled to N points (with normals, binary PLY, as a content pipeline sends them), decoded
//! in this process and in an isolated child of the release binary, then whole bakes (the
//! default method) with each; runs alternate between the two so a drifting host affects both.
//!
//!     cargo build --release && cargo run --release --example bench_isolation -- --points 10000

use std::path::PathBuf;
use std::time::Instant;

use aobake::io::{self, DecodeLimits, InputFormat, OutputFormat};
use aobake::options::BakeOptions;
use aobake::plan::{self, Decoding};
use aobake::progress::Silent;
use aobake::sandbox::{DecodeJob, Decoder, Input, Isolation};
use clap::Parser;

#[derive(Parser)]
struct Args {
    /// The aobake binary whose `decode-child` runs the isolated decodes.
    #[arg(long, default_value = "target/release/aobake")]
    program: PathBuf,
    #[arg(long, default_value = "assets/bunny.ply")]
    model: PathBuf,
    #[arg(long, default_value_t = 10_000)]
    points: usize,
    /// Runs of each measurement (the median is shown).
    #[arg(long, default_value_t = 40)]
    runs: usize,
    /// Start each job's child when the job comes, instead of taking a spare started ahead.
    #[arg(long)]
    no_spare: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2] * 1e3
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mesh = io::read_path(&args.model)?;
    let s = aobake::geometry::sampling::sample_mesh(&mesh, args.points, 1)?;
    let bytes = io::ply_out::write_points(mesh.origin, &s.positions, Some(&s.normals));
    let in_process = Decoding::in_process();
    let isolated = Decoding {
        decoder: Decoder::Isolated(Isolation {
            keep_spare: !args.no_spare,
            ..Isolation::new(&args.program)
        }),
        limits: DecodeLimits::default(),
    };
    let job = DecodeJob {
        input: Input::Bytes(&bytes),
        format: InputFormat::Ply,
        base_dir: None,
        limits: DecodeLimits::default(),
    };
    let opts = BakeOptions::default();
    let (mut dec, mut dec_iso, mut whole, mut whole_iso) = (vec![], vec![], vec![], vec![]);
    for _ in 0..args.runs.max(1) {
        for (decoding, out) in [(&in_process, &mut dec), (&isolated, &mut dec_iso)] {
            let t = Instant::now();
            decoding.decoder.decode(&job, &Silent)?;
            out.push(t.elapsed().as_secs_f64());
        }
        for (decoding, out) in [(&in_process, &mut whole), (&isolated, &mut whole_iso)] {
            let t = Instant::now();
            plan::bake_bytes(
                &bytes,
                InputFormat::Ply,
                None,
                OutputFormat::Glb,
                &opts,
                decoding,
                &Silent,
            )?;
            out.push(t.elapsed().as_secs_f64());
        }
    }
    let (d, di, w, wi) = (
        median(dec),
        median(dec_iso),
        median(whole),
        median(whole_iso),
    );
    println!(
        "bench_isolation: {} points ({} bytes of binary PLY with normals), median of {} runs, {} threads, {}",
        args.points,
        bytes.len(),
        args.runs,
        rayon::current_num_threads(),
        if args.no_spare { "a child started per job" } else { "a spare child started ahead" }
    );
    println!();
    println!(
        "| what | in process (ms) | isolated (ms) | isolation costs (ms) | of the whole bake |"
    );
    println!("|---|---:|---:|---:|---:|");
    println!("| decode | {d:.2} | {di:.2} | {:.2} | |", di - d);
    println!(
        "| whole bake (horizon, decode to encode) | {w:.2} | {wi:.2} | {:.2} | {:.1}% |",
        wi - w,
        (wi - w) / w * 100.0
    );
    Ok(())
}
