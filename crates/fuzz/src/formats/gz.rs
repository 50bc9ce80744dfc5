//! Gzip wrapping for the `.bgeo.gz` / `.geo.gz` kinds: most mutants edit the decompressed
//! document and recompress it (so the edit reaches the reader); the rest edit the gzip stream
//! itself (header flags, CRC/ISIZE trailer, truncation, extra members, a decompression bomb).

use crate::mutate;
use crate::rng::Rng;
use flate2::write::GzEncoder;
use flate2::Compression;
use std::io::{Read, Write};

pub fn gunzip(d: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    flate2::read::MultiGzDecoder::new(d)
        .read_to_end(&mut out)
        .ok()?;
    Some(out)
}

pub fn gzip(d: &[u8]) -> Vec<u8> {
    let mut e = GzEncoder::new(Vec::new(), Compression::new(6));
    e.write_all(d).expect("in-memory gzip");
    e.finish().expect("in-memory gzip")
}

/// `inner` followed by `zeros` zero bytes, compressed (a small file that inflates to much more
/// than the memory cap when `zeros` is large). Compressed in 1 MiB steps.
pub fn bomb(inner: &[u8], zeros: u64) -> Vec<u8> {
    let mut e = GzEncoder::new(Vec::new(), Compression::new(1));
    e.write_all(inner).expect("gzip");
    let chunk = vec![0u8; 1 << 20];
    let mut left = zeros;
    while left > 0 {
        let n = left.min(chunk.len() as u64) as usize;
        e.write_all(&chunk[..n]).expect("gzip");
        left -= n as u64;
    }
    e.finish().expect("gzip")
}

/// An edit of the gzip stream itself.
pub fn stream_op(rng: &mut Rng, d: &mut Vec<u8>) -> String {
    let n = d.len();
    match rng.below(6) {
        0 if n > 10 => {
            // header flag bits: FTEXT FHCRC FEXTRA FNAME FCOMMENT, reserved
            let bit = 1u8 << rng.below(8);
            d[3] ^= bit;
            format!("gzip header flag ^= {bit:#04x}")
        }
        1 if n > 8 => {
            // trailer: CRC32 or ISIZE
            let at = n - 8 + 4 * rng.below_usize(2);
            let (b, v) = mutate::interesting_bytes(rng, 4, 0);
            d[at..at + 4].copy_from_slice(&b);
            format!("gzip trailer u32 at {at} = {v}")
        }
        2 => {
            // a second member: the same stream again, or garbage after the end
            if rng.chance(1, 2) {
                let copy = d.clone();
                d.extend_from_slice(&copy);
                "gzip stream doubled (two members)".into()
            } else {
                d.extend_from_slice(b"\x1f\x8b\x08\x00garbage");
                "gzip garbage member after the end".into()
            }
        }
        _ => format!(
            "gzip bytes: {}",
            mutate::byte_op(rng, d, (0, n), &[10, n.saturating_sub(8)])
        ),
    }
}
