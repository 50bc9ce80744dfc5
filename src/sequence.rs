//! Frame sequences: file-name patterns, frame ranges, discovery on disk, missing-frame policy.
//!
//! Patterns (the frame token must be in the file name, not in a directory):
//! - `$F` (unpadded), `$F4` (padded to 4) — Houdini;
//! - `####` — padded to the number of `#`;
//! - `%04d`, `%d` — printf;
//! - `@` runs — like `#`: one digit of padding per `@` (`@` = unpadded);
//! - no token: a single file (frame given by `--frames` or 0).
//!
//! Padding counts the sign: frame −5 with 4 digits is `-005` (Rust's `{:04}`), as Houdini writes it.
//! Frame ranges: `1001-1100`, `1-100x2` (step), comma lists `1,5,10-12`, negative frames
//! `-5--1`, `-3-3`. The result is sorted and without duplicates.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// What to do when a requested frame is not on disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize)]
pub enum Missing {
    /// Stop with an error naming the frame and the path.
    #[default]
    Error,
    /// Use the closest earlier frame that exists (the first existing frame for leading gaps).
    Hold,
    /// Leave the frame out.
    Skip,
}

fireflakes_base::choices!(Missing { Error = "error": "stop with an error naming the frame and the path", Hold = "hold": "use the closest earlier frame that exists", Skip = "skip": "leave the frame out" });

/// Widest frame padding a pattern may ask for (an i64 frame has at most 19 digits and a sign).
pub const MAX_PAD: usize = 32;

/// Most frames a frame list may name (over all its items).
pub const MAX_FRAMES: u64 = 10_000_000;

/// A parsed file-name pattern.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sequence {
    pattern: String,
    /// Everything before the token.
    prefix: String,
    /// Everything after the token.
    suffix: String,
    /// Zero-padding width; `None` for a single file (no token).
    pad: Option<usize>,
}

/// One frame of a resolved sequence.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameSource {
    pub frame: i64,
    pub path: PathBuf,
    /// The file belongs to another frame (`Missing::Hold`).
    pub held_from: Option<i64>,
}

impl Sequence {
    /// Parse a pattern. A path with no frame token is a single file.
    pub fn parse(pattern: &str) -> Result<Sequence> {
        let bad = |m: &str| Error::param("pattern", format!("{pattern}: {m}"));
        let tokens = find_tokens(pattern);
        if tokens.len() > 1 {
            return Err(bad("more than one frame token"));
        }
        let Some((start, end, pad)) = tokens.first().copied() else {
            return Ok(Sequence {
                pattern: pattern.into(),
                prefix: pattern.into(),
                suffix: String::new(),
                pad: None,
            });
        };
        if pad > MAX_PAD {
            return Err(bad(&format!(
                "frame padding of {pad} digits is over the limit of {MAX_PAD}"
            )));
        }
        let (prefix, suffix) = (&pattern[..start], &pattern[end..]);
        if suffix.contains('/') || suffix.contains(std::path::MAIN_SEPARATOR) {
            return Err(bad(
                "the frame token must be in the file name, not a directory",
            ));
        }
        Ok(Sequence {
            pattern: pattern.into(),
            prefix: prefix.into(),
            suffix: suffix.into(),
            pad: Some(pad),
        })
    }

    pub fn pattern(&self) -> &str {
        &self.pattern
    }

    /// A single file (no frame token).
    pub fn is_single(&self) -> bool {
        self.pad.is_none()
    }

    /// The file of a frame (the pattern itself for a single file).
    pub fn path_for(&self, frame: i64) -> PathBuf {
        match self.pad {
            None => PathBuf::from(&self.pattern),
            Some(p) => PathBuf::from(format!(
                "{}{:0width$}{}",
                self.prefix,
                frame,
                self.suffix,
                width = p
            )),
        }
    }

    /// The frame a file name belongs to, if it matches the pattern exactly (round trip through
    /// [`Sequence::path_for`], so padding must match).
    pub fn frame_of(&self, path: &Path) -> Option<i64> {
        self.pad?;
        let s = path.to_str()?;
        let mid = s.strip_prefix(&self.prefix)?.strip_suffix(&self.suffix)?;
        let digits = mid.strip_prefix('-').unwrap_or(mid);
        if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        let f: i64 = mid.parse().ok()?;
        (self.path_for(f) == Path::new(s)).then_some(f)
    }

