//! Issue 16: hostile inputs that aborted the process or took gigabytes on main (3f67055) are
//! refused by the readers with typed errors, before the allocation or decode they would have
//! caused. Each test finishing at all (no abort, no OOM kill) is part of what it checks; none
//! asserts a time.
#![allow(dead_code)]

mod common;

use std::io::Cursor;

use aobake::io::e57::E57Error;
use aobake::io::las::LasError;
use aobake::io::usd_in::UsdReadError;
use aobake::io::{read_bytes_limited, DecodeLimits, InputFormat, IoError};
use common::hostile;

fn read(bytes: &[u8], format: InputFormat, limits: &DecodeLimits) -> Result<(), IoError> {
    read_bytes_limited(bytes, format, None, limits).map(|_| ())
}

// ---------------------------------------------------------------------------------------------
// LAZ

#[test]
fn laz_chunk_table_claiming_4_billion_chunks_is_refused_before_allocating() {
    let (bytes, ext, _) = hostile::laz_huge_chunk_table();
    assert_eq!(ext, "laz");
    assert!(bytes.len() < 1024, "{} bytes", bytes.len());
    // No limits: the chunk count is refused for what the file can hold, whatever the caller
    // allows (the CLI reads unlimited).
    let e = read(&bytes, InputFormat::Las, &DecodeLimits::UNLIMITED).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            IoError::Las(LasError::ImplausibleChunks {
                chunks: 4_294_967_295,
                ..
            })
        ),
        "{e:?}"
    );
    assert!(msg.contains("4294967295") && msg.contains("bytes"), "{msg}");
}

#[test]
fn laz_with_an_honest_chunk_table_still_reads() {
    // The same file with the count put back to its one chunk: the pre-scan must accept what
    // the laz crate writes.
    let (mut bytes, _, _) = hostile::laz_huge_chunk_table();
    let data = u32::from_le_bytes(bytes[96..100].try_into().unwrap()) as usize;
    let table = u64::from_le_bytes(bytes[data..data + 8].try_into().unwrap()) as usize;
    bytes[table + 4..table + 8].copy_from_slice(&1u32.to_le_bytes());
    let s = read_bytes_limited(&bytes, InputFormat::Las, None, &DecodeLimits::default()).unwrap();
    assert_eq!(s.positions.len(), 10);
}

#[test]
fn laz_header_declaring_60m_points_is_refused_before_decoding() {
    let (bytes, _, _) = hostile::laz_60m_identical_points();
    assert!(bytes.len() < 2 << 20, "{} bytes", bytes.len());
    let e = read(&bytes, InputFormat::Las, &DecodeLimits::default()).unwrap_err();
    assert!(
        matches!(
            e,
            IoError::TooManyPoints {
                points: 60_000_000,
                limit: 5_000_000,
                ..
            }
        ),
        "{e:?}"
    );
    assert_eq!(
        e.to_string(),
        "the LAZ header declares 60000000 points, more than the limit of 5000000"
    );
}

