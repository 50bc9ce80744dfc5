//! The neural advector's per-frame velocity field and its vector loops.
//!
//! [`VelField`] holds the fire velocity of one frame in voxels/frame (`world velocity · k`, the
//! modifier's units), interleaved per voxel and padded with a one-voxel halo that repeats the
//! faces — so the 7-point stencil of any voxel is seven reads at fixed offsets, with no clamping
//! branch, and the halo values are exactly the clamped neighbours of the unpadded gather. Two
//! forms, built once per frame and shared by every substep and thread: `f32` (x, y, z, 0) for the
//! f32 and scalar kernels, and bf16 (x, y, z, 0) as one `u64` for the AMX kernel (8 bytes a voxel).
//!
//! [`VelField::voxels`] is the voxel index of a flake (`floor(p/h − origin + ½)` clamped into the
//! box, NaN → 0), [`integrate`] the closed-form move of a frame without per-move terms; both have an
//! AVX-512 form and an AVX2 one (run-time detected; AVX2 where AVX-512F is missing) that give the
//! same bits as the scalar one for every input.

use fireflakes_base::field::FireFrame;
use rayon::prelude::*;

/// The frame's velocity in voxels/frame with a one-voxel halo (see the module docs).
#[derive(Default, Debug)]
pub(crate) struct VelField {
    /// The frame's dims.
    pub d: [usize; 3],
    /// Padded dims (`d + 2`).
    pub pd: [usize; 3],
    /// World → voxel: `q = p · inv_h − off + ½`.
    pub inv_h: [f32; 3],
    pub off: [f32; 3],
    /// (vx·k, vy·k, vz·k, 0) per padded voxel (empty unless built).
    pub f4: Vec<[f32; 4]>,
    /// bf16 (vx·k, vy·k, vz·k, w) per padded voxel, x in the low 16 bits (empty unless built);
    /// w = 0, or the normalised scalar of [`VelField::rebuild_box`]'s `w` (the extended modifier's
    /// fire temperature).
    pub bf: Vec<u64>,
}

impl VelField {
    /// Takes `fire`'s geometry (dims, world → voxel) without building either form.
    pub fn geometry(&mut self, fire: &FireFrame) {
        let d = fire.dims.as_array();
        self.d = d;
        self.pd = d.map(|x| x + 2);
        let t = &fire.transform;
        for a in 0..3 {
            self.inv_h[a] = (1.0 / t.voxel_size[a]) as f32;
            self.off[a] = (t.origin[a] / t.voxel_size[a] + fire.bbox.min[a] as f64) as f32;
        }
    }

    /// Padded voxels of a frame of `fire`'s size.
    pub fn padded_len(fire: &FireFrame) -> usize {
        fire.dims.as_array().iter().map(|x| x + 2).product()
    }

    /// [`VelField::rebuild_box`] of the whole field (the advector's per-substep models; per-frame
    /// ones build only the flakes' box, [`VelField::flake_box`]).
    pub fn rebuild(
        &mut self,
        fire: &FireFrame,
        vel: [&[f32]; 3],
        k: [f32; 3],
        bf16: bool,
        w: Option<(&[f32], f32, f32)>,
    ) {
        let pd = fire.dims.as_array().map(|x| x + 2);
        self.rebuild_box(fire, vel, k, bf16, w, [0, pd[1]], [0, pd[2]]);
    }

    /// Builds the field for `fire` from the velocity components `vel` (the frame's, or a
    /// permutation of them: the network's axes) with `k` = world/s → voxels/frame per component,
    /// in the padded rows `rows[0]..rows[1]` of the padded z-planes `planes[0]..planes[1]` only
    /// (whole rows along x); the rest of the field keeps whatever it held (a caller reads only
    /// inside the box: see [`VelField::flake_box`]). `bf16` chooses the form;
    /// `w = Some((s, m, r))` puts bf16((s − m)·r) of the per-voxel scalar `s` (the frame's
    /// layout) in the bf16 form's fourth lane (else 0; the f32 form's is 0).
    #[allow(clippy::too_many_arguments)]
    pub fn rebuild_box(
        &mut self,
        fire: &FireFrame,
        vel: [&[f32]; 3],
        k: [f32; 3],
        bf16: bool,
        w: Option<(&[f32], f32, f32)>,
        rows: [usize; 2],
        planes: [usize; 2],
    ) {
        self.geometry(fire);
        let d = self.d;
        let pd = self.pd;
        let n = pd[0] * pd[1] * pd[2];
        let plane = pd[0] * pd[1];
        // the unpadded row of padded row (j, k): the halo repeats the faces
        let cl = |x: usize, n: usize| x.saturating_sub(1).min(n - 1);
        let srow = move |j: usize, kk: usize| d[0] * (cl(j, d[1]) + d[1] * cl(kk, d[2]));
        let planes = planes[0].min(pd[2])..planes[1].min(pd[2]);
        let rows = rows[0].min(pd[1])..rows[1].min(pd[1]);
        if bf16 {
            self.f4 = Vec::new();
            self.bf.resize(n, 0);
            let vector = avx512bf16();
            self.bf[plane * planes.start..plane * planes.end]
                .par_chunks_mut(plane)
                .zip(planes)
                .for_each(|(slab, kk)| {
                    for j in rows.clone() {
                        let sr = srow(j, kk);
                        let out = &mut slab[pd[0] * j..pd[0] * (j + 1)];
                        let src = [0, 1, 2].map(|a| &vel[a][sr..sr + d[0]]);
                        let w = w.map(|(s, m, r)| (&s[sr..sr + d[0]], m, r));
                        pack_bf16_row(src, k, w, &mut out[1..d[0] + 1], vector);
                        out[0] = out[1];
                        out[d[0] + 1] = out[d[0]];
                    }
                });
        } else {
            self.bf = Vec::new();
            self.f4.resize(n, [0.0; 4]);
            self.f4[plane * planes.start..plane * planes.end]
                .par_chunks_mut(plane)
                .zip(planes)
                .for_each(|(slab, kk)| {
                    for j in rows.clone() {
                        let sr = srow(j, kk);
                        let out = &mut slab[pd[0] * j..pd[0] * (j + 1)];
                        let (x, y, z) = (
                            &vel[0][sr..sr + d[0]],
                            &vel[1][sr..sr + d[0]],
                            &vel[2][sr..sr + d[0]],
                        );
                        for (i, o) in out[1..d[0] + 1].iter_mut().enumerate() {
                            *o = [x[i] * k[0], y[i] * k[1], z[i] * k[2], 0.0];
                        }
                        out[0] = out[1];
                        out[d[0] + 1] = out[d[0]];
                    }
                });
        }
    }