    /// Frames found on disk, sorted. A single file gives `[0]` if it exists.
    pub fn discover(&self) -> Result<Vec<i64>> {
        if self.is_single() {
            let p = PathBuf::from(&self.pattern);
            return Ok(if p.exists() { vec![0] } else { vec![] });
        }
        let proto = self.path_for(0);
        let dir = match proto.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let rd = std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?;
        let mut frames = Vec::new();
        let base = proto.parent().filter(|d| !d.as_os_str().is_empty());
        for e in rd {
            let e = e.map_err(|e| Error::io(&dir, e))?;
            let full = match base {
                Some(b) => b.join(e.file_name()),
                None => PathBuf::from(e.file_name()),
            };
            if let Some(f) = self.frame_of(&full) {
                frames.push(f);
            }
        }
        frames.sort_unstable();
        frames.dedup();
        Ok(frames)
    }

    /// The files for `frames` (or every frame on disk when `None`), applying `missing`.
    pub fn resolve(&self, frames: Option<&[i64]>, missing: Missing) -> Result<Vec<FrameSource>> {
        if self.is_single() {
            let p = PathBuf::from(&self.pattern);
            let fr = frames.map(|f| f.to_vec()).unwrap_or_else(|| vec![0]);
            if !p.exists() {
                return Err(Error::MissingFrame {
                    path: p,
                    frame: fr.first().copied().unwrap_or(0),
                });
            }
            return Ok(fr
                .into_iter()
                .map(|frame| FrameSource {
                    frame,
                    path: p.clone(),
                    held_from: None,
                })
                .collect());
        }
        let on_disk = self.discover()?;
        let wanted: Vec<i64> = match frames {
            Some(f) => f.to_vec(),
            None => on_disk.clone(),
        };
        let mut out = Vec::with_capacity(wanted.len());
        for &f in &wanted {
            if on_disk.binary_search(&f).is_ok() {
                out.push(FrameSource {
                    frame: f,
                    path: self.path_for(f),
                    held_from: None,
                });
                continue;
            }
            match missing {
                Missing::Error => {
                    return Err(Error::MissingFrame {
                        path: self.path_for(f),
                        frame: f,
                    })
                }
                Missing::Skip => {}
                Missing::Hold => {
                    let i = on_disk.partition_point(|&x| x < f);
                    let src = if i > 0 {
                        on_disk[i - 1]
                    } else if let Some(&first) = on_disk.first() {
                        first
                    } else {
                        return Err(Error::MissingFrame {
                            path: self.path_for(f),
                            frame: f,
                        });
                    };
                    out.push(FrameSource {
                        frame: f,
                        path: self.path_for(src),
                        held_from: Some(src),
                    });
                }
            }
        }
        Ok(out)
    }
}

/// Frame tokens in `s` as (start, end, pad).
fn find_tokens(s: &str) -> Vec<(usize, usize, usize)> {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'#' | b'@' => {
                let c = b[i];
                let j = (i..b.len()).find(|&j| b[j] != c).unwrap_or(b.len());
                let pad = if c == b'@' && j - i == 1 { 0 } else { j - i };
                out.push((i, j, pad));
                i = j;
            }
            b'$' if b.get(i + 1) == Some(&b'F') => {
                let mut j = i + 2;
                while j < b.len() && b[j].is_ascii_digit() {
                    j += 1;
                }
                let pad = digits_width(&s[i + 2..j]);
                out.push((i, j, pad));
                i = j;
            }
            b'%' => {
                let mut j = i + 1;
                while j < b.len() && b[j].is_ascii_digit() {
                    j += 1;
                }
                if b.get(j) == Some(&b'd') {
                    let pad = digits_width(&s[i + 1..j]);
                    out.push((i, j + 1, pad));
                    i = j + 1;
                } else {
                    i += 1;
                }
            }
            _ => i += 1,
        }
    }
    out
}

/// A padding width written as digits (`$F4`, `%04d`): empty is 0, anything over `usize` saturates
/// (and is refused as over [`MAX_PAD`]).
fn digits_width(d: &str) -> usize {
    if d.is_empty() {
        0
    } else {
        d.parse().unwrap_or(usize::MAX)
    }
}

