//! Writes the E57 seeds of fuzz/corpus/e57 with the `e57` crate's writer (no Python library
//! writes E57). Not built by anything in the repository: copy it into a scratch crate with
//! `e57 = "0.11.13"` and run it from the repository root, `cargo run -- fuzz/corpus/e57`.
use e57::{E57Writer, Quaternion, Record, RecordValue, Transform, Translation};

fn main() {
    let dir = std::env::args().nth(1).expect("output folder");
    std::fs::create_dir_all(&dir).unwrap();

    // Two posed Cartesian scans with colours and intensity.
    let path = format!("{dir}/two_scans_colour.e57");
    let mut w = E57Writer::from_file(&path, "aobake-fuzz-seed").unwrap();
    for s in 0..2 {
        let prototype = vec![
            Record::CARTESIAN_X_F64,
            Record::CARTESIAN_Y_F64,
            Record::CARTESIAN_Z_F64,
            Record::COLOR_RED_U8,
            Record::COLOR_GREEN_U8,
            Record::COLOR_BLUE_U8,
            Record::INTENSITY_U16,
        ];
        let mut pc = w.add_pointcloud(&format!("scan-{s}"), prototype).unwrap();
        pc.set_transform(Some(Transform {
            rotation: Quaternion {
                w: if s == 0 { 1.0 } else { 0.0 },
                x: if s == 0 { 0.0 } else { 1.0 },
                y: 0.0,
                z: 0.0,
            },
            translation: Translation {
                x: 10.0 * s as f64,
                y: 0.0,
                z: 5.0,
            },
        }));
        for i in 0..6 {
            for j in 0..6 {
                let (x, y) = (i as f64 / 5.0 - 0.5, j as f64 / 5.0 - 0.5);
                pc.add_point(vec![
                    RecordValue::Double(x),
                    RecordValue::Double(y),
                    RecordValue::Double(-2.0 + 0.01 * (x * 6.0).sin()),
                    RecordValue::Integer(i * 40),
                    RecordValue::Integer(j * 40),
                    RecordValue::Integer(200),
                    RecordValue::Integer(1000 * i + j),
                ])
                .unwrap();
            }
        }
        pc.finalize().unwrap();
    }
    w.finalize().unwrap();

    // One spherical scan (the scanner at the origin), single precision.
    let path = format!("{dir}/spherical.e57");
    let mut w = E57Writer::from_file(&path, "aobake-fuzz-seed").unwrap();
    let prototype = vec![
        Record::SPHERICAL_RANGE_F32,
        Record::SPHERICAL_AZIMUTH_F32,
        Record::SPHERICAL_ELEVATION_F32,
    ];
    let mut pc = w.add_pointcloud("sphere", prototype).unwrap();
    for i in 0..8 {
        for j in 0..5 {
            pc.add_point(vec![
                RecordValue::Single(3.0),
                RecordValue::Single(i as f32 * 0.7),
                RecordValue::Single(j as f32 * 0.3 - 0.6),
            ])
            .unwrap();
        }
    }
    pc.finalize().unwrap();
    w.finalize().unwrap();
}
