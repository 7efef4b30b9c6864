//! Hostile inputs of issue 16, generated in Rust: each function returns the file's bytes, its
//! extension and the HTTP content type it is sent with. The reader tests
//! (tests/hostile_readers.rs) and the HTTP tests share them; keep names and signatures.
//!
//! Each is a small file that cost far more than its size to decode on main at 3f67055 (the
//! issue's table): an allocation abort, an endless fill, a stack overflow, or gigabytes.
#![allow(dead_code)]

use std::io::{Cursor, Write};

/// The extension and content type of each format here.
const LAZ: (&str, &str) = ("laz", "application/vnd.laszip");
const E57: (&str, &str) = ("e57", "application/e57");
const USDA: (&str, &str) = ("usda", "model/vnd.usda");
const USDZ: (&str, &str) = ("usdz", "model/vnd.usdz+zip");

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

/// A LAS 1.2 point-format-0 LAZ of `n` copies of one point, written by the `las` crate (its
/// laszip writer: fixed chunks of 50 000 points, a chunk table at the end).
fn laz_of(n: u64) -> Vec<u8> {
    let mut builder = las::Builder::from((1, 2));
    let mut format = las::point::Format::new(0).unwrap();
    format.is_compressed = true;
    builder.point_format = format;
    let header = builder.into_header().unwrap();
    let mut w = las::Writer::new(Cursor::new(Vec::new()), header).unwrap();
    let p = las::Point {
        x: 1.0,
        y: 2.0,
        z: 3.0,
        ..Default::default()
    };
    for _ in 0..n {
        w.write_point(p.clone()).unwrap();
    }
    w.into_inner().unwrap().into_inner()
}

/// Where a LAZ's point data starts (the 8-byte chunk table offset) and where its chunk table
/// is (a u32 version, then the u32 chunk count).
fn laz_layout(b: &[u8]) -> (usize, usize) {
    let data = u32_at(b, 96) as usize;
    let table = u64_at(b, data) as usize;
    (data, table)
}

/// A 10-point LAZ (about 550 bytes) whose chunk table claims 2^32-1 chunks: the `laz` crate
/// reserves 16 bytes per claimed chunk before reading one (64 GiB: an allocation abort).
pub fn laz_huge_chunk_table() -> (Vec<u8>, &'static str, &'static str) {
    let mut b = laz_of(10);
    let (_, table) = laz_layout(&b);
    b[table + 4..table + 8].copy_from_slice(&u32::MAX.to_le_bytes());
    (b, LAZ.0, LAZ.1)
}

/// A valid LAZ of 60 000 000 identical points in about 1 MB: 1 200 identical chunks of
/// 50 000 points. One chunk is compressed by the `las` crate; as every chunk restarts the
/// coder, the other chunks are byte copies of it, and the chunk table is rewritten by the
/// `laz` crate for 1 200 entries. Decoding it all takes gigabytes.
pub fn laz_60m_identical_points() -> (Vec<u8>, &'static str, &'static str) {
    const CHUNK: u64 = 50_000;
    const CHUNKS: u64 = 1_200;
    let one = laz_of(CHUNK);
    let (data, table) = laz_layout(&one);
    let chunk = &one[data + 8..table];
    // The laszip VLR: the first VLR after the 227-byte header (54-byte VLR header, then data).
    let header_size = u16::from_le_bytes([one[94], one[95]]) as usize;
    let vlr_len = u16::from_le_bytes([one[header_size + 20], one[header_size + 21]]) as usize;
    assert_eq!(&one[header_size + 2..header_size + 16], b"laszip encoded");
    let vlr = laz::LazVlr::from_buffer(&one[header_size + 54..header_size + 54 + vlr_len]).unwrap();
    assert_eq!(u64::from(vlr.chunk_size()), CHUNK);

    let mut out = one[..data].to_vec();
    let total = CHUNK * CHUNKS;
    // Legacy point count (107) and the first return's count (111).
    out[107..111].copy_from_slice(&(total as u32).to_le_bytes());
    out[111..115].copy_from_slice(&(total as u32).to_le_bytes());
    let table_at = (data + 8 + chunk.len() * CHUNKS as usize) as u64;
    out.extend_from_slice(&table_at.to_le_bytes());
    for _ in 0..CHUNKS {
        out.extend_from_slice(chunk);
    }
    let mut entries = laz::laszip::ChunkTable::with_capacity(CHUNKS as usize);
    for _ in 0..CHUNKS {
        entries.push(laz::laszip::ChunkTableEntry {
            point_count: CHUNK,
            byte_count: chunk.len() as u64,
        });
    }
    entries.write_to(&mut out, &vlr).unwrap();
    (out, LAZ.0, LAZ.1)
}