    /// The padded rows and z-planes (half-open, `[rows, planes]`) the 7-point stencils of flakes
    /// at `y`, `z` read: the voxel index per axis is monotone in the position (NaN → 0), so the
    /// flakes' voxels lie between those of the smallest and the largest coordinate, and the
    /// stencil adds one voxel each side (padded index = voxel + 1 ± 1). Needs
    /// [`VelField::geometry`]. One pass over two columns (a parallel min/max).
    pub fn flake_box(&self, y: &[f32], z: &[f32]) -> [[usize; 2]; 2] {
        let range = |a: usize, c: &[f32]| -> [usize; 2] {
            let (lo, hi, nan) = c.par_chunks(1 << 14).map(min_max_nan).reduce(
                || (f32::INFINITY, f32::NEG_INFINITY, false),
                |a, b| (a.0.min(b.0), a.1.max(b.1), a.2 | b.2),
            );
            if lo > hi {
                // no finite coordinate: NaN flakes read voxel 0, none reads nothing
                return if nan { [0, 3] } else { [0, 0] };
            }
            let v = |x: f32| self.axis_voxel(a, x) as usize;
            let first = if nan { 0 } else { v(lo) };
            [first, v(hi) + 3]
        };
        [range(1, y), range(2, z)]
    }

    /// The voxel index of coordinate `x` on axis `a`: [`VelField::ijk`]'s arithmetic.
    #[inline]
    pub fn axis_voxel(&self, a: usize, x: f32) -> u32 {
        let q = x * self.inv_h[a] - self.off[a] + 0.5;
        (q.max(0.0) as u32).min((self.d[a] - 1) as u32)
    }

    /// Offsets of the stencil points centre, −x, +x, −y, +y, −z, +z in the padded field.
    pub fn stencil(&self) -> [isize; 7] {
        let (sy, sz) = (self.pd[0] as isize, (self.pd[0] * self.pd[1]) as isize);
        [0, -1, 1, -sy, sy, -sz, sz]
    }

    /// The voxel of one position: `floor(q)` clamped to `0..=d−1` per axis (NaN → 0, ±inf → the
    /// ends), without the libm `floor` call of baseline x86-64.
    #[inline]
    pub fn ijk(&self, p: [f32; 3]) -> [u32; 3] {
        [0, 1, 2].map(|a| self.axis_voxel(a, p[a]))
    }

    /// For every flake: `pad[n]` = the padded index of its voxel, `lin[n]` = the frame's (unpadded)
    /// index. `vector` allows the AVX-512 loop (the same results; used when the CPU has it).
    pub fn voxels(&self, p: [&[f32]; 3], pad: &mut [u32], lin: &mut [u32], vector: bool) {
        let m = p[0].len();
        assert!(p[1].len() == m && p[2].len() == m && pad.len() >= m && lin.len() >= m);
        #[cfg(target_arch = "x86_64")]
        if vector && avx512f() {
            // SAFETY: AVX-512F checked; the slices hold m values (asserted).
            unsafe { voxels_avx512(self, p, pad, lin) };
            return;
        }
        let mut n0 = 0;
        #[cfg(target_arch = "x86_64")]
        if vector && avx2() && self.d.iter().all(|&x| x <= 1 << 24) {
            // SAFETY: AVX2 checked; the slices hold m values (asserted); every axis's last
            // voxel exact in f32 (checked).
            n0 = unsafe { voxels_avx2(self, p, pad, lin) };
        }
        let _ = vector;
        let [d0, d1, _] = self.d;
        let [p0, p1, _] = self.pd;
        for n in n0..m {
            let [i, j, k] = self.ijk([p[0][n], p[1][n], p[2][n]]).map(|x| x as usize);
            lin[n] = (i + d0 * (j + d1 * k)) as u32;
            pad[n] = (i + 1 + p0 * (j + 1 + p1 * (k + 1))) as u32;
        }
    }
}

/// The smallest and the largest non-NaN value of `c` (±inf when there is none) and whether `c`
/// holds a NaN: `f32::min`/`max` folded over the values, written as 16 independent compare-and-
/// select lanes so it vectorises (a NaN never compares, so it never replaces a bound; of the
/// zeros −0 and +0 either may be kept, which maps to the same voxel).
fn min_max_nan(c: &[f32]) -> (f32, f32, bool) {
    let mut lo = [f32::INFINITY; 16];
    let mut hi = [f32::NEG_INFINITY; 16];
    let mut nan = [false; 16];
    let mut it = c.chunks_exact(16);
    for ch in &mut it {
        for i in 0..16 {
            let x = ch[i];
            lo[i] = if x < lo[i] { x } else { lo[i] };
            hi[i] = if x > hi[i] { x } else { hi[i] };
            nan[i] |= x.is_nan();
        }
    }
    for (i, &x) in it.remainder().iter().enumerate() {
        lo[i] = if x < lo[i] { x } else { lo[i] };
        hi[i] = if x > hi[i] { x } else { hi[i] };
        nan[i] |= x.is_nan();
    }
    let lo = lo.iter().fold(f32::INFINITY, |a, &b| a.min(b));
    let hi = hi.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    (lo, hi, nan.iter().any(|&b| b))
}

