//! The f32 SIMD kernels, written once over a [`Lanes`] vector type and instantiated for AVX-512F
//! (16 lanes, `__m512`) and AVX2+FMA (8 lanes, `__m256`).
//!
//! Every generic function here is `#[inline(always)]` and reached only through one of the
//! `#[target_feature]` entry points at the bottom, so it is compiled inside a function that has the
//! instruction set enabled and the intrinsics inline (BENCHMARKS.md "Neural kernels: one lane
//! trait" has the before/after of folding the two hand-written copies into this one).
//!
//! Arithmetic order (the same for both widths, hence bit-identical results): an output starts
//! from its bias and adds `fma(w_i, x_i, acc)` for i = 0, 1, …; tails are masked, so a sample's
//! result never depends on where it sits in a tile.

#![cfg(target_arch = "x86_64")]

use crate::mlp::{Dense, Mlp};
use std::arch::x86_64::*;

/// One f32 vector type of an instruction set.
///
/// # Safety
/// The methods use the instructions of the set; they may only run where it is available (the
/// entry points below check nothing: their callers dispatch on [`super::Isa`]).
pub(super) unsafe trait Lanes: Copy {
    /// f32 lanes.
    const N: usize;
    /// A tail mask (lanes `0..r` active).
    type Mask: Copy;
    unsafe fn zero() -> Self;
    unsafe fn splat(x: f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(p: *mut f32, v: Self);
    unsafe fn full() -> Self::Mask;
    unsafe fn mask(r: usize) -> Self::Mask;
    unsafe fn load_masked(p: *const f32, m: Self::Mask) -> Self;
    unsafe fn store_masked(p: *mut f32, m: Self::Mask, v: Self);
    /// `a · b + c` with one rounding.
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self;
    unsafe fn add(a: Self, b: Self) -> Self;
    unsafe fn max(a: Self, b: Self) -> Self;
    /// Sum of the lanes (fixed order per type).
    unsafe fn sum(v: Self) -> f32;
}

#[derive(Clone, Copy)]
pub(super) struct Z(__m512);

unsafe impl Lanes for Z {
    const N: usize = 16;
    type Mask = __mmask16;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Z(_mm512_setzero_ps())
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        Z(_mm512_set1_ps(x))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Z(_mm512_loadu_ps(p))
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: Self) {
        _mm512_storeu_ps(p, v.0)
    }
    #[inline(always)]
    unsafe fn full() -> __mmask16 {
        !0
    }
    #[inline(always)]
    unsafe fn mask(r: usize) -> __mmask16 {
        ((1u32 << r) - 1) as __mmask16
    }
    #[inline(always)]
    unsafe fn load_masked(p: *const f32, m: __mmask16) -> Self {
        Z(_mm512_maskz_loadu_ps(m, p))
    }
    #[inline(always)]
    unsafe fn store_masked(p: *mut f32, m: __mmask16, v: Self) {
        _mm512_mask_storeu_ps(p, m, v.0)
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
        Z(_mm512_fmadd_ps(a.0, b.0, c.0))
    }
    #[inline(always)]
    unsafe fn add(a: Self, b: Self) -> Self {
        Z(_mm512_add_ps(a.0, b.0))
    }
    #[inline(always)]
    unsafe fn max(a: Self, b: Self) -> Self {
        Z(_mm512_max_ps(a.0, b.0))
    }
    #[inline(always)]
    unsafe fn sum(v: Self) -> f32 {
        _mm512_reduce_add_ps(v.0)
    }
}

#[derive(Clone, Copy)]
pub(super) struct Y(__m256);

