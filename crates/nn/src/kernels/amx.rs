//! The AMX-BF16 path (`tdpbf16ps`): bf16 weights and activations, f32 accumulation, bias/ReLU and
//! the bf16 conversion in f32 between layers. Built on stable Rust: the tile instructions through
//! `asm!` (the `amx-tile` target feature and the AMX intrinsics are unstable in Rust 1.95), the
//! AVX-512 BF16 conversions through the stable intrinsics.
//!
//! Detection: CPUID.(7,0):EDX bits 22 (AMX-BF16) and 24 (AMX-TILE), OSXSAVE and XCR0 bits 17–18
//! (XTILECFG/XTILEDATA enabled by the OS), AVX-512F/BW/BF16 for the conversions; then Linux's
//! permission for the tile data (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`, a raw
//! syscall, asked once per process). Any failure makes the path unavailable.
//!
//! Form: `C = X · Wᵀ` per block of 16 samples. A tile = the block's activations, one row per sample
//! (32 bf16 inputs, zero-padded), B tile = 16 output neurons' weights in VNNI pairs (row `r` =
//! inputs `2r, 2r+1`), C tile = 16 samples × 16 outputs in f32, started from zero. So the network
//! runs on any layer sizes up to [`MAX_DIM`] (padding K to 32, outputs to 16 or 32), and a sample's
//! outputs are one row of C: between layers an AVX-512 pass adds the bias (one register per 16
//! outputs), applies ReLU and converts the row to bf16 (round to nearest even, `vcvtne2ps2bf16`)
//! — which is already the next layer's A-tile row; no interleave, no bias tiles. The f32 input of
//! the generic entry (`run`) is converted to rows by a 16 × 16 transpose of bf16 pairs; the last
//! layer's outputs are gathered back to feature-major rows.
//!
//! Determinism: element `(s, o)` of C depends only on the weights and sample `s`'s row, so a
//! sample's result never depends on its position, the tile or the thread. The rounding of the
//! TMUL's f32 sums is implementation specific (no sequential recipe reproduces it, see
//! docs/networks.md): the same CPU model gives the same bits, another may differ in the last bits.

use crate::mlp::Mlp;
use std::arch::asm;
use std::arch::x86_64::*;
use std::cell::{Cell, RefCell};
use std::sync::{Arc, OnceLock};

/// Widest layer (inputs or outputs) the AMX path runs.
pub const MAX_DIM: usize = 32;

const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
const XFEATURE_XTILEDATA: i64 = 18;
const SYS_ARCH_PRCTL: i64 = 158;

/// Whether the CPU and the OS support AMX-BF16 (and the AVX-512 conversions it needs here).
pub fn cpu_supports() -> bool {
    let r = __cpuid_count(7, 0);
    let amx = r.edx & (1 << 22) != 0 && r.edx & (1 << 24) != 0;
    let osxsave = __cpuid(1).ecx & (1 << 27) != 0;
    if !(amx && osxsave) {
        return false;
    }
    // SAFETY: OSXSAVE is set, so xgetbv is enabled.
    let xcr0 = unsafe { _xgetbv(0) };
    xcr0 & (3 << 17) == 3 << 17
        && is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512bf16")
}

/// What the CPU and the OS say about AMX (for `fireflakes info`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Support {
    /// CPUID.(7,0):EDX bit 24 and bit 22.
    pub amx_tile: bool,
    pub amx_bf16: bool,
    /// CPUID.(7,1):EAX bit 5 (the AVX-512 BF16 conversions this path uses).
    pub avx512_bf16: bool,
    /// The OS enables the tile state (XCR0 bits 17–18).
    pub os_enabled: bool,
    /// Linux granted the tile-data permission (`arch_prctl(ARCH_REQ_XCOMP_PERM)`); asked only when
    /// everything else is there.
    pub permission: bool,
}

impl Support {
    /// Detects (and, when the CPU and OS have AMX, asks for the permission once per process).
    pub fn detect() -> Support {
        let r = __cpuid_count(7, 0);
        let osxsave = __cpuid(1).ecx & (1 << 27) != 0;
        // SAFETY: xgetbv is enabled when OSXSAVE is set.
        let xcr0 = if osxsave { unsafe { _xgetbv(0) } } else { 0 };
        Support {
            amx_tile: r.edx & (1 << 24) != 0,
            amx_bf16: r.edx & (1 << 22) != 0,
            avx512_bf16: is_x86_feature_detected!("avx512bf16"),
            os_enabled: xcr0 & (3 << 17) == 3 << 17,
            permission: enable(),
        }
    }
}