/// CRC-32C (Castagnoli), as E57 pages carry it.
fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// An E57 of one scan whose prototype's three ScaledIntegers all take 0 bits (minimum =
/// maximum = 0): the `e57` crate fills 0-bit fields without reading, up to the smallest count
/// another field has, and with no other field that count is unbounded (gigabytes in seconds).
/// Written by the `e57` crate with 1-bit fields (its writer refuses 0-bit records), then the
/// three `maximum="1"` become `maximum="0"` in the XML and the CRCs of the pages touched are
/// recomputed.
pub fn e57_zero_bit_fields() -> (Vec<u8>, &'static str, &'static str) {
    use e57::{Record, RecordDataType, RecordName, RecordValue};
    let field = |name| Record {
        name,
        data_type: RecordDataType::ScaledInteger {
            min: 0,
            max: 1,
            scale: 0.001,
            offset: 0.0,
        },
    };
    let mut cursor = Cursor::new(Vec::new());
    {
        let mut w = e57::E57Writer::new(&mut cursor, "hostile-e57").unwrap();
        let proto = vec![
            field(RecordName::CartesianX),
            field(RecordName::CartesianY),
            field(RecordName::CartesianZ),
        ];
        let mut pc = w.add_pointcloud("hostile-scan", proto).unwrap();
        for i in 0..1000i64 {
            let v = RecordValue::ScaledInteger(i % 2);
            pc.add_point(vec![v.clone(), v.clone(), v]).unwrap();
        }
        pc.finalize().unwrap();
        w.finalize().unwrap();
    }
    let mut b = cursor.into_inner();
    let needle = b"maximum=\"1\"";
    let mut pages = Vec::new();
    let mut at = 0;
    while let Some(p) = b[at..].windows(needle.len()).position(|w| w == needle) {
        let i = at + p;
        b[i + needle.len() - 2] = b'0';
        pages.push(i / 1024);
        at = i + needle.len();
    }
    assert_eq!(
        pages.len(),
        3,
        "the three prototype fields in one page each"
    );
    for page in pages {
        let start = page * 1024;
        let crc = crc32c(&b[start..start + 1020]);
        b[start + 1020..start + 1024].copy_from_slice(&crc.to_be_bytes());
    }
    (b, E57.0, E57.1)
}

/// A Points prim with three points, as the innermost prim of the nested cases.
const LEAF: &str =
    "def Points \"Leaf\"\n{\n    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]\n}\n";

/// USD text whose prims nest `depth` deep (`def Xform "P0" { def Xform "P1" { ... } }`),
/// with a Points prim innermost: the `openusd` parser recurses once per level (2 000 levels:
/// about 36 KB, a stack overflow on a 2 MiB stack such as a tokio worker's or a test
/// thread's; 20 000 levels overflow an 8 MiB main thread).
pub fn usda_nested_prims(depth: usize) -> (Vec<u8>, &'static str, &'static str) {
    let mut s = String::from("#usda 1.0\n");
    for i in 0..depth {
        s.push_str(&format!("def Xform \"P{i}\" {{\n"));
    }
    s.push_str(LEAF);
    for _ in 0..depth {
        s.push_str("}\n");
    }
    (s.into_bytes(), USDA.0, USDA.1)
}

/// USD text whose layer metadata holds a dictionary nested `depth` deep
/// (`customLayerData = { dictionary d = { dictionary d = { ... } } }`), then a Points prim:
/// the parser recurses once per dictionary.
pub fn usda_nested_dictionary(depth: usize) -> (Vec<u8>, &'static str, &'static str) {
    let mut s = String::from("#usda 1.0\n(\n    customLayerData = {\n");
    for _ in 0..depth {
        s.push_str("dictionary d = {\n");
    }
    s.push_str("int x = 1\n");
    for _ in 0..depth {
        s.push_str("}\n");
    }
    s.push_str("    }\n)\n");
    s.push_str(LEAF);
    (s.into_bytes(), USDA.0, USDA.1)
}

/// A USDZ whose one layer, `layer.usda`, is valid USD text of exactly `bytes` bytes (a Points
/// prim whose `points` array repeats `(0,0,0),`; at least the text's frame, about 70 bytes),
/// deflated: about 1 000 times smaller than it inflates to, so 256 MiB ride in a few hundred
/// KB. Its sizes are honest: the zip's declared size is the layer's.
pub fn usdz_inflating_to(bytes: usize) -> (Vec<u8>, &'static str, &'static str) {
    let head = "#usda 1.0\ndef Points \"P\"\n{\n    point3f[] points = [(0,0,0)";
    let tail = "]\n}\n";
    let body = bytes.saturating_sub(head.len() + tail.len());
    let (repeats, pad) = (body / 8, body % 8);
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .large_file(bytes as u64 >= u32::MAX as u64);
    w.start_file("layer.usda", options).unwrap();
    w.write_all(head.as_bytes()).unwrap();
    // Written in 1 MiB blocks: the whole layer is never in memory here.
    let block = ",(0,0,0)".repeat(1 << 17);
    let mut left = repeats;
    while left > 0 {
        let n = left.min(1 << 17);
        w.write_all(&block.as_bytes()[..n * 8]).unwrap();
        left -= n;
    }
    w.write_all(" ".repeat(pad).as_bytes()).unwrap();
    w.write_all(tail.as_bytes()).unwrap();
    (w.finish().unwrap().into_inner(), USDZ.0, USDZ.1)
}