unsafe impl Lanes for Y {
    const N: usize = 8;
    type Mask = __m256i;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Y(_mm256_setzero_ps())
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        Y(_mm256_set1_ps(x))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Y(_mm256_loadu_ps(p))
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: Self) {
        _mm256_storeu_ps(p, v.0)
    }
    #[inline(always)]
    unsafe fn full() -> __m256i {
        _mm256_set1_epi32(-1)
    }
    #[inline(always)]
    unsafe fn mask(r: usize) -> __m256i {
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(r as i32), lane)
    }
    #[inline(always)]
    unsafe fn load_masked(p: *const f32, m: __m256i) -> Self {
        Y(_mm256_maskload_ps(p, m))
    }
    #[inline(always)]
    unsafe fn store_masked(p: *mut f32, m: __m256i, v: Self) {
        _mm256_maskstore_ps(p, m, v.0)
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
        Y(_mm256_fmadd_ps(a.0, b.0, c.0))
    }
    #[inline(always)]
    unsafe fn add(a: Self, b: Self) -> Self {
        Y(_mm256_add_ps(a.0, b.0))
    }
    #[inline(always)]
    unsafe fn max(a: Self, b: Self) -> Self {
        Y(_mm256_max_ps(a.0, b.0))
    }
    #[inline(always)]
    unsafe fn sum(v: Self) -> f32 {
        let mut out = [0f32; 8];
        _mm256_storeu_ps(out.as_mut_ptr(), v.0);
        ((out[0] + out[4]) + (out[1] + out[5])) + ((out[2] + out[6]) + (out[3] + out[7]))
    }
}

// ---------------- dense layer: OB outputs × SB vectors of samples in registers ----------------
// The per-ISA call tree (layer → outs → block) is stamped out by `entry_points!` with a
// `#[target_feature]` on every level, like the two hand-written copies had (so the compiler keeps
// the block variants as separate functions instead of one huge one); only the block body is
// generic.

#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block<V: Lanes, const OB: usize, const SB: usize>(
    d: &Dense,
    x: *const f32,
    xs: usize,
    y: *mut f32,
    ys: usize,
    s: usize,
    o: usize,
    relu: bool,
    m: V::Mask,
) {
    let ni = d.in_dim;
    let w = d.w.as_ptr();
    let b = d.b.as_ptr();
    let act = |a: V| if relu { V::max(a, V::zero()) } else { a };
    if SB == 0 {
        let mut acc = [V::zero(); OB];
        for (j, a) in acc.iter_mut().enumerate() {
            *a = V::splat(*b.add(o + j));
        }
        for i in 0..ni {
            let xv = V::load_masked(x.add(i * xs + s), m);
            for (j, a) in acc.iter_mut().enumerate() {
                *a = V::fma(V::splat(*w.add((o + j) * ni + i)), xv, *a);
            }
        }
        for (j, a) in acc.iter().enumerate() {
            V::store_masked(y.add((o + j) * ys + s), m, act(*a));
        }
        return;
    }
    let mut acc = [[V::zero(); SB]; OB];
    for (j, row) in acc.iter_mut().enumerate() {
        let bj = V::splat(*b.add(o + j));
        for a in row.iter_mut() {
            *a = bj;
        }
    }
    for i in 0..ni {
        let xr = x.add(i * xs + s);
        let mut xv = [V::zero(); SB];
        for (k, v) in xv.iter_mut().enumerate() {
            *v = V::load(xr.add(k * V::N));
        }
        for (j, row) in acc.iter_mut().enumerate() {
            let wv = V::splat(*w.add((o + j) * ni + i));
            for (a, v) in row.iter_mut().zip(&xv) {
                *a = V::fma(wv, *v, *a);
            }
        }
    }
    for (j, row) in acc.iter().enumerate() {
        let yr = y.add((o + j) * ys + s);
        for (k, a) in row.iter().enumerate() {
            V::store(yr.add(k * V::N), act(*a));
        }
    }
}

// ---------------- fused 3-layer network (the generator) ----------------
// All activations of one vector of samples live in registers (I + H1 ≤ 20 of 32 zmm on AVX-512);
// the arithmetic order is the layered kernel's, so results are bit-identical to it.

