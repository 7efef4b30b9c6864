//! `aobake bench accuracy` end to end on small cases: it writes the table and the plot, and
//! its numbers say what they should (the reference setting is the most accurate, the paper's
//! normalised values only rank points).

mod common;

use aobake::bench::accuracy::{self, Setting};
use common::scenes;

#[test]
fn writes_a_table_and_a_plot_with_every_setting() {
    let dir = tempfile::tempdir().unwrap();
    let bunny = aobake::io::read_path(&scenes::bunny()).unwrap();
    let md = accuracy::bench(dir.path(), &[("bunny".into(), bunny)], 600, 1, "test").unwrap();
    for s in Setting::table() {
        assert!(md.contains(&format!("| {} |", s.label())), "{}", s.label());
    }
    let png = std::fs::read(dir.path().join("accuracy.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(png.len() > 10_000);
    let written = std::fs::read_to_string(dir.path().join("accuracy.md")).unwrap();
    assert_eq!(written, md);
    // Raycast against the mesh with 1024 rays is the most accurate setting in the summary.
    let summary_line = |label: &str| -> f64 {
        let line = md
            .lines()
            .find(|l| l.starts_with(&format!("| {label} |")))
            .unwrap();
        line.split('|').nth(2).unwrap().trim().parse().unwrap()
    };
    let best = summary_line("raycast mesh K=1024");
    for s in Setting::table() {
        assert!(summary_line(&s.label()) >= best, "{}", s.label());
    }
}