/// Asks Linux for the tile-data state (once per process); whether the AMX path can run.
pub fn enable() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        if !cpu_supports() || !cfg!(target_os = "linux") {
            return false;
        }
        let r: i64;
        // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM, 18) only changes the process's permitted
        // XSAVE features; rcx and r11 are clobbered by `syscall`.
        unsafe {
            asm!("syscall",
                inlateout("rax") SYS_ARCH_PRCTL => r,
                in("rdi") ARCH_REQ_XCOMP_PERM, in("rsi") XFEATURE_XTILEDATA,
                lateout("rcx") _, lateout("r11") _, options(nostack));
        }
        r == 0
    })
}

/// One 16 × 64-byte tile, cache-line aligned. As an input of [`run_tiles`]: the A tile of a block
/// of 16 samples, row `s` = sample `s`'s 32 bf16 inputs (input `i` at bytes `64s + 2i`; a row is
/// 8 little-endian `u64` words of 4 inputs each, see [`Tile::rows_mut`]).
#[repr(C, align(64))]
#[derive(Clone, Copy)]
pub struct Tile(pub [u8; 1024]);

impl Tile {
    /// A zero tile.
    pub const ZERO: Tile = Tile([0; 1024]);

    /// The tile as 16 rows (samples) × 8 u64 words: word `w` of row `s` = inputs `4w..4w + 4` of
    /// sample `s`, input `4w` in the low 16 bits.
    #[inline]
    pub fn rows_mut(&mut self) -> &mut [[u64; 8]; 16] {
        // SAFETY: 1024 bytes, 64-byte aligned ⇒ a valid, aligned [[u64; 8]; 16].
        unsafe { &mut *(self.0.as_mut_ptr() as *mut [[u64; 8]; 16]) }
    }
}

impl std::fmt::Debug for Tile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "amx::Tile")
    }
}

const ZERO: Tile = Tile::ZERO;

/// One layer packed for the tiles: `nt` (1 or 2) B tiles of weights (tile `t` row `r` column `n`
/// = the bf16 pair of inputs `2r, 2r + 1` of output `16t + n`; zero past the layer) and the bias
/// (f32, zero past the outputs).
struct Layer {
    in_dim: usize,
    out_dim: usize,
    w: [Tile; 2],
    bias: [f32; 32],
    nt: usize,
}

/// A network packed for the AMX path ([`Net::new`]).
pub struct Net {
    layers: Vec<Layer>,
}

impl std::fmt::Debug for Net {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let dims: Vec<usize> = std::iter::once(self.layers[0].in_dim)
            .chain(self.layers.iter().map(|l| l.out_dim))
            .collect();
        write!(f, "amx::Net{dims:?}")
    }
}

/// Round-to-nearest-even f32 → bf16 bits (what `vcvtne2ps2bf16` does for normal numbers).
pub fn bf16(x: f32) -> u16 {
    let u = x.to_bits();
    if x.is_nan() {
        return ((u >> 16) | 0x40) as u16;
    }
    (u.wrapping_add(0x7fff + ((u >> 16) & 1)) >> 16) as u16
}

/// The f32 value of bf16 bits.
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

impl Net {
    /// Packs `m`; `None` if a layer has more than [`MAX_DIM`] inputs or outputs.
    pub fn new(m: &Mlp) -> Option<Net> {
        if m.layers.is_empty()
            || m.layers
                .iter()
                .any(|d| d.in_dim > MAX_DIM || d.out_dim > MAX_DIM || d.in_dim == 0)
        {
            return None;
        }
        let layers = m
            .layers
            .iter()
            .map(|d| {
                let mut l = Layer {
                    in_dim: d.in_dim,
                    out_dim: d.out_dim,
                    w: [ZERO; 2],
                    bias: [0.0; 32],
                    nt: d.out_dim.div_ceil(16),
                };
                for o in 0..d.out_dim {
                    let (t, n) = (o / 16, o % 16);
                    for i in 0..d.in_dim {
                        let at = (i / 2) * 64 + 4 * n + 2 * (i % 2);
                        l.w[t].0[at..at + 2].copy_from_slice(&bf16(d.weight(o, i)).to_le_bytes());
                    }
                    l.bias[o] = d.b[o];
                }
                l
            })
            .collect();
        Some(Net { layers })
    }

