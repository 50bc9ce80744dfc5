//! Run checkpoints for farm chunks and crash recovery (docs/neural.md, "Checkpoints").
//!
//! Layout of `DIR/checkpoint.ffck` (little-endian), rewritten atomically after every frame:
//!
//! ```text
//! magic    8 bytes  "FFCKPT\0\x01"
//! version  u32      1
//! key_len  u32      length of the run key (UTF-8 JSON of the parameters that shape the result)
//! key      key_len bytes
//! frame    i64      the last frame whose cache is written
//! next_id  u32
//! count    u64      live flakes
//! arrays   11 × count × 4 bytes: px py pz vx vy vz temperature age life pscale (f32 bits), id (u32)
//! ember    only when the run tracks ember columns (docs/physics.md, "Embers"): u8 flags
//!          (1: spin, 2: state), then 7 × count × 4 bytes qx qy qz qw wx wy wz (f32) if spin,
//!          count bytes of state bits if state
//! checksum u64      FNV-1a 64 of every byte above
//! ```
//!
//! The previous fire frame is not stored: on resume it is re-read from the input sequence (it is
//! the input of frame `frame`), which keeps checkpoints small.

use crate::bytes::{Le, ReadError, ReadLe};
use crate::error::{Error, Result};
use crate::flakes::Flakes;
use std::path::{Path, PathBuf};

pub const MAGIC: &[u8; 8] = b"FFCKPT\0\x01";
pub const VERSION: u32 = 1;
/// The file name inside the checkpoint directory.
pub const FILE_NAME: &str = "checkpoint.ffck";

/// What a checkpoint holds.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The parameters of the run, as text (resuming with different ones is refused).
    pub key: String,
    pub frame: i64,
    pub next_id: u32,
    pub flakes: Flakes,
}

/// FNV-1a, 64 bit.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

pub fn path_in(dir: &Path) -> PathBuf {
    dir.join(FILE_NAME)
}

impl Checkpoint {
    pub fn to_bytes(&self) -> Vec<u8> {
        let f = &self.flakes;
        let n = f.len();
        let mut b = Vec::with_capacity(40 + self.key.len() + 44 * n);
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&VERSION.to_le_bytes());
        b.extend_from_slice(&(self.key.len() as u32).to_le_bytes());
        b.extend_from_slice(self.key.as_bytes());
        b.extend_from_slice(&self.frame.to_le_bytes());
        b.extend_from_slice(&self.next_id.to_le_bytes());
        b.extend_from_slice(&(n as u64).to_le_bytes());
        for a in [
            &f.px,
            &f.py,
            &f.pz,
            &f.vx,
            &f.vy,
            &f.vz,
            &f.temperature,
            &f.age,
            &f.life,
            &f.pscale,
        ] {
            for v in a.iter() {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        for v in &f.id {
            b.extend_from_slice(&v.to_le_bytes());
        }
        // the ember columns (absent for the paper's runs: their checkpoints are unchanged)
        let flags = u8::from(f.spin.is_some()) | (u8::from(f.state.is_some()) << 1);
        if flags != 0 {
            b.push(flags);
            if let Some(sp) = &f.spin {
                for a in [&sp.qx, &sp.qy, &sp.qz, &sp.qw, &sp.wx, &sp.wy, &sp.wz] {
                    for v in a.iter() {
                        b.extend_from_slice(&v.to_le_bytes());
                    }
                }
            }
            if let Some(st) = &f.state {
                b.extend_from_slice(st);
            }
        }
        let h = fnv1a64(&b);
        b.extend_from_slice(&h.to_le_bytes());
        b
    }

    pub fn from_bytes(b: &[u8], path: &Path) -> Result<Self> {
        let bad = |m: &str| Error::invalid(path, format!("checkpoint: {m}"));
        if b.len() < 8 + 4 + 4 + 8 + 4 + 8 + 8 {
            return Err(bad("truncated"));
        }
        if &b[..8] != MAGIC {
            return Err(bad("not a fireflakes checkpoint (bad magic)"));
        }
        let (body, tail) = b.split_at(b.len() - 8);
        let want = u64::from_le_bytes(tail.try_into().unwrap());
        if fnv1a64(body) != want {
            return Err(bad("checksum mismatch (corrupt or truncated)"));
        }
        let mut r = Le::new(body);
        let bad_read = |e: ReadError| bad(&e.to_string());
        r.skip(8, "magic").map_err(bad_read)?;
        let version = r.u32("version").map_err(bad_read)?;
        if version != VERSION {
            return Err(Error::not_supported(
                path,
                format!("checkpoint version {version} (this build reads {VERSION})"),
            ));
        }
        let kl = r.u32("key length").map_err(bad_read)?;
        let key = r.string(kl as u64, 1 << 20, "key").map_err(bad_read)?;
        let frame = r.i64("frame").map_err(bad_read)?;
        let next_id = r.u32("next id").map_err(bad_read)?;
        let n = r.u64("flake count").map_err(bad_read)?;
        let base = n.checked_mul(44);
        let extra = match (base, r.remaining()) {
            (Some(b), have) if have >= b => have - b,
            _ => return Err(bad("flake count does not match the file size")),
        };
        let mut f = Flakes::default();
        for (dst, what) in [
            (&mut f.px, "px"),
            (&mut f.py, "py"),
            (&mut f.pz, "pz"),
            (&mut f.vx, "vx"),
            (&mut f.vy, "vy"),
            (&mut f.vz, "vz"),
            (&mut f.temperature, "temperature"),
            (&mut f.age, "age"),
            (&mut f.life, "life"),
            (&mut f.pscale, "pscale"),
        ] {
            *dst = r.f32s(n, what).map_err(bad_read)?;
        }
        f.id = r.u32s(n, "id").map_err(bad_read)?;
        if extra > 0 {
            let flags = r.u8("ember flags").map_err(bad_read)?;
            let want =
                1 + if flags & 1 != 0 { 28 * n } else { 0 } + if flags & 2 != 0 { n } else { 0 };
            if flags & !3 != 0 || flags == 0 || want != extra {
                return Err(bad("flake count does not match the file size"));
            }
            if flags & 1 != 0 {
                let mut sp = crate::flakes::Spin::default();
                for (dst, what) in [
                    (&mut sp.qx, "qx"),
                    (&mut sp.qy, "qy"),
                    (&mut sp.qz, "qz"),
                    (&mut sp.qw, "qw"),
                    (&mut sp.wx, "wx"),
                    (&mut sp.wy, "wy"),
                    (&mut sp.wz, "wz"),
                ] {
                    *dst = r.f32s(n, what).map_err(bad_read)?;
                }
                f.spin = Some(sp);
            }
            if flags & 2 != 0 {
                f.state = Some(r.take(n, "state").map_err(bad_read)?.to_vec());
            }
        }
        Ok(Checkpoint {
            key,
            frame,
            next_id,
            flakes: f,
        })
    }

    /// Write `DIR/checkpoint.ffck` atomically (creating DIR).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        crate::atomic::write_bytes(&path_in(dir), &self.to_bytes())
    }