/// Parse a frame list: `1001-1100`, `1-100x2`, `1,5,10-12`, `-5--1`. Sorted, deduplicated.
pub fn parse_frames(spec: &str) -> Result<Vec<i64>> {
    let bad = |m: String| Error::param("frames", format!("{spec:?}: {m}"));
    let mut out = Vec::new();
    for part in spec.split(',') {
        let part = part.trim();
        if part.is_empty() {
            return Err(bad("empty item".into()));
        }
        let (range, step) = match part.split_once('x') {
            Some((r, s)) => {
                let st: i64 = s
                    .parse()
                    .map_err(|_| bad(format!("step {s:?} is not an integer")))?;
                if st < 1 {
                    return Err(bad(format!("step {st} must be at least 1")));
                }
                (r, st)
            }
            None => (part, 1),
        };
        let (a, rest) =
            take_int(range).ok_or_else(|| bad(format!("{part:?}: expected a frame")))?;
        let b = if rest.is_empty() {
            if step != 1 {
                return Err(bad(format!("{part:?}: a step needs a range")));
            }
            a
        } else {
            let r = rest
                .strip_prefix('-')
                .ok_or_else(|| bad(format!("{part:?}: expected '-' between frames")))?;
            let (b, rest) =
                take_int(r).ok_or_else(|| bad(format!("{part:?}: expected an end frame")))?;
            if !rest.is_empty() {
                return Err(bad(format!("{part:?}: unexpected {rest:?}")));
            }
            b
        };
        if b < a {
            return Err(bad(format!("{part:?}: end {b} is before start {a}")));
        }
        // i128: `b - a` of two i64 frames cannot overflow there
        let count = (b as i128 - a as i128) / step as i128 + 1;
        if count + out.len() as i128 > MAX_FRAMES as i128 {
            return Err(bad(format!("more than {MAX_FRAMES} frames in the list")));
        }
        out.extend((0..count).map(|k| (a as i128 + k * step as i128) as i64));
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// An optionally negative integer at the start of `s`, and the rest.
fn take_int(s: &str) -> Option<(i64, &str)> {
    let neg = s.starts_with('-');
    let body = if neg { &s[1..] } else { s };
    let n = body.bytes().take_while(|b| b.is_ascii_digit()).count();
    if n == 0 {
        return None;
    }
    let end = n + neg as usize;
    Some((s[..end].parse().ok()?, &s[end..]))
}

/// Gaps in a sorted frame list, as inclusive ranges (steps of 1 assumed).
pub fn gaps(frames: &[i64]) -> Vec<(i64, i64)> {
    frames
        .windows(2)
        .filter(|w| w[1] > w[0] + 1)
        .map(|w| (w[0] + 1, w[1] - 1))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_format_frames() {
        let cases = [
            ("fire.$F.vdb", 7, "fire.7.vdb"),
            ("fire.$F4.vdb", 7, "fire.0007.vdb"),
            ("fire.####.vdb", 1001, "fire.1001.vdb"),
            ("fire.##.vdb", 7, "fire.07.vdb"),
            ("fire.%04d.vdb", 12, "fire.0012.vdb"),
            ("fire.%d.vdb", 12, "fire.12.vdb"),
            ("fire.@.vdb", 3, "fire.3.vdb"),
            ("fire.@@@.vdb", 3, "fire.003.vdb"),
            ("dir.v2/fire_####.vdb", 5, "dir.v2/fire_0005.vdb"),
            ("fire.$F4.vdb", -5, "fire.-005.vdb"),
            ("fire.####.vdb", 12345, "fire.12345.vdb"),
        ];
        for (p, f, want) in cases {
            let s = Sequence::parse(p).unwrap();
            assert!(!s.is_single(), "{p}");
            assert_eq!(s.path_for(f), PathBuf::from(want), "{p}");
            assert_eq!(s.frame_of(Path::new(want)), Some(f), "{p}");
        }
    }

    #[test]
    fn single_file_and_bad_patterns() {
        let s = Sequence::parse("/tmp/fire.vdb").unwrap();
        assert!(s.is_single());
        assert_eq!(s.path_for(42), PathBuf::from("/tmp/fire.vdb"));
        assert!(Sequence::parse("a_####_$F.vdb").is_err());
        assert!(Sequence::parse("shot_####/fire.vdb").is_err());
        // a lone % is not a token
        assert!(Sequence::parse("fire%.vdb").unwrap().is_single());
    }

    #[test]
    fn frame_of_requires_exact_padding() {
        let s = Sequence::parse("f_####.vdb").unwrap();
        assert_eq!(s.frame_of(Path::new("f_0010.vdb")), Some(10));
        assert_eq!(s.frame_of(Path::new("f_010.vdb")), None);
        assert_eq!(s.frame_of(Path::new("f_00010.vdb")), None);
        assert_eq!(s.frame_of(Path::new("f_abcd.vdb")), None);
        assert_eq!(s.frame_of(Path::new("f_0010.vdb.bak")), None);
        assert_eq!(s.frame_of(Path::new("f_-001.vdb")), Some(-1));
        let u = Sequence::parse("f_$F.vdb").unwrap();
        assert_eq!(u.frame_of(Path::new("f_10.vdb")), Some(10));
        assert_eq!(u.frame_of(Path::new("f_010.vdb")), None);
    }

    #[test]
    fn frame_ranges() {
        assert_eq!(
            parse_frames("1001-1100").unwrap(),
            (1001..=1100).collect::<Vec<_>>()
        );
        assert_eq!(parse_frames("1-10x3").unwrap(), vec![1, 4, 7, 10]);
        assert_eq!(parse_frames("1-100x2").unwrap().len(), 50);
        assert_eq!(parse_frames("5,1,3-4,3").unwrap(), vec![1, 3, 4, 5]);
        assert_eq!(parse_frames("-5--1").unwrap(), vec![-5, -4, -3, -2, -1]);
        assert_eq!(parse_frames("-2-1").unwrap(), vec![-2, -1, 0, 1]);
        assert_eq!(parse_frames("-7").unwrap(), vec![-7]);
        for bad in [
            "", "a", "1-", "5-1", "1-10x0", "1-10x", "3x2", "1--", "1,,2", "1-2-3",
        ] {
            let e = parse_frames(bad).unwrap_err();
            // the field; the CLI names it --frames
            assert!(
                matches!(&e, Error::Param { field, .. } if field == "frames"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn huge_paddings_and_frame_lists_are_refused() {
        // these panicked ("Formatting argument out of range") or grew memory without bound
        for p in [
            "x.%65536d.vdb".to_string(),
            "x.$F65536.vdb".to_string(),
            format!("x.{}.vdb", "#".repeat(65536)),
            "x.$F99999999999999999999999.vdb".to_string(),
            "x.%33d.vdb".to_string(),
        ] {
            let e = Sequence::parse(&p).unwrap_err();
            assert!(e.to_string().contains("over the limit of 32"), "{e}");
        }
        let s = Sequence::parse("x.%032d.vdb").unwrap();
        assert_eq!(s.path_for(-1).to_str().unwrap().len(), "x..vdb".len() + 32);
        for bad in [
            "9223372036854775807-9223372036854775807x1,0-10000000",
            "-9223372036854775808-9223372036854775807",
            "1-10000001",
            "0-5000000,6000000-11000000",
        ] {
            let e = parse_frames(bad).unwrap_err();
            assert!(
                e.to_string().contains("more than 10000000 frames"),
                "{bad}: {e}"
            );
        }
        // the extremes themselves are fine, and a huge step does not overflow
        assert_eq!(parse_frames("9223372036854775807").unwrap(), vec![i64::MAX]);
        assert_eq!(
            parse_frames("-9223372036854775808-9223372036854775807x9223372036854775807").unwrap(),
            vec![i64::MIN, -1, i64::MAX - 1]
        );
        assert_eq!(parse_frames("1-2x9223372036854775807").unwrap(), vec![1]);
        assert_eq!(parse_frames("1-10000000").unwrap().len(), 10_000_000);
    }

    #[test]
    fn discovery_gaps_and_missing_policies() {
        let dir = tempfile::tempdir().unwrap();
        for f in [1, 2, 4, 7] {
            std::fs::write(dir.path().join(format!("fire_{f:04}.vdb")), b"x").unwrap();
        }
        std::fs::write(dir.path().join("fire_03.vdb"), b"x").unwrap(); // wrong padding
        std::fs::write(dir.path().join("other_0003.vdb"), b"x").unwrap();
        let pat = dir.path().join("fire_####.vdb");
        let s = Sequence::parse(pat.to_str().unwrap()).unwrap();
        assert_eq!(s.discover().unwrap(), vec![1, 2, 4, 7]);
        assert_eq!(gaps(&[1, 2, 4, 7]), vec![(3, 3), (5, 6)]);

        let want = parse_frames("1-5").unwrap();
        let e = s.resolve(Some(&want), Missing::Error).unwrap_err();
        assert!(matches!(e, Error::MissingFrame { frame: 3, .. }), "{e}");
        let skip = s.resolve(Some(&want), Missing::Skip).unwrap();
        assert_eq!(
            skip.iter().map(|f| f.frame).collect::<Vec<_>>(),
            vec![1, 2, 4]
        );
        let hold = s
            .resolve(Some(&parse_frames("0-5").unwrap()), Missing::Hold)
            .unwrap();
        let h: Vec<_> = hold.iter().map(|f| (f.frame, f.held_from)).collect();
        assert_eq!(
            h,
            vec![
                (0, Some(1)),
                (1, None),
                (2, None),
                (3, Some(2)),
                (4, None),
                (5, Some(4))
            ]
        );
        assert_eq!(hold[3].path, s.path_for(2));
        let all = s.resolve(None, Missing::Error).unwrap();
        assert_eq!(all.len(), 4);
    }

    #[test]
    fn negative_frames_on_disk() {
        let dir = tempfile::tempdir().unwrap();
        let pat = dir.path().join("n.$F4.vdb");
        let s = Sequence::parse(pat.to_str().unwrap()).unwrap();
        for f in -3..=1 {
            std::fs::write(s.path_for(f), b"x").unwrap();
        }
        assert_eq!(s.discover().unwrap(), vec![-3, -2, -1, 0, 1]);
        assert!(s.path_for(-3).to_str().unwrap().ends_with("n.-003.vdb"));
    }
}