    pub fn in_dim(&self) -> usize {
        self.layers[0].in_dim
    }

    pub fn out_dim(&self) -> usize {
        self.layers[self.layers.len() - 1].out_dim
    }

    fn same_shape(&self, m: &Mlp) -> bool {
        self.layers.len() == m.layers.len()
            && self
                .layers
                .iter()
                .zip(&m.layers)
                .all(|(a, b)| a.in_dim == b.in_dim && a.out_dim == b.out_dim)
    }
}

thread_local! {
    /// Networks packed on this thread, with the network they were packed from (compared by
    /// value, bit for bit, so a changed network is never run with stale weights).
    static PACKED: RefCell<Vec<(Mlp, Arc<Net>)>> = const { RefCell::new(Vec::new()) };
    static CONFIGURED: Cell<bool> = const { Cell::new(false) };
}

fn same_bits(a: &Mlp, b: &Mlp) -> bool {
    let eq = |x: &[f32], y: &[f32]| {
        x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits())
    };
    a.layers.len() == b.layers.len()
        && a.layers.iter().zip(&b.layers).all(|(p, q)| {
            p.in_dim == q.in_dim && p.out_dim == q.out_dim && eq(&p.w, &q.w) && eq(&p.b, &q.b)
        })
}

/// The packed form of `m`, from this thread's cache (packed on first use; a few networks kept).
pub fn packed(m: &Mlp) -> Option<Arc<Net>> {
    PACKED.with(|c| {
        let mut c = c.borrow_mut();
        if let Some((_, n)) = c.iter().find(|(k, _)| same_bits(k, m)) {
            return Some(n.clone());
        }
        let n = Arc::new(Net::new(m)?);
        if c.len() >= 4 {
            c.remove(0);
        }
        c.push((m.clone(), n.clone()));
        Some(n)
    })
}

/// Loads the tile configuration (palette 1, 8 tiles of 16 rows × 64 bytes) on this thread once.
///
/// # Safety
/// [`enable`] returned true.
unsafe fn configure() {
    if CONFIGURED.with(|c| c.get()) {
        return;
    }
    #[repr(C, align(64))]
    struct Cfg([u8; 64]);
    let mut c = Cfg([0; 64]);
    c.0[0] = 1;
    for t in 0..8 {
        c.0[16 + 2 * t..18 + 2 * t].copy_from_slice(&64u16.to_le_bytes());
        c.0[48 + t] = 16;
    }
    // SAFETY: a valid palette-1 configuration; AMX is enabled (caller).
    unsafe { asm!("ldtilecfg [{0}]", in(reg) c.0.as_ptr(), options(nostack, readonly)) };
    CONFIGURED.with(|c| c.set(true));
}

/// Buffers of one call of up to `tile` samples: `y` = the f32 C tiles of a layer (two per block of
/// 16 samples: outputs 0..16 and 16..32), `v` = the next layer's A tiles (one per block).
#[derive(Clone)]
pub struct Buf {
    tile: usize,
    y: Vec<Tile>,
    v: Vec<Tile>,
}

impl std::fmt::Debug for Buf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "amx::Buf({} samples)", self.tile)
    }
}

impl Buf {
    /// For calls of up to `tile` (a multiple of 16) samples.
    pub fn new(tile: usize) -> Self {
        assert!(tile.is_multiple_of(16), "AMX buffers for {tile} samples");
        Buf {
            tile,
            y: vec![ZERO; tile / 8],
            v: vec![ZERO; tile / 16],
        }
    }
}

/// Runs `net` on `c ≤ buf.tile` samples: input row `f` of sample `j` at `x[f * xs + j]`, output row
/// `o` at `out[o * os + j]`.
///
/// # Safety
/// [`enable`] returned true; `x` holds `in_dim` rows of `c` values at stride `xs`, `out` `out_dim`
/// rows at stride `os` (`c ≤ xs, os`); the CPU has AVX-512F/BW/BF16 (implied by [`enable`]).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn run(
    net: &Net,
    x: *const f32,
    xs: usize,
    c: usize,
    out: *mut f32,
    os: usize,
    buf: &mut Buf,
) {
    assert!(c <= buf.tile);
    if c == 0 {
        return;
    }
    // SAFETY: the caller's contract covers every pointer below; buffers are sized for the tile.
    unsafe {
        let v = buf.v.as_mut_ptr() as *mut u8;
        to_rows(x, xs, net.layers[0].in_dim, c, v);
        run_from(net, v, c, out, os, buf);
    }
}

