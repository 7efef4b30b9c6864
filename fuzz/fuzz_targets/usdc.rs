//! The Usdc reader. Any input may be an error, never a panic or an abort.
//!
//! The USD reader runs `openusd` under `catch_unwind` and turns its panics into errors (see
//! src/io/usd_in.rs); libfuzzer-sys's panic hook would abort on those caught panics too, so this
//! target replaces it with a silent one. A panic that escapes the reader still aborts
//! (libfuzzer-sys aborts when the target unwinds), as do allocation failures and stack
//! overflows. The hook is silent: reproduce a crash with its regression test or `aobake bake`
//! to see its message.
#![no_main]

use aobake::io::{read_bytes, InputFormat};
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: {
        std::panic::set_hook(Box::new(|_| {}));
    },
    |data: &[u8]| {
        let _ = read_bytes(data, InputFormat::Usdc, None);
    }
);
