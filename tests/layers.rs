//! The layers of docs/architecture.md, checked: every `crate::` path a module of `src/` names
//! belongs to a lower layer, so the dependencies point one way (geometry -> index -> normals /
//! ao / effects -> gpu -> options -> backend -> plan -> batch, render, service -> bench; the CLI
//! in main.rs on top).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Each top-level module of the library and its layer (lower layers never name higher ones).
const LAYERS: &[(&str, u32)] = &[
    ("stage", 0),
    ("scene", 0),
    ("progress", 1),
    ("geometry", 1),
    ("index", 2),
    ("io", 3),
    ("normals", 3),
    ("ao", 4),
    ("sandbox", 4),
    ("effects", 5),
    ("gpu", 5),
    ("options", 6),
    ("backend", 7),
    ("plan", 8),
    ("store", 8),
    ("batch", 9),
    ("render", 9),
    ("service", 9),
    // The accuracy bench draws its error maps with render's rasterizer.
    ("bench", 10),
];

fn sources(path: &Path, out: &mut Vec<PathBuf>) {
    collect(path, out);
    out.retain(|f| f.extension().is_some_and(|e| e == "rs"));
}

/// The modules a file names as `crate::<module>`.
fn named_modules(text: &str) -> Vec<String> {
    text.match_indices("crate::")
        .map(|(i, m)| {
            text[i + m.len()..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect()
        })
        .collect()
}

#[test]
fn dependencies_point_down_the_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let layer: BTreeMap<&str, u32> = LAYERS.iter().copied().collect();
    let mut violations = Vec::new();
    for (module, rank) in LAYERS {
        let mut files = Vec::new();
        let dir = src.join(module);
        sources(if dir.is_dir() { &dir } else { &src }, &mut files);
        if !dir.is_dir() {
            files.retain(|f| f.file_stem().is_some_and(|s| s == *module));
        }
        assert!(!files.is_empty(), "no source for module {module}");
        for file in files {
            let text = std::fs::read_to_string(&file).unwrap();
            for used in named_modules(&text) {
                match layer.get(used.as_str()) {
                    Some(r) if used != *module && r >= rank => violations.push(format!(
                        "{} ({module}, layer {rank}) names crate::{used} (layer {r})",
                        file.display()
                    )),
                    None if !used.is_empty() => {
                        violations.push(format!("{}: crate::{used} has no layer", file.display()))
                    }
                    _ => {}
                }
            }
        }
    }
    assert!(violations.is_empty(), "{}", violations.join("\n"));
}

/// Every module lib.rs declares has a layer, and every layer is a module.
#[test]
fn every_module_has_a_layer() {
    let lib =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
    let mut declared: Vec<&str> = lib
        .lines()
        .filter_map(|l| l.strip_prefix("pub mod "))
        .map(|l| l.trim_end_matches(';'))
        .collect();
    declared.sort();
    let mut layered: Vec<&str> = LAYERS.iter().map(|(m, _)| *m).collect();
    layered.sort();
    assert_eq!(declared, layered);
}

/// The repository stands alone (issue 19, row 1): no test, bench, example, script or CI step
/// reads a file from beside the checkout, where a user who clones it has nothing. Every string
/// literal starting with `../` is resolved where it would be (the file's folder for
/// `include_bytes!` / `include_str!`, the checkout, the tests' working directory, otherwise)
/// and must not name an existing file or folder outside the checkout. (Fixtures of hostile
/// inputs that point outside a temporary folder name nothing that exists, and pass.)
#[test]
fn nothing_reads_from_beside_the_checkout() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for dir in [
        "src",
        "tests",
        "examples",
        "scripts",
        "fuzz/fuzz_targets",
        ".ci",
    ] {
        collect(&root.join(dir), &mut files);
    }
    let mut outside = Vec::new();
    for file in &files {
        let Ok(text) = std::fs::read_to_string(file) else {
            continue;
        };
        for (at, path) in climbing_literals(&text) {
            let before = text[..at].trim_end();
            let included = ["include_bytes!(", "include_str!(", "concat!("]
                .iter()
                .any(|m| before.ends_with(m));
            let base = match file.parent() {
                Some(folder) if included => folder,
                _ => root,
            };
            if names_something_outside(root, base, path) {
                outside.push(format!("{}: {path:?}", file.display()));
            }
        }
    }
    assert!(
        outside.is_empty(),
        "files read from beside the checkout: {outside:?}"
    );
}

/// Each string literal that starts with `../`, with the offset of its opening quote.
fn climbing_literals(text: &str) -> Vec<(usize, &str)> {
    let needle = format!("{}../", '"');
    let mut out = Vec::new();
    let mut rest = 0;
    while let Some(open) = text[rest..].find(&needle).map(|i| rest + i) {
        let start = open + 1;
        let end = text[start..].find('"').map_or(text.len(), |i| start + i);
        out.push((open, &text[start..end]));
        rest = (end + 1).min(text.len());
    }
    out
}

/// Whether `path`, resolved from `base`, is an existing file or folder outside `root`.
fn names_something_outside(root: &Path, base: &Path, path: &str) -> bool {
    let (Ok(root), Ok(target)) = (root.canonicalize(), base.join(path).canonicalize()) else {
        return false;
    };
    !target.starts_with(root)
}

#[test]
fn a_path_to_a_sibling_of_the_checkout_is_found() {
    let dir = tempfile::tempdir().unwrap();
    let (repo, sibling) = (dir.path().join("repo"), dir.path().join("models"));
    std::fs::create_dir_all(repo.join("tests")).unwrap();
    std::fs::create_dir_all(&sibling).unwrap();
    std::fs::write(sibling.join("bunny.ply"), b"ply").unwrap();
    assert!(names_something_outside(&repo, &repo, "../models/bunny.ply"));
    assert!(!names_something_outside(
        &repo,
        &repo,
        "../nothing/bunny.ply"
    ));
    assert!(!names_something_outside(
        &repo,
        &repo.join("tests"),
        "../tests"
    ));
    let text = r#"include_bytes!("../../a.ttf") and "../b""#;
    let found: Vec<&str> = climbing_literals(text)
        .into_iter()
        .map(|(_, p)| p)
        .collect();
    assert_eq!(found, ["../../a.ttf", "../b"]);
}

/// Every file under `path` (text or not; unreadable ones are skipped by the caller).
fn collect(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        for entry in std::fs::read_dir(path).unwrap() {
            let p = entry.unwrap().path();
            if !p.ends_with("node_modules") {
                collect(&p, out);
            }
        }
    } else if path.is_file() {
        out.push(path.to_path_buf());
    }
}
