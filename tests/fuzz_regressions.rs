//! Inputs the fuzz targets (fuzz/fuzz_targets, scripts/fuzz.sh) found, minimised with `cargo
//! fuzz tmin`, kept as ordinary tests: each must give an error or a scene, never a panic, an
//! abort, a hang or an allocation out of proportion to its size. The inputs are in
//! tests/data/fuzz/, named after what they were. See docs/testing.md, "Fuzzing".

use std::path::{Path, PathBuf};

use aobake::io::{read_bytes, InputFormat};

fn data(name: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/fuzz")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Reads a regression input; it must not panic. Returns the error message, if any.
fn read(name: &str, format: InputFormat) -> Option<String> {
    read_bytes(&data(name), format, None)
        .err()
        .map(|e| e.to_string())
}

/// The committed seeds (fuzz/corpus/<target>/) are valid models: a seed the reader refuses
/// would start the fuzzer in the error paths only.
#[test]
fn every_fuzz_seed_is_a_valid_model() {
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let targets = [
        ("ply", InputFormat::Ply),
        ("gltf", InputFormat::Gltf),
        ("glb", InputFormat::Glb),
        ("obj", InputFormat::Obj),
        ("xyz", InputFormat::Xyz),
        ("usda", InputFormat::Usda),
        ("usdc", InputFormat::Usdc),
        ("usdz", InputFormat::Usdz),
        ("las", InputFormat::Las),
        ("laz", InputFormat::Las),
        ("e57", InputFormat::E57),
    ];
    for (target, format) in targets {
        let mut seeds: Vec<PathBuf> = std::fs::read_dir(corpus.join(target))
            .unwrap_or_else(|e| panic!("fuzz/corpus/{target}: {e}"))
            .map(|e| e.unwrap().path())
            .collect();
        seeds.sort();
        assert!(!seeds.is_empty(), "no seeds for {target}");
        for seed in seeds {
            let bytes = std::fs::read(&seed).unwrap();
            assert!(
                bytes.len() <= 16 * 1024,
                "{}: keep seeds small",
                seed.display()
            );
            let scene = read_bytes(&bytes, format, None)
                .unwrap_or_else(|e| panic!("{}: {e}", seed.display()));
            assert!(!scene.is_empty(), "{}: no points", seed.display());
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Found by the fuzz targets on 2026-12-19 in readers owned by branch i16-readers (las.rs,
// usd_in.rs): kept here, ignored until that branch lands. Run them with `cargo test --test
// fuzz_regressions -- --ignored`; until the fix each aborts or panics the test process.

/// fuzz target `las`: a LAS 1.4 header whose 64-bit point count times the record length
/// overflows u64 inside the `las` crate (`raw::Header::offset_to_end_of_points`), a panic
/// under overflow checks (the test profile) and a wrapped size in release. las.rs could check
/// the raw header's count against the bytes before `las::Reader::new`.
#[test]
#[ignore = "fixed on branch i16-readers: las.rs checks the header's point count before the las crate multiplies it"]
fn las_point_count_overflows_the_las_crate() {
    assert!(read("las_point_count_overflow.las", InputFormat::Las).is_some());
}

/// fuzz target `laz`: a LAZ whose chunk table declares a huge number of chunks; the `laz`
/// crate allocates the table up front (tens of GB: "memory allocation failed", an abort).
#[test]
#[ignore = "fixed on branch i16-readers: LAZ huge chunk tables"]
fn laz_huge_chunk_table_is_an_error() {
    assert!(read("laz_huge_chunk_table.laz", InputFormat::Las).is_some());
}

/// fuzz target `usdc`: a crate file whose compressed TOKENS section declares an uncompressed
/// size of ~10^17 bytes; `openusd` allocates it before decompressing (an abort).
#[test]
#[ignore = "fixed on branch i16-readers: usd_in.rs bounds the crate file's declared section sizes"]
fn usdc_huge_declared_section_size_is_an_error() {
    assert!(read("usdc_huge_tokens_size.usdc", InputFormat::Usdc).is_some());
}