    /// Load `DIR/checkpoint.ffck`; `Ok(None)` when there is none.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        let p = path_in(dir);
        match std::fs::read(&p) {
            Ok(b) => Self::from_bytes(&b, &p).map(Some),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(p, e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flakes::Flake;

    #[test]
    fn round_trip_and_corruption() {
        let mut f = Flakes::default();
        for i in 0..5u32 {
            f.push(Flake {
                p: [i as f32, -0.5, f32::MIN_POSITIVE],
                v: [1.0, 2.0, 3.0 + i as f32],
                temperature: 0.7,
                age: 0.1,
                life: f32::MAX,
                pscale: 0.01,
                id: u32::MAX - i,
            });
        }
        let c = Checkpoint {
            key: "{\"seed\":1}".into(),
            frame: -3,
            next_id: 77,
            flakes: f,
        };
        let dir = tempfile::tempdir().unwrap();
        c.save(dir.path()).unwrap();
        assert_eq!(Checkpoint::load(dir.path()).unwrap().unwrap(), c);
        let b = c.to_bytes();
        let p = Path::new("ck");
        for cut in [0, 10, b.len() - 1] {
            assert!(Checkpoint::from_bytes(&b[..cut], p).is_err());
        }
        let mut x = b.clone();
        x[50] ^= 1;
        let e = Checkpoint::from_bytes(&x, p).unwrap_err().to_string();
        assert!(e.contains("checksum"), "{e}");
        assert!(Checkpoint::load(&dir.path().join("none"))
            .unwrap()
            .is_none());
    }

    #[test]
    fn ember_columns_round_trip_and_the_paper_layout_is_unchanged() {
        let mut f = Flakes::default();
        for i in 0..3u32 {
            f.push(Flake {
                p: [i as f32, 0.0, 0.0],
                v: [0.0; 3],
                temperature: 0.5,
                age: 0.0,
                life: 1.0,
                pscale: 0.01,
                id: i,
            });
        }
        let plain = Checkpoint {
            key: "k".into(),
            frame: 1,
            next_id: 3,
            flakes: f.clone(),
        };
        // the paper's checkpoints: exactly the 44 bytes per flake of the layout
        assert_eq!(
            plain.to_bytes().len(),
            8 + 4 + 4 + 1 + 8 + 4 + 8 + 44 * 3 + 8
        );
        for (spin, state) in [(true, false), (false, true), (true, true)] {
            let mut g = f.clone();
            if spin {
                g.track_spin();
                let s = g.spin.as_mut().unwrap();
                s.qx[1] = 0.6;
                s.qw[1] = 0.8;
                s.wz[2] = -3.0;
            }
            if state {
                g.track_state();
                g.state.as_mut().unwrap()[2] = crate::flakes::state::ASH;
            }
            let c = Checkpoint {
                flakes: g,
                ..plain.clone()
            };
            let b = c.to_bytes();
            assert_eq!(Checkpoint::from_bytes(&b, Path::new("ck")).unwrap(), c);
            // a cut-off ember block is refused, not read as a paper checkpoint
            let mut cut = b[..b.len() - 9].to_vec();
            cut.extend_from_slice(&fnv1a64(&cut).to_le_bytes());
            assert!(Checkpoint::from_bytes(&cut, Path::new("ck")).is_err());
        }
    }
}
