//! The pass every frame read for the flakes takes once after the read: the NaN policy, the
//! temperature and density scales, the velocity's unit factor and the maxima the run reports
//! ([`InputMaxima`]), all in one walk over the grids ([`prepare_input`]).
//!
//! Per value it does what the separate passes did one after the other (the policy's non-finite
//! count, the policy's zeroing, the scales, the velocity factor, then the maxima of the final
//! values), in the same order: a non-finite value is zeroed (`--nan zero`) and then scaled, so
//! every value of the frame keeps its bits. The walk goes over chunks of [`CHUNK`] voxels of all
//! five grids at once (in parallel), reading each chunk once from memory: a chunk that needs no
//! change (no scale, factor 1, no non-finite value: a run's usual frame) is only read.
//!
//! The results do not depend on the thread count: the counts are sums, the first non-finite
//! voxel is the smallest index, and the maxima are order-free ([`InputMaxima`]).

use crate::neural::{InputPolicy, NanPolicy};
use fireflakes_base::error::{Error, Result};
use fireflakes_base::field::FireFrame;
use rayon::prelude::*;

/// Voxels per chunk of the walk: 64 KiB per grid, the five grids' chunks (320 KiB) stay in a
/// Zen 2 core's 512 KiB L2 while a chunk that needs changes is walked a second time.
pub const CHUNK: usize = 1 << 14;

/// The largest values of a frame's grids after [`prepare_input`] (what the run's `--stats`
/// `"inputs"` report, `InputStats` in the session), each `+0.0` when no value is greater than 0;
/// a NaN never counts.
///
/// These are the values the folds `fold(0f32, f32::max)` over the final grids gave before the
/// pass was fused (they start at +0 and keep their accumulator on ties and NaN): the largest
/// value when one is positive, else +0 (never −0). That result does not depend on the order the
/// values are visited in, so chunks and threads give the same bits.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct InputMaxima {
    pub temperature: f32,
    pub density: f32,
    /// The largest `vx.powi(2) + vy.powi(2) + vz.powi(2)` of a voxel (summed in that order), in
    /// the frame's velocity units squared.
    pub speed_squared: f32,
}

impl InputMaxima {
    /// The maxima of a frame as it is (no policy or scale: a frame that already had them, e.g.
    /// one of an in-memory source). One parallel read of the five grids.
    pub fn of(fire: &FireFrame) -> InputMaxima {
        let FireFrame {
            density,
            temperature,
            vel: [vx, vy, vz],
            ..
        } = fire;
        check_lengths(fire);
        density
            .par_chunks(CHUNK)
            .zip(temperature.par_chunks(CHUNK))
            .zip(vx.par_chunks(CHUNK))
            .zip(vy.par_chunks(CHUNK))
            .zip(vz.par_chunks(CHUNK))
            .map(|((((d, t), x), y), z)| InputMaxima {
                density: scan(d).1,
                temperature: scan(t).1,
                speed_squared: scan_vel([x, y, z]).1,
            })
            .reduce(InputMaxima::default, InputMaxima::max)
    }

    /// Both maxima per field (order-free, see the type).
    fn max(self, o: InputMaxima) -> InputMaxima {
        InputMaxima {
            temperature: gt_max(self.temperature, o.temperature),
            density: gt_max(self.density, o.density),
            speed_squared: gt_max(self.speed_squared, o.speed_squared),
        }
    }
}

/// `v` when it is greater than `m`, else `m` (a NaN `v` keeps `m`): from `m = +0` the largest
/// positive value or +0, whatever the order (`maxps(v, m)`).
#[inline(always)]
fn gt_max(m: f32, v: f32) -> f32 {
    if v > m {
        v
    } else {
        m
    }
}

/// The grids the policy walks, in the order it reports them.
const NAMES: [&str; 5] = ["density", "temperature", "vel.x", "vel.y", "vel.z"];