/// [`run`] from the first layer's A tiles at `input` (`c.div_ceil(16)` tiles).
///
/// Per layer: the weights in tmm4 (outputs 0..16) and tmm5 (16..32); per pair of blocks the A
/// tiles in tmm2/tmm3 and the C tiles (from zero) in tmm0/tmm1 and tmm6/tmm7, stored to `y`;
/// then one AVX-512 pass adds the bias, applies ReLU and converts each sample's outputs to one
/// bf16 row of the next layer's A tile (or, after the last layer, gathers the output columns).
///
/// # Safety
/// As [`run`]; `input` holds the tiles (it may be `buf.v`).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn run_from(net: &Net, input: *const u8, c: usize, out: *mut f32, os: usize, buf: &mut Buf) {
    // SAFETY: the caller's contract covers every pointer below; buffers are sized for the tile.
    unsafe {
        configure();
        let blocks = c.div_ceil(16);
        let y = buf.y.as_mut_ptr() as *mut u8;
        let v = buf.v.as_mut_ptr() as *mut u8;
        let nl = net.layers.len();
        for (l, ly) in net.layers.iter().enumerate() {
            let src = if l == 0 { input } else { v as *const u8 };
            let w0 = ly.w[0].0.as_ptr();
            asm!("tileloadd tmm4, [{b} + {s}*1]", b = in(reg) w0, s = in(reg) 64usize, options(nostack));
            if ly.nt == 2 {
                let w1 = ly.w[1].0.as_ptr();
                asm!("tileloadd tmm5, [{b} + {s}*1]", b = in(reg) w1, s = in(reg) 64usize, options(nostack));
            }
            let mut j = 0;
            while j < blocks {
                let va = src.add(j * 1024);
                // block j's C tiles at y + 2048 j (outputs 0..16) and + 1024 (16..32)
                let ya = y.add(2048 * j);
                if j + 1 < blocks {
                    // two blocks at once: 2 or 4 independent tdpbf16ps
                    let vb = va.add(1024);
                    let yb = ya.add(2048);
                    if ly.nt == 2 {
                        asm!(
                            "tileloadd tmm2, [{va} + {s}*1]",
                            "tileloadd tmm3, [{vb} + {s}*1]",
                            "tilezero tmm0",
                            "tilezero tmm6",
                            "tilezero tmm1",
                            "tilezero tmm7",
                            "tdpbf16ps tmm0, tmm2, tmm4",
                            "tdpbf16ps tmm6, tmm3, tmm4",
                            "tdpbf16ps tmm1, tmm2, tmm5",
                            "tdpbf16ps tmm7, tmm3, tmm5",
                            "tilestored [{ya} + {s}*1], tmm0",
                            "tilestored [{yb} + {s}*1], tmm6",
                            "tilestored [{ya1} + {s}*1], tmm1",
                            "tilestored [{yb1} + {s}*1], tmm7",
                            va = in(reg) va, vb = in(reg) vb, s = in(reg) 64usize,
                            ya = in(reg) ya, yb = in(reg) yb, ya1 = in(reg) ya.add(1024),
                            yb1 = in(reg) yb.add(1024), options(nostack)
                        );
                    } else {
                        asm!(
                            "tileloadd tmm2, [{va} + {s}*1]",
                            "tileloadd tmm3, [{vb} + {s}*1]",
                            "tilezero tmm0",
                            "tilezero tmm6",
                            "tdpbf16ps tmm0, tmm2, tmm4",
                            "tdpbf16ps tmm6, tmm3, tmm4",
                            "tilestored [{ya} + {s}*1], tmm0",
                            "tilestored [{yb} + {s}*1], tmm6",
                            va = in(reg) va, vb = in(reg) vb, s = in(reg) 64usize,
                            ya = in(reg) ya, yb = in(reg) yb, options(nostack)
                        );
                    }
                    j += 2;
                } else {
                    asm!(
                        "tileloadd tmm2, [{va} + {s}*1]",
                        "tilezero tmm0",
                        "tdpbf16ps tmm0, tmm2, tmm4",
                        "tilestored [{ya} + {s}*1], tmm0",
                        va = in(reg) va, s = in(reg) 64usize, ya = in(reg) ya, options(nostack)
                    );
                    if ly.nt == 2 {
                        asm!(
                            "tilezero tmm1",
                            "tdpbf16ps tmm1, tmm2, tmm5",
                            "tilestored [{ya} + {s}*1], tmm1",
                            s = in(reg) 64usize, ya = in(reg) ya.add(1024), options(nostack)
                        );
                    }
                    j += 1;
                }
            }
            if l + 1 < nl {
                // a pass of its own after the products (measured: interleaving it one pair
                // behind the products was no faster)
                to_next(y, ly, blocks, v);
            } else {
                to_out(y, ly, c, out, os);
            }
        }
    }
}