/// Whether the AVX-512F loops may run.
#[inline]
pub(crate) fn avx512f() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether the AVX2 loops may run (where AVX-512F is missing: the AVX-512 loops are preferred).
#[inline]
pub(crate) fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[inline]
fn avx512bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// bf16 bits of `x` as `vcvtneps2bf16` gives them: round to nearest even, subnormals flushed to
/// ±0 (so the vector and the scalar conversions agree on every input).
#[inline]
pub(crate) fn bf16(x: f32) -> u16 {
    let u = x.to_bits();
    if x != 0.0 && x.abs() < f32::MIN_POSITIVE {
        return ((u >> 16) & 0x8000) as u16;
    }
    if x.is_nan() {
        return ((u >> 16) | 0x40) as u16;
    }
    (u.wrapping_add(0x7fff + ((u >> 16) & 1)) >> 16) as u16
}

/// One row of bf16 (x·k0, y·k1, z·k2, w) voxels, w = bf16((s − m)·r) of the optional scalar
/// row or 0 (the vector and the scalar loop give the same bits).
fn pack_bf16_row(
    src: [&[f32]; 3],
    k: [f32; 3],
    w: Option<(&[f32], f32, f32)>,
    out: &mut [u64],
    vector: bool,
) {
    let n = out.len();
    let mut i = 0;
    #[cfg(target_arch = "x86_64")]
    if vector {
        // SAFETY: AVX-512F/BF16 checked by the caller; reads/writes below n.
        i = unsafe { pack_bf16_avx512(src, k, w, out) };
    }
    let _ = vector;
    while i < n {
        let lane = w.map_or(0, |(s, m, r)| (bf16((s[i] - m) * r) as u64) << 48);
        out[i] = bf16(src[0][i] * k[0]) as u64
            | (bf16(src[1][i] * k[1]) as u64) << 16
            | (bf16(src[2][i] * k[2]) as u64) << 32
            | lane;
        i += 1;
    }
}

/// The 16-voxel blocks of [`pack_bf16_row`]; returns how many voxels it did.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_bf16_avx512(
    src: [&[f32]; 3],
    k: [f32; 3],
    w: Option<(&[f32], f32, f32)>,
    out: &mut [u64],
) -> usize {
    use std::arch::x86_64::*;
    let n = out
        .len()
        .min(src[0].len())
        .min(src[1].len())
        .min(src[2].len())
        .min(w.map_or(usize::MAX, |w| w.0.len()));
    let kv = k.map(|x| _mm512_set1_ps(x));
    let (wm, wr) = w.map_or((0.0, 0.0), |w| (w.1, w.2));
    let (wm, wr) = (_mm512_set1_ps(wm), _mm512_set1_ps(wr));
    let mut i = 0;
    while i + 16 <= n {
        // SAFETY: i + 16 ≤ n for every load and store.
        unsafe {
            let cv = |a: usize| -> __m256i {
                let x = _mm512_mul_ps(_mm512_loadu_ps(src[a].as_ptr().add(i)), kv[a]);
                std::mem::transmute(_mm512_cvtneps_pbh(x))
            };
            let (bx, by, bz) = (cv(0), cv(1), cv(2));
            // (s − m)·r: sub then mul, the scalar loop's bits
            let bw: Option<__m256i> = w.map(|(s, _, _)| {
                let x = _mm512_sub_ps(_mm512_loadu_ps(s.as_ptr().add(i)), wm);
                std::mem::transmute(_mm512_cvtneps_pbh(_mm512_mul_ps(x, wr)))
            });
            for half in 0..2 {
                let e = |b: __m256i| {
                    if half == 0 {
                        _mm512_cvtepu16_epi64(_mm256_castsi256_si128(b))
                    } else {
                        _mm512_cvtepu16_epi64(_mm256_extracti128_si256::<1>(b))
                    }
                };
                let mut v = _mm512_or_si512(
                    e(bx),
                    _mm512_or_si512(
                        _mm512_slli_epi64::<16>(e(by)),
                        _mm512_slli_epi64::<32>(e(bz)),
                    ),
                );
                if let Some(bw) = bw {
                    v = _mm512_or_si512(v, _mm512_slli_epi64::<48>(e(bw)));
                }
                _mm512_storeu_si512(out.as_mut_ptr().add(i + 8 * half) as *mut _, v);
            }
        }
        i += 16;
    }
    i
}

/// AVX-512 [`VelField::voxels`]: the same result for every input (`max(q, 0)` maps NaN to 0, the
/// unsigned truncation saturates large q and +inf to 2³²−1, then `min(d − 1)`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn voxels_avx512(f: &VelField, p: [&[f32]; 3], pad: &mut [u32], lin: &mut [u32]) {
    use std::arch::x86_64::*;
    let m = p[0].len();
    let inv = f.inv_h.map(|x| _mm512_set1_ps(x));
    let off = f.off.map(|x| _mm512_set1_ps(x));
    let half = _mm512_set1_ps(0.5);
    let dmax = f.d.map(|x| _mm512_set1_epi32(x as i32 - 1));
    let one = _mm512_set1_epi32(1);
    let (p0, p1) = (
        _mm512_set1_epi32(f.pd[0] as i32),
        _mm512_set1_epi32(f.pd[1] as i32),
    );
    let (d0, d1) = (
        _mm512_set1_epi32(f.d[0] as i32),
        _mm512_set1_epi32(f.d[1] as i32),
    );
    let z = _mm512_setzero_ps();
    let mut s = 0;
    while s < m {
        let r = (m - s).min(16);
        let k: __mmask16 = if r == 16 {
            !0
        } else {
            ((1u32 << r) - 1) as u16
        };
        let mut ijk = [_mm512_setzero_si512(); 3];
        for a in 0..3 {
            // SAFETY: masked load of the r ≤ m − s values left.
            let x = unsafe { _mm512_maskz_loadu_ps(k, p[a].as_ptr().add(s)) };
            // ((p·inv − off) + ½), the scalar order
            let q = _mm512_add_ps(_mm512_sub_ps(_mm512_mul_ps(x, inv[a]), off[a]), half);
            // max(q, 0) returns the second operand (0) when q is NaN, like f32::max
            let q = _mm512_max_ps(q, z);
            ijk[a] = _mm512_min_epu32(_mm512_cvttps_epu32(q), dmax[a]);
        }
        let t = _mm512_add_epi32(
            ijk[0],
            _mm512_mullo_epi32(d0, _mm512_add_epi32(ijk[1], _mm512_mullo_epi32(d1, ijk[2]))),
        );
        let q = ijk.map(|v| _mm512_add_epi32(v, one));
        let padded = _mm512_add_epi32(
            q[0],
            _mm512_mullo_epi32(p0, _mm512_add_epi32(q[1], _mm512_mullo_epi32(p1, q[2]))),
        );
        // SAFETY: masked stores of r values (pad and lin hold ≥ m).
        unsafe {
            _mm512_mask_storeu_epi32(lin.as_mut_ptr().add(s) as *mut i32, k, t);
            _mm512_mask_storeu_epi32(pad.as_mut_ptr().add(s) as *mut i32, k, padded);
        }
        s += 16;
    }
}