/// Apply the NaN policy (first, on the raw values), the temperature and density scales and the
/// velocity factor (after the policy: a zeroed velocity is `0 · factor`) to a frame read from
/// `path`, and give the maxima of the values it leaves ([`InputMaxima`]).
///
/// With [`NanPolicy::Error`] the first grid (density, temperature, vel.x, vel.y, vel.z, flame,
/// fuel) holding a NaN or ±inf is an [`Error::NonFinite`] with its count and its first voxel
/// (global index); the frame's values are then unspecified. Flame and fuel, when read, take the
/// policy only (no scale, no maxima).
pub fn prepare_input(
    fire: &mut FireFrame,
    path: &std::path::Path,
    pol: &InputPolicy,
    velocity_factor: f32,
) -> Result<InputMaxima> {
    check_lengths(fire);
    let zero = pol.nan == NanPolicy::Zero;
    let error = pol.nan == NanPolicy::Error;
    let (sd, st, sv) = (pol.density_scale, pol.temperature_scale, velocity_factor);
    let FireFrame {
        density,
        temperature,
        vel: [vx, vy, vz],
        flame,
        fuel,
        ..
    } = fire;
    let acc = density
        .par_chunks_mut(CHUNK)
        .zip(temperature.par_chunks_mut(CHUNK))
        .zip(vx.par_chunks_mut(CHUNK))
        .zip(vy.par_chunks_mut(CHUNK))
        .zip(vz.par_chunks_mut(CHUNK))
        .enumerate()
        .map(|(k, ((((d, t), x), y), z))| {
            let base = k * CHUNK;
            let mut a = Acc::default();
            for (g, (c, s)) in [(&mut *d, sd), (&mut *t, st)].into_iter().enumerate() {
                let (n, m) = scan(c);
                a.count[g] = n;
                let mut m = m;
                if n > 0 && error {
                    a.first[g] = base + first_non_finite(c);
                } else if (n > 0 && zero) || s != 1.0 {
                    m = fix(c, zero && n > 0, s);
                }
                a.max[g] = m;
            }
            let (n, mut m) = scan_vel([x, y, z]);
            a.count[2..].copy_from_slice(&n);
            if error && n.iter().any(|&n| n > 0) {
                for (a_first, (n, c)) in a.first[2..].iter_mut().zip(n.iter().zip([&*x, &*y, &*z]))
                {
                    if *n > 0 {
                        *a_first = base + first_non_finite(c);
                    }
                }
            } else if (zero && n.iter().any(|&n| n > 0)) || sv != 1.0 {
                for (n, c) in n.iter().zip([&mut *x, &mut *y, &mut *z]) {
                    if (zero && *n > 0) || sv != 1.0 {
                        fix(c, zero && *n > 0, sv);
                    }
                }
                m = scan_vel([x, y, z]).1;
            }
            a.max[2] = m;
            a
        })
        .reduce(Acc::default, Acc::add);
    let (bbox_min, dims) = (fire.bbox.min, fire.dims);
    let err = |name: &str, count: usize, n: usize| {
        let ijk = dims.ijk(n);
        Error::NonFinite {
            path: path.to_path_buf(),
            grid: name.to_string(),
            count,
            first: [0, 1, 2].map(|a| bbox_min[a] + ijk[a] as i32),
        }
    };
    if error {
        if let Some(g) = (0..5).find(|&g| acc.count[g] > 0) {
            return Err(err(NAMES[g], acc.count[g], acc.first[g]));
        }
    }
    // flame and fuel (read for the source measurement, dropped before the run): the policy only
    for (name, g) in [("flame", flame), ("fuel", fuel)] {
        let Some(g) = g.as_mut() else { continue };
        let (count, first) = g
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(k, c)| {
                let n = scan(c).0;
                if n > 0 && zero {
                    fix(c, true, 1.0);
                }
                let first = if n > 0 && error {
                    k * CHUNK + first_non_finite(c)
                } else {
                    usize::MAX
                };
                (n, first)
            })
            .reduce(|| (0, usize::MAX), |a, b| (a.0 + b.0, a.1.min(b.1)));
        if count > 0 && error {
            return Err(err(name, count, first));
        }
    }
    Ok(InputMaxima {
        density: acc.max[0],
        temperature: acc.max[1],
        speed_squared: acc.max[2],
    })
}

/// Every grid of the frame has its voxel count (the zips below would stop at the shortest).
fn check_lengths(fire: &FireFrame) {
    let n = fire.len();
    let ok = [&fire.density, &fire.temperature]
        .into_iter()
        .chain(&fire.vel)
        .chain(fire.flame.as_ref())
        .chain(fire.fuel.as_ref())
        .all(|g| g.len() == n);
    assert!(ok, "a frame's grids must each hold its {n} voxels");
}

/// What the chunks of [`prepare_input`] found: per grid (density, temperature, vel.x/y/z) the
/// non-finite count and the first non-finite index (`usize::MAX`: none or not looked for), and
/// the maxima of density, temperature and the squared speed.
#[derive(Clone, Copy)]
struct Acc {
    count: [usize; 5],
    first: [usize; 5],
    max: [f32; 3],
}

