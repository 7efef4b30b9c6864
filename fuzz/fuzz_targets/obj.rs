//! The Obj reader. Any input may be an error, never a panic or an abort.
#![no_main]

use aobake::io::{read_bytes, InputFormat};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = read_bytes(data, InputFormat::Obj, None);
});
