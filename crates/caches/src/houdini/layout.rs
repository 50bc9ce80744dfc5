//! The document layout (Houdini 19.5 token style) and the atomic writer.

use super::*;

/// One point attribute to write.
enum Data<'a> {
    F32(Vec<&'a [f32]>),
    U32(&'a [u32]),
}

struct Attr<'a> {
    name: &'static str,
    /// Houdini type-info (`options.type`): "point", "vector", "color" or none.
    typeinfo: Option<&'static str>,
    default: f64,
    data: Data<'a>,
}

/// Write the whole document for `flakes` to `s`.
pub fn emit<S: Sink>(s: &mut S, flakes: &Flakes, meta: &CacheMeta) -> io::Result<()> {
    let n = flakes.len();
    let cd: Option<[Vec<f32>; 3]> = meta.with_cd.then(|| {
        let mut r = Vec::with_capacity(n);
        let mut g = Vec::with_capacity(n);
        let mut b = Vec::with_capacity(n);
        for k in 0..n {
            let c = flake_color(flakes, k);
            r.push(c[0]);
            g.push(c[1]);
            b.push(c[2]);
        }
        [r, g, b]
    });
    let mut attrs = vec![
        Attr {
            name: "P",
            typeinfo: Some("point"),
            default: 0.0,
            data: Data::F32(vec![&flakes.px, &flakes.py, &flakes.pz]),
        },
        Attr {
            name: "v",
            typeinfo: Some("vector"),
            default: 0.0,
            data: Data::F32(vec![&flakes.vx, &flakes.vy, &flakes.vz]),
        },
        Attr {
            name: "id",
            typeinfo: None,
            default: 0.0,
            data: Data::U32(&flakes.id),
        },
        Attr {
            name: "age",
            typeinfo: None,
            default: 0.0,
            data: Data::F32(vec![&flakes.age]),
        },
        Attr {
            name: "life",
            typeinfo: None,
            default: 0.0,
            data: Data::F32(vec![&flakes.life]),
        },
        Attr {
            name: "pscale",
            typeinfo: None,
            default: 1.0,
            data: Data::F32(vec![&flakes.pscale]),
        },
        Attr {
            name: "temperature",
            typeinfo: None,
            default: 0.0,
            data: Data::F32(vec![&flakes.temperature]),
        },
    ];
    // ember columns (docs/caches.md): Houdini's `orient` (quaternion x, y, z, w) and `w`
    // (angular velocity, rad/s), and the 0/1 integers `ash`, `stuck`
    if let Some(sp) = &flakes.spin {
        attrs.push(Attr {
            name: "orient",
            typeinfo: Some("quaternion"),
            default: 0.0,
            data: Data::F32(vec![&sp.qx, &sp.qy, &sp.qz, &sp.qw]),
        });
        attrs.push(Attr {
            name: "w",
            typeinfo: Some("vector"),
            default: 0.0,
            data: Data::F32(vec![&sp.wx, &sp.wy, &sp.wz]),
        });
    }
    let flags = flakes.state.is_some().then(|| {
        [
            state_flag(flakes, state::ASH),
            state_flag(flakes, state::STUCK),
        ]
    });
    if let Some([ash, stuck]) = &flags {
        for (name, c) in [("ash", ash), ("stuck", stuck)] {
            attrs.push(Attr {
                name,
                typeinfo: None,
                default: 0.0,
                data: Data::U32(c),
            });
        }
    }
    if let Some([r, g, b]) = &cd {
        attrs.push(Attr {
            name: "Cd",
            typeinfo: Some("color"),
            default: 1.0,
            data: Data::F32(vec![r, g, b]),
        });
    }

    s.begin_array()?;
    s.string("fileversion")?;
    s.string(FILEVERSION)?;
    s.string("hasindex")?;
    s.boolean(false)?;
    s.string("pointcount")?;
    s.int(n as i64)?;
    s.string("vertexcount")?;
    s.int(0)?;
    s.string("primitivecount")?;
    s.int(0)?;

    s.string("info")?;
    s.begin_map()?;
    s.key("software")?;
    s.string(concat!("fireflakes ", env!("CARGO_PKG_VERSION")))?;
    s.key("artist")?;
    s.string("fireflakes")?;
    s.key("time")?;
    s.real((meta.frame as f64 - 1.0) / meta.fps)?;
    if n > 0 {
        let b = bounds(flakes);
        s.key("bounds")?;
        s.f32_array(&b)?;
    }
    s.key("primcount_summary")?;
    s.string("")?;
    let names: Vec<&str> = attrs.iter().map(|a| a.name).collect();
    s.key("attribute_summary")?;
    s.string(&format!(
        "     {} point attributes:\t{}\n",
        attrs.len(),
        names.join(", ")
    ))?;
    s.end_map()?;

    s.string("topology")?;
    s.begin_array()?;
    s.string("pointref")?;
    s.begin_array()?;
    s.string("indices")?;
    s.i32_array(&[])?;
    s.end_array()?;
    s.end_array()?;

    s.string("attributes")?;
    s.begin_array()?;
    s.string("pointattributes")?;
    s.begin_array()?;
    for a in &attrs {
        let (size, storage) = match &a.data {
            Data::F32(c) => (c.len(), "fpreal32"),
            Data::U32(_) => (1, "int32"),
        };
        s.begin_array()?;
        // header
        s.begin_array()?;
        s.string("scope")?;
        s.string("public")?;
        s.string("type")?;
        s.string("numeric")?;
        s.string("name")?;
        s.string(a.name)?;
        s.string("options")?;
        s.begin_map()?;
        if let Some(t) = a.typeinfo {
            s.key("type")?;
            s.begin_map()?;
            s.key("type")?;
            s.string("string")?;
            s.key("value")?;
            s.string(t)?;
            s.end_map()?;
        }
        s.end_map()?;
        s.end_array()?;
        // body
        s.begin_array()?;
        s.string("size")?;
        s.int(size as i64)?;
        s.string("storage")?;
        s.string(storage)?;
        s.string("defaults")?;
        s.begin_array()?;
        s.string("size")?;
        s.int(1)?;
        match &a.data {
            Data::F32(_) => {
                s.string("storage")?;
                s.string("fpreal64")?;
                s.string("values")?;
                s.f64_array(&[a.default])?;
            }
            Data::U32(_) => {
                s.string("storage")?;
                s.string("int32")?;
                s.string("values")?;
                s.i32_array(&[a.default as i32])?;
            }
        }
        s.end_array()?;
        s.string("values")?;
        s.begin_array()?;
        s.string("size")?;
        s.int(size as i64)?;
        s.string("storage")?;
        s.string(storage)?;
        match &a.data {
            Data::F32(c) => s.f32_values(c)?,
            Data::U32(c) => s.u32_values(c)?,
        }
        s.end_array()?;
        s.end_array()?;
        s.end_array()?;
    }
    s.end_array()?;
    s.end_array()?;

    s.string("primitives")?;
    s.begin_array()?;
    s.end_array()?;
    s.end_array()
}