impl Default for Acc {
    fn default() -> Self {
        Acc {
            count: [0; 5],
            first: [usize::MAX; 5],
            max: [0.0; 3],
        }
    }
}

impl Acc {
    fn add(self, o: Acc) -> Acc {
        Acc {
            count: std::array::from_fn(|g| self.count[g] + o.count[g]),
            first: std::array::from_fn(|g| self.first[g].min(o.first[g])),
            max: std::array::from_fn(|g| gt_max(self.max[g], o.max[g])),
        }
    }
}

/// Lanes of the scans (independent accumulators the compiler keeps in one vector register).
const L: usize = 8;

/// The non-finite count and the maximum ([`gt_max`] from +0) of a chunk.
fn scan(c: &[f32]) -> (usize, f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2
        return unsafe { avx2::scan(c) };
    }
    scan_scalar(c)
}

/// The non-finite count of each velocity component of a chunk and the largest squared speed
/// (`vx.powi(2) + vy.powi(2) + vz.powi(2)`, [`gt_max`] from +0).
fn scan_vel(v: [&[f32]; 3]) -> ([usize; 3], f32) {
    assert!(v[1].len() == v[0].len() && v[2].len() == v[0].len());
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2; the three slices have one length
        return unsafe { avx2::scan_vel(v) };
    }
    scan_vel_scalar(v)
}

/// Zero the non-finite values of a chunk (when `zero`), then multiply by `s` (when not 1); the
/// maximum of the values left ([`gt_max`] from +0).
fn fix(c: &mut [f32], zero: bool, s: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2
        return unsafe { avx2::fix(c, zero, s) };
    }
    fix_scalar(c, zero, s)
}

/// [`scan`] without vector instructions.
fn scan_scalar(c: &[f32]) -> (usize, f32) {
    let mut n = [0u32; L];
    let mut m = [0f32; L];
    let mut it = c.chunks_exact(L);
    for b in &mut it {
        for j in 0..L {
            n[j] += u32::from(!b[j].is_finite());
            m[j] = gt_max(m[j], b[j]);
        }
    }
    for (j, &v) in it.remainder().iter().enumerate() {
        n[j] += u32::from(!v.is_finite());
        m[j] = gt_max(m[j], v);
    }
    (
        n.iter().map(|&n| n as usize).sum(),
        m.into_iter().fold(0.0, gt_max),
    )
}

/// [`scan_vel`] without vector instructions.
fn scan_vel_scalar([x, y, z]: [&[f32]; 3]) -> ([usize; 3], f32) {
    let mut n = [[0u32; L]; 3];
    let mut m = [0f32; L];
    let (xb, yb, zb) = (x.chunks_exact(L), y.chunks_exact(L), z.chunks_exact(L));
    let (xr, yr, zr) = (xb.remainder(), yb.remainder(), zb.remainder());
    for ((bx, by), bz) in xb.zip(yb).zip(zb) {
        for j in 0..L {
            n[0][j] += u32::from(!bx[j].is_finite());
            n[1][j] += u32::from(!by[j].is_finite());
            n[2][j] += u32::from(!bz[j].is_finite());
            let s = bx[j].powi(2) + by[j].powi(2) + bz[j].powi(2);
            m[j] = gt_max(m[j], s);
        }
    }
    for j in 0..xr.len() {
        n[0][j] += u32::from(!xr[j].is_finite());
        n[1][j] += u32::from(!yr[j].is_finite());
        n[2][j] += u32::from(!zr[j].is_finite());
        let s = xr[j].powi(2) + yr[j].powi(2) + zr[j].powi(2);
        m[j] = gt_max(m[j], s);
    }
    (
        n.map(|n| n.iter().map(|&n| n as usize).sum()),
        m.into_iter().fold(0.0, gt_max),
    )
}

/// [`fix`] without vector instructions.
fn fix_scalar(c: &mut [f32], zero: bool, s: f32) -> f32 {
    let mut m = [0f32; L];
    let mut it = c.chunks_exact_mut(L);
    let one = |v: &mut f32| {
        let mut x = *v;
        if zero && !x.is_finite() {
            x = 0.0;
        }
        if s != 1.0 {
            x *= s;
        }
        *v = x;
        x
    };
    for b in &mut it {
        for j in 0..L {
            m[j] = gt_max(m[j], one(&mut b[j]));
        }
    }
    for (j, v) in it.into_remainder().iter_mut().enumerate() {
        m[j] = gt_max(m[j], one(v));
    }
    m.into_iter().fold(0.0, gt_max)
}

