//! The E57 reader. Any input may be an error, never a panic or an abort.
//!
//! Every 1024-byte E57 page ends in a CRC-32C of its 1020 data bytes, which the reader checks
//! first: almost every mutation would stop there. So the target rewrites each whole page's
//! checksum before reading, and the fuzzer reaches the XML section and the binary sections. (The
//! checksum test itself is covered by tests/formats.rs.)
#![no_main]

use aobake::io::{read_bytes, InputFormat};
use libfuzzer_sys::fuzz_target;

const PAGE: usize = 1024;
const DATA: usize = 1020;

fn crc32c(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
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

fuzz_target!(|data: &[u8]| {
    let mut bytes = data.to_vec();
    for page in bytes.chunks_exact_mut(PAGE) {
        let crc = crc32c(&page[..DATA]);
        page[DATA..].copy_from_slice(&crc.to_be_bytes());
    }
    let _ = read_bytes(&bytes, InputFormat::E57, None);
});