#[test]
fn laz_60m_points_over_the_decode_budget_is_refused_before_decoding() {
    let (bytes, _, _) = hostile::laz_60m_identical_points();
    let limits = DecodeLimits {
        max_points: usize::MAX,
        max_bytes: 1 << 30,
        ..DecodeLimits::UNLIMITED
    };
    let e = read(&bytes, InputFormat::Las, &limits).unwrap_err();
    match &e {
        IoError::OverBudget { bytes, limit, what } => {
            assert_eq!(*limit, 1 << 30);
            assert!(*bytes > *limit, "{bytes}");
            assert!(what.contains("60000000"), "{what}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn laz_60m_fixture_is_a_valid_laz_of_identical_points() {
    // The fixture must be what it claims, or the refusal above would prove nothing: the `las`
    // crate opens it, reads across a chunk boundary, and seeks into the last chunk.
    let (bytes, _, _) = hostile::laz_60m_identical_points();
    let mut r = las::Reader::new(Cursor::new(bytes)).unwrap();
    assert_eq!(r.header().number_of_points(), 60_000_000);
    let first = r.read_points(60_000).unwrap();
    assert_eq!(first.len(), 60_000);
    r.seek(59_999_990).unwrap();
    let last = r.read_points(100).unwrap();
    assert_eq!(last.len(), 10);
    for p in first.points().chain(last.points()) {
        let p = p.unwrap();
        assert_eq!((p.x, p.y, p.z), (1.0, 2.0, 3.0));
    }
}

// ---------------------------------------------------------------------------------------------
// E57

#[test]
fn e57_prototype_whose_fields_all_take_0_bits_is_refused_before_reading_points() {
    let (bytes, ext, ctype) = hostile::e57_zero_bit_fields();
    assert_eq!((ext, ctype), ("e57", "application/e57"));
    let e = read(&bytes, InputFormat::E57, &DecodeLimits::UNLIMITED).unwrap_err();
    assert!(
        matches!(e, IoError::E57(E57Error::ZeroBitRecord { scan: 0 })),
        "{e:?}"
    );
    assert!(e.to_string().contains("0 bits"), "{e}");
}

/// A valid E57 of one scan of `n` points with Double coordinates.
fn e57_points(n: usize) -> Vec<u8> {
    use e57::{Record, RecordDataType, RecordName, RecordValue};
    let double = |name| Record {
        name,
        data_type: RecordDataType::Double {
            min: None,
            max: None,
        },
    };
    let mut cursor = Cursor::new(Vec::new());
    {
        let mut w = e57::E57Writer::new(&mut cursor, "e57-points").unwrap();
        let proto = vec![
            double(RecordName::CartesianX),
            double(RecordName::CartesianY),
            double(RecordName::CartesianZ),
        ];
        let mut pc = w.add_pointcloud("scan", proto).unwrap();
        for i in 0..n {
            let v = RecordValue::Double(i as f64);
            pc.add_point(vec![v.clone(), RecordValue::Double(0.0), v])
                .unwrap();
        }
        pc.finalize().unwrap();
        w.finalize().unwrap();
    }
    cursor.into_inner()
}

#[test]
fn e57_scans_declaring_more_points_than_the_limit_are_refused_before_reading() {
    let bytes = e57_points(1000);
    let limits = DecodeLimits {
        max_points: 999,
        ..DecodeLimits::default()
    };
    let e = read(&bytes, InputFormat::E57, &limits).unwrap_err();
    assert!(
        matches!(
            e,
            IoError::TooManyPoints {
                points: 1000,
                limit: 999,
                ..
            }
        ),
        "{e:?}"
    );
    // At the limit it reads.
    let limits = DecodeLimits {
        max_points: 1000,
        ..DecodeLimits::default()
    };
    let s = read_bytes_limited(&bytes, InputFormat::E57, None, &limits).unwrap();
    assert_eq!(s.positions.len(), 1000);
}

// ---------------------------------------------------------------------------------------------
// USD

fn assert_too_deep(e: IoError) {
    assert!(
        matches!(e, IoError::UsdIn(UsdReadError::TooDeep { limit: 200 })),
        "{e:?}"
    );
    assert!(e.to_string().contains("nested deeper than 200"), "{e}");
}

#[test]
fn usda_prims_nested_2000_deep_are_refused_before_parsing() {
    let (bytes, ext, ctype) = hostile::usda_nested_prims(2000);
    assert_eq!((ext, ctype), ("usda", "model/vnd.usda"));
    assert_too_deep(read(&bytes, InputFormat::Usda, &DecodeLimits::UNLIMITED).unwrap_err());
    // `.usd` (detected as text) goes the same way.
    assert_too_deep(read(&bytes, InputFormat::Usd, &DecodeLimits::UNLIMITED).unwrap_err());
}

#[test]
fn usda_dictionary_nested_2000_deep_is_refused_before_parsing() {
    let (bytes, _, _) = hostile::usda_nested_dictionary(2000);
    assert_too_deep(read(&bytes, InputFormat::Usda, &DecodeLimits::UNLIMITED).unwrap_err());
}

#[test]
fn usda_nested_just_under_the_bound_still_reads_on_any_thread() {
    // 190 prims or dictionaries deep (plus the brackets around them) is under the bound and
    // must parse; on a 2 MiB thread like a tokio worker's, because the parser runs on its own
    // thread with a known stack.
    let prims = hostile::usda_nested_prims(190).0;
    let dict = hostile::usda_nested_dictionary(190).0;
    std::thread::Builder::new()
        .stack_size(2 << 20)
        .spawn(move || {
            for bytes in [prims, dict] {
                let s =
                    read_bytes_limited(&bytes, InputFormat::Usda, None, &DecodeLimits::default())
                        .unwrap();
                assert_eq!(s.positions.len(), 3);
            }
        })
        .unwrap()
        .join()
        .unwrap();
}

#[test]
fn usda_brackets_inside_strings_paths_and_comments_do_not_count() {
    let deep = "{".repeat(500);
    let text = format!(
        "#usda 1.0\n(\n    doc = \"{deep}\"\n    # {deep}\n)\n/* {deep} */\n\
         def Points \"P\" (\n    doc = '''{deep}'''\n)\n{{\n    asset a = @{deep}@\n    \
         point3f[] points = [(0, 0, 0)]\n}}\n"
    );
    let s = read_bytes_limited(
        text.as_bytes(),
        InputFormat::Usda,
        None,
        &DecodeLimits::default(),
    )
    .unwrap();
    assert_eq!(s.positions.len(), 1);
}

#[test]
fn usdz_layer_inflating_to_256_mib_is_refused_before_inflating() {
    let (bytes, ext, ctype) = hostile::usdz_inflating_to(256 << 20);
    assert_eq!((ext, ctype), ("usdz", "model/vnd.usdz+zip"));
    assert!(bytes.len() < 4 << 20, "{} bytes", bytes.len());
    let e = read(&bytes, InputFormat::Usdz, &DecodeLimits::default()).unwrap_err();
    match &e {
        IoError::OverBudget { what, bytes, limit } => {
            assert!(what.contains("268435456"), "{what}");
            assert!(bytes > limit, "{e}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn usdz_layer_within_the_budget_reads() {
    // The same generator, small: the fixture is valid USD, and honest sizes pass.
    let (bytes, _, _) = hostile::usdz_inflating_to(4096);
    let s = read_bytes_limited(&bytes, InputFormat::Usdz, None, &DecodeLimits::default()).unwrap();
    assert!(s.positions.len() > 400, "{}", s.positions.len());
}

/// Overwrites the uncompressed size of every entry, in its local header (+22) and in the
/// central directory (+24).
fn understate_zip_sizes(bytes: &mut [u8], size: u32) {
    for i in 0..bytes.len().saturating_sub(30) {
        let at = match &bytes[i..i + 4] {
            [0x50, 0x4b, 0x03, 0x04] => i + 22,
            [0x50, 0x4b, 0x01, 0x02] => i + 24,
            _ => continue,
        };
        bytes[at..at + 4].copy_from_slice(&size.to_le_bytes());
    }
}

#[test]
fn usdz_entry_understating_its_size_is_cut_one_byte_past_it() {
    // A header that says 10 000 bytes over a layer that inflates to 64 MiB: the budget check
    // passes on the lie, and inflation must stop at 10 001 bytes, not run to 64 MiB.
    let (mut bytes, _, _) = hostile::usdz_inflating_to(64 << 20);
    understate_zip_sizes(&mut bytes, 10_000);
    let limits = DecodeLimits {
        max_points: usize::MAX,
        max_bytes: 1 << 20,
        ..DecodeLimits::UNLIMITED
    };
    let e = read(&bytes, InputFormat::Usdz, &limits).unwrap_err();
    assert!(
        matches!(e, IoError::UsdIn(UsdReadError::Package(_))),
        "{e:?}"
    );
}

// ---------------------------------------------------------------------------------------------
// PLY and glTF: header counts

#[test]
fn ply_header_declaring_more_vertices_than_the_limit_is_refused_before_decoding() {
    let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 10000000\n\
                property float x\nproperty float y\nproperty float z\nend_header\n";
    let e = read(ply, InputFormat::Ply, &DecodeLimits::default()).unwrap_err();
    assert!(
        matches!(
            e,
            IoError::TooManyPoints {
                points: 10_000_000,
                limit: 5_000_000,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(e.to_string().starts_with("the PLY header declares"), "{e}");
}

#[test]
fn gltf_accessors_declaring_more_points_than_the_limit_are_refused_before_decoding() {
    let gltf = br#"{"asset":{"version":"2.0"},
        "buffers":[{"byteLength":12}],
        "bufferViews":[{"buffer":0,"byteLength":12}],
        "accessors":[{"bufferView":0,"componentType":5126,"count":6000000,"type":"VEC3"}],
        "meshes":[{"primitives":[{"attributes":{"POSITION":0},"mode":0}]}],
        "nodes":[{"mesh":0}],"scenes":[{"nodes":[0]}],"scene":0}"#;
    let e = read(gltf, InputFormat::Gltf, &DecodeLimits::default()).unwrap_err();
    assert!(
        matches!(
            e,
            IoError::TooManyPoints {
                points: 6_000_000,
                ..
            }
        ),
        "{e:?}"
    );
}