/// The kernels on AVX2: 8 values per instruction, the same operations per value as the scalar
/// loops (`vmaxps(v, m)` is [`gt_max`]`(m, v)`; the squares and sums are separate multiplies and
/// adds in the scalar order, no FMA; a zeroed value is +0), so the same bits.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::gt_max;
    use std::arch::x86_64::*;

    /// Lanes that hold NaN or ±inf: all-ones (−1 as an integer).
    #[inline(always)]
    unsafe fn non_finite(v: __m256) -> __m256i {
        let a = _mm256_and_si256(_mm256_castps_si256(v), _mm256_set1_epi32(0x7fff_ffff));
        _mm256_cmpgt_epi32(a, _mm256_set1_epi32(0x7f7f_ffff))
    }

    /// The lanes' counts summed and their maxima folded (order-free).
    #[inline(always)]
    unsafe fn lanes(n: __m256i, m: __m256) -> (usize, f32) {
        let mut nl = [0u32; 8];
        let mut ml = [0f32; 8];
        _mm256_storeu_si256(nl.as_mut_ptr().cast(), n);
        _mm256_storeu_ps(ml.as_mut_ptr(), m);
        (
            nl.iter().map(|&n| n as usize).sum(),
            ml.into_iter().fold(0.0, gt_max),
        )
    }

    /// # Safety
    /// AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn scan(c: &[f32]) -> (usize, f32) {
        let p = c.as_ptr();
        let end = c.len() / 16 * 16;
        let (mut n0, mut n1) = (_mm256_setzero_si256(), _mm256_setzero_si256());
        let (mut m0, mut m1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        let mut i = 0;
        while i < end {
            let a = _mm256_loadu_ps(p.add(i));
            let b = _mm256_loadu_ps(p.add(i + 8));
            n0 = _mm256_sub_epi32(n0, non_finite(a));
            n1 = _mm256_sub_epi32(n1, non_finite(b));
            m0 = _mm256_max_ps(a, m0);
            m1 = _mm256_max_ps(b, m1);
            i += 16;
        }
        let (n, m) = lanes(_mm256_add_epi32(n0, n1), _mm256_max_ps(m1, m0));
        let (tn, tm) = super::scan_scalar(&c[end..]);
        (n + tn, gt_max(m, tm))
    }

    /// # Safety
    /// AVX2; the three slices have one length.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn scan_vel([x, y, z]: [&[f32]; 3]) -> ([usize; 3], f32) {
        let (px, py, pz) = (x.as_ptr(), y.as_ptr(), z.as_ptr());
        let end = x.len() / 8 * 8;
        let mut n = [_mm256_setzero_si256(); 3];
        let mut m = _mm256_setzero_ps();
        let mut i = 0;
        while i < end {
            let a = _mm256_loadu_ps(px.add(i));
            let b = _mm256_loadu_ps(py.add(i));
            let c = _mm256_loadu_ps(pz.add(i));
            n[0] = _mm256_sub_epi32(n[0], non_finite(a));
            n[1] = _mm256_sub_epi32(n[1], non_finite(b));
            n[2] = _mm256_sub_epi32(n[2], non_finite(c));
            // (x·x + y·y) + z·z, as the scalar powi(2) sums
            let s = _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(a, a), _mm256_mul_ps(b, b)),
                _mm256_mul_ps(c, c),
            );
            m = _mm256_max_ps(s, m);
            i += 8;
        }
        let zero = _mm256_setzero_ps();
        let (nx, mm) = lanes(n[0], m);
        let (ny, _) = lanes(n[1], zero);
        let (nz, _) = lanes(n[2], zero);
        let (tn, tm) = super::scan_vel_scalar([&x[end..], &y[end..], &z[end..]]);
        ([nx + tn[0], ny + tn[1], nz + tn[2]], gt_max(mm, tm))
    }

    /// # Safety
    /// AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn fix(c: &mut [f32], zero: bool, s: f32) -> f32 {
        let p = c.as_mut_ptr();
        let end = c.len() / 8 * 8;
        let sv = _mm256_set1_ps(s);
        let mut m = _mm256_setzero_ps();
        let mut i = 0;
        while i < end {
            let mut v = _mm256_loadu_ps(p.add(i));
            if zero {
                // the non-finite lanes' bits cleared: +0
                v = _mm256_castsi256_ps(_mm256_andnot_si256(non_finite(v), _mm256_castps_si256(v)));
            }
            if s != 1.0 {
                v = _mm256_mul_ps(v, sv);
            }
            _mm256_storeu_ps(p.add(i), v);
            m = _mm256_max_ps(v, m);
            i += 8;
        }
        let (_, mm) = lanes(_mm256_setzero_si256(), m);
        gt_max(mm, super::fix_scalar(&mut c[end..], zero, s))
    }
}