#[inline(always)]
unsafe fn fused3<V: Lanes, const I: usize, const H1: usize, const H2: usize, const O: usize>(
    mlp: &Mlp,
    x: *const f32,
    xs: usize,
    y: *mut f32,
    ys: usize,
    width: usize,
) {
    let (l0, l1, l2) = (&mlp.layers[0], &mlp.layers[1], &mlp.layers[2]);
    debug_assert!(l0.in_dim == I && l0.out_dim == H1 && l1.out_dim == H2 && l2.out_dim == O);
    let mut s = 0;
    while s < width {
        let r = (width - s).min(V::N);
        let m = if r == V::N { V::full() } else { V::mask(r) };
        let mut xv = [V::zero(); I];
        for (i, v) in xv.iter_mut().enumerate() {
            *v = V::load_masked(x.add(i * xs + s), m);
        }
        let h1 = dense_regs::<V, I, H1>(&l0.w, &l0.b, &xv, true);
        let h2 = dense_regs::<V, H1, H2>(&l1.w, &l1.b, &h1, true);
        let o = dense_regs::<V, H2, O>(&l2.w, &l2.b, &h2, false);
        for (k, v) in o.iter().enumerate() {
            V::store_masked(y.add(k * ys + s), m, *v);
        }
        s += V::N;
    }
}

#[inline(always)]
unsafe fn dense_regs<V: Lanes, const I: usize, const O: usize>(
    w: &[f32],
    b: &[f32],
    x: &[V; I],
    relu: bool,
) -> [V; O] {
    let w = w.as_ptr();
    let mut acc = [V::zero(); O];
    for (o, a) in acc.iter_mut().enumerate() {
        let mut v = V::splat(*b.get_unchecked(o));
        for (i, xi) in x.iter().enumerate() {
            v = V::fma(V::splat(*w.add(o * I + i)), *xi, v);
        }
        *a = if relu { V::max(v, V::zero()) } else { v };
    }
    acc
}

// ---------------- the generator on AVX2: two vectors of samples per pass ----------------
// With 16 ymm registers `fused3` on one vector spills (5 inputs + 15 hidden > 16) and its 15→5 layer
// is 5 dependency chains of 15 FMAs: latency-bound (Zen 2: 5-cycle FMA latency, 2 FMA pipes, so 10
// chains keep them busy). This form runs 2 vectors (16 samples) per pass: 5→15 output by output on
// both vectors (10 inputs in registers, each weight broadcast once for 2 FMAs; the hidden layer in a
// stack array), 15→5 and 5→2 with the inputs outer and every output × vector inner (10 and 4
// chains). Each output is still `acc = b; acc = fma(w_i, x_i, acc)` for i = 0, 1, … in order and
// ReLU is the same `max(acc, 0)`, so every lane has `fused3`'s bits (and the layered kernel's).

#[inline(always)]
unsafe fn generator2<V: Lanes, const MASKED: bool>(
    mlp: &Mlp,
    x: *const f32,
    xs: usize,
    y: *mut f32,
    ys: usize,
    m: [V::Mask; 2],
) {
    let (l0, l1, l2) = (&mlp.layers[0], &mlp.layers[1], &mlp.layers[2]);
    debug_assert!(l0.in_dim == 5 && l0.out_dim == 15 && l1.out_dim == 5 && l2.out_dim == 2);
    let (w0, b0) = (l0.w.as_ptr(), l0.b.as_ptr());
    let (w1, b1) = (l1.w.as_ptr(), l1.b.as_ptr());
    let (w2, b2) = (l2.w.as_ptr(), l2.b.as_ptr());
    let z = V::zero();
    let mut xv = [[z; 2]; 5];
    for (i, v) in xv.iter_mut().enumerate() {
        for (k, e) in v.iter_mut().enumerate() {
            let p = x.add(i * xs + k * V::N);
            *e = if MASKED {
                V::load_masked(p, m[k])
            } else {
                V::load(p)
            };
        }
    }
    // 5 → 15 (written in place: a zeroed array would cost a memset per pass)
    let mut h1 = std::mem::MaybeUninit::<[[V; 2]; 15]>::uninit();
    let hp = h1.as_mut_ptr() as *mut [V; 2];
    for o in 0..15 {
        let bo = V::splat(*b0.add(o));
        let mut a = [bo, bo];
        for (i, xi) in xv.iter().enumerate() {
            let w = V::splat(*w0.add(o * 5 + i));
            for (ak, xk) in a.iter_mut().zip(xi) {
                *ak = V::fma(w, *xk, *ak);
            }
        }
        *hp.add(o) = [V::max(a[0], z), V::max(a[1], z)];
    }
    let h1 = h1.assume_init();
    // 15 → 5 and 5 → 2, inputs outer
    let h2 = dense_pairs::<V, 15, 5>(w1, b1, &h1, true);
    let out = dense_pairs::<V, 5, 2>(w2, b2, &h2, false);
    for (o, a) in out.iter().enumerate() {
        for (k, ak) in a.iter().enumerate() {
            let p = y.add(o * ys + k * V::N);
            if MASKED {
                V::store_masked(p, m[k], *ak)
            } else {
                V::store(p, *ak)
            }
        }
    }
}

