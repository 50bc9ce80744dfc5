//! Frame lists (`parse_frames`) and file-name patterns (`Sequence::parse`, `path_for`,
//! `frame_of`) on arbitrary text: bounded lists, no overflow, formatting that never panics.
#![no_main]
use fireflakes::sequence::{parse_frames, Sequence, MAX_FRAMES};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(s) = std::str::from_utf8(data) else { return };
    if let Ok(f) = parse_frames(s) {
        assert!(f.len() as u64 <= MAX_FRAMES);
        assert!(f.windows(2).all(|w| w[0] < w[1]));
    }
    if let Ok(seq) = Sequence::parse(s) {
        for frame in [i64::MIN, -1, 0, 7, i64::MAX] {
            let p = seq.path_for(frame);
            if !seq.is_single() {
                assert_eq!(seq.frame_of(&p), Some(frame), "{s:?} {frame}");
            }
        }
    }
});