/// The hidden layer's C tiles of `blocks` blocks at `y` → the next layer's A tiles at `v`: per
/// sample row, `max(C + bias, 0)` (outputs past the layer forced to 0, so a 0·inf of a zero weight
/// never reaches the next layer) converted to bf16 (`vcvtne2ps2bf16`: round to nearest even)
/// as one 64-byte row.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn to_next(y: *const u8, ly: &Layer, blocks: usize, v: *mut u8) {
    let n0 = ly.out_dim.min(16);
    let n1 = ly.out_dim.saturating_sub(16);
    let m0: __mmask16 = ((1u32 << n0) - 1) as u16;
    let m1: __mmask16 = ((1u32 << n1) - 1) as u16;
    let z = _mm512_setzero_ps();
    // SAFETY: reads inside the C tiles of `blocks` blocks, writes inside their A tiles; the bias
    // array holds 32 values.
    unsafe {
        let b0 = _mm512_loadu_ps(ly.bias.as_ptr());
        let b1 = _mm512_loadu_ps(ly.bias.as_ptr().add(16));
        for j in 0..blocks {
            let c0 = y.add(2048 * j) as *const f32;
            let c1 = c0.add(256);
            let t = v.add(1024 * j);
            for s in 0..16 {
                let a = _mm512_max_ps(
                    _mm512_maskz_add_ps(m0, _mm512_load_ps(c0.add(16 * s)), b0),
                    z,
                );
                let b = if n1 > 0 {
                    _mm512_max_ps(
                        _mm512_maskz_add_ps(m1, _mm512_load_ps(c1.add(16 * s)), b1),
                        z,
                    )
                } else {
                    z
                };
                let h: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(b, a));
                _mm512_store_si512(t.add(64 * s) as *mut __m512i, h);
            }
        }
    }
}

/// The last layer's C tiles at `y` → output row `o` of sample `j` at `out[o * os + j]` (a column
/// of the C tile gathered per block, + bias).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn to_out(y: *const u8, ly: &Layer, c: usize, out: *mut f32, os: usize) {
    let col = _mm512_set_epi32(
        240, 224, 208, 192, 176, 160, 144, 128, 112, 96, 80, 64, 48, 32, 16, 0,
    );
    // SAFETY: the gathers read inside the C tiles of `c.div_ceil(16)` blocks; the masked stores
    // write the c values of each output row.
    unsafe {
        for j in 0..c.div_ceil(16) {
            let n = (c - 16 * j).min(16);
            let m: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
            for o in 0..ly.out_dim {
                let base = (y.add(2048 * j + 1024 * (o / 16)) as *const f32).add(o % 16);
                let g = _mm512_i32gather_ps::<4>(col, base);
                let r = _mm512_add_ps(g, _mm512_set1_ps(ly.bias[o]));
                _mm512_mask_storeu_ps(out.add(o * os + 16 * j), m, r);
            }
        }
    }
}

