//! clap value parsers that check a flag against the library's named ranges
//! ([`fireflakes::limits`]) where the flag is defined, so a bad value is refused by the parser with
//! the flag's name and the range ("invalid value '0' for '--fps <FPS>': must be in [0.01, 10000],
//! got 0", exit 2) before any work starts. The library checks its fields against the same ranges.

use fireflakes::limits::{Count, Interval};

/// A float flag inside `r` (`1e309` parses as inf and is refused unless `r` allows inf).
pub fn f32_in(r: Interval) -> impl Fn(&str) -> Result<f32, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: f32 = s
            .trim()
            .parse()
            .map_err(|_| format!("{s:?} is not a number"))?;
        r.check(v)
    }
}

/// A float flag inside `r`, as f64.
pub fn f64_in(r: Interval) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("{s:?} is not a number"))?;
        r.check(v)
    }
}

fn integer(s: &str) -> Result<u64, String> {
    s.trim()
        .parse::<u64>()
        .map_err(|_| format!("{s:?} is not a whole number ≥ 0 below 2^64"))
}

/// An integer flag inside `c`.
pub fn u64_in(c: Count) -> impl Fn(&str) -> Result<u64, String> + Clone + Send + Sync + 'static {
    move |s: &str| c.check(integer(s)?)
}

/// An integer flag inside `c`, as usize.
pub fn usize_in(
    c: Count,
) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v = c.check(integer(s)?)?;
        usize::try_from(v).map_err(|_| format!("{v} does not fit this machine's usize"))
    }
}

/// An integer flag inside `c`, as u32 (`c.hi` must fit).
pub fn u32_in(c: Count) -> impl Fn(&str) -> Result<u32, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v = c.check(integer(s)?)?;
        u32::try_from(v).map_err(|_| format!("{v} is over {}", u32::MAX))
    }
}

/// A frame list (`1001-1100`, `1-100x2`, `1,5,10-12`), checked by the library's parser (at most
/// [`fireflakes::sequence::MAX_FRAMES`] frames, no overflow) and kept as text.
pub fn frame_list(s: &str) -> Result<String, String> {
    fireflakes::sequence::parse_frames(s).map_err(|e| match e {
        fireflakes::Error::Param { msg, .. } => msg,
        e => e.to_string(),
    })?;
    Ok(s.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes::limits;

    #[test]
    fn parsers_refuse_out_of_range_values_with_the_range() {
        let fps = f32_in(limits::FPS);
        assert_eq!(fps("24"), Ok(24.0));
        for bad in ["0", "-1", "1e-45", "nan", "inf", "1e309", "x"] {
            assert!(fps(bad).is_err(), "{bad}");
        }
        assert_eq!(fps("0").unwrap_err(), "must be in [0.01, 10000], got 0");
        let t = usize_in(limits::THREADS);
        assert_eq!(t("2"), Ok(2));
        assert_eq!(t("100000").unwrap_err(), "must be in 1..=1024, got 100000");
        assert!(t("18446744073709551616")
            .unwrap_err()
            .contains("not a whole number"));
        assert!(t("-1").is_err());
        assert!(frame_list("1-9223372036854775807").is_err());
        assert_eq!(frame_list("1-3").unwrap(), "1-3");
    }
}