/// `[xmin, xmax, ymin, ymax, zmin, zmax]` over finite positions (Houdini's `info.bounds` order);
/// all zeros when no x is finite.
///
/// Defined exactly, ties included: each column is split into 16 lanes (value `i` goes to lane
/// `i % 16` while full groups of 16 last, the tail to lane 0, in order); a lane's minimum is
/// replaced only by a finite value strictly less than it (its maximum: strictly greater), so of
/// −0 and +0 the one seen first stays; then the lanes are folded in lane order the same way.
/// This is what the earlier `f32::min` / `f32::max` loop compiled to on x86-64 (its `minnum` keeps
/// the first operand on equal inputs), so the caches are byte-identical to it; the AVX-512 pass
/// (16 lanes) and the AVX pass (two 8-lane halves, where AVX-512F is missing) do the same
/// operations on whole 16-lane groups.
fn bounds(f: &Flakes) -> [f32; 6] {
    let mut b = [0.0f32; 6];
    for (k, col) in [&f.px, &f.py, &f.pz].into_iter().enumerate() {
        let (lo, hi) = column_bounds(col);
        b[2 * k] = lo;
        b[2 * k + 1] = hi;
    }
    if !b[0].is_finite() {
        return [0.0; 6];
    }
    b
}

/// Lanes of [`bounds`]' column pass.
const LANES: usize = 16;