/// The index of the first non-finite value of a chunk that has one.
fn first_non_finite(c: &[f32]) -> usize {
    c.iter()
        .position(|v| !v.is_finite())
        .expect("the chunk's count found one")
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::field::{IndexBox, Transform};

    /// The passes before the fusion, as they were (main c07b0a4): `apply_input_policy`, then
    /// `pipeline::scale_velocity`, then the folds of the session's `InputStats::of`.
    fn separate_passes(
        fire: &mut FireFrame,
        path: &std::path::Path,
        pol: &InputPolicy,
        factor: f32,
    ) -> Result<InputMaxima> {
        let bbox_min = fire.bbox.min;
        let dims = fire.dims;
        let mut grids: Vec<(&str, &mut Vec<f32>)> = vec![
            ("density", &mut fire.density),
            ("temperature", &mut fire.temperature),
        ];
        let [v0, v1, v2] = &mut fire.vel;
        grids.push(("vel.x", v0));
        grids.push(("vel.y", v1));
        grids.push(("vel.z", v2));
        if let Some(g) = fire.flame.as_mut() {
            grids.push(("flame", g));
        }
        if let Some(g) = fire.fuel.as_mut() {
            grids.push(("fuel", g));
        }
        for (name, g) in grids {
            let count = g
                .par_chunks(1 << 16)
                .map(|c| c.iter().filter(|v| !v.is_finite()).count())
                .sum::<usize>();
            if count == 0 {
                continue;
            }
            match pol.nan {
                NanPolicy::Error => {
                    let n = g.iter().position(|v| !v.is_finite()).unwrap_or(0);
                    let ijk = dims.ijk(n);
                    return Err(Error::NonFinite {
                        path: path.to_path_buf(),
                        grid: name.to_string(),
                        count,
                        first: [0, 1, 2].map(|a| bbox_min[a] + ijk[a] as i32),
                    });
                }
                NanPolicy::Zero => g.par_iter_mut().with_min_len(1 << 14).for_each(|v| {
                    if !v.is_finite() {
                        *v = 0.0
                    }
                }),
            }
        }
        for (s, g) in [
            (pol.temperature_scale, &mut fire.temperature),
            (pol.density_scale, &mut fire.density),
        ] {
            if s != 1.0 {
                g.par_iter_mut().with_min_len(1 << 14).for_each(|v| *v *= s);
            }
        }
        if factor != 1.0 {
            for c in &mut fire.vel {
                c.par_iter_mut()
                    .with_min_len(1 << 14)
                    .for_each(|x| *x *= factor);
            }
        }
        let f = &*fire;
        let mx = |g: &[f32]| {
            g.par_chunks(1 << 16)
                .map(|c| c.iter().fold(0f32, |a, &b| a.max(b)))
                .reduce(|| 0.0, f32::max)
        };
        let n = f.len();
        let sp = (0..n.div_ceil(1 << 16))
            .into_par_iter()
            .map(|c| {
                let mut m = 0f32;
                for i in c << 16..((c + 1) << 16).min(n) {
                    let s = f.vel[0][i].powi(2) + f.vel[1][i].powi(2) + f.vel[2][i].powi(2);
                    m = m.max(s);
                }
                m
            })
            .reduce(|| 0.0, f32::max);
        Ok(InputMaxima {
            temperature: mx(&f.temperature),
            density: mx(&f.density),
            speed_squared: sp,
        })
    }

    /// A small deterministic generator.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            self.0 >> 11
        }
    }

    /// Values that make the passes' edge cases: NaN (two payloads), ±inf, ±0, ±3e38 (scaled past
    /// f32::MAX), denormals, ±1.
    const HOSTILE: [f32; 12] = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.0,
        -0.0,
        3e38,
        -3e38,
        1e-40,
        -1e-40,
        1.0,
        -1.0,
        f32::MIN_POSITIVE,
    ];

    /// A frame of `dims` at a box offset from 0, its values ordinary except those `hostile` picks.
    fn frame(
        dims: [usize; 3],
        seed: u64,
        flame_fuel: bool,
        hostile: &dyn Fn(usize, usize) -> Option<f32>,
    ) -> FireFrame {
        let min = [-3, 5, 7];
        let bbox = IndexBox::new(min, [0, 1, 2].map(|a| min[a] + dims[a] as i32 - 1));
        let mut f = FireFrame::zeroed(4, bbox, Transform::uniform(0.1));
        if flame_fuel {
            f.flame = Some(vec![0.0; f.len()]);
            f.fuel = Some(vec![0.0; f.len()]);
        }
        let mut r = Rng(seed);
        let n = f.len();
        let mut grids: Vec<&mut Vec<f32>> = vec![&mut f.density, &mut f.temperature];
        grids.extend(f.vel.iter_mut());
        grids.extend(f.flame.as_mut());
        grids.extend(f.fuel.as_mut());
        for (g, v) in grids.into_iter().enumerate() {
            for (i, x) in v.iter_mut().enumerate() {
                *x = hostile(g, i).unwrap_or_else(|| {
                    // negative and positive, some exactly ±0
                    let u = r.next();
                    match u % 16 {
                        0 => 0.0,
                        1 => -0.0,
                        _ => (u % 20001) as f32 / 1000.0 - 10.0 + (u >> 40) as f32 * 1e-9,
                    }
                });
            }
        }
        debug_assert_eq!(n, f.len());
        f
    }

    fn bits(f: &FireFrame) -> Vec<Vec<u32>> {
        let mut out = vec![f.density.clone(), f.temperature.clone()];
        out.extend(f.vel.iter().cloned());
        out.extend(f.flame.clone());
        out.extend(f.fuel.clone());
        out.into_iter()
            .map(|g| g.into_iter().map(f32::to_bits).collect())
            .collect()
    }

    fn max_bits(m: &InputMaxima) -> [u32; 3] {
        [m.temperature, m.density, m.speed_squared].map(f32::to_bits)
    }

    /// The fused pass and the separate passes on the same frame: the same error (message, count,
    /// first voxel) or the same frame bits and maxima bits.
    fn assert_same(f: &FireFrame, pol: &InputPolicy, factor: f32, what: &str) {
        let path: &std::path::Path = "dir/fire.0004.vdb".as_ref();
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let (mut a, mut b) = (f.clone(), f.clone());
            let (ra, rb) = pool.install(|| {
                (
                    prepare_input(&mut a, path, pol, factor),
                    separate_passes(&mut b, path, pol, factor),
                )
            });
            let ctx = format!("{what}, {threads} threads, {pol:?}, factor {factor}");
            match (ra, rb) {
                (Ok(ma), Ok(mb)) => {
                    assert_eq!(
                        max_bits(&ma),
                        max_bits(&mb),
                        "maxima: {ctx}: {ma:?} vs {mb:?}"
                    );
                    assert!(bits(&a) == bits(&b), "frame bits: {ctx}");
                }
                (Err(ea), Err(eb)) => {
                    match (&ea, &eb) {
                        (
                            Error::NonFinite {
                                grid: ga,
                                count: ca,
                                first: fa,
                                ..
                            },
                            Error::NonFinite {
                                grid: gb,
                                count: cb,
                                first: fb,
                                ..
                            },
                        ) => assert_eq!((ga, ca, fa), (gb, cb, fb), "{ctx}"),
                        _ => panic!("{ctx}: not NonFinite: {ea} / {eb}"),
                    }
                    assert_eq!(ea.to_string(), eb.to_string(), "{ctx}");
                }
                (ra, rb) => panic!("{ctx}: {ra:?} vs {rb:?}"),
            }
        }
    }

    fn policies() -> Vec<(InputPolicy, f32)> {
        let mut out = Vec::new();
        for nan in [NanPolicy::Error, NanPolicy::Zero] {
            for (t, d) in [
                (1.0, 1.0),
                (2.5, 1.0),
                (1.0, 0.3),
                (-1.5, -2.0),
                (0.0, 1e30),
            ] {
                for factor in [1.0, 3.0, -0.5, 0.0, f32::INFINITY] {
                    out.push((
                        InputPolicy {
                            temperature_scale: t,
                            density_scale: d,
                            nan,
                        },
                        factor,
                    ));
                }
            }
        }
        out
    }

    /// Every policy, scale and factor on frames with each hostile value in each grid at the chunk
    /// edges (the first, last of a chunk and of the frame), across three chunks and a tail.
    #[test]
    fn the_fused_pass_is_the_separate_passes_bit_for_bit() {
        // 2 chunks and a tail of 37 values; a remainder of the 8-lane loops in the last chunk
        let dims = [7, 13, (2 * CHUNK + 37).div_ceil(7 * 13)];
        let n = dims[0] * dims[1] * dims[2];
        let edges = [
            0,
            1,
            CHUNK - 1,
            CHUNK,
            CHUNK + 1,
            2 * CHUNK - 1,
            2 * CHUNK,
            n - 2,
            n - 1,
        ];
        // ordinary frames (no hostile value), with and without flame and fuel
        for ff in [false, true] {
            let f = frame(dims, 1, ff, &|_, _| None);
            for (pol, factor) in policies() {
                assert_same(&f, &pol, factor, "ordinary");
            }
        }
        // each hostile value in each grid at every third edge from edge e (the count and the
        // first voxel across chunks); a rotating third of the policies per frame (all of them
        // over the frames of one value)
        let all = policies();
        for (h, &v) in HOSTILE.iter().enumerate() {
            for g in 0..7 {
                for e in 0..3 {
                    let at: Vec<usize> = edges[e..].iter().copied().step_by(3).collect();
                    let f = frame(dims, h as u64 * 131 + g as u64, g >= 5, &|gg, i| {
                        (gg == g && at.contains(&i)).then_some(v)
                    });
                    for (k, (pol, factor)) in all.iter().enumerate() {
                        if (k + g + e) % 3 == 0 {
                            assert_same(&f, pol, *factor, &format!("{v} in grid {g} at {at:?}"));
                        }
                    }
                }
            }
        }
    }

    /// Frames made of one hostile value (all −0, all NaN, ...) or of hostile values everywhere,
    /// NaN in one velocity component only, every grid's first non-finite voxel in a later chunk
    /// than the one before it; one voxel; no voxel.
    #[test]
    fn the_fused_pass_matches_on_degenerate_frames() {
        let dims = [5, 11, (CHUNK + 9).div_ceil(55)];
        for &v in &HOSTILE {
            let f = frame(dims, 3, true, &|_, _| Some(v));
            for (pol, factor) in policies() {
                assert_same(&f, &pol, factor, &format!("all {v}"));
            }
        }
        let f = frame(dims, 4, false, &|_, i| Some(HOSTILE[i % HOSTILE.len()]));
        for (pol, factor) in policies() {
            assert_same(&f, &pol, factor, "mixed");
        }
        // all ≤ 0 (the maxima +0 whatever the sign of the zeros)
        let f = frame(dims, 5, false, &|_, i| {
            Some([-0.0, 0.0, -1.0, -1e-40][i % 4])
        });
        for (pol, factor) in policies() {
            assert_same(&f, &pol, factor, "non-positive");
        }
        for c in 2..5 {
            let f = frame(dims, 6, false, &|g, i| {
                (g == c && i % 1000 == 7).then_some(f32::NAN)
            });
            for (pol, factor) in policies() {
                assert_same(&f, &pol, factor, &format!("NaN in component {c}"));
            }
        }
        let f = frame(dims, 7, true, &|g, i| {
            (i == 3 + g * (CHUNK / 3)).then_some(f32::INFINITY)
        });
        for (pol, factor) in policies() {
            assert_same(&f, &pol, factor, "staggered firsts");
        }
        for d in [[1, 1, 1], [1, 1, 9], [0, 0, 0]] {
            for &v in &HOSTILE {
                let f = frame(d, 8, true, &|g, _| (g == 1).then_some(v));
                for (pol, factor) in policies() {
                    assert_same(&f, &pol, factor, &format!("{d:?} with {v}"));
                }
            }
        }
    }

    /// The read-only maxima are the separate folds' (no policy, no scale), NaN and ±inf included.
    #[test]
    fn the_maxima_of_a_frame_are_the_folds() {
        let dims = [9, 9, (2 * CHUNK + 5).div_ceil(81)];
        let pol = InputPolicy {
            nan: NanPolicy::Zero,
            ..InputPolicy::default()
        };
        for (k, &v) in HOSTILE.iter().enumerate() {
            let f = frame(dims, k as u64, false, &|_, i| (i % 97 == k).then_some(v));
            // the separate passes' folds see the frame as it is only when the policy leaves it
            let mut g = f.clone();
            let want = match v.is_finite() {
                true => separate_passes(&mut g, "x".as_ref(), &pol, 1.0).unwrap(),
                false => {
                    // the folds of the session's InputStats::of, read-only
                    let mx = |g: &[f32]| g.iter().fold(0f32, |a, &b| a.max(b));
                    let sp = (0..f.len())
                        .map(|i| f.vel[0][i].powi(2) + f.vel[1][i].powi(2) + f.vel[2][i].powi(2))
                        .fold(0f32, f32::max);
                    InputMaxima {
                        temperature: mx(&f.temperature),
                        density: mx(&f.density),
                        speed_squared: sp,
                    }
                }
            };
            for threads in [1, 2] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| InputMaxima::of(&f));
                assert_eq!(max_bits(&got), max_bits(&want), "{v}: {got:?} vs {want:?}");
            }
        }
    }

    /// The AVX2 kernels give the scalar loops' counts, maxima and values bit for bit: every
    /// length 0..=70 (the 16- and 8-lane bodies and each tail), hostile values in every lane,
    /// every zero/scale combination. (On a CPU without AVX2 the dispatch takes the scalar loops;
    /// this test then checks nothing and says so.)
    #[test]
    fn the_avx2_kernels_are_the_scalar_loops() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            let mut r = Rng(17);
            for len in 0..=70usize {
                for round in 0..40 {
                    let mut g = || -> Vec<f32> {
                        (0..len)
                            .map(|_| {
                                let u = r.next();
                                if u.is_multiple_of(3) || round == 0 {
                                    HOSTILE[(u >> 8) as usize % HOSTILE.len()]
                                } else {
                                    (u % 2001) as f32 / 100.0 - 10.0
                                }
                            })
                            .collect()
                    };
                    let (x, y, z) = (g(), g(), g());
                    let b = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
                    let (a, s) = (super::scan_scalar(&x), unsafe { avx2::scan(&x) });
                    assert_eq!(
                        (a.0, a.1.to_bits()),
                        (s.0, s.1.to_bits()),
                        "scan {len} {x:?}"
                    );
                    let a = super::scan_vel_scalar([&x, &y, &z]);
                    let s = unsafe { avx2::scan_vel([&x, &y, &z]) };
                    assert_eq!((a.0, a.1.to_bits()), (s.0, s.1.to_bits()), "scan_vel {len}");
                    for zero in [false, true] {
                        for sc in [1.0, 2.5, -0.5, 0.0, f32::INFINITY] {
                            let (mut a, mut v) = (x.clone(), x.clone());
                            let ma = super::fix_scalar(&mut a, zero, sc);
                            let mv = unsafe { avx2::fix(&mut v, zero, sc) };
                            assert_eq!(ma.to_bits(), mv.to_bits(), "fix {len} {zero} {sc}");
                            assert_eq!(b(&a), b(&v), "fix {len} {zero} {sc}");
                        }
                    }
                }
            }
            return;
        }
        fireflakes_base::skipped(
            "the_avx2_kernels_are_the_scalar_loops",
            "no AVX2 on this CPU, the scalar loops are the only path",
        );
    }

    /// A mutation of the fused pass fails the comparison: the check itself can fail (a factor
    /// applied before the zeroing, a scale applied to a zeroed velocity twice).
    #[test]
    fn the_comparison_sees_a_wrong_order() {
        let dims = [4, 4, 4];
        let f = frame(dims, 9, false, &|g, i| {
            (g == 2 && i == 5).then_some(f32::NAN)
        });
        let pol = InputPolicy {
            nan: NanPolicy::Zero,
            ..InputPolicy::default()
        };
        let mut a = f.clone();
        let mut b = f.clone();
        prepare_input(&mut a, "x".as_ref(), &pol, f32::INFINITY).unwrap();
        separate_passes(&mut b, "x".as_ref(), &pol, f32::INFINITY).unwrap();
        assert!(bits(&a) == bits(&b));
        // zeroing after the factor would leave 0 where 0 · inf is NaN
        assert!(b.vel[0][5].is_nan());
        let mut c = f.clone();
        c.vel[0][5] = 0.0;
        assert!(bits(&c) != bits(&b));
    }
}
