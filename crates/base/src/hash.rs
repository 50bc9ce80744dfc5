//! Fast non-cryptographic content hashes: a four-lane multiply–rotate over little-endian 8-byte
//! words (32-byte blocks), the lanes independent so one core hashes several bytes per cycle where
//! a byte-serial FNV-1a takes one byte per multiply latency (≈ 4 cycles).
//!
//! [`block`] is the shared round ([`crate`] users: the `.vdb` content UUID, the checkpoint
//! checksum); [`Lanes`] is a streaming 64-bit checksum over pieces of any size. They detect
//! corruption, they do not authenticate: a forger can recompute them.

/// The lane multipliers.
pub const K: [u64; 4] = [
    0x9e37_79b9_7f4a_7c15,
    0xc2b2_ae3d_27d4_eb4f,
    0x1656_67b1_9e37_79f9,
    0xd6e8_feb8_6659_fd93,
];

/// One 32-byte block into the four lanes: lane `i` takes word `i`.
#[inline(always)]
pub fn block(s: &mut [u64; 4], b: &[u8; 32]) {
    for (i, h) in s.iter_mut().enumerate() {
        let w = u64::from_le_bytes(b[8 * i..8 * i + 8].try_into().expect("8 bytes"));
        *h = (*h ^ w).wrapping_mul(K[i]).rotate_left(29);
    }
}

/// MurmurHash3's 64-bit finaliser (every input bit reaches every output bit).
pub fn fmix64(mut k: u64) -> u64 {
    k ^= k >> 33;
    k = k.wrapping_mul(0xff51_afd7_ed55_8ccd);
    k ^= k >> 33;
    k = k.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    k ^ (k >> 33)
}

/// A streaming 64-bit checksum: the bytes in 32-byte [`block`]s (the last one zero-padded), the
/// length mixed in at the end, so the result does not depend on how the bytes were split into
/// pieces. Format-stable: checkpoint files (version 3) store it; `known_answers` pins it.
#[derive(Clone, Debug)]
pub struct Lanes {
    s: [u64; 4],
    /// Bytes of an unfinished block.
    buf: [u8; 32],
    nbuf: usize,
    len: u64,
}

impl Default for Lanes {
    fn default() -> Self {
        Self::new()
    }
}

impl Lanes {
    pub fn new() -> Lanes {
        Lanes {
            s: [
                0x4528_21e6_38d0_1377,
                0xbe54_66cf_34e9_0c6c,
                0xc0ac_29b7_c97c_50dd,
                0x3f84_d5b5_b547_0917,
            ],
            buf: [0; 32],
            nbuf: 0,
            len: 0,
        }
    }

    /// The checksum of `bytes` in one piece.
    pub fn of(bytes: &[u8]) -> u64 {
        let mut h = Lanes::new();
        h.update(bytes);
        h.finish()
    }

    /// The next piece.
    pub fn update(&mut self, mut data: &[u8]) {
        self.len += data.len() as u64;
        if self.nbuf > 0 {
            let take = (32 - self.nbuf).min(data.len());
            self.buf[self.nbuf..self.nbuf + take].copy_from_slice(&data[..take]);
            self.nbuf += take;
            data = &data[take..];
            if self.nbuf < 32 {
                return;
            }
            block(&mut self.s, &self.buf);
            self.nbuf = 0;
        }
        let mut chunks = data.chunks_exact(32);
        for c in &mut chunks {
            block(&mut self.s, c.try_into().expect("32 bytes"));
        }
        let r = chunks.remainder();
        self.buf[..r.len()].copy_from_slice(r);
        self.nbuf = r.len();
    }

    /// The checksum of every byte given so far (the state is kept: more pieces may follow).
    pub fn finish(&self) -> u64 {
        let mut s = self.s;
        if self.nbuf > 0 {
            let mut b = [0u8; 32];
            b[..self.nbuf].copy_from_slice(&self.buf[..self.nbuf]);
            block(&mut s, &b);
        }
        let x = fmix64(s[0] ^ s[1].rotate_left(17) ^ self.len.wrapping_mul(K[0]));
        let y = fmix64(s[2] ^ s[3].rotate_left(41) ^ self.len.wrapping_mul(K[1]));
        fmix64(x ^ y.rotate_left(23))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bytes(n: usize) -> Vec<u8> {
        (0..n).map(|i| (i * 131 + 7) as u8).collect()
    }

    #[test]
    fn pieces_of_any_size_give_the_one_piece_checksum() {
        for n in [0usize, 1, 31, 32, 33, 63, 64, 65, 1000, 4099] {
            let b = bytes(n);
            let one = Lanes::of(&b);
            for step in [1usize, 3, 7, 31, 32, 33, 100] {
                let mut h = Lanes::new();
                for p in b.chunks(step) {
                    h.update(p);
                }
                assert_eq!(h.finish(), one, "n {n} step {step}");
            }
            // finish keeps the state
            let mut h = Lanes::new();
            h.update(&b[..n / 2]);
            let _ = h.finish();
            h.update(&b[n / 2..]);
            assert_eq!(h.finish(), one, "n {n}: finish in the middle");
        }
    }

    #[test]
    fn every_bit_and_the_length_change_the_checksum() {
        let b = bytes(100);
        let one = Lanes::of(&b);
        for i in 0..b.len() {
            for bit in 0..8 {
                let mut c = b.clone();
                c[i] ^= 1 << bit;
                assert_ne!(Lanes::of(&c), one, "byte {i} bit {bit}");
            }
        }
        // trailing zeros are content, not padding
        let mut z = b.clone();
        z.push(0);
        assert_ne!(Lanes::of(&z), one);
        assert_ne!(Lanes::of(&[]), Lanes::of(&[0]));
        assert_ne!(Lanes::of(&[0; 31]), Lanes::of(&[0; 32]));
    }

    /// The values checkpoint files of version 3 carry: a change here is a format change.
    #[test]
    fn known_answers() {
        let got = [
            Lanes::of(b""),
            Lanes::of(b"a"),
            Lanes::of(b"fireflakes checkpoint"),
            Lanes::of(&bytes(1000)),
        ];
        let want: [u64; 4] = [
            0xca8e_7bfc_3239_bf5d,
            0x94d3_c55d_2d14_f68a,
            0xd15a_f49d_943c_d7b9,
            0xd037_27fd_f197_3ae0,
        ];
        assert_eq!(got, want, "{got:#018x?}");
    }
}