/// The vector pass [`column_bounds`] takes for the whole groups of 16 (all give the same bits).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Pass {
    Scalar,
    /// Two 8-lane halves per group (AVX, where AVX-512F is missing).
    Avx2,
    Avx512,
}

/// One column's `(min, max)` over its finite values (`(+inf, −inf)` when there is none), with
/// [`bounds`]' lanes and tie rule.
fn column_bounds(col: &[f32]) -> (f32, f32) {
    column_bounds_with(col, best_pass())
}

/// The fastest [`Pass`] this CPU runs (detected at run time).
fn best_pass() -> Pass {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Pass::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx") {
            return Pass::Avx2;
        }
    }
    Pass::Scalar
}

/// [`column_bounds`] with the given pass for the whole groups (a vector pass only where the CPU
/// has it: the tests compare every pass the CPU runs with the scalar one).
fn column_bounds_with(col: &[f32], pass: Pass) -> (f32, f32) {
    let mut lo = [f32::INFINITY; LANES];
    let mut hi = [f32::NEG_INFINITY; LANES];
    let full = col.len() / LANES * LANES;
    #[cfg(target_arch = "x86_64")]
    let done = match pass {
        // SAFETY: `best_pass` (or a test that checked) gives a vector pass only where the CPU
        // has its instructions
        Pass::Avx512 => {
            unsafe { lanes_avx512(&col[..full], &mut lo, &mut hi) };
            full
        }
        Pass::Avx2 => {
            unsafe { lanes_avx(&col[..full], &mut lo, &mut hi) };
            full
        }
        Pass::Scalar => 0,
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = {
        let _ = pass;
        0
    };
    lanes_scalar(&col[done..full], &mut lo, &mut hi);
    for &v in &col[full..] {
        keep(&mut lo[0], &mut hi[0], v);
    }
    let (mut l, mut h) = (f32::INFINITY, f32::NEG_INFINITY);
    for i in 0..LANES {
        if lo[i] < l {
            l = lo[i];
        }
        if hi[i] > h {
            h = hi[i];
        }
    }
    (l, h)
}

/// One value into a lane: replaced only by a finite value strictly beyond it.
#[inline(always)]
fn keep(lo: &mut f32, hi: &mut f32, v: f32) {
    if v.is_finite() {
        if v < *lo {
            *lo = v;
        }
        if v > *hi {
            *hi = v;
        }
    }
}

/// The column pass over whole groups of 16 (`col.len()` a multiple of [`LANES`]), one value at
/// a time.
fn lanes_scalar(col: &[f32], lo: &mut [f32; LANES], hi: &mut [f32; LANES]) {
    for c in col.chunks_exact(LANES) {
        for i in 0..LANES {
            keep(&mut lo[i], &mut hi[i], c[i]);
        }
    }
}

/// [`lanes_scalar`] with AVX-512F: `vminps(x, lo)` is `x < lo ? x : lo` (the second operand on
/// equal inputs and on NaN), masked to the finite lanes of `x` (|x| < inf, ordered), so every
/// lane takes exactly the scalar pass's value.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn lanes_avx512(col: &[f32], lo: &mut [f32; LANES], hi: &mut [f32; LANES]) {
    use std::arch::x86_64::*;
    let mut l = _mm512_loadu_ps(lo.as_ptr());
    let mut h = _mm512_loadu_ps(hi.as_ptr());
    let abs = _mm512_set1_epi32(0x7fff_ffff);
    let inf = _mm512_set1_ps(f32::INFINITY);
    for c in col.chunks_exact(LANES) {
        // SAFETY: `c` holds 16 floats
        let x = _mm512_loadu_ps(c.as_ptr());
        let ax = _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x), abs));
        let fin = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(ax, inf);
        l = _mm512_mask_min_ps(l, fin, x, l);
        h = _mm512_mask_max_ps(h, fin, x, h);
    }
    _mm512_storeu_ps(lo.as_mut_ptr(), l);
    _mm512_storeu_ps(hi.as_mut_ptr(), h);
}

