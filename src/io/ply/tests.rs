use std::time::Instant;

use glam::{DVec3, Vec3};

use super::*;

/// One vertex property of a hand-built test file.
#[derive(Clone, Copy)]
enum Value {
    F32(f32),
    F64(f64),
    I32(i32),
    I16(i16),
    U8(u8),
}

/// Writes `values` in the given encoding (each row is one element record).
fn body(encoding: Encoding, rows: &[Vec<Value>]) -> Vec<u8> {
    let mut out = Vec::new();
    for row in rows {
        let mut words = Vec::new();
        for value in row {
            match encoding {
                Encoding::Ascii => words.push(match value {
                    Value::F32(v) => v.to_string(),
                    Value::F64(v) => v.to_string(),
                    Value::I32(v) => v.to_string(),
                    Value::I16(v) => v.to_string(),
                    Value::U8(v) => v.to_string(),
                }),
                Encoding::LittleEndian => match value {
                    Value::F32(v) => out.extend(v.to_le_bytes()),
                    Value::F64(v) => out.extend(v.to_le_bytes()),
                    Value::I32(v) => out.extend(v.to_le_bytes()),
                    Value::I16(v) => out.extend(v.to_le_bytes()),
                    Value::U8(v) => out.push(*v),
                },
                Encoding::BigEndian => match value {
                    Value::F32(v) => out.extend(v.to_be_bytes()),
                    Value::F64(v) => out.extend(v.to_be_bytes()),
                    Value::I32(v) => out.extend(v.to_be_bytes()),
                    Value::I16(v) => out.extend(v.to_be_bytes()),
                    Value::U8(v) => out.push(*v),
                },
            }
        }
        if encoding == Encoding::Ascii {
            out.extend(words.join(" ").bytes());
            out.push(b'\n');
        }
    }
    out
}

fn file(encoding: Encoding, header: &str, rows: &[Vec<Value>]) -> Vec<u8> {
    let format = match encoding {
        Encoding::Ascii => "ascii",
        Encoding::LittleEndian => "binary_little_endian",
        Encoding::BigEndian => "binary_big_endian",
    };
    let mut out =
        format!("ply\nformat {format} 1.0\ncomment test\n{header}end_header\n").into_bytes();
    out.extend(body(encoding, rows));
    out
}

const ENCODINGS: [Encoding; 3] = [Encoding::Ascii, Encoding::LittleEndian, Encoding::BigEndian];

/// A unit quad (two triangles after the fan) with normals, colours and an ignored property.
const QUAD_HEADER: &str = "element vertex 4\nproperty float x\nproperty float y\n\
    property float z\nproperty float nx\nproperty float ny\nproperty float nz\n\
    property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float quality\n\
    element face 1\nproperty list uchar int vertex_indices\n";

fn quad_rows() -> Vec<Vec<Value>> {
    use Value::*;
    let corners = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    let mut rows: Vec<Vec<Value>> = corners
        .iter()
        .map(|&[x, y]| {
            vec![
                F32(x),
                F32(y),
                F32(2.5),
                F32(0.0),
                F32(0.0),
                F32(1.0),
                U8(255),
                U8(128),
                U8(0),
                F32(7.0),
            ]
        })
        .collect();
    rows.push(vec![U8(4), I32(0), I32(1), I32(2), I32(3)]);
    rows
}