/// One dense layer `I → O` on two vectors of samples with the inputs outer and every output ×
/// vector inner (`2·O` FMA chains): each output still starts from its bias and adds
/// `fma(w_i, x_i, acc)` for i = 0, 1, … in order, then ReLU as `max(acc, 0)` when `relu`.
#[inline(always)]
unsafe fn dense_pairs<V: Lanes, const I: usize, const O: usize>(
    w: *const f32,
    b: *const f32,
    x: &[[V; 2]; I],
    relu: bool,
) -> [[V; 2]; O] {
    let mut acc = [[V::zero(); 2]; O];
    for (o, a) in acc.iter_mut().enumerate() {
        let bo = V::splat(*b.add(o));
        *a = [bo, bo];
    }
    for (i, xi) in x.iter().enumerate() {
        for (o, a) in acc.iter_mut().enumerate() {
            let wv = V::splat(*w.add(o * I + i));
            for (ak, xk) in a.iter_mut().zip(xi) {
                *ak = V::fma(wv, *xk, *ak);
            }
        }
    }
    if relu {
        for a in acc.iter_mut() {
            for ak in a.iter_mut() {
                *ak = V::max(*ak, V::zero());
            }
        }
    }
    acc
}

/// The generator shape 5→15→5→2 on AVX2: 16 samples per pass ([`generator2`]), a tail of up to 8
/// on one masked vector (`fused3`); the bits of [`fused_generator_avx2_v1`] for every sample.
///
/// # Safety
/// The CPU has AVX2 and FMA; `x` rows `0..5` (stride `xs`) and `y` rows `0..2` (stride `ys`)
/// valid for `width` floats each and not overlapping; `mlp` has that shape.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn fused_generator_avx2(
    mlp: &Mlp,
    x: *const f32,
    xs: usize,
    y: *mut f32,
    ys: usize,
    width: usize,
) {
    let mut s = 0;
    while s + 2 * Y::N <= width {
        generator2::<Y, false>(mlp, x.add(s), xs, y.add(s), ys, [Y::full(); 2]);
        s += 2 * Y::N;
    }
    let r = width - s;
    if r > Y::N {
        let m = [Y::full(), Y::mask(r - Y::N)];
        generator2::<Y, true>(mlp, x.add(s), xs, y.add(s), ys, m);
    } else if r > 0 {
        fused3::<Y, 5, 15, 5, 2>(mlp, x.add(s), xs, y.add(s), ys, r);
    }
}

// ---------------- the dense layer on AVX2: output blocks outer ----------------
// The same 6 × 2 blocks (`block`) in the other loop order: each block of up to 6 outputs runs over
// all the sample vectors of the call before the next block starts (`layer_avx2_v1` runs every
// output block per 16 samples, the AVX-512 layer per 64). One block's weight rows are
// then reused by the whole tile back to back. Measured in the advection (perf samples in the layer,
// five interleaved pairs): −3.4 %, 4 of 5 pairs lower; on a cached tile the same except the 12→3
// layer (54 → 61 GFLOP/s). Each output's arithmetic is the block's, so the bits are
// `layer_avx2_v1`'s (tested).