/// [`lanes_scalar`] with AVX on two 8-lane halves per group: `vminps(x, lo)` is
/// `x < lo ? x : lo` (the second operand on equal inputs and on NaN), blended into the lanes where
/// `x` is finite (|x| < inf, ordered), so every lane takes exactly the scalar pass's value.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn lanes_avx(col: &[f32], lo: &mut [f32; LANES], hi: &mut [f32; LANES]) {
    use std::arch::x86_64::*;
    let mut l = [
        _mm256_loadu_ps(lo.as_ptr()),
        _mm256_loadu_ps(lo.as_ptr().add(8)),
    ];
    let mut h = [
        _mm256_loadu_ps(hi.as_ptr()),
        _mm256_loadu_ps(hi.as_ptr().add(8)),
    ];
    let abs = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
    let inf = _mm256_set1_ps(f32::INFINITY);
    for c in col.chunks_exact(LANES) {
        for k in 0..2 {
            // SAFETY: `c` holds 16 floats
            let x = _mm256_loadu_ps(c.as_ptr().add(8 * k));
            let fin = _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(x, abs), inf);
            l[k] = _mm256_blendv_ps(l[k], _mm256_min_ps(x, l[k]), fin);
            h[k] = _mm256_blendv_ps(h[k], _mm256_max_ps(x, h[k]), fin);
        }
    }
    for k in 0..2 {
        _mm256_storeu_ps(lo.as_mut_ptr().add(8 * k), l[k]);
        _mm256_storeu_ps(hi.as_mut_ptr().add(8 * k), h[k]);
    }
}

/// Write a Houdini geometry file atomically.
pub fn write(
    path: &Path,
    flakes: &Flakes,
    meta: &CacheMeta,
    enc: Encoding,
    gz: bool,
) -> Result<()> {
    if enc == Encoding::Ascii {
        crate::check_finite(path, flakes)?;
    }
    let io = |e: io::Error| Error::io(path, e);
    fireflakes_base::atomic::write_with(path, |w| {
        if gz {
            let mut g = flate2::write::GzEncoder::new(w, flate2::Compression::fast());
            encode(&mut g, flakes, meta, enc).map_err(io)?;
            g.finish().map_err(io)?;
        } else {
            encode(w, flakes, meta, enc).map_err(io)?;
        }
        Ok(())
    })
}