/// Converts `rows` f32 rows of `c` samples (stride `xs`) into A tiles: tile `j` row `s` = the
/// inputs of sample `16j + s` as bf16 (round to nearest even), zero past the inputs and past the
/// samples. Per block: the inputs in pairs across the 16 samples (`vcvtne2ps2bf16` and an
/// interleave), then a 16 × 16 transpose of the pairs.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn to_rows(x: *const f32, xs: usize, rows: usize, c: usize, v: *mut u8) {
    // interleave: result word 2i = low half word i (input 2r), 2i + 1 = high half word i (2r + 1)
    let idx = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    );
    let z = _mm512_setzero_ps();
    let pairs = rows.div_ceil(2);
    let blocks = c.div_ceil(16);
    // SAFETY: reads stay inside the `rows × c` input (masked tail), writes inside `blocks` tiles.
    unsafe {
        for j in 0..blocks {
            let n = (c - 16 * j).min(16);
            let m: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
            let mut p = [_mm512_setzero_si512(); 16];
            for (r, pr) in p.iter_mut().enumerate().take(pairs) {
                let a = _mm512_maskz_loadu_ps(m, x.add(2 * r * xs + 16 * j));
                let b = if 2 * r + 1 < rows {
                    _mm512_maskz_loadu_ps(m, x.add((2 * r + 1) * xs + 16 * j))
                } else {
                    z
                };
                let h: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(b, a));
                *pr = _mm512_permutexvar_epi16(idx, h);
            }
            if pairs <= 4 {
                // at most 8 inputs (the generator's 5): a 4 × 16 transpose, each row's 4 words
                // moved to the front of an otherwise zero row
                let (t0, t1) = (
                    _mm512_unpacklo_epi32(p[0], p[1]),
                    _mm512_unpackhi_epi32(p[0], p[1]),
                );
                let (t2, t3) = (
                    _mm512_unpacklo_epi32(p[2], p[3]),
                    _mm512_unpackhi_epi32(p[2], p[3]),
                );
                // u[e] lane L = row 4L + e
                let u = [
                    _mm512_unpacklo_epi64(t0, t2),
                    _mm512_unpackhi_epi64(t0, t2),
                    _mm512_unpacklo_epi64(t1, t3),
                    _mm512_unpackhi_epi64(t1, t3),
                ];
                for s in 0..16 {
                    let l = (4 * (s / 4)) as i32;
                    let idx = _mm512_set_epi32(
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        l + 3,
                        l + 2,
                        l + 1,
                        l,
                    );
                    let row = _mm512_maskz_permutexvar_epi32(0x000f, idx, u[s % 4]);
                    _mm512_store_si512(v.add(1024 * j + 64 * s) as *mut __m512i, row);
                }
                continue;
            }
            let t = transpose16(p);
            for (s, row) in t.iter().enumerate() {
                _mm512_store_si512(v.add(1024 * j + 64 * s) as *mut __m512i, *row);
            }
        }
    }
}

/// The 16 × 16 transpose of 32-bit elements: `out[c]` lane `r` = `r_in[r]` lane `c`.
#[target_feature(enable = "avx512f")]
fn transpose16(r: [__m512i; 16]) -> [__m512i; 16] {
    let mut t = [_mm512_setzero_si512(); 16];
    for i in 0..8 {
        // per 128-bit lane: (r[2i][0], r[2i+1][0], r[2i][1], r[2i+1][1]) and elements 2, 3
        t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
    }
    let mut u = [_mm512_setzero_si512(); 16];
    for g in 0..4 {
        // u[4g + e] lane L = rows 4g..4g+4, element 4L + e
        let (a, b) = (t[4 * g], t[4 * g + 2]);
        let (c, d) = (t[4 * g + 1], t[4 * g + 3]);
        u[4 * g] = _mm512_unpacklo_epi64(a, b);
        u[4 * g + 1] = _mm512_unpackhi_epi64(a, b);
        u[4 * g + 2] = _mm512_unpacklo_epi64(c, d);
        u[4 * g + 3] = _mm512_unpackhi_epi64(c, d);
    }
    let mut o = [_mm512_setzero_si512(); 16];
    for e in 0..4 {
        // lanes 0/2 and 1/3 of row groups (0, 1) and (2, 3)
        let v0 = _mm512_shuffle_i32x4::<0x88>(u[e], u[4 + e]);
        let w0 = _mm512_shuffle_i32x4::<0xdd>(u[e], u[4 + e]);
        let v1 = _mm512_shuffle_i32x4::<0x88>(u[8 + e], u[12 + e]);
        let w1 = _mm512_shuffle_i32x4::<0xdd>(u[8 + e], u[12 + e]);
        o[e] = _mm512_shuffle_i32x4::<0x88>(v0, v1);
        o[8 + e] = _mm512_shuffle_i32x4::<0xdd>(v0, v1);
        o[4 + e] = _mm512_shuffle_i32x4::<0x88>(w0, w1);
        o[12 + e] = _mm512_shuffle_i32x4::<0xdd>(w0, w1);
    }
    o
}