/// AVX2 [`VelField::voxels`] of the full groups of 8 (returns how many flakes it did; the scalar
/// loop does the rest): the AVX-512 loop's arithmetic, with the unsigned truncation and its
/// `min(d − 1)` as a float clamp to `d − 1` (exact: d ≤ 2²⁴) before a signed truncation — the
/// same integer for every input (NaN → 0 by `max(q, 0)`, +inf and large q → d − 1).
///
/// # Safety
/// AVX2; the slices hold `p[0].len()` values; every `d[a] ≤ 2²⁴`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn voxels_avx2(f: &VelField, p: [&[f32]; 3], pad: &mut [u32], lin: &mut [u32]) -> usize {
    use std::arch::x86_64::*;
    let m = p[0].len();
    let inv = f.inv_h.map(|x| _mm256_set1_ps(x));
    let off = f.off.map(|x| _mm256_set1_ps(x));
    let half = _mm256_set1_ps(0.5);
    let hi = f.d.map(|x| _mm256_set1_ps((x - 1) as f32));
    let one = _mm256_set1_epi32(1);
    let (p0, p1) = (
        _mm256_set1_epi32(f.pd[0] as i32),
        _mm256_set1_epi32(f.pd[1] as i32),
    );
    let (d0, d1) = (
        _mm256_set1_epi32(f.d[0] as i32),
        _mm256_set1_epi32(f.d[1] as i32),
    );
    let z = _mm256_setzero_ps();
    let mut s = 0;
    while s + 8 <= m {
        let mut ijk = [_mm256_setzero_si256(); 3];
        for (a, v) in ijk.iter_mut().enumerate() {
            // SAFETY: s + 8 ≤ m values in every row.
            let x = unsafe { _mm256_loadu_ps(p[a].as_ptr().add(s)) };
            // ((p·inv − off) + ½), the scalar order; max(q, 0) gives 0 for NaN like f32::max
            let q = _mm256_add_ps(_mm256_sub_ps(_mm256_mul_ps(x, inv[a]), off[a]), half);
            *v = _mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(q, z), hi[a]));
        }
        let t = _mm256_add_epi32(
            ijk[0],
            _mm256_mullo_epi32(d0, _mm256_add_epi32(ijk[1], _mm256_mullo_epi32(d1, ijk[2]))),
        );
        let q = ijk.map(|v| _mm256_add_epi32(v, one));
        let padded = _mm256_add_epi32(
            q[0],
            _mm256_mullo_epi32(p0, _mm256_add_epi32(q[1], _mm256_mullo_epi32(p1, q[2]))),
        );
        // SAFETY: s + 8 ≤ m ≤ their lengths.
        unsafe {
            _mm256_storeu_si256(lin.as_mut_ptr().add(s) as *mut _, t);
            _mm256_storeu_si256(pad.as_mut_ptr().add(s) as *mut _, padded);
        }
        s += 8;
    }
    s
}

/// The constants of a closed-form move ([`integrate`]).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Move {
    /// world/s → voxels/frame, and back.
    pub k: [f32; 3],
    pub kinv: [f32; 3],
    /// Substep length (s) and moves per evaluation.
    pub h: f32,
    pub moves: u32,
    /// Σ over the moves of the Δv ramp: `(m + 1)/2 · h` (m > 1).
    pub ramp: f32,
    /// Temperature decay over the moves, and the heat/cool rates.
    pub decay_m: f32,
    pub heat: f32,
    pub rate: f32,
}