#[test]
fn ascii_and_both_endiannesses_agree() {
    let scenes: Vec<Scene> = ENCODINGS
        .iter()
        .map(|&e| read(&file(e, QUAD_HEADER, &quad_rows())).unwrap())
        .collect();
    let s = &scenes[0];
    assert_eq!(s.len(), 4);
    assert_eq!(s.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    assert_eq!(s.origin, DVec3::new(0.5, 0.5, 2.5));
    assert_eq!(s.positions[2], Vec3::new(0.5, 0.5, 0.0));
    assert_eq!(s.normals.as_ref().unwrap()[1], Vec3::Z);
    let c = s.colors.as_ref().unwrap()[0];
    assert_eq!(c.x, 1.0);
    // sRGB 128/255 is linear 0.2158605.
    assert!((c.y - 0.215_860_5).abs() < 1e-6, "{}", c.y);
    assert_eq!(c.z, 0.0);
    assert_eq!(c.w, 1.0);
    assert_eq!(&scenes[1], s);
    assert_eq!(&scenes[2], s);
}

#[test]
fn fast_and_generic_paths_agree() {
    for e in [Encoding::LittleEndian, Encoding::BigEndian] {
        let bytes = file(e, QUAD_HEADER, &quad_rows());
        assert_eq!(
            read_impl(&bytes, true).unwrap(),
            read_impl(&bytes, false).unwrap()
        );
    }
    let bunny = std::fs::read(data("bunny.ply")).unwrap();
    assert_eq!(
        read_impl(&bunny, true).unwrap(),
        read_impl(&bunny, false).unwrap()
    );
}

#[test]
fn lists_and_other_elements_are_skipped() {
    use Value::*;
    // A list inside the vertex element, a second list after the indices and an unknown
    // element between vertices and faces: the fast paths do not apply, the generic one must.
    let header = "element vertex 3\nproperty float x\nproperty list uchar short tags\n\
        property float y\nproperty float z\nelement edge 2\nproperty int a\nproperty int b\n\
        element face 1\nproperty list uchar uint vertex_indices\n\
        property list uchar float texcoord\n";
    let mut rows: Vec<Vec<Value>> = Vec::new();
    for i in 0..3u8 {
        let mut row = vec![F32(f32::from(i)), U8(i)];
        row.extend((0..i).map(|t| I16(-300 * i16::from(t))));
        row.extend([F32(1.0), F32(-f32::from(i))]);
        rows.push(row);
    }
    rows.push(vec![I32(0), I32(1)]);
    rows.push(vec![I32(1), I32(2)]);
    rows.push(vec![
        U8(3),
        I32(2),
        I32(1),
        I32(0),
        U8(2),
        F32(0.5),
        F32(0.5),
    ]);
    let scenes: Vec<Scene> = ENCODINGS
        .iter()
        .map(|&e| {
            let bytes = file(e, header, &rows);
            let fast = read_impl(&bytes, true).unwrap();
            assert_eq!(fast, read_impl(&bytes, false).unwrap(), "{e:?}");
            fast
        })
        .collect();
    assert_eq!(scenes[0].triangles, vec![[2, 1, 0]]);
    let p = &scenes[0].positions;
    assert_eq!(p[2] - p[0], Vec3::new(2.0, 0.0, -2.0));
    assert_eq!(scenes[1], scenes[0]);
    assert_eq!(scenes[2], scenes[0]);
}

#[test]
fn double_and_int_vertices_and_float_colours_with_alpha() {
    use Value::*;
    let header = "element vertex 2\nproperty double x\nproperty int y\nproperty uchar z\n\
        property float red\nproperty float green\nproperty float blue\nproperty uchar alpha\n";
    let rows = vec![
        vec![
            F64(1e6 + 0.001),
            I32(-3),
            U8(200),
            F32(1.0),
            F32(0.5),
            F32(0.0),
            U8(51),
        ],
        vec![
            F64(1e6 - 0.001),
            I32(5),
            U8(0),
            F32(0.0),
            F32(0.0),
            F32(0.0),
            U8(255),
        ],
    ];
    for e in ENCODINGS {
        let s = read(&file(e, header, &rows)).unwrap();
        assert_eq!(s.origin, DVec3::new(1e6, 1.0, 100.0), "{e:?}");
        assert!((s.positions[0].x - 0.001).abs() < 1e-9);
        assert_eq!(s.positions[0].y, -4.0);
        assert_eq!(s.positions[1].z, -100.0);
        assert!(s.normals.is_none() && s.triangles.is_empty());
        let c = s.colors.as_ref().unwrap()[0];
        assert!((c.y - 0.214_041_1).abs() < 1e-6, "{}", c.y); // sRGB 0.5
        assert!((c.w - 0.2).abs() < 1e-6, "alpha stays linear: {}", c.w);
    }
}

#[test]
fn vertex_index_name_polygons_and_short_faces() {
    use Value::*;
    // A pentagon (3 triangles) and a 2-vertex face (skipped), with scalars around the list.
    let header = "element vertex 5\nproperty float x\nproperty float y\nproperty float z\n\
        element face 3\nproperty uchar flags\nproperty list uchar int vertex_index\n\
        property float quality\n";
    let mut rows: Vec<Vec<Value>> = (0..5)
        .map(|i| vec![F32(i as f32), F32(0.0), F32(0.0)])
        .collect();
    rows.push(vec![
        U8(9),
        U8(5),
        I32(0),
        I32(1),
        I32(2),
        I32(3),
        I32(4),
        F32(0.5),
    ]);
    rows.push(vec![U8(9), U8(2), I32(0), I32(1), F32(0.5)]);
    rows.push(vec![U8(9), U8(3), I32(4), I32(3), I32(2), F32(0.5)]);
    for e in ENCODINGS {
        let s = read(&file(e, header, &rows)).unwrap();
        assert_eq!(
            s.triangles,
            vec![[0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 3, 2]],
            "{e:?}"
        );
    }
}

#[test]
fn huge_declared_counts_fail_fast() {
    for e in ENCODINGS {
        for header in [
            "element vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\n",
            "element vertex 18446744073709551615\nproperty uchar x\nproperty uchar y\nproperty uchar z\n",
            "element vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
             element face 1000000000000\nproperty list uchar int vertex_indices\n",
        ] {
            let bytes = file(e, header, &[vec![Value::F32(0.0); 3]]);
            let start = Instant::now();
            let err = read(&bytes).unwrap_err().to_string();
            assert!(err.contains("more than"), "{e:?}: {err}");
            assert!(start.elapsed().as_millis() < 100);
        }
    }
}

#[test]
fn huge_list_count_is_an_error() {
    // The face count fits, but one face claims 2^31 indices.
    let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n\
        property float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list int int vertex_indices\nend_header\n"
        .to_vec();
    bytes.extend([0u8; 12]);
    bytes.extend(i32::MAX.to_le_bytes());
    bytes.extend([0u8; 16]);
    let err = read(&bytes).unwrap_err().to_string();
    assert!(err.contains("runs past the end"), "{err}");
    // ply-rs-bw alone reads items until the data ends (it caps what it preallocates).
    let err = read_impl(&bytes, false).unwrap_err().to_string();
    assert!(err.contains("end of data"), "{err}");
}

#[test]
fn empty_elements_and_duplicate_names() {
    let xyz = "element vertex 1\nproperty float x\nproperty float y\nproperty float z\n";
    // Records without properties take no bytes in binary, a line each in ascii.
    let empty = format!("{xyz}element nothing 1000000000000\n");
    let start = Instant::now();
    let s = read(&file(
        Encoding::LittleEndian,
        &empty,
        &[vec![Value::F32(1.0); 3]],
    ))
    .unwrap();
    assert_eq!(s.len(), 1);
    assert!(start.elapsed().as_millis() < 100);
    let err = read(&file(Encoding::Ascii, &empty, &[vec![Value::F32(1.0); 3]]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("more than"), "{err}");
    let s = read(&file(
        Encoding::Ascii,
        &format!("{xyz}element nothing 2\n"),
        &[vec![Value::F32(1.0); 3], vec![], vec![]],
    ))
    .unwrap();
    assert_eq!(s.len(), 1);
    // ply-rs-bw keeps names in maps: a second declaration would replace the first.
    for (header, expect) in [
        (format!("{xyz}{xyz}"), "element 'vertex' twice"),
        (format!("{xyz}property float x\n"), "property 'x' twice"),
        (
            format!("{xyz}element face 0\nproperty uchar x\nproperty uchar x\n"),
            "element 'face' declares property 'x' twice",
        ),
    ] {
        for e in ENCODINGS {
            let err = read(&file(e, &header, &[vec![Value::F32(1.0); 3]]))
                .unwrap_err()
                .to_string();
            assert!(err.contains(expect), "{e:?}: {err}");
        }
    }
    // Duplicate names in different elements are fine.
    let header = format!("{xyz}element other 0\nproperty float x\n");
    assert!(read(&file(Encoding::Ascii, &header, &[vec![Value::F32(1.0); 3]])).is_ok());
}

#[test]
fn truncated_files_are_errors() {
    for e in ENCODINGS {
        let bytes = file(e, QUAD_HEADER, &quad_rows());
        let header_end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        // Every cut that removes data is an error (ascii may lose just the final newline).
        let last = if e == Encoding::Ascii {
            bytes.len() - 1
        } else {
            bytes.len()
        };
        for cut in 0..last {
            for fast in [true, false] {
                assert!(
                    read_impl(&bytes[..cut], fast).is_err(),
                    "{e:?} cut at {cut} (header ends {header_end}), fast {fast}"
                );
            }
        }
    }
}

#[test]
fn empty_and_random_bytes_are_errors() {
    assert!(read(b"").is_err());
    assert!(read(b"ply\n").is_err());
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut random = Vec::new();
    for _ in 0..4096 {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        random.push(state as u8);
    }
    assert!(read(&random).is_err());
    // A valid header over random data: an error or a scene, never a panic.
    let mut bytes = file(Encoding::LittleEndian, QUAD_HEADER, &[]);
    bytes.extend(&random);
    let _ = read(&bytes);
    let mut bytes = file(Encoding::Ascii, QUAD_HEADER, &[]);
    bytes.extend(&random);
    assert!(read(&bytes).is_err());
}

#[test]
fn bad_face_indices_are_errors() {
    use Value::*;
    let header = "element vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list uchar int vertex_indices\n";
    let vertices: Vec<Vec<Value>> = (0..3)
        .map(|i| vec![F32(i as f32), F32(i as f32 * i as f32), F32(0.0)])
        .collect();
    for (index, expect) in [(3, "only 3 vertices"), (-1, "negative")] {
        let mut rows = vertices.clone();
        rows.push(vec![U8(3), I32(0), I32(1), I32(index)]);
        for e in ENCODINGS {
            let err = read(&file(e, header, &rows)).unwrap_err().to_string();
            assert!(err.contains(expect), "{e:?}: {err}");
        }
    }
}

#[test]
fn header_errors() {
    let missing_z = "element vertex 1\nproperty float x\nproperty float y\n";
    let err = read(&file(
        Encoding::Ascii,
        missing_z,
        &[vec![Value::F32(0.0); 2]],
    ))
    .unwrap_err()
    .to_string();
    assert!(err.contains("x, y or z"), "{err}");
    assert!(read(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n").is_err());
    assert!(read(b"ply\nformat ascii 1.0\nproperty float x\nend_header\n").is_err());
    assert!(read(b"ply\nformat xml 1.0\nend_header\n").is_err());
    assert!(read(b"ply\nelement vertex 0\nend_header\n").is_err());
    let err = read(b"ply\nformat ascii 1.0\nend_header\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("no 'vertex'"), "{err}");
    // ply-rs-bw's messages span lines; ours are one line each.
    for bytes in [
        &b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"[..],
        b"ply\nformat ascii 1.0\nproperty float x\nend_header\n",
        b"ply\nformat xml 1.0\nend_header\n",
        b"ply\nelement vertex 0\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list float int x\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
          property float z\nend_header\n1 2 three\n",
    ] {
        let err = read(bytes).unwrap_err().to_string();
        assert!(!err.contains('\n'), "{err}");
    }
}

fn data(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(name)
}

/// The bunny (binary) and the same data written as ascii read the same.
#[test]
fn ascii_bunny_equals_binary_bunny() {
    let bunny = read(&std::fs::read(data("bunny.ply")).unwrap()).unwrap();
    let mut text = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\n\
         property double z\nelement face {}\nproperty list uchar int vertex_indices\n\
         end_header\n",
        bunny.len(),
        bunny.triangles.len()
    );
    for p in &bunny.positions {
        let w = p.as_dvec3() + bunny.origin;
        text.push_str(&format!("{} {} {}\n", w.x, w.y, w.z));
    }
    for [a, b, c] in &bunny.triangles {
        text.push_str(&format!("3 {a} {b} {c}\n"));
    }
    assert_eq!(read(text.as_bytes()).unwrap(), bunny);
}

/// A binary PLY of `n` points with normals and colours, as scanners write them.
fn scan(n: usize) -> Vec<u8> {
    let mut bytes = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n\
         property float y\nproperty float z\nproperty float nx\nproperty float ny\n\
         property float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
         end_header\n"
    )
    .into_bytes();
    for i in 0..n {
        let t = i as f32 * 0.001;
        for v in [t.cos(), t.sin(), t, 0.0, 0.0, 1.0] {
            bytes.extend(v.to_le_bytes());
        }
        bytes.extend([(i % 256) as u8, 128, 7]);
    }
    bytes
}

/// Timing of a 300k-point binary scan, fast path and ply-rs-bw alone:
/// `cargo test --lib io::ply::tests::decode_timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing, run by hand"]
fn decode_timing() {
    let bytes = scan(300_000);
    for fast in [true, false] {
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            let start = Instant::now();
            let s = read_impl(&bytes, fast).unwrap();
            best = best.min(start.elapsed().as_secs_f64());
            assert_eq!(s.len(), 300_000);
        }
        println!(
            "300k-point binary PLY, fast path {fast}: {:.2} ms",
            best * 1e3
        );
    }
    assert_eq!(
        read_impl(&bytes, true).unwrap(),
        read_impl(&bytes, false).unwrap()
    );
}

#[test]
fn real_models_load_with_their_counts() {
    for (name, vertices, faces) in [("bunny.ply", 28088, 56172), ("airplane.ply", 5400, 10796)] {
        let s = read(&std::fs::read(data(name)).unwrap()).unwrap();
        assert_eq!((s.len(), s.triangles.len()), (vertices, faces), "{name}");
    }
}
