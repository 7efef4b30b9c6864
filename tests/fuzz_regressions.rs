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
