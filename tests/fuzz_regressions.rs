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

/// fuzz target `usdc`, before the USD targets silenced libfuzzer-sys's panic hook: `openusd`
/// panics on these crate files (token indices past the TOKENS table, in a path at
/// `usdc/reader.rs:404` and in a field at `:519`; a TOKENS size past isize::MAX, "capacity
/// overflow"), and usd_in.rs catches the panic and returns an error, which is what this checks.
/// (libfuzzer-sys's hook aborted on the caught panics: not reader bugs. The panic message still
/// reaches stderr through the default hook before the error: reported to the reader's owners.)
#[test]
fn usdc_panics_inside_openusd_are_errors() {
    for name in [
        "usdc_path_token_index_out_of_range.usdc",
        "usdc_field_token_index_out_of_range.usdc",
        "usdc_tokens_size_capacity_overflow.usdc",
    ] {
        let e = read(name, InputFormat::Usdc).unwrap_or_else(|| panic!("{name}: read as a model"));
        assert!(e.contains("USD"), "{name}: {e}");
    }
}

/// fuzz target `usda`: 2 KB of nested blocks in a property's metadata (`xformOpOrder = [...`).
/// openusd's text parser turns each nested level's values into a string through `Debug`
/// (`usda/parser.rs`, `parse_property_metadata_value`), escaping the level below again, so
/// the work grows with the nesting: over 15 s here, a denial of service for the service.
/// Not minimised (each try takes over 10 s).
#[test]
#[ignore = "fixed on branch i16-readers: USD deep nesting"]
fn usda_nested_metadata_blocks_finish_quickly() {
    // The second, 551 bytes of 130 nested `[`, came from the fork-mode run after the USD
    // targets' panic hook was silenced.
    for name in [
        "usda_nested_metadata_blocks_slow.usda",
        "usda_nested_brackets_slow.usda",
    ] {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(read(name, InputFormat::Usda));
        });
        assert!(
            rx.recv_timeout(std::time::Duration::from_secs(10)).is_ok(),
            "{name}: reading it took over 10 s"
        );
    }
}

/// fuzz target `laz` (found with `-fork=1 -ignore_crashes=1`, past the two above): a LAZ whose
/// chunk sizes run past the compressed data; the `laz` crate's chunk iterator splits its
/// buffer at a size beyond its end (`byteslice.rs`, "mid > len"), a panic while reading
/// points. Not minimised: `tmin` slid to the header overflow above.
#[test]
#[ignore = "fixed on branch i16-readers: las.rs checks LAZ chunk sizes against the bytes (LAZ chunk tables)"]
fn laz_chunk_past_the_data_is_an_error() {
    assert!(read("laz_chunk_past_the_data.laz", InputFormat::Las).is_some());
}
