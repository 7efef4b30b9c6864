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
// Found by the fuzz targets on 2026-12-19 in las.rs and usd_in.rs, fixed on branch
// i16-fuzzfix: each is now a typed error from our own checks before the crate runs (or, for
// the `laz` panic, a caught one).

/// fuzz target `las`: a LAS 1.4 header whose 64-bit point count times the record length
/// overflows u64 inside the `las` crate (`raw::Header::offset_to_end_of_points`), a panic
/// under overflow checks (the test profile) and a wrapped size in release. las.rs could check
/// the raw header's count against the bytes before `las::Reader::new`.
#[test]
fn las_point_count_overflows_the_las_crate() {
    let e = read("las_point_count_overflow.las", InputFormat::Las).expect("read as a model");
    assert!(e.contains("past any 64-bit file size"), "{e}");
}

/// fuzz target `laz`: a LAZ whose chunk table declares a huge number of chunks; the `laz`
/// crate allocates the table up front (tens of GB: "memory allocation failed", an abort).
#[test]
fn laz_huge_chunk_table_is_an_error() {
    let e = read("laz_huge_chunk_table.laz", InputFormat::Las).expect("read as a model");
    assert!(e.contains("invalid LA"), "{e}");
}

/// fuzz target `usdc`: a crate file whose compressed TOKENS section declares an uncompressed
/// size of ~10^17 bytes; `openusd` allocates it before decompressing (an abort).
#[test]
fn usdc_huge_declared_section_size_is_an_error() {
    let e = read("usdc_huge_tokens_size.usdc", InputFormat::Usdc).expect("read as a model");
    assert!(
        e.contains("crate file: a compressed block of 81328676083335168 bytes")
            && e.contains("section TOKENS"),
        "{e}"
    );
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
fn usda_nested_metadata_blocks_finish_quickly() {
    // The second, 551 bytes of 130 nested `[`, came from the fork-mode run after the USD
    // targets' panic hook was silenced.
    for name in [
        "usda_nested_metadata_blocks_slow.usda",
        "usda_nested_brackets_slow.usda",
    ] {
        // Refused before parsing by the nesting bounds (usd_in::MAX_NESTING, 200 brackets, for
        // the first; usd_in::MAX_ARRAY_NESTING, 8 arrays, for the second).
        let e = read(name, InputFormat::Usda).unwrap_or_else(|| panic!("{name}: read as a model"));
        assert!(e.contains("nested deeper than"), "{name}: {e}");
    }
}

/// fuzz target `laz` (found with `-fork=1 -ignore_crashes=1`, past the two above): a LAZ whose
/// chunk sizes run past the compressed data; the `laz` crate's chunk iterator splits its
/// buffer at a size beyond its end (`byteslice.rs`, "mid > len"), a panic while reading
/// points. Not minimised: `tmin` slid to the header overflow above.
#[test]
fn laz_chunk_past_the_data_is_an_error() {
    // The panic is caught (las.rs, `guarded`); its message still reaches stderr through the
    // default hook.
    let e = read("laz_chunk_past_the_data.laz", InputFormat::Las).expect("read as a model");
    assert!(e.contains("crate failed on this file (mid > len)"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// Found on 2026-12-19 by the deterministic run (scripts/fuzz.sh: -seed=1, fixed -runs) after the
// fixes above, not fixed yet: ignored, since each aborts the test process. Until they are
// fixed the `laz` and `usdc` steps of scripts/fuzz.sh fail on them (deterministically).

/// fuzz target `usdc` (5th input from seed 1): a value's array count, read by openusd at the
/// value's file offset when the reader asks for a field (`read_vec` in `usdc/reader.rs`,
/// reached from `local_xform` -> `attr` -> `field`), is ~2 * 10^18; openusd allocates
/// `vec![0u32; count]` before reading, "memory allocation failed", an abort. The section
/// checks do not see it: it needs the FIELDS value reps (LZ4-compressed) walked and every
/// array's count checked against the file, or a fix in openusd (docs/upstream,
/// openusd-crate-declared-sizes.md covers the same pattern). Not minimised.
#[test]
#[ignore = "aborts: openusd allocates a value array's declared count (not fixed yet)"]
fn usdc_huge_value_array_count_is_an_error() {
    let e = read("usdc_value_array_count_huge.usdc", InputFormat::Usdc).expect("read as a model");
    assert!(e.contains("USD"), "{e}");
}

/// fuzz target `laz` (189th input from seed 1): a 749-byte LAZ 1.4 (point format 6, layered
/// compression) whose compressed point data was mutated (bytes 538-541 became ff ff ff 08),
/// which peaks at 3.9 GB RSS inside the `laz` crate, over the fuzz step's 2 GiB limit. The
/// header, the laszip VLR (chunk size 50000, one 30-byte item) and the chunk table are the
/// seed's; the mutated bytes are where layered chunks keep their point count and layer sizes
/// (u32 each), so the likely cause, not yet confirmed, is a layer buffer sized from them; a
/// prescan would check them against the chunk's bytes from the chunk table. Not minimised.
#[test]
#[ignore = "allocates about 4 GB inside the laz crate (not fixed yet)"]
fn laz_huge_layer_sizes_are_an_error() {
    let e = read("laz_oom_seed1.laz", InputFormat::Las).expect("read as a model");
    assert!(e.contains("LAZ"), "{e}");
}

/// fuzz target `las` (from seed 1, after the fixes above): a LAS 1.4 header whose header size
/// field is 0; the prescan read the 1.4 fields (the EVLR start, the 64-bit count) only for a
/// header size of 375 or more, while the `las` crate reads them for any 1.4 file, so the first
/// EVLR's length of 30 GB (`raw/vlr.rs:86`, a buffer resized to it) went unchecked: an abort.
/// Fixed: the prescan reads them whenever the minor version is 4 or more, and checks every
/// EVLR in the chain.
#[test]
fn las_huge_evlr_with_a_zero_header_size_is_an_error() {
    let e = read("las_evlr_zero_header_size.las", InputFormat::Las).expect("read as a model");
    assert!(e.contains("EVLR 0 declares 30064771072 bytes"), "{e}");
}
