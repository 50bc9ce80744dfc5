//! The independent VDB header pass and grid walk (`vdb::check_header`: header, metadata,
//! descriptors, transforms, topology, leaf-buffer chunk sizes) on arbitrary bytes, through a file
//! in /dev/shm (the pass reads files). OpenVDB itself is never called here.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let dir = std::env::temp_dir();
    let p = dir.join(format!("fireflakes-fuzz-{}.vdb", std::process::id()));
    if std::fs::write(&p, data).is_ok() {
        let _ = fireflakes::vdb::check_header(&p);
    }
});
