//! The streamed readers of an out-of-core bake (src/io/stream.rs): the first byte picks the
//! format (binary PLY, XYZ, LAS, E57), the rest is the file, written to a temporary file and read
//! to its end in small chunks, twice. Any input may be an error, never a panic or an abort.
//!
//! As the las target, the `las` and `laz` crates' caught panics are silenced.
#![no_main]

use aobake::io::stream::open_stream;
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: {
        std::panic::set_hook(Box::new(|_| {}));
    },
    |data: &[u8]| {
        let Some((&pick, file)) = data.split_first() else {
            return;
        };
        let ext = ["ply", "xyz", "las", "e57"][usize::from(pick % 4)];
        let path = std::env::temp_dir().join(format!("aobake-fuzz-stream-{}.{ext}", std::process::id()));
        if std::fs::write(&path, file).is_err() {
            return;
        }
        if let Ok(Some(mut stream)) = open_stream(&path) {
            for _ in 0..2 {
                while let Ok(Some(_)) = stream.next_chunk(64) {}
                if stream.rewind().is_err() {
                    break;
                }
            }
        }
    }
);