/// Encode the document to any writer.
pub fn encode<W: Write>(w: W, flakes: &Flakes, meta: &CacheMeta, enc: Encoding) -> io::Result<()> {
    match enc {
        Encoding::Binary => {
            let mut s = BinarySink::new(w)?;
            emit(&mut s, flakes, meta)
        }
        Encoding::Ascii => {
            let mut s = AsciiSink::new(w);
            emit(&mut s, flakes, meta)?;
            s.w.write_all(b"\n")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loop `bounds` had before the AVX-512 pass (`f32::min` / `f32::max`, 16 lanes): the
    /// caches written with it are the reference.
    fn column_bounds_old(col: &[f32]) -> (f32, f32) {
        const L: usize = 16;
        let fin = |v: f32| if v.is_finite() { v } else { f32::NAN };
        let mut lo = [f32::INFINITY; L];
        let mut hi = [f32::NEG_INFINITY; L];
        let mut chunks = col.chunks_exact(L);
        for c in &mut chunks {
            for i in 0..L {
                lo[i] = lo[i].min(fin(c[i]));
                hi[i] = hi[i].max(fin(c[i]));
            }
        }
        for &v in chunks.remainder() {
            lo[0] = lo[0].min(fin(v));
            hi[0] = hi[0].max(fin(v));
        }
        (
            lo.iter().fold(f32::INFINITY, |a, &v| a.min(v)),
            hi.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v)),
        )
    }

    /// The scalar definition (`lanes_scalar` for every group), whatever the CPU has.
    fn column_bounds_scalar(col: &[f32]) -> (f32, f32) {
        column_bounds_with(col, Pass::Scalar)
    }

    fn bits(p: (f32, f32)) -> (u32, u32) {
        (p.0.to_bits(), p.1.to_bits())
    }

    #[test]
    fn column_bounds_match_the_scalar_pass_and_the_old_loop_bit_for_bit() {
        let special = [
            0.0,
            -0.0,
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7f80_0001), // signalling NaN
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE / 4.0, // subnormal
            -f32::MIN_POSITIVE / 4.0,
            f32::MAX,
            f32::MIN,
            1.5,
            -2.25,
        ];
        // a small deterministic generator: columns of every length 0..=70 mixing the special
        // values (so ±0 ties fall in the same lane and across lanes, both orders) with plain ones
        let mut state = 0x9e37_79b9_u32;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state
        };
        let mut checked = 0;
        for len in 0..=70usize {
            for round in 0..40 {
                let col: Vec<f32> = (0..len)
                    .map(|_| {
                        let r = next();
                        match (r >> 28, round % 4) {
                            // only zeros and non-finite: the tie rule alone decides
                            (_, 0) => special[(r % 7) as usize],
                            (0..=7, _) => special[(r % special.len() as u32) as usize],
                            _ => (r % 2001) as f32 / 100.0 - 10.0,
                        }
                    })
                    .collect();
                let want = bits(column_bounds_scalar(&col));
                assert_eq!(bits(column_bounds(&col)), want, "{col:?}");
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx") {
                    assert_eq!(
                        bits(column_bounds_with(&col, Pass::Avx2)),
                        want,
                        "avx: {col:?}"
                    );
                }
                assert_eq!(bits(column_bounds_old(&col)), want, "old loop: {col:?}");
                checked += 1;
            }
        }
        assert_eq!(checked, 71 * 40);
        // the first of ±0 stays, in a lane and across lanes
        let mut col = vec![1.0f32; 32];
        col[3] = -0.0;
        col[19] = 0.0;
        assert_eq!(bits(column_bounds(&col)).0, (-0.0f32).to_bits());
        col[3] = 0.0;
        col[19] = -0.0;
        assert_eq!(bits(column_bounds(&col)).0, 0.0f32.to_bits());
        col[19] = 1.0;
        col[4] = -0.0; // lane 4 after lane 3: lane order decides
        assert_eq!(bits(column_bounds(&col)).0, 0.0f32.to_bits());
        assert_eq!(
            column_bounds(&[f32::NAN; 20]),
            (f32::INFINITY, f32::NEG_INFINITY)
        );
    }

    /// A vector pass over four groups of an increasing column leaves the first group in `lo` and
    /// the last in `hi`, lane by lane.
    ///
    /// # Safety
    /// The CPU has the pass's instructions.
    #[cfg(target_arch = "x86_64")]
    unsafe fn assert_takes_the_groups(
        pass: unsafe fn(&[f32], &mut [f32; LANES], &mut [f32; LANES]),
    ) {
        let col: Vec<f32> = (0..64).map(|i| (i as f32 - 20.0) * 0.5).collect();
        let mut lo = [f32::INFINITY; LANES];
        let mut hi = [f32::NEG_INFINITY; LANES];
        pass(&col, &mut lo, &mut hi);
        for i in 0..LANES {
            assert_eq!(lo[i], col[i]);
            assert_eq!(hi[i], col[48 + i]);
        }
    }

    #[test]
    fn column_bounds_take_the_avx_pass_on_a_cpu_without_avx512() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            if !std::arch::is_x86_feature_detected!("avx512f") {
                assert_eq!(best_pass(), Pass::Avx2);
            }
            // SAFETY: AVX detected
            unsafe { assert_takes_the_groups(lanes_avx) };
            return;
        }
        fireflakes_base::skipped(
            "column_bounds_take_the_avx_pass_on_a_cpu_without_avx512",
            "this CPU lacks AVX (only the scalar pass was checked)",
        );
    }

    #[test]
    fn column_bounds_take_the_avx512_pass_when_the_cpu_has_it() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F detected
            unsafe { assert_takes_the_groups(lanes_avx512) };
            return;
        }
        fireflakes_base::skipped(
            "column_bounds_take_the_avx512_pass_when_the_cpu_has_it",
            "this CPU lacks AVX-512F (only the scalar pass was checked)",
        );
    }
}
