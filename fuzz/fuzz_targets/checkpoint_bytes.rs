//! The run checkpoint reader (`Checkpoint::from_bytes`) on arbitrary bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = fireflakes::checkpoint::Checkpoint::from_bytes(data, std::path::Path::new("fuzz.ffck"));
});
