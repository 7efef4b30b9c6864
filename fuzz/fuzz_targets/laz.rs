//! LAZ (compressed LAS): the same reader as LAS, which tells them apart by the header; its own
//! target so that its seeds and the corpus it grows stay LAZ. Any input may be an error, never a
//! panic or an abort.
#![no_main]

use aobake::io::{read_bytes, InputFormat};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = read_bytes(data, InputFormat::Las, None);
});