/// One dense layer `y = act(W·x + b)` on `width` samples (AVX2: output blocks outer).
///
/// # Safety
/// The CPU has AVX2 and FMA; `x` rows `0..in_dim` (stride `xs`) and `y` rows `0..out_dim`
/// (stride `ys`) valid for `width` floats each and not overlapping.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn layer_avx2(
    d: &Dense,
    x: *const f32,
    xs: usize,
    y: *mut f32,
    ys: usize,
    width: usize,
    relu: bool,
) {
    let no = d.out_dim;
    let mut o = 0;
    while o < no {
        let r = (no - o).min(6);
        match r {
            6 => layer_block_avx2::<6>(d, x, xs, y, ys, width, o, relu),
            5 => layer_block_avx2::<5>(d, x, xs, y, ys, width, o, relu),
            4 => layer_block_avx2::<4>(d, x, xs, y, ys, width, o, relu),
            3 => layer_block_avx2::<3>(d, x, xs, y, ys, width, o, relu),
            2 => layer_block_avx2::<2>(d, x, xs, y, ys, width, o, relu),
            _ => layer_block_avx2::<1>(d, x, xs, y, ys, width, o, relu),
        }
        o += r;
    }
}

/// Outputs `o..o + OB` of [`layer_avx2`] for all `width` samples: 16 at a time, then 8, then a
/// masked tail (inlined into `layer_avx2`, whose target features it runs under).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn layer_block_avx2<const OB: usize>(
    d: &Dense,
    x: *const f32,
    xs: usize,
    y: *mut f32,
    ys: usize,
    width: usize,
    o: usize,
    relu: bool,
) {
    let mut s = 0;
    while s + 2 * Y::N <= width {
        block::<Y, OB, 2>(d, x, xs, y, ys, s, o, relu, Y::full());
        s += 2 * Y::N;
    }
    while s + Y::N <= width {
        block::<Y, OB, 1>(d, x, xs, y, ys, s, o, relu, Y::full());
        s += Y::N;
    }
    if s < width {
        block::<Y, OB, 0>(d, x, xs, y, ys, s, o, relu, Y::mask(width - s));
    }
}

// ---------------- dot product (training's weight gradients) ----------------

#[inline(always)]
unsafe fn dot<V: Lanes>(a: *const f32, b: *const f32, n: usize) -> f32 {
    let mut acc = [V::zero(); 4];
    let mut s = 0;
    while s + 4 * V::N <= n {
        for (k, c) in acc.iter_mut().enumerate() {
            let o = s + V::N * k;
            *c = V::fma(V::load(a.add(o)), V::load(b.add(o)), *c);
        }
        s += 4 * V::N;
    }
    while s < n {
        let r = (n - s).min(V::N);
        let m = V::mask(r);
        acc[0] = V::fma(
            V::load_masked(a.add(s), m),
            V::load_masked(b.add(s), m),
            acc[0],
        );
        s += r;
    }
    V::sum(V::add(V::add(acc[0], acc[1]), V::add(acc[2], acc[3])))
}

// ---------------- FMA peak: 12 independent accumulators, no memory traffic ----------------
// The empty `asm!` makes every accumulator opaque to the optimiser each iteration (zero cost), so
// the FMA chain cannot be folded or shortened. (Register classes in `asm!` need the target feature
// on the function itself, so these two are written per instruction set.)

macro_rules! peak {
    ($name:ident, $feat:literal, $v:ident, $reg:ident) => {
        /// # Safety
        /// The CPU has the instruction set.
        #[target_feature(enable = $feat)]
        pub(super) unsafe fn $name(iters: u64) -> f32 {
            let mut acc = [$v::zero(); 12];
            for (k, a) in acc.iter_mut().enumerate() {
                *a = $v::splat(1.0 + k as f32 * 1e-3);
            }
            let mul = $v::splat(0.999_999);
            let add = $v::splat(1e-6);
            for _ in 0..iters {
                for a in acc.iter_mut() {
                    *a = $v::fma(*a, mul, add);
                    std::arch::asm!("/* {0} */", inout($reg) a.0, options(nomem, nostack));
                }
            }
            let mut s = $v::zero();
            for a in acc {
                s = $v::add(s, a);
            }
            $v::sum(s)
        }
    };
}

peak!(peak_avx512, "avx512f", Z, zmm_reg);
peak!(peak_avx2, "avx2,fma", Y, ymm_reg);

// ---------------- the entry points: one per instruction set ----------------

