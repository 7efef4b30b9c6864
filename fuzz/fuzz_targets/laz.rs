//! LAZ (compressed LAS): the same reader as LAS, which tells them apart by the header; its own
//! target so that its seeds and the corpus it grows stay LAZ. Any input may be an error, never a
//! panic or an abort.
//!
//! src/io/las.rs runs the `las` and `laz` crates under `catch_unwind` and turns their panics into
//! errors (the `laz` crate panics on chunk sizes past its buffer); libfuzzer-sys's panic hook
//! would abort on those caught panics too, so this target replaces it with a silent one, as the
//! USD targets do. A panic that escapes the reader still aborts.
#![no_main]

use aobake::io::{read_bytes, InputFormat};
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: {
        std::panic::set_hook(Box::new(|_| {}));
    },
    |data: &[u8]| {
        let _ = read_bytes(data, InputFormat::Las, None);
    }
);