/// `m` flakes' closed-form moves: one move: v ← (v·k + Δv)·k⁻¹, p ← p + v·h; m moves of a per-frame
/// Δv ramped in evenly: p ← p + (m·h·v + ramp·Δv·k⁻¹), v ← v + Δv·k⁻¹; temperature relaxed towards
/// `heat·T/rate` at the flake's voxel (`lin`). Δv row `a` at `dv[a * ds ..]` (voxels/frame).
/// `vector` allows the AVX-512 loop (mul then add, no FMA: the same bits as the scalar loop).
#[allow(clippy::too_many_arguments)]
pub(crate) fn integrate(
    mv: &Move,
    temp: &[f32],
    lin: &[u32],
    dv: &[f32],
    ds: usize,
    p: [&mut [f32]; 3],
    v: [&mut [f32]; 3],
    tt: &mut [f32],
    vector: bool,
) {
    let m = tt.len();
    assert!(lin.len() >= m && dv.len() >= 2 * ds + m && ds >= m);
    assert!(p.iter().all(|x| x.len() == m) && v.iter().all(|x| x.len() == m));
    assert!(lin[..m].iter().all(|&l| (l as usize) < temp.len()));
    #[cfg(target_arch = "x86_64")]
    if vector && avx512f() {
        // SAFETY: AVX-512F checked; lengths and the temperature indices asserted above.
        unsafe { integrate_avx512(mv, temp, lin, dv, ds, p, v, tt) };
        return;
    }
    let _ = vector;
    let [px, py, pz] = p;
    let [vx, vy, vz] = v;
    let mut n0 = 0;
    #[cfg(target_arch = "x86_64")]
    if vector && avx2() && temp.len() <= i32::MAX as usize {
        // SAFETY: AVX2 checked; lengths and the temperature indices asserted above.
        n0 = unsafe {
            integrate_avx2(
                mv,
                temp,
                lin,
                dv,
                ds,
                [&mut *px, &mut *py, &mut *pz],
                [&mut *vx, &mut *vy, &mut *vz],
                tt,
            )
        };
    }
    let (k, kinv, h) = (mv.k, mv.kinv, mv.h);
    let mf = mv.moves as f32;
    for n in n0..m {
        let t_fire = temp[lin[n] as usize];
        let eq = if mv.rate > 0.0 {
            mv.heat * t_fire / mv.rate
        } else {
            0.0
        };
        let d = [dv[n], dv[ds + n], dv[2 * ds + n]];
        if mv.moves == 1 {
            vx[n] = (vx[n] * k[0] + d[0]) * kinv[0];
            vy[n] = (vy[n] * k[1] + d[1]) * kinv[1];
            vz[n] = (vz[n] * k[2] + d[2]) * kinv[2];
            px[n] += vx[n] * h;
            py[n] += vy[n] * h;
            pz[n] += vz[n] * h;
        } else {
            let d = [0, 1, 2].map(|a| d[a] * kinv[a]);
            px[n] += mf * h * vx[n] + mv.ramp * d[0];
            py[n] += mf * h * vy[n] + mv.ramp * d[1];
            pz[n] += mf * h * vz[n] + mv.ramp * d[2];
            vx[n] += d[0];
            vy[n] += d[1];
            vz[n] += d[2];
        }
        tt[n] = eq + (tt[n] - eq) * mv.decay_m;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn integrate_avx512(
    mv: &Move,
    temp: &[f32],
    lin: &[u32],
    dv: &[f32],
    ds: usize,
    p: [&mut [f32]; 3],
    v: [&mut [f32]; 3],
    tt: &mut [f32],
) {
    use std::arch::x86_64::*;
    let m = tt.len();
    let hv = _mm512_set1_ps(mv.h);
    let mh = _mm512_set1_ps(mv.moves as f32 * mv.h);
    let ramp = _mm512_set1_ps(mv.ramp);
    let kv = mv.k.map(|x| _mm512_set1_ps(x));
    let ki = mv.kinv.map(|x| _mm512_set1_ps(x));
    let (heat, rate, dc) = (
        _mm512_set1_ps(mv.heat),
        _mm512_set1_ps(mv.rate),
        _mm512_set1_ps(mv.decay_m),
    );
    let hot = mv.rate > 0.0;
    let [px, py, pz] = p;
    let [vx, vy, vz] = v;
    let (pp, vv) = (
        [px.as_mut_ptr(), py.as_mut_ptr(), pz.as_mut_ptr()],
        [vx.as_mut_ptr(), vy.as_mut_ptr(), vz.as_mut_ptr()],
    );
    let mut s = 0;
    while s < m {
        let r = (m - s).min(16);
        let k: __mmask16 = if r == 16 {
            !0
        } else {
            ((1u32 << r) - 1) as u16
        };
        // SAFETY: masked loads/stores of the r values left in every row (lengths asserted by
        // `integrate`); the gather indices are < temp.len() (asserted) in the active lanes.
        unsafe {
            for a in 0..3 {
                let d = _mm512_maskz_loadu_ps(k, dv.as_ptr().add(a * ds + s));
                let v0 = _mm512_maskz_loadu_ps(k, vv[a].add(s));
                let p0 = _mm512_maskz_loadu_ps(k, pp[a].add(s));
                let (pn, vn) = if mv.moves == 1 {
                    let vn = _mm512_mul_ps(_mm512_add_ps(_mm512_mul_ps(v0, kv[a]), d), ki[a]);
                    (_mm512_add_ps(p0, _mm512_mul_ps(vn, hv)), vn)
                } else {
                    let d = _mm512_mul_ps(d, ki[a]);
                    let step = _mm512_add_ps(_mm512_mul_ps(mh, v0), _mm512_mul_ps(ramp, d));
                    (_mm512_add_ps(p0, step), _mm512_add_ps(v0, d))
                };
                _mm512_mask_storeu_ps(vv[a].add(s), k, vn);
                _mm512_mask_storeu_ps(pp[a].add(s), k, pn);
            }
            let t0 = _mm512_maskz_loadu_ps(k, tt.as_ptr().add(s));
            let eq = if hot {
                let ti = _mm512_maskz_loadu_epi32(k, lin.as_ptr().add(s) as *const i32);
                let tf = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), k, ti, temp.as_ptr());
                _mm512_div_ps(_mm512_mul_ps(heat, tf), rate)
            } else {
                _mm512_setzero_ps()
            };
            let tn = _mm512_add_ps(eq, _mm512_mul_ps(_mm512_sub_ps(t0, eq), dc));
            _mm512_mask_storeu_ps(tt.as_mut_ptr().add(s), k, tn);
        }
        s += 16;
    }
}