macro_rules! entry_points {
    ($feat:literal, $v:ty, $sb:literal, $layer:ident, $outs:ident, $block:ident, $fused:ident, $dot:ident) => {
        /// One dense layer `y = act(W·x + b)` on `width` samples, `SB` vectors per block.
        ///
        /// # Safety
        /// The CPU has the instruction set; `x` rows `0..in_dim` (stride `xs`) and `y` rows
        /// `0..out_dim` (stride `ys`) valid for `width` floats each and not overlapping.
        #[target_feature(enable = $feat)]
        #[allow(clippy::too_many_arguments)]
        #[cfg_attr(not(test), allow(dead_code))]
        pub(super) unsafe fn $layer(
            d: &Dense,
            x: *const f32,
            xs: usize,
            y: *mut f32,
            ys: usize,
            width: usize,
            relu: bool,
        ) {
            const N: usize = <$v as Lanes>::N;
            let mut s = 0;
            while s + $sb * N <= width {
                $outs::<$sb>(d, x, xs, y, ys, s, relu, <$v>::full());
                s += $sb * N;
            }
            while s + N <= width {
                $outs::<1>(d, x, xs, y, ys, s, relu, <$v>::full());
                s += N;
            }
            if s < width {
                $outs::<0>(d, x, xs, y, ys, s, relu, <$v>::mask(width - s));
            }
        }

        /// All outputs for `SB` full vectors of samples from column `s` (`SB == 0`: one masked
        /// vector), in blocks of up to 6 outputs.
        #[target_feature(enable = $feat)]
        #[inline]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $outs<const SB: usize>(
            d: &Dense,
            x: *const f32,
            xs: usize,
            y: *mut f32,
            ys: usize,
            s: usize,
            relu: bool,
            m: <$v as Lanes>::Mask,
        ) {
            let no = d.out_dim;
            let mut o = 0;
            while o < no {
                let r = (no - o).min(6);
                match r {
                    6 => $block::<6, SB>(d, x, xs, y, ys, s, o, relu, m),
                    5 => $block::<5, SB>(d, x, xs, y, ys, s, o, relu, m),
                    4 => $block::<4, SB>(d, x, xs, y, ys, s, o, relu, m),
                    3 => $block::<3, SB>(d, x, xs, y, ys, s, o, relu, m),
                    2 => $block::<2, SB>(d, x, xs, y, ys, s, o, relu, m),
                    _ => $block::<1, SB>(d, x, xs, y, ys, s, o, relu, m),
                }
                o += r;
            }
        }

        #[target_feature(enable = $feat)]
        #[inline]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $block<const OB: usize, const SB: usize>(
            d: &Dense,
            x: *const f32,
            xs: usize,
            y: *mut f32,
            ys: usize,
            s: usize,
            o: usize,
            relu: bool,
            m: <$v as Lanes>::Mask,
        ) {
            block::<$v, OB, SB>(d, x, xs, y, ys, s, o, relu, m)
        }

        /// The generator shape 5→15→5→2 with every activation in registers (one vector of
        /// samples per pass).
        ///
        /// # Safety
        /// As the layer for the input and output rows; `mlp` has that shape.
        #[target_feature(enable = $feat)]
        #[cfg_attr(not(test), allow(dead_code))]
        pub(super) unsafe fn $fused(
            mlp: &Mlp,
            x: *const f32,
            xs: usize,
            y: *mut f32,
            ys: usize,
            width: usize,
        ) {
            fused3::<$v, 5, 15, 5, 2>(mlp, x, xs, y, ys, width)
        }

        /// # Safety
        /// `a` and `b` valid for `n` floats; the CPU has the instruction set.
        #[target_feature(enable = $feat)]
        pub(super) unsafe fn $dot(a: *const f32, b: *const f32, n: usize) -> f32 {
            dot::<$v>(a, b, n)
        }
    };
}

entry_points!(
    "avx512f",
    Z,
    4,
    layer_avx512,
    outs_avx512,
    block_avx512,
    fused_generator_avx512,
    dot_avx512
);
entry_points!(
    "avx2,fma",
    Y,
    2,
    layer_avx2_v1,
    outs_avx2,
    block_avx2,
    fused_generator_avx2_v1,
    dot_avx2
);