/// Runs `net` (packed from a network of the same shape as `m`) through [`run`] with slices.
/// Panics if the slices are too short.
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_slices(
    net: &Net,
    m: &Mlp,
    x: &[f32],
    xs: usize,
    out: &mut [f32],
    os: usize,
    c: usize,
    buf: &mut Buf,
) {
    assert!(net.same_shape(m), "packed network of another shape");
    assert!(enable(), "AMX is not available on this CPU");
    super::check_rows(x, net.in_dim(), xs, c, "input");
    super::check_rows(out, net.out_dim(), os, c, "output");
    // SAFETY: AMX enabled (asserted), rows checked.
    unsafe { run(net, x.as_ptr(), xs, c, out.as_mut_ptr(), os, buf) }
}

/// Runs `net` on `c` samples whose first-layer input is already in B-tile form (`input[j]` = the
/// tile of samples `16j..16j + 16`, see [`Tile`]; inputs past the network's are ignored because
/// their weights are zero), output row `o` of sample `j` at `out[o * os + j]`. The caller prepares
/// the network once ([`Net::new`]) and the tiles in its own layout (e.g. a gather that writes
/// bf16 pairs straight into them), so nothing is converted or looked up per call. Panics if AMX is
/// unavailable, `c > buf`'s size, or the slices are too short.
pub fn run_tiles(net: &Net, input: &[Tile], c: usize, out: &mut [f32], os: usize, buf: &mut Buf) {
    assert!(enable(), "AMX is not available on this CPU");
    assert!(c <= buf.tile, "{c} samples in AMX buffers of {}", buf.tile);
    assert!(
        input.len() >= c.div_ceil(16),
        "{} input tiles for {c} samples",
        input.len()
    );
    super::check_rows(out, net.out_dim(), os, c, "output");
    if c == 0 {
        return;
    }
    // SAFETY: AMX enabled (asserted; it implies AVX-512F/BW/BF16), tiles and rows checked.
    unsafe {
        run_from(
            net,
            input.as_ptr() as *const u8,
            c,
            out.as_mut_ptr(),
            os,
            buf,
        )
    }
}

/// Peak `tdpbf16ps` throughput of one core in GFLOP/s: 4 independent 16×16×32 products per
/// iteration (16384 FLOP each) on zero tiles, `iters` iterations.
///
/// # Safety
/// [`enable`] returned true.
pub(crate) unsafe fn peak(iters: u64) {
    // SAFETY: AMX enabled (caller); the tiles only hold zeros loaded from `z`.
    unsafe {
        configure();
        let z = ZERO;
        asm!(
            "tileloadd tmm4, [{z} + {s}*1]",
            "tileloadd tmm5, [{z} + {s}*1]",
            "tileloadd tmm6, [{z} + {s}*1]",
            "tileloadd tmm7, [{z} + {s}*1]",
            "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3",
            z = in(reg) z.0.as_ptr(), s = in(reg) 64usize, options(nostack)
        );
        for _ in 0..iters {
            asm!(
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                options(nostack, nomem)
            );
        }
    }
}

/// The scalar model of the AMX arithmetic (bf16 inputs, weights and hidden activations, sums in
/// f64): what the kernel computes up to the TMUL's f32 summation. For tests and error studies.
pub fn emulate(m: &Mlp, x: &[f32]) -> Vec<f32> {
    let r = |v: f32| from_bf16(bf16(v));
    let mut a: Vec<f32> = x.iter().map(|&v| r(v)).collect();
    let nl = m.layers.len();
    for (l, d) in m.layers.iter().enumerate() {
        let y: Vec<f32> = (0..d.out_dim)
            .map(|o| {
                let s: f64 = a
                    .iter()
                    .enumerate()
                    .map(|(i, &ai)| r(d.weight(o, i)) as f64 * ai as f64)
                    .sum::<f64>()
                    + d.b[o] as f64;
                if l + 1 < nl {
                    r((s as f32).max(0.0))
                } else {
                    s as f32
                }
            })
            .collect();
        a = y;
    }
    a
}