/// AVX2 [`integrate`] of the full groups of 8 (the AVX-512 loop's arithmetic: mul then add, no
/// FMA, the same bits as the scalar loop); returns how many flakes it did.
///
/// # Safety
/// AVX2; the lengths and the temperature indices as [`integrate`] asserts them;
/// `temp.len() ≤ i32::MAX`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn integrate_avx2(
    mv: &Move,
    temp: &[f32],
    lin: &[u32],
    dv: &[f32],
    ds: usize,
    p: [&mut [f32]; 3],
    v: [&mut [f32]; 3],
    tt: &mut [f32],
) -> usize {
    use std::arch::x86_64::*;
    let m = tt.len();
    let hv = _mm256_set1_ps(mv.h);
    let mh = _mm256_set1_ps(mv.moves as f32 * mv.h);
    let ramp = _mm256_set1_ps(mv.ramp);
    let kv = mv.k.map(|x| _mm256_set1_ps(x));
    let ki = mv.kinv.map(|x| _mm256_set1_ps(x));
    let (heat, rate, dc) = (
        _mm256_set1_ps(mv.heat),
        _mm256_set1_ps(mv.rate),
        _mm256_set1_ps(mv.decay_m),
    );
    let hot = mv.rate > 0.0;
    let [px, py, pz] = p;
    let [vx, vy, vz] = v;
    let (pp, vv) = (
        [px.as_mut_ptr(), py.as_mut_ptr(), pz.as_mut_ptr()],
        [vx.as_mut_ptr(), vy.as_mut_ptr(), vz.as_mut_ptr()],
    );
    let mut s = 0;
    while s + 8 <= m {
        // SAFETY: s + 8 ≤ m values in every row (lengths asserted by `integrate`); the gather
        // indices are < temp.len() ≤ i32::MAX (asserted).
        unsafe {
            for a in 0..3 {
                let d = _mm256_loadu_ps(dv.as_ptr().add(a * ds + s));
                let v0 = _mm256_loadu_ps(vv[a].add(s));
                let p0 = _mm256_loadu_ps(pp[a].add(s));
                let (pn, vn) = if mv.moves == 1 {
                    let vn = _mm256_mul_ps(_mm256_add_ps(_mm256_mul_ps(v0, kv[a]), d), ki[a]);
                    (_mm256_add_ps(p0, _mm256_mul_ps(vn, hv)), vn)
                } else {
                    let d = _mm256_mul_ps(d, ki[a]);
                    let step = _mm256_add_ps(_mm256_mul_ps(mh, v0), _mm256_mul_ps(ramp, d));
                    (_mm256_add_ps(p0, step), _mm256_add_ps(v0, d))
                };
                _mm256_storeu_ps(vv[a].add(s), vn);
                _mm256_storeu_ps(pp[a].add(s), pn);
            }
            let t0 = _mm256_loadu_ps(tt.as_ptr().add(s));
            let eq = if hot {
                let ti = _mm256_loadu_si256(lin.as_ptr().add(s) as *const _);
                let tf = _mm256_i32gather_ps::<4>(temp.as_ptr(), ti);
                _mm256_div_ps(_mm256_mul_ps(heat, tf), rate)
            } else {
                _mm256_setzero_ps()
            };
            let tn = _mm256_add_ps(eq, _mm256_mul_ps(_mm256_sub_ps(t0, eq), dc));
            _mm256_storeu_ps(tt.as_mut_ptr().add(s), tn);
        }
        s += 8;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_firesim::plume::{plume_frame, PlumeParams};

    fn special() -> Vec<f32> {
        vec![
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            -0.0,
            0.0,
            1e-45,
            4.294_967e9,
            4.294_968e9,
            -1e30,
            1e30,
        ]
    }

    /// Every voxel's stencil from the padded field equals the clamped neighbours of the frame's
    /// own arrays (× k, the same f32 product), in both forms; and the vector and scalar voxel
    /// index agree bit for bit on positions inside, on the faces, outside the box, ±inf and NaN.
    #[test]
    fn the_padded_field_is_the_clamped_stencil_and_the_voxel_index_is_nan_safe() {
        let fire = plume_frame(&PlumeParams::small(), 3);
        let d = fire.dims.as_array();
        let k = [0.37f32, 0.41, 0.29];
        let mut f = VelField::default();
        let vel = [&fire.vel[0][..], &fire.vel[1][..], &fire.vel[2][..]];
        f.rebuild(&fire, vel, k, false, None);
        let mut b = VelField::default();
        b.rebuild(&fire, vel, k, true, None);
        let st = f.stencil();
        for kk in 0..d[2] {
            for j in 0..d[1] {
                for i in 0..d[0] {
                    let c = [i, j, kk];
                    let pad = (i + 1) + f.pd[0] * ((j + 1) + f.pd[1] * (kk + 1));
                    for (p, &o) in st.iter().enumerate() {
                        let mut q = c;
                        if p > 0 {
                            let a = (p - 1) / 2;
                            q[a] = if p % 2 == 1 {
                                q[a].saturating_sub(1)
                            } else {
                                (q[a] + 1).min(d[a] - 1)
                            };
                        }
                        let src = fire.dims.idx(q[0], q[1], q[2]);
                        let want = [0, 1, 2].map(|a| fire.vel[a][src] * k[a]);
                        let at = (pad as isize + o) as usize;
                        let got = f.f4[at];
                        for a in 0..3 {
                            assert_eq!(got[a].to_bits(), want[a].to_bits(), "{c:?} point {p}");
                            let h = ((b.bf[at] >> (16 * a)) & 0xffff) as u16;
                            assert_eq!(h, bf16(want[a]), "{c:?} point {p}");
                        }
                        assert_eq!(got[3], 0.0);
                        assert_eq!(b.bf[at] >> 48, 0);
                    }
                }
            }
        }
        // positions: a grid across and beyond the box (faces and halo included) and specials
        let (lo, hi) = fire.world_bounds();
        let mut ps: Vec<[f32; 3]> = Vec::new();
        for t in -8..=24 {
            let u = t as f32 / 16.0;
            ps.push([0, 1, 2].map(|a| lo[a] + u * (hi[a] - lo[a])));
        }
        let h = fire.voxel_size() as f32;
        for a in 0..3 {
            // exactly on voxel faces, and a hair either side
            for e in [-1e-4f32, 0.0, 1e-4] {
                let mut p = [0, 1, 2].map(|b| 0.5 * (lo[b] + hi[b]));
                p[a] = lo[a] + e;
                ps.push(p);
                p[a] = hi[a] + e;
                ps.push(p);
                p[a] = lo[a] + 3.0 * h + e;
                ps.push(p);
            }
        }
        for (n, &s) in special().iter().enumerate() {
            let c = [0, 1, 2].map(|b| 0.5 * (lo[b] + hi[b]));
            for a in 0..3 {
                let mut p = c;
                p[a] = s;
                ps.push(p);
            }
            ps.push([s, special()[(n + 3) % 13], special()[(n + 7) % 13]]);
        }
        let cols: [Vec<f32>; 3] = [0, 1, 2].map(|a| ps.iter().map(|p| p[a]).collect());
        let m = ps.len();
        let (mut pa, mut la, mut pb, mut lb) = (vec![0; m], vec![0; m], vec![0; m], vec![0; m]);
        let c = [&cols[0][..], &cols[1][..], &cols[2][..]];
        f.voxels(c, &mut pa, &mut la, false);
        f.voxels(c, &mut pb, &mut lb, true);
        assert_eq!((&pa, &la), (&pb, &lb));
        for (n, p) in ps.iter().enumerate() {
            // the unpadded voxel of the pipeline's rule (FireFrame::voxel_of clamps the same way
            // for finite positions); NaN → voxel 0 on that axis
            let ijk = f.ijk(*p);
            for a in 0..3 {
                assert!((ijk[a] as usize) < d[a]);
                if p[a].is_nan() || p[a] == f32::NEG_INFINITY {
                    assert_eq!(ijk[a], 0, "{p:?}");
                }
                if p[a] == f32::INFINITY {
                    assert_eq!(ijk[a] as usize, d[a] - 1, "{p:?}");
                }
            }
            // against the f64 rule of FireFrame::voxel_of, away from voxel faces (where the f32
            // and f64 roundings may pick either side)
            let ql = fire.world_to_local(*p);
            let off_face = ql.iter().all(|&x| {
                let y = x + 0.5;
                (y - y.round()).abs() > 1e-3
            });
            if p.iter().all(|x| x.is_finite() && x.abs() < 1e6) && off_face {
                let v = fire.voxel_of(ql);
                assert_eq!(ijk.map(|x| x as usize), v, "{p:?}");
            }
            let [i, j, kk] = ijk.map(|x| x as usize);
            assert_eq!(la[n] as usize, fire.dims.idx(i, j, kk));
            assert_eq!(
                pa[n] as usize,
                (i + 1) + f.pd[0] * ((j + 1) + f.pd[1] * (kk + 1))
            );
        }
    }

    /// The 16-lane min/max gives the bounds of the `f32::min`/`max` fold, NaN skipped, for
    /// lengths around the lane width and ±inf, ±0 and MAX at the start, middle and end.
    #[test]
    fn the_lane_min_max_is_the_folded_min_max() {
        let fold = |c: &[f32]| {
            c.iter().fold(
                (f32::INFINITY, f32::NEG_INFINITY, false),
                |(l, h, n), &x| (l.min(x), h.max(x), n | x.is_nan()),
            )
        };
        let sp = special();
        for len in [0usize, 1, 5, 16, 17, 40, 100] {
            for at in [None, Some(0), Some(len / 2), Some(len.saturating_sub(1))] {
                for &v in &sp {
                    let mut c: Vec<f32> = (0..len).map(|i| ((i * 37) % 23) as f32 - 11.5).collect();
                    if let (Some(a), true) = (at, len > 0) {
                        c[a] = v;
                    }
                    let (l, h, n) = min_max_nan(&c);
                    let (fl, fh, fnan) = fold(&c);
                    assert_eq!(
                        (l.to_bits(), h.to_bits(), n),
                        (fl.to_bits(), fh.to_bits(), fnan),
                        "{len} {at:?} {v}"
                    );
                }
            }
        }
        // all NaN: no bound
        let (l, h, n) = min_max_nan(&[f32::NAN; 20]);
        assert!(l == f32::INFINITY && h == f32::NEG_INFINITY && n);
    }

    /// The box [`VelField::flake_box`] returns holds every flake's 7 stencil points (padded rows
    /// and planes), for flakes inside, outside, on the faces, NaN and ±inf; and it is the
    /// smallest such box of whole rows.
    #[test]
    fn the_flake_box_holds_every_stencil_read() {
        let fire = plume_frame(&PlumeParams::small(), 3);
        let mut f = VelField::default();
        f.geometry(&fire);
        let (lo, hi) = fire.world_bounds();
        let h = fire.voxel_size() as f32;
        let sp = special();
        for case in 0..6 {
            let (mut y, mut z) = (Vec::new(), Vec::new());
            for n in 0..40 {
                let t = n as f32 / 39.0;
                // a slab of the box, then wider than the box, then single points
                let (a, b) = [
                    (0.3, 0.4),
                    (-0.2, 1.3),
                    (0.5, 0.5),
                    (0.0, 0.0),
                    (1.0, 1.0),
                    (0.7, 0.9),
                ][case];
                let u = a + (b - a) * t;
                y.push(lo[1] + u * (hi[1] - lo[1]) + 0.25 * h * (n % 3) as f32);
                z.push(lo[2] + (1.0 - u) * (hi[2] - lo[2]));
            }
            if case == 1 {
                y.extend(&sp);
                z.extend(sp.iter().rev());
            }
            let [rows, planes] = f.flake_box(&y, &z);
            let (mut rmin, mut rmax, mut pmin, mut pmax) = (usize::MAX, 0, usize::MAX, 0);
            for n in 0..y.len() {
                let v = f.ijk([0.0, y[n], z[n]]);
                let (r, p) = (v[1] as usize + 1, v[2] as usize + 1);
                assert!(
                    rows[0] < r && r + 1 < rows[1],
                    "case {case} y {}: {r} in {rows:?}",
                    y[n]
                );
                assert!(
                    planes[0] < p && p + 1 < planes[1],
                    "case {case} z {}: {p} in {planes:?}",
                    z[n]
                );
                (rmin, rmax, pmin, pmax) = (rmin.min(r), rmax.max(r), pmin.min(p), pmax.max(p));
            }
            assert_eq!(
                [rows, planes],
                [[rmin - 1, rmax + 2], [pmin - 1, pmax + 2]],
                "case {case}"
            );
        }
        assert_eq!(f.flake_box(&[], &[]), [[0, 0], [0, 0]]);
        assert_eq!(f.flake_box(&[f32::NAN], &[f32::NAN]), [[0, 3], [0, 3]]);
    }

    /// The scalar bf16 conversion equals the vector one on normal, subnormal, special values.
    #[test]
    fn scalar_bf16_equals_the_vector_conversion() {
        let mut xs = special();
        xs.extend([
            1e-39f32,
            -1e-39,
            1.17e-38,
            -3.0e-40,
            1.0,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            -2.5e-3,
        ]);
        let mut c =
            fireflakes_base::rng::Counter::new(9, 0, 0, fireflakes_base::rng::Stream::Training);
        xs.extend((0..200).map(|_| c.normal() * 10f32.powi((c.uniform() * 20.0) as i32 - 10)));
        while !xs.len().is_multiple_of(16) {
            xs.push(0.5);
        }
        let n = xs.len();
        let one = vec![1.0f32; n];
        // the fourth lane: (s − m)·r of the same values reversed
        let ws: Vec<f32> = xs.iter().rev().copied().collect();
        let w = Some((&ws[..], 0.3f32, 1.7f32));
        let mut scalar = vec![0u64; n];
        pack_bf16_row([&xs, &one, &one], [1.0; 3], w, &mut scalar, false);
        if avx512bf16() {
            let mut vector = vec![0u64; n];
            pack_bf16_row([&xs, &one, &one], [1.0; 3], w, &mut vector, true);
            for i in 0..n {
                for (lane, x) in [(0, xs[i]), (48, (ws[i] - 0.3) * 1.7)] {
                    let (a, b) = ((scalar[i] >> lane) & 0xffff, (vector[i] >> lane) & 0xffff);
                    // NaN payloads may differ; both must be NaN
                    let nan = x.is_nan();
                    assert!(
                        a == b || nan && a & 0x7f80 == 0x7f80 && b & 0x7f80 == 0x7f80,
                        "lane {lane}, {x}: {a:#x} vs {b:#x}"
                    );
                }
                assert_eq!(scalar[i] >> 48, bf16((ws[i] - 0.3) * 1.7) as u64);
            }
        } else {
            eprintln!("AVX-512 BF16 not available: only the scalar conversion checked");
        }
        assert_eq!(bf16(1e-45), 0);
        assert_eq!(bf16(-1e-39), 0x8000);
        assert_eq!(bf16(1.0), 0x3f80);
    }

    /// The AVX-512 closed-form move gives the scalar loop's bits (one move and a ramp of four,
    /// with and without heating), special values included.
    #[test]
    fn the_vector_move_equals_the_scalar_move_bit_for_bit() {
        let m = 77;
        let mut c =
            fireflakes_base::rng::Counter::new(1, 2, 3, fireflakes_base::rng::Stream::Training);
        let mut col = |s: f32| -> Vec<f32> { (0..m).map(|_| c.normal() * s).collect() };
        let temp: Vec<f32> = col(1.0).iter().map(|x| x.abs()).collect();
        let lin: Vec<u32> = (0..m as u32).map(|n| (n * 7) % m as u32).collect();
        // three rows of m (row stride m)
        let mut dv: Vec<f32> = (0..3).flat_map(|_| col(0.3)).collect();
        dv[5] = f32::NAN;
        dv[m + 6] = f32::INFINITY;
        let p0 = [col(1.0), col(1.0), col(1.0)];
        let mut v0 = [col(2.0), col(2.0), col(2.0)];
        v0[1][9] = f32::NEG_INFINITY;
        let t0 = col(1.0);
        for (moves, rate) in [(1u32, 3.0f32), (4, 3.0), (4, 0.0), (1, 0.0)] {
            let h = 1.0 / 24.0 / moves as f32;
            let mv = Move {
                k: [0.4, 0.5, 0.6],
                kinv: [2.5, 2.0, 1.0 / 0.6],
                h,
                moves,
                ramp: (moves as f32 + 1.0) * 0.5 * h,
                decay_m: 0.9,
                heat: 2.0,
                rate,
            };
            let run = |vector: bool| {
                let (mut p, mut v, mut t) = (p0.clone(), v0.clone(), t0.clone());
                let [a, b, cc] = &mut p;
                let [x, y, z] = &mut v;
                integrate(
                    &mv,
                    &temp,
                    &lin,
                    &dv,
                    m,
                    [a, b, cc],
                    [x, y, z],
                    &mut t,
                    vector,
                );
                (p, v, t)
            };
            let bits = |x: &([Vec<f32>; 3], [Vec<f32>; 3], Vec<f32>)| -> Vec<u32> {
                x.0.iter()
                    .chain(&x.1)
                    .flatten()
                    .chain(&x.2)
                    .map(|f| f.to_bits())
                    .collect()
            };
            let (s, w) = (run(false), run(true));
            assert_eq!(bits(&s), bits(&w), "{moves} moves, rate {rate}");
            // the NaN Δv reaches the position, the finite flakes stay finite
            assert!(s.0[0][5].is_nan() && s.0[0][4].is_finite() && s.2[4].is_finite());
        }
    }
}
