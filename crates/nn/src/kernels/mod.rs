//! Batched MLP forward passes over feature-major (structure-of-arrays) data.
//!
//! Layout: `x[f * n + s]` is feature `f` of sample `s` (and likewise for outputs). A batch is processed
//! in tiles of [`Scratch::tile`] samples so the hidden activations of a tile (≤ 30 × tile floats per
//! buffer) stay in L1/L2. Each layer is a register-blocked kernel: for a block of `OB` output neurons ×
//! `SB` vectors of samples it keeps `OB·SB` accumulators in registers, broadcasts one weight at a time
//! and streams the input rows; bias initialises the accumulators and ReLU is applied before the store.
//!
//! Dispatch ([`Isa`]): AVX-512F (16 lanes, up to 6 outputs × 4 vectors, every output block per
//! 64 samples), AVX2+FMA (8 lanes, 6 × 2, each output block over all the samples of the call before
//! the next: measured slightly faster in the advection) — one generic block over a lane trait
//! (`simd.rs`) — and a portable scalar path written as
//! `a * b + c` (never `f32::mul_add`, which is a libm call without the `fma` target feature). Tails use
//! masked loads/stores, so within one ISA every sample goes through exactly the same arithmetic
//! (`acc = b; acc = fma(w_i, x_i, acc)` for i = 0, 1, …) wherever it sits in a tile: the result of a
//! sample never depends on N, on the tiling or on the thread count. AVX-512 and AVX2 give the same
//! bits; the scalar path rounds twice per step (mul then add), so it differs in the last bits.
//!
//! The generator shape (5→15→5→2) has a fused kernel with every activation of a pass in registers
//! or a stack array: one vector of samples per pass on AVX-512, two on AVX2 (16 ymm registers: one
//! vector spills and its 15→5 layer is 5 latency-bound FMA chains; two give 10 chains and share each
//! weight broadcast). Its per-output arithmetic is the layered kernel's, so it gives the same bits.
//!
//! Execution ([`Exec`]): the path, and where the tiles run — on the calling thread with the
//! caller's [`Scratch`], or over the rayon pool with one scratch per worker thread. Outputs are cut
//! into disjoint per-tile slices (no shared raw pointers), so both give the same bits.

#[cfg(target_arch = "x86_64")]
pub mod amx;
mod simd;

use super::mlp::{Dense, Mlp};
use rayon::prelude::*;
use std::cell::RefCell;
use std::sync::OnceLock;

/// Default samples per tile (measured: see BENCHMARKS.md "Neural kernels").
pub const DEFAULT_TILE: usize = 128;

/// An instruction-set path of the kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Isa {
    /// Portable scalar code (the compiler may still vectorise it with the baseline SSE2).
    Scalar,
    /// AVX2 + FMA, 8 lanes.
    Avx2Fma,
    /// AVX-512F, 16 lanes.
    Avx512,
    /// AMX-BF16 tiles (bf16 weights and activations, f32 sums) for networks whose layers are at
    /// most [`amx::MAX_DIM`] wide; any other network, and training, run the AVX-512 f32 path.
    Amx,
}

impl Isa {
    /// The best path this CPU supports (detected once).
    pub fn detect() -> Isa {
        static BEST: OnceLock<Isa> = OnceLock::new();
        *BEST.get_or_init(|| {
            if Isa::Avx512.is_available() {
                Isa::Avx512
            } else if Isa::Avx2Fma.is_available() {
                Isa::Avx2Fma
            } else {
                Isa::Scalar
            }
        })
    }

    /// Whether this CPU can run the path.
    pub fn is_available(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => amx::enable(),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Every path this CPU supports, scalar first.
    pub fn available() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_available()).collect()
    }

    /// Every path, scalar first.
    pub const ALL: [Isa; 4] = [Isa::Scalar, Isa::Avx2Fma, Isa::Avx512, Isa::Amx];

    /// Tests that loop over [`Isa::available`] check only this CPU's paths: name the others
    /// loudly on behalf of `test` ([`fireflakes_base::skipped`]), never a quiet pass. Returns
    /// the paths not run.
    #[doc(hidden)]
    pub fn name_the_paths_not_run(test: &str) -> Vec<Isa> {
        let missing: Vec<Isa> = Isa::ALL.into_iter().filter(|i| !i.is_available()).collect();
        if !missing.is_empty() {
            let names: Vec<&str> = missing.iter().map(|i| i.name()).collect();
            let ran: Vec<&str> = Isa::available().iter().map(|i| i.name()).collect();
            fireflakes_base::skipped(
                test,
                &format!(
                    "this CPU cannot run the {} path(s): checked only {}",
                    names.join(", "),
                    ran.join(", ")
                ),
            );
        }
        missing
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2Fma => "avx2+fma",
            Isa::Avx512 => "avx512f",
            Isa::Amx => "amx-bf16",
        }
    }

    /// The f32 path this one uses for everything but the AMX networks (itself for the f32 paths).
    pub fn f32_path(self) -> Isa {
        match self {
            Isa::Amx => Isa::Avx512,
            i => i,
        }
    }

    /// Whether results are bf16 (not bit-identical to the f32 paths).
    pub fn is_bf16(self) -> bool {
        self == Isa::Amx
    }

    /// f32 lanes per vector.
    pub fn lanes(self) -> usize {
        match self {
            Isa::Scalar => 1,
            Isa::Avx2Fma => 8,
            Isa::Avx512 | Isa::Amx => 16,
        }
    }

    fn assert_available(self) {
        assert!(
            self.is_available(),
            "{} is not available on this CPU",
            self.name()
        );
    }
}

/// The kernel choice of a run (`--kernel`): which path the velocity modifier runs on. The
/// generator (births) always runs on the f32 path of the choice, so births never depend on bf16.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Kernel {
    /// AMX-BF16 when the CPU and the OS allow it, else the best f32 path.
    #[default]
    Auto,
    /// AMX-BF16 (an error where it is unavailable).
    Amx,
    /// The best f32 path (AVX-512 or AVX2+FMA, bit-identical to each other; scalar without FMA).
    F32,
    /// The portable scalar reference.
    Scalar,
}

fireflakes_base::choices!(Kernel {
    Auto = "auto": "AMX-BF16 where the CPU and OS allow it, else f32",
    Amx = "amx": "AMX-BF16 tiles (bf16 weights/activations, f32 sums; bits specific to the CPU model)",
    F32 = "f32": "AVX-512 or AVX2+FMA f32 (the same bits on every x86-64 CPU with FMA)",
    Scalar = "scalar": "the portable scalar reference"
});

impl Kernel {
    /// The path this choice runs on this CPU, or why it cannot run (for [`Kernel::Amx`]).
    pub fn resolve(self) -> std::result::Result<Isa, String> {
        match self {
            Kernel::Auto if Isa::Amx.is_available() => Ok(Isa::Amx),
            Kernel::Auto | Kernel::F32 => Ok(Isa::detect()),
            Kernel::Scalar => Ok(Isa::Scalar),
            Kernel::Amx if Isa::Amx.is_available() => Ok(Isa::Amx),
            Kernel::Amx => Err(
                "AMX-BF16 is not available here (needs CPUID AMX-BF16 and AMX-TILE, AVX-512 BF16, \
                 the OS's XTILEDATA state and Linux's arch_prctl permission)"
                    .into(),
            ),
        }
    }

    /// The name a resolved path is recorded under (run key, checkpoint, stats): `amx`, `f32` or
    /// `scalar` (AVX-512 and AVX2+FMA give the same bits, so both are `f32`).
    pub fn recorded(isa: Isa) -> &'static str {
        match isa {
            Isa::Amx => "amx",
            Isa::Avx512 | Isa::Avx2Fma => "f32",
            Isa::Scalar => "scalar",
        }
    }
}

/// Activation buffers for one tile, kept by the caller and reused (no allocation per call).
///
/// `x` receives a prepared input tile (e.g. normalised features), `o` a tile of outputs; `a` and `b`
/// hold hidden activations in ping-pong. All are `width × tile`, row `f` at `f * tile`.
#[derive(Clone, Debug)]
pub struct Scratch {
    tile: usize,
    width: usize,
    x: Vec<f32>,
    o: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    /// The AMX path's buffers (made on first use).
    #[cfg(target_arch = "x86_64")]
    amx: Option<amx::Buf>,
}

impl Scratch {
    /// Buffers for networks no wider than `max_width`, `tile` samples per tile (rounded up to 16).
    pub fn new(max_width: usize, tile: usize) -> Self {
        let tile = tile.max(16).div_ceil(16) * 16;
        let len = max_width * tile;
        Scratch {
            tile,
            width: max_width,
            x: vec![0.0; len],
            o: vec![0.0; len],
            a: vec![0.0; len],
            b: vec![0.0; len],
            #[cfg(target_arch = "x86_64")]
            amx: None,
        }
    }

    /// Buffers sized for `mlp` with the default tile.
    pub fn for_mlp(mlp: &Mlp) -> Self {
        Self::new(mlp.max_width(), DEFAULT_TILE)
    }

    /// Samples per tile.
    pub fn tile(&self) -> usize {
        self.tile
    }

    /// Grows the buffers if a network wider than they were made for comes along (allocates only then).
    pub fn ensure(&mut self, max_width: usize) {
        if max_width > self.width {
            *self = Scratch::new(max_width, self.tile);
        }
    }

    /// The input tile (`width × tile`, row stride [`Scratch::tile`]) that [`Scratch::run`] reads.
    pub fn input(&mut self) -> &mut [f32] {
        &mut self.x
    }

    /// The output tile of the last [`Scratch::run`] (row stride [`Scratch::tile`]).
    pub fn output(&self) -> &[f32] {
        &self.o
    }

    /// Runs `mlp` on `c ≤ tile` samples whose inputs are in [`Scratch::input`], or, with
    /// `src = Some((x, stride))`, in the rows of `x` (`x[f * stride + j]` for sample `j`). The outputs
    /// land in [`Scratch::output`].
    /// Panics if `mlp` is wider than the scratch ([`Scratch::ensure`] first) or `c > tile`.
    pub fn run(&mut self, isa: Isa, mlp: &Mlp, src: Option<(&[f32], usize)>, c: usize) {
        self.run_to(isa, mlp, src, None, c)
    }

    /// [`Scratch::run`] with the outputs written to the rows of `dst = (y, stride)` instead of
    /// [`Scratch::output`] when given.
    #[inline]
    pub fn run_to(
        &mut self,
        isa: Isa,
        mlp: &Mlp,
        src: Option<(&[f32], usize)>,
        dst: Option<(&mut [f32], usize)>,
        c: usize,
    ) {
        #[cfg(target_arch = "x86_64")]
        let net = if isa == Isa::Amx {
            amx::packed(mlp)
        } else {
            None
        };
        #[cfg(target_arch = "x86_64")]
        let net = net.as_deref();
        #[cfg(not(target_arch = "x86_64"))]
        let net = None;
        self.run_with(isa, mlp, net, src, dst, c)
    }

    /// [`Scratch::run_to`] with the AMX form of `mlp` given (`isa == Amx` and `net` = Some) or
    /// not (the f32 path of `isa`).
    #[inline]
    pub(crate) fn run_with(
        &mut self,
        isa: Isa,
        mlp: &Mlp,
        net: Option<&Packed>,
        src: Option<(&[f32], usize)>,
        dst: Option<(&mut [f32], usize)>,
        c: usize,
    ) {
        assert!(
            mlp.max_width() <= self.width,
            "a network of width {} in a scratch of width {}",
            mlp.max_width(),
            self.width
        );
        assert!(c <= self.tile, "{c} samples in a tile of {}", self.tile);
        let Scratch {
            tile, x, o, a, b, ..
        } = self;
        let (inp, is) = src.unwrap_or((&x[..], *tile));
        let (out, os) = dst.unwrap_or((&mut o[..], *tile));
        #[cfg(target_arch = "x86_64")]
        if let (Isa::Amx, Some(net)) = (isa, net) {
            let buf = self.amx.get_or_insert_with(|| amx::Buf::new(*tile));
            amx::run_slices(net, mlp, inp, is, out, os, c, buf);
            return;
        }
        let _ = net;
        run_layers(isa.f32_path(), mlp, inp, is, out, os, c, a, b, *tile);
    }
}

/// A network in the form the AMX path runs (a placeholder type off x86-64).
#[cfg(target_arch = "x86_64")]
pub(crate) type Packed = amx::Net;
#[cfg(not(target_arch = "x86_64"))]
pub(crate) enum Packed {}

/// The AMX form of `mlp` when `isa` is [`Isa::Amx`] and the network fits (this thread's cache).
#[cfg(target_arch = "x86_64")]
pub(crate) fn packed_for(isa: Isa, mlp: &Mlp) -> Option<std::sync::Arc<Packed>> {
    if isa == Isa::Amx {
        amx::packed(mlp)
    } else {
        None
    }
}

#[cfg(not(target_arch = "x86_64"))]
pub(crate) fn packed_for(_: Isa, _: &Mlp) -> Option<std::sync::Arc<Packed>> {
    None
}

/// Where the tiles of a batched call run.
#[derive(Debug)]
pub enum Threads<'a> {
    /// On the calling thread, with this scratch (its tile size is the tile).
    Caller(&'a mut Scratch),
    /// Spread over the current rayon pool in tiles of [`DEFAULT_TILE`], one reused scratch per
    /// worker thread.
    Pool,
}

/// The execution context of inference: the kernel path and where the tiles run. Results do not
/// depend on the threads (every sample goes through the same arithmetic wherever it runs), only on
/// the path.
#[derive(Debug)]
pub struct Exec<'a> {
    pub isa: Isa,
    pub threads: Threads<'a>,
}

impl<'a> Exec<'a> {
    /// The best path, on the calling thread with `scratch`.
    pub fn caller(scratch: &'a mut Scratch) -> Self {
        Exec {
            isa: Isa::detect(),
            threads: Threads::Caller(scratch),
        }
    }

    /// The best path, over the rayon pool.
    pub fn pool() -> Exec<'static> {
        Exec {
            isa: Isa::detect(),
            threads: Threads::Pool,
        }
    }

    /// The same context with another path (panics if this CPU lacks it).
    pub fn with_isa(self, isa: Isa) -> Self {
        isa.assert_available();
        Exec { isa, ..self }
    }

    /// Runs `n` samples in tiles: `tile(scratch, t0, c, None)` leaves the outputs of samples
    /// `t0..t0+c` in `scratch.output()`; then `post(k, output, tile, dst)` writes output row `k` of
    /// the tile into `dst` (`c` values: row `k` of `out`, row stride `n`, columns `t0..t0+c`).
    /// `out` holds `rows × n` values. With `direct` (outputs need no post-processing) and on the
    /// calling thread, `tile` gets `Some((&mut out[t0..], n))` to write into instead and `post`
    /// is not called.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn drive<T, P>(
        &mut self,
        n: usize,
        width: usize,
        rows: usize,
        out: &mut [f32],
        direct: bool,
        tile: T,
        post: P,
    ) where
        T: Fn(&mut Scratch, usize, usize, Option<(&mut [f32], usize)>) + Sync,
        P: Fn(usize, &[f32], usize, &mut [f32]) + Sync,
    {
        assert!(
            out.len() >= rows * n,
            "output has {} values, need {rows}×{n}",
            out.len()
        );
        if n == 0 {
            return;
        }
        match &mut self.threads {
            Threads::Caller(sc) => {
                sc.ensure(width);
                let t = sc.tile();
                let mut t0 = 0;
                while t0 < n {
                    let c = t.min(n - t0);
                    if direct {
                        tile(sc, t0, c, Some((&mut out[t0..], n)));
                    } else {
                        tile(sc, t0, c, None);
                        for k in 0..rows {
                            post(k, sc.output(), t, &mut out[k * n + t0..k * n + t0 + c]);
                        }
                    }
                    t0 += c;
                }
            }
            Threads::Pool => {
                let t = DEFAULT_TILE;
                // column k of the tiles: tile j owns out[r * n + j*t ..][..c] of every row r
                let mut cols: Vec<Vec<&mut [f32]>> = (0..n.div_ceil(t))
                    .map(|_| Vec::with_capacity(rows))
                    .collect();
                for row in out[..rows * n].chunks_mut(n) {
                    for (j, c) in row.chunks_mut(t).enumerate() {
                        cols[j].push(c);
                    }
                }
                cols.into_par_iter().enumerate().for_each(|(j, mut dst)| {
                    with_thread_scratch(width, |sc| {
                        let t0 = j * t;
                        let c = t.min(n - t0);
                        tile(sc, t0, c, None);
                        for (k, d) in dst.iter_mut().enumerate() {
                            post(k, sc.output(), sc.tile(), d);
                        }
                    })
                });
            }
        }
    }
}

/// Checks the slice lengths of a batched call.
fn check_io(mlp: &Mlp, x: &[f32], n: usize, out: &[f32]) {
    assert!(
        x.len() >= mlp.in_dim() * n,
        "input has {} values, need {}×{}",
        x.len(),
        mlp.in_dim(),
        n
    );
    assert!(
        out.len() >= mlp.out_dim() * n,
        "output has {} values, need {}×{}",
        out.len(),
        mlp.out_dim(),
        n
    );
}

/// Forward `n` feature-major samples through `mlp`: `out[o * n + s]`. Panics if the path is not
/// available or the slices are too short for `n` samples.
pub fn forward(mlp: &Mlp, x: &[f32], n: usize, out: &mut [f32], exec: &mut Exec) {
    exec.isa.assert_available();
    check_io(mlp, x, n, out);
    let isa = exec.isa;
    let ni = mlp.in_dim();
    let net = packed_for(isa, mlp);
    exec.drive(
        n,
        mlp.max_width(),
        mlp.out_dim(),
        out,
        true,
        |sc, t0, c, dst| {
            prefetch_ahead(x, n, ni, t0, sc.tile());
            sc.run_with(isa, mlp, net.as_deref(), Some((&x[t0..], n)), dst, c);
        },
        |k, o, t, dst| dst.copy_from_slice(&o[k * t..k * t + dst.len()]),
    );
}

/// Samples ahead of the current tile that `prefetch_ahead` fetches (measured: BENCHMARKS.md).
pub const PREFETCH_DISTANCE: usize = 512;

/// Prefetches the tile of width `t` that starts [`PREFETCH_DISTANCE`] samples after `t0`.
#[inline]
pub(crate) fn prefetch_ahead(x: &[f32], n: usize, rows: usize, t0: usize, t: usize) {
    let p = t0 + PREFETCH_DISTANCE.max(t);
    if p < n {
        prefetch_cols(x, n, rows, p, t.min(n - p));
    }
}

/// Software prefetch of columns `t0..t0+c` of `rows` feature rows (row stride `n`) into L2: a tile
/// reads `in_dim` streams far apart, more than the hardware prefetchers follow.
#[inline]
pub(crate) fn prefetch_cols(x: &[f32], n: usize, rows: usize, t0: usize, c: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
        for f in 0..rows {
            let row = &x[f * n + t0..f * n + t0 + c];
            for k in (0..c).step_by(16) {
                // SAFETY: prefetching an address inside the slice (prefetch never faults anyway).
                unsafe { _mm_prefetch::<_MM_HINT_T1>(row[k..].as_ptr() as *const i8) };
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (x, n, rows, t0, c);
}

thread_local! {
    static TLS_SCRATCH: RefCell<Option<Scratch>> = const { RefCell::new(None) };
}

/// Runs `f` with this thread's reusable scratch (created once per thread with [`DEFAULT_TILE`],
/// grown if needed).
pub fn with_thread_scratch<R>(max_width: usize, f: impl FnOnce(&mut Scratch) -> R) -> R {
    TLS_SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        let s = s.get_or_insert_with(|| Scratch::new(max_width, DEFAULT_TILE));
        s.ensure(max_width);
        f(s)
    })
}

/// All layers of `mlp` on `c` samples: input rows `x[f * xs ..]`, output rows `out[o * os ..]`,
/// hidden activations ping-pong in `a`/`b` with row stride `ts`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn run_layers(
    isa: Isa,
    mlp: &Mlp,
    x: &[f32],
    xs: usize,
    out: &mut [f32],
    os: usize,
    c: usize,
    a: &mut [f32],
    b: &mut [f32],
    ts: usize,
) {
    if c == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if isa != Isa::Scalar && is_generator_shape(mlp) {
        let isa = isa.f32_path();
        check_rows(x, mlp.in_dim(), xs, c, "input");
        check_rows(out, mlp.out_dim(), os, c, "output");
        let (x, out) = (x.as_ptr(), out.as_mut_ptr());
        // SAFETY: the path is available (the caller's context), rows checked, distinct slices.
        unsafe {
            if isa == Isa::Avx512 {
                simd::fused_generator_avx512(mlp, x, xs, out, os, c)
            } else {
                simd::fused_generator_avx2(mlp, x, xs, out, os, c)
            }
        };
        return;
    }
    let nl = mlp.layers.len();
    let (mut a, mut b) = (a, b);
    for (l, d) in mlp.layers.iter().enumerate() {
        let last = l + 1 == nl;
        match (l, last) {
            (0, true) => layer(isa, d, x, xs, out, os, c, false),
            (0, false) => layer(isa, d, x, xs, a, ts, c, true),
            (_, true) => layer(isa, d, a, ts, out, os, c, false),
            (_, false) => {
                layer(isa, d, a, ts, b, ts, c, true);
                std::mem::swap(&mut a, &mut b);
            }
        }
    }
}

/// Whether `mlp` is 5→15→5→2 (the generator), which has a register-resident fused kernel.
#[inline]
fn is_generator_shape(mlp: &Mlp) -> bool {
    mlp.layers.len() == 3
        && mlp.layers[0].in_dim == 5
        && mlp.layers[0].out_dim == 15
        && mlp.layers[1].out_dim == 5
        && mlp.layers[2].out_dim == 2
}

#[inline]
fn check_rows(v: &[f32], rows: usize, stride: usize, width: usize, what: &str) {
    assert!(
        width <= stride || rows <= 1,
        "{what}: {width} columns in rows of stride {stride}"
    );
    assert!(
        rows == 0 || v.len() >= (rows - 1) * stride + width,
        "{what}: {} values for {rows} rows of stride {stride} and {width} columns",
        v.len()
    );
}

/// One dense layer `y = act(W·x + b)` on `width` samples: input row `i` at `x[i * xs ..]`, output
/// row `o` at `y[o * ys ..]`. Panics if a slice is too short or the path unavailable.
#[allow(clippy::too_many_arguments)]
#[inline]
pub(crate) fn layer(
    isa: Isa,
    d: &Dense,
    x: &[f32],
    xs: usize,
    y: &mut [f32],
    ys: usize,
    width: usize,
    relu: bool,
) {
    check_rows(x, d.in_dim, xs, width, "layer input");
    check_rows(y, d.out_dim, ys, width, "layer output");
    if width == 0 {
        return;
    }
    match isa.f32_path() {
        // SAFETY: the rows are checked above, x and y are distinct borrows, and the path was
        // checked available when the execution context was made.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe {
            simd::layer_avx512(d, x.as_ptr(), xs, y.as_mut_ptr(), ys, width, relu)
        },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => unsafe {
            simd::layer_avx2(d, x.as_ptr(), xs, y.as_mut_ptr(), ys, width, relu)
        },
        _ => layer_scalar(d, x, xs, y, ys, width, relu),
    }
}

/// Dot product of two equal-length rows (training's weight gradients). Fixed summation order for a
/// given ISA and length.
#[inline]
pub(crate) fn dot(isa: Isa, a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    match isa.f32_path() {
        // SAFETY: the path was checked available by the caller's dispatch; n ≤ both lengths.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { simd::dot_avx512(a.as_ptr(), b.as_ptr(), n) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => unsafe { simd::dot_avx2(a.as_ptr(), b.as_ptr(), n) },
        _ => dot_scalar(&a[..n], &b[..n]),
    }
}

fn dot_scalar(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let n8 = a.len() / 8 * 8;
    for (ca, cb) in a[..n8].chunks_exact(8).zip(b[..n8].chunks_exact(8)) {
        for k in 0..8 {
            acc[k] += ca[k] * cb[k];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in a[n8..].iter().zip(&b[n8..]) {
        s += x * y;
    }
    s
}

/// The portable reference: per output row, start from the bias and add `w·x` input by input.
#[allow(clippy::too_many_arguments)]
fn layer_scalar(
    d: &Dense,
    x: &[f32],
    xs: usize,
    y: &mut [f32],
    ys: usize,
    width: usize,
    relu: bool,
) {
    let ni = d.in_dim;
    for o in 0..d.out_dim {
        let yr = &mut y[o * ys..o * ys + width];
        yr.fill(d.b[o]);
        for i in 0..ni {
            let wv = d.w[o * ni + i];
            let xr = &x[i * xs..i * xs + width];
            for (yv, &xv) in yr.iter_mut().zip(xr) {
                *yv += wv * xv; // two roundings (mul, add): no FMA contraction in Rust
            }
        }
        if relu {
            for v in yr.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }
}

/// Scalar `a * m + c` (mul + add: 2 FLOPs) on 12 independent accumulators.
fn peak_scalar(iters: u64) -> f32 {
    let mut acc = [1.0f32; 12];
    for (k, a) in acc.iter_mut().enumerate() {
        *a += k as f32 * 1e-3;
    }
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = *a * 0.999_999 + 1e-6;
            // an empty asm block that only claims to modify the register keeps the chain opaque
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the block has no instructions.
            unsafe {
                std::arch::asm!("/* {0} */", inout(xmm_reg) * a, options(nomem, nostack))
            };
            #[cfg(not(target_arch = "x86_64"))]
            {
                *a = std::hint::black_box(*a);
            }
        }
    }
    acc.iter().sum()
}

/// Single-core FMA peak of `isa` in GFLOP/s (an FMA counts 2 FLOPs), measured with a register-only
/// loop of 12 independent vector accumulators (AMX: 4 independent `tdpbf16ps` of 16×16×32 bf16
/// products, 16384 FLOP each) (best of runs of ≥ 5 ms over ≥ 0.3 s: the best run is
/// the one least disturbed by other processes).
pub fn fma_peak_gflops_isa(isa: Isa) -> f64 {
    isa.assert_available();
    let run = |iters: u64| -> f64 {
        let t = std::time::Instant::now();
        let iters = std::hint::black_box(iters);
        let r: f32 = match isa {
            // SAFETY: the path is available (asserted above).
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => unsafe {
                amx::peak(iters);
                0.0
            },
            // SAFETY: the path is available (asserted above).
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { simd::peak_avx512(iters) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => unsafe { simd::peak_avx2(iters) },
            _ => peak_scalar(iters),
        };
        std::hint::black_box(r);
        let flops = if isa == Isa::Amx {
            4.0 * 16384.0 * iters as f64
        } else {
            2.0 * 12.0 * isa.lanes() as f64 * iters as f64
        };
        flops / t.elapsed().as_secs_f64() / 1e9
    };
    // calibrate runs to ≥ 5 ms, then keep the best of runs over ≥ 0.3 s (like
    // `measure_forward_gflops`): on a shared machine the best run is the least disturbed one
    let mut iters = 1u64 << 14;
    loop {
        let t = std::time::Instant::now();
        run(iters);
        if t.elapsed().as_secs_f64() > 0.005 || iters > 1 << 32 {
            break;
        }
        iters *= 2;
    }
    let start = std::time::Instant::now();
    let mut best = 0.0f64;
    let mut runs = 0;
    while runs < 10 || start.elapsed().as_secs_f64() < 0.3 {
        best = best.max(run(iters));
        runs += 1;
    }
    best
}

/// Single-core FMA peak of the best available path in GFLOP/s (see [`fma_peak_gflops_isa`]).
pub fn fma_peak_gflops() -> f64 {
    fma_peak_gflops_isa(Isa::detect())
}

/// Measured single-thread throughput (GFLOP/s, as [`measure_forward_gflops`]) of `mlp` on the
/// AMX path fed with ready A tiles ([`amx::run_tiles`], calls of 128 samples: the neural
/// advector's gathered-tile form), `n` random samples; `None` without AMX or for a network the
/// path does not run.
pub fn measure_tiles_gflops(mlp: &Mlp, n: usize, min_seconds: f64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if !amx::enable() {
            return None;
        }
        let net = amx::Net::new(mlp)?;
        let n = n.div_ceil(16) * 16;
        let mut c =
            fireflakes_base::rng::Counter::new(0, 0, 1, fireflakes_base::rng::Stream::Training);
        let mut tiles = vec![amx::Tile::ZERO; n / 16];
        for t in &mut tiles {
            for row in t.rows_mut() {
                for (w, word) in row.iter_mut().enumerate() {
                    *word = (0..4)
                        .filter(|q| 4 * w + q < mlp.in_dim())
                        .map(|q| (amx::bf16(c.normal()) as u64) << (16 * q))
                        .fold(0, |a, b| a | b);
                }
            }
        }
        const CALL: usize = 128;
        let mut buf = amx::Buf::new(CALL);
        let mut out = vec![0.0f32; mlp.out_dim() * n];
        let mut run = || {
            let mut t0 = 0;
            while t0 < n {
                let m = (n - t0).min(CALL);
                amx::run_tiles(&net, &tiles[t0 / 16..], m, &mut out[t0..], n, &mut buf);
                t0 += m;
            }
        };
        run(); // warm up
        let start = std::time::Instant::now();
        let mut best = f64::INFINITY;
        let mut runs = 0;
        while runs < 3 || start.elapsed().as_secs_f64() < min_seconds {
            let t = std::time::Instant::now();
            run();
            best = best.min(t.elapsed().as_secs_f64());
            runs += 1;
        }
        std::hint::black_box(&out);
        Some(2.0 * mlp.macs() as f64 * n as f64 / best / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (mlp, n, min_seconds);
        None
    }
}

/// Measured single-thread forward throughput of `mlp` with `isa` on `n` random feature-major samples:
/// GFLOP/s = 2·Σ(in·out)·n / t, best of repeated runs over at least `min_seconds`. For the `bench`
/// command (next to [`fma_peak_gflops`]) and the benches.
pub fn measure_forward_gflops(isa: Isa, mlp: &Mlp, n: usize, min_seconds: f64) -> f64 {
    let mut c = fireflakes_base::rng::Counter::new(0, 0, 0, fireflakes_base::rng::Stream::Training);
    let x: Vec<f32> = (0..mlp.in_dim() * n).map(|_| c.normal()).collect();
    let mut out = vec![0.0f32; mlp.out_dim() * n];
    let mut sc = Scratch::for_mlp(mlp);
    let mut exec = Exec::caller(&mut sc).with_isa(isa);
    forward(mlp, &x, n, &mut out, &mut exec); // warm up
    let start = std::time::Instant::now();
    let mut best = f64::INFINITY;
    let mut runs = 0;
    while runs < 3 || start.elapsed().as_secs_f64() < min_seconds {
        let t = std::time::Instant::now();
        forward(mlp, &x, n, &mut out, &mut exec);
        best = best.min(t.elapsed().as_secs_f64());
        runs += 1;
    }
    std::hint::black_box(&out);
    2.0 * mlp.macs() as f64 * n as f64 / best / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::rng::{Counter, Stream};

    /// The paths this CPU runs are the detected best and all below it, scalar always; the
    /// ones it cannot run are named (every test here that loops over `Isa::available()` skips
    /// them).
    #[test]
    fn the_kernel_paths_this_cpu_cannot_run_are_named() {
        let ran = Isa::available();
        assert_eq!(ran.first(), Some(&Isa::Scalar));
        assert!(ran.contains(&Isa::detect()), "{ran:?}");
        let missing =
            Isa::name_the_paths_not_run("the kernel tests that loop over Isa::available()");
        assert_eq!(ran.len() + missing.len(), Isa::ALL.len());
        assert!(missing.iter().all(|i| !ran.contains(i)));
        // a path's prerequisites: AMX needs the AVX-512 path, AVX-512 the AVX2 one
        if ran.contains(&Isa::Amx) {
            assert!(ran.contains(&Isa::Avx512));
        }
        if ran.contains(&Isa::Avx512) {
            assert!(ran.contains(&Isa::Avx2Fma));
        }
    }

    fn random_input(f: usize, n: usize, seed: u64) -> Vec<f32> {
        let mut c = Counter::new(seed, 0, 0, Stream::Training);
        (0..f * n).map(|_| c.normal() * 2.0).collect()
    }

    fn random_mlp(dims: &[usize], seed: u64) -> Mlp {
        let mut m = Mlp::he_init(dims, seed);
        let mut c = Counter::new(seed, 1, 1, Stream::Training);
        for l in &mut m.layers {
            for b in &mut l.b {
                *b = c.normal() * 0.3;
            }
        }
        m
    }

    /// Reference per sample through `Mlp::forward_one` (scalar, sample-major).
    fn reference(m: &Mlp, x: &[f32], n: usize) -> Vec<f32> {
        let (fi, fo) = (m.in_dim(), m.out_dim());
        let mut out = vec![0.0; fo * n];
        for s in 0..n {
            let xs: Vec<f32> = (0..fi).map(|f| x[f * n + s]).collect();
            let y = m.forward_one(&xs);
            for o in 0..fo {
                out[o * n + s] = y[o];
            }
        }
        out
    }

    #[test]
    fn scalar_kernel_equals_forward_one_bitwise() {
        for dims in [&[5usize, 15, 5, 2][..], &[24, 30, 24, 12, 3]] {
            let m = random_mlp(dims, 11);
            let n = 613;
            let x = random_input(dims[0], n, 5);
            let mut out = vec![0.0; m.out_dim() * n];
            let mut sc = Scratch::new(m.max_width(), 128);
            forward(
                &m,
                &x,
                n,
                &mut out,
                &mut Exec::caller(&mut sc).with_isa(Isa::Scalar),
            );
            assert_eq!(out, reference(&m, &x, n));
        }
    }

    #[test]
    fn every_simd_path_matches_scalar_for_odd_and_edge_sizes() {
        // Tolerance: |Δ| ≤ 1e-5·(1+|y|) (FMA single rounding vs mul+add double rounding through
        // up to four layers).
        for dims in [&[5usize, 15, 5, 2][..], &[24, 30, 24, 12, 3], &[3, 7, 1]] {
            let m = random_mlp(dims, 21);
            for n in [0usize, 1, 7, 15, 17, 33, 255, 257, 1000, 1031] {
                let x = random_input(dims[0], n, n as u64);
                let mut want = vec![0.0; m.out_dim() * n];
                let mut sc = Scratch::new(m.max_width(), 256);
                forward(
                    &m,
                    &x,
                    n,
                    &mut want,
                    &mut Exec::caller(&mut sc).with_isa(Isa::Scalar),
                );
                for isa in Isa::available().into_iter().filter(|i| !i.is_bf16()) {
                    let mut got = vec![f32::NAN; m.out_dim() * n];
                    forward(
                        &m,
                        &x,
                        n,
                        &mut got,
                        &mut Exec::caller(&mut sc).with_isa(isa),
                    );
                    for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                            "{} dims {dims:?} n {n} idx {k}: {g} vs {w}",
                            isa.name()
                        );
                    }
                    let mut par = vec![f32::NAN; m.out_dim() * n];
                    forward(&m, &x, n, &mut par, &mut Exec::pool().with_isa(isa));
                    assert_eq!(par, got, "{} forward_par differs from forward", isa.name());
                }
            }
        }
    }

    #[test]
    fn a_sample_result_does_not_depend_on_its_position_or_the_tile() {
        let m = random_mlp(&[24, 30, 24, 12, 3], 4);
        let n = 301;
        let x = random_input(24, n, 9);
        for isa in Isa::available() {
            let mut a = vec![0.0; 3 * n];
            let mut b = vec![0.0; 3 * n];
            forward(
                &m,
                &x,
                n,
                &mut a,
                &mut Exec::caller(&mut Scratch::new(30, 16)).with_isa(isa),
            );
            forward(
                &m,
                &x,
                n,
                &mut b,
                &mut Exec::caller(&mut Scratch::new(30, 512)).with_isa(isa),
            );
            assert_eq!(a, b, "{}", isa.name());
            // sample 300 alone (n = 1, masked tail) equals sample 300 inside the batch
            let one: Vec<f32> = (0..24).map(|f| x[f * n + 300]).collect();
            let mut y = vec![0.0; 3];
            forward(
                &m,
                &one,
                1,
                &mut y,
                &mut Exec::caller(&mut Scratch::new(30, 16)).with_isa(isa),
            );
            assert_eq!(
                y,
                vec![a[300], a[n + 300], a[2 * n + 300]],
                "{}",
                isa.name()
            );
        }
    }

    #[test]
    fn fused_generator_kernel_equals_the_layered_kernel_bitwise() {
        let m = random_mlp(&[5, 15, 5, 2], 8);
        for isa in Isa::available() {
            if isa == Isa::Scalar || isa.is_bf16() {
                continue;
            }
            for n in [
                1usize, 7, 8, 9, 15, 16, 17, 24, 25, 31, 32, 33, 127, 128, 129, 300,
            ] {
                let x = random_input(5, n, 40 + n as u64);
                let mut fused = vec![0.0; 2 * n];
                let mut sc = Scratch::for_mlp(&m);
                forward(
                    &m,
                    &x,
                    n,
                    &mut fused,
                    &mut Exec::caller(&mut sc).with_isa(isa),
                );
                let mut layered = vec![0.0; 2 * n];
                let (mut a, mut b) = (vec![0.0; 15 * n], vec![0.0; 15 * n]);
                layer(isa, &m.layers[0], &x, n, &mut a, n, n, true);
                layer(isa, &m.layers[1], &a, n, &mut b, n, n, true);
                layer(isa, &m.layers[2], &b, n, &mut layered, n, n, false);
                assert_eq!(fused, layered, "{} n {n}", isa.name());
            }
        }
    }

    /// The widths the exact kernel tests run: every width up to 40 (full passes, masked
    /// vectors, short tails) and widths around the tile.
    fn exact_widths() -> impl Iterator<Item = usize> {
        (0usize..=40).chain([63, 64, 65, 127, 128, 129, 300])
    }

    /// `rows` random input rows of stride `xs` with NaN, ±inf, a huge value and −0 placed inside
    /// the first `width` columns (as many as fit).
    fn hostile_input(rows: usize, xs: usize, width: usize, seed: u64) -> Vec<f32> {
        let mut x = random_input(rows, xs, seed);
        for (k, v) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 3e38, -0.0]
            .into_iter()
            .enumerate()
        {
            if width > 2 * k + 1 {
                x[(k % rows) * xs + 2 * k + 1] = v;
            }
        }
        x
    }

    /// The bits the exact tests fill the outputs with before a kernel runs.
    const UNWRITTEN: u32 = 0x7fc0_1234;

    /// Output rows of stride `ys` (as bits) hold [`UNWRITTEN`] past column `width`.
    fn assert_past_width_unwritten(y: &[u32], ys: usize, width: usize, what: &str) {
        for r in 0..y.len() / ys {
            assert!(
                y[r * ys + width..(r + 1) * ys]
                    .iter()
                    .all(|&b| b == UNWRITTEN),
                "{what} width {width}: a column past the width was written"
            );
        }
    }

    /// The AVX2 generator (two vectors per pass, `simd::generator2`) against the one-vector
    /// kernel it replaced (`fused3`), bit for bit: every width up to 40 (the 16-sample passes, a
    /// masked second vector, a tail of ≤ 8 on one vector), widths around the tile, row strides
    /// wider than the width (columns past it untouched), NaN, ±inf, huge and signed-zero inputs.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_generator_equals_the_one_vector_kernel_bit_for_bit() {
        if !Isa::Avx2Fma.is_available() {
            fireflakes_base::skipped(
                "avx2_generator_equals_the_one_vector_kernel_bit_for_bit",
                "this CPU lacks AVX2+FMA",
            );
            return;
        }
        let m = random_mlp(&[5, 15, 5, 2], 21);
        for width in exact_widths() {
            let (xs, ys) = (width + 3, width + 5);
            let x = hostile_input(5, xs, width, 100 + width as u64);
            let run = |f: unsafe fn(&Mlp, *const f32, usize, *mut f32, usize, usize)| {
                let mut y = vec![f32::from_bits(UNWRITTEN); 2 * ys];
                // SAFETY: AVX2+FMA checked above; 5 rows of stride xs ≥ width, 2 of stride ys.
                unsafe { f(&m, x.as_ptr(), xs, y.as_mut_ptr(), ys, width) };
                y.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            };
            let new = run(simd::fused_generator_avx2);
            let old = run(simd::fused_generator_avx2_v1);
            assert_eq!(new, old, "width {width}");
            assert_past_width_unwritten(&new, ys, width, "generator");
        }
    }

    /// The AVX2 layer (output blocks outer) against the layered kernel it replaced (sample
    /// blocks outer, `layer_avx2_v1`), bit for bit: the L2, e1 and generator layer shapes and odd
    /// ones, with and without ReLU, every width up to 40 and around the tile, row strides wider
    /// than the width (columns past it untouched), NaN, ±inf, huge and signed-zero inputs.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_layer_equals_the_sample_major_kernel_bit_for_bit() {
        if !Isa::Avx2Fma.is_available() {
            fireflakes_base::skipped(
                "avx2_layer_equals_the_sample_major_kernel_bit_for_bit",
                "this CPU lacks AVX2+FMA",
            );
            return;
        }
        let shapes = [
            (32usize, 30usize),
            (30, 24),
            (24, 30),
            (24, 12),
            (12, 3),
            (5, 15),
            (15, 5),
            (5, 2),
            (1, 1),
            (7, 13),
            (3, 7),
        ];
        for (k, &(ni, no)) in shapes.iter().enumerate() {
            let m = random_mlp(&[ni, no], 200 + k as u64);
            let d = &m.layers[0];
            for width in exact_widths() {
                let (xs, ys) = (width + 3, width + 5);
                let x = hostile_input(ni, xs, width, 300 + width as u64);
                for relu in [false, true] {
                    let run =
                        |f: unsafe fn(&Dense, *const f32, usize, *mut f32, usize, usize, bool)| {
                            let mut y = vec![f32::from_bits(UNWRITTEN); no * ys];
                            // SAFETY: AVX2+FMA checked above; ni rows of stride xs ≥ width, no of ys.
                            unsafe { f(d, x.as_ptr(), xs, y.as_mut_ptr(), ys, width, relu) };
                            y.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                        };
                    let new = run(simd::layer_avx2);
                    let old = run(simd::layer_avx2_v1);
                    assert_eq!(new, old, "{ni}→{no} width {width} relu {relu}");
                    assert_past_width_unwritten(&new, ys, width, &format!("{ni}→{no}"));
                }
            }
        }
    }

    #[test]
    fn avx512_and_avx2_give_the_same_bits() {
        if !(Isa::Avx512.is_available() && Isa::Avx2Fma.is_available()) {
            fireflakes_base::skipped(
                "avx512_and_avx2_give_the_same_bits",
                "this CPU lacks AVX-512 or AVX2",
            );
            return;
        }
        for dims in [&[5usize, 15, 5, 2][..], &[24, 30, 24, 12, 3], &[3, 7, 1]] {
            let m = random_mlp(dims, 31);
            for n in [1usize, 9, 100, 1031] {
                let x = random_input(dims[0], n, 70 + n as u64);
                let run = |isa| {
                    let mut out = vec![0.0; m.out_dim() * n];
                    forward(&m, &x, n, &mut out, &mut Exec::pool().with_isa(isa));
                    out.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                };
                assert_eq!(run(Isa::Avx512), run(Isa::Avx2Fma), "dims {dims:?} n {n}");
            }
        }
    }

    /// The AMX path against the scalar model of its arithmetic ([`amx::emulate`]: bf16 inputs,
    /// weights and hidden activations, exact sums) and against the f32 scalar path, for the
    /// shipped shapes, an "extended" modifier (32 wide) and odd sizes. Bounds (measured with a
    /// margin of ≥ 3×): vs the emulation |Δ| ≤ 2e-2·(1 + |y|) (a TMUL f32 sum that rounds a hidden
    /// activation to the neighbouring bf16 moves the output by ~2⁻⁸ of a term), rms ≤ 1e-3 (measured ≤ 1.2e-4); vs f32
    /// scalar |Δ| ≤ 0.1·(1 + |y|), rms ≤ 1.5e-2 (measured 1e-3–7e-3; bf16 keeps 8 bits: 2⁻⁹ relative per rounding
    /// through up to four layers of random weights).
    /// `amx::run_tiles` on A tiles written by hand (a bf16 row per sample, the layout a gather writes) gives
    /// the bits of the f32-input AMX path on the same (bf16-exact) inputs, for partial blocks and
    /// calls of up to 128 samples.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn amx_tiles_input_equals_the_f32_input_path() {
        if !Isa::Amx.is_available() {
            fireflakes_base::skipped(
                "amx_tiles_input_equals_the_f32_input_path",
                "this CPU/OS has no AMX-BF16 (run_tiles is not tested here)",
            );
            return;
        }
        for dims in [
            &[24usize, 30, 24, 12, 3][..],
            &[32, 30, 24, 12, 3],
            &[3, 7, 1],
        ] {
            let m = random_mlp(dims, 52);
            let ni = dims[0];
            for n in [1usize, 16, 17, 100, 128] {
                // inputs exactly representable in bf16, so both paths see the same values
                let x: Vec<f32> = random_input(ni, n, 7 + n as u64)
                    .iter()
                    .map(|&v| amx::from_bf16(amx::bf16(v)))
                    .collect();
                let mut tiles = vec![amx::Tile::ZERO; n.div_ceil(16)];
                for s in 0..n {
                    let row = &mut tiles[s / 16].rows_mut()[s % 16];
                    for (w, word) in row.iter_mut().enumerate() {
                        // inputs past the network's are zero (a zero weight times NaN is NaN)
                        *word = (0..4)
                            .filter(|q| 4 * w + q < ni)
                            .map(|q| (amx::bf16(x[(4 * w + q) * n + s]) as u64) << (16 * q))
                            .fold(0, |a, b| a | b);
                    }
                }
                let net = amx::Net::new(&m).unwrap();
                let mut buf = amx::Buf::new(128);
                let mut got = vec![f32::NAN; m.out_dim() * n];
                amx::run_tiles(&net, &tiles, n, &mut got, n, &mut buf);
                let mut want = vec![0.0; m.out_dim() * n];
                let mut sc = Scratch::new(m.max_width(), 128);
                forward(
                    &m,
                    &x,
                    n,
                    &mut want,
                    &mut Exec::caller(&mut sc).with_isa(Isa::Amx),
                );
                let b = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(b(&got), b(&want), "{dims:?} n {n}");
            }
        }
    }

    /// A non-finite sample (NaN, ±inf in one input or all) on the AMX path leaves every other
    /// sample's bits unchanged, and its own outputs have the emulation's class: NaN where it is
    /// NaN, the same infinity, else within the emulation bound (a zero-padded input or output
    /// never turns an infinity into a 0·inf NaN). Odd sizes: partial blocks and calls.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn amx_non_finite_samples_stay_in_their_row() {
        if !Isa::Amx.is_available() {
            fireflakes_base::skipped(
                "amx_non_finite_samples_stay_in_their_row",
                "this CPU/OS has no AMX-BF16",
            );
            return;
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for dims in [&[24usize, 30, 24, 12, 3][..], &[5, 15, 5, 2], &[32, 17, 32]] {
            let m = random_mlp(dims, 61);
            let (ni, no) = (dims[0], m.out_dim());
            for n in [1usize, 17, 37, 145] {
                let x = random_input(ni, n, 3 + n as u64);
                let run = |x: &[f32]| {
                    let mut out = vec![f32::NAN; no * n];
                    let mut sc = Scratch::new(m.max_width(), 128);
                    forward(
                        &m,
                        x,
                        n,
                        &mut out,
                        &mut Exec::caller(&mut sc).with_isa(Isa::Amx),
                    );
                    out
                };
                let base = run(&x);
                let bad = n / 2;
                for (case, v) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY]
                    .iter()
                    .enumerate()
                {
                    for all in [false, true] {
                        let mut xb = x.clone();
                        for f in 0..ni {
                            if all || f == (case + n) % ni {
                                xb[f * n + bad] = *v;
                            }
                        }
                        let got = run(&xb);
                        for s in (0..n).filter(|&s| s != bad) {
                            let col = |v: &[f32]| (0..no).map(|o| v[o * n + s]).collect::<Vec<_>>();
                            assert_eq!(bits(&col(&got)), bits(&col(&base)), "{dims:?} n {n} s {s}");
                        }
                        let xs: Vec<f32> = (0..ni).map(|f| xb[f * n + bad]).collect();
                        for (o, e) in amx::emulate(&m, &xs).into_iter().enumerate() {
                            let g = got[o * n + bad];
                            let ok = if e.is_nan() || e.is_infinite() {
                                g.to_bits() == e.to_bits() || (e.is_nan() && g.is_nan())
                            } else {
                                (g - e).abs() <= 2e-2 * (1.0 + e.abs())
                            };
                            assert!(
                                ok,
                                "{dims:?} n {n} {v} all {all} o {o}: amx {g} vs bf16 model {e}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn amx_path_matches_its_bf16_model_and_scalar_within_bounds() {
        if !Isa::Amx.is_available() {
            fireflakes_base::skipped(
                "amx_path_matches_its_bf16_model_and_scalar_within_bounds",
                "this CPU/OS has no AMX-BF16",
            );
            return;
        }
        for dims in [
            &[24usize, 30, 24, 12, 3][..],
            &[5, 15, 5, 2],
            &[28, 32, 32, 12, 3],
            &[3, 7, 1],
            &[32, 17, 32],
        ] {
            let m = random_mlp(dims, 51);
            for n in [1usize, 15, 16, 17, 33, 130, 1031] {
                let x = random_input(dims[0], n, 90 + n as u64);
                let mut got = vec![f32::NAN; m.out_dim() * n];
                let mut sc = Scratch::new(m.max_width(), 128);
                forward(
                    &m,
                    &x,
                    n,
                    &mut got,
                    &mut Exec::caller(&mut sc).with_isa(Isa::Amx),
                );
                let mut f32s = vec![0.0; m.out_dim() * n];
                forward(
                    &m,
                    &x,
                    n,
                    &mut f32s,
                    &mut Exec::caller(&mut sc).with_isa(Isa::Scalar),
                );
                let (mut se, mut ss, mut k) = (0.0f64, 0.0f64, 0usize);
                for s in 0..n {
                    let xs: Vec<f32> = (0..dims[0]).map(|f| x[f * n + s]).collect();
                    let e = amx::emulate(&m, &xs);
                    for (o, &eo) in e.iter().enumerate() {
                        let g = got[o * n + s];
                        let w = f32s[o * n + s];
                        assert!(
                            (g - eo).abs() <= 2e-2 * (1.0 + eo.abs()),
                            "dims {dims:?} n {n} s {s} o {o}: amx {g} vs bf16 model {eo}"
                        );
                        assert!(
                            (g - w).abs() <= 0.1 * (1.0 + w.abs()),
                            "dims {dims:?} n {n} s {s} o {o}: amx {g} vs f32 {w}"
                        );
                        se += ((g - eo) as f64 / (1.0 + eo.abs() as f64)).powi(2);
                        ss += ((g - w) as f64 / (1.0 + w.abs() as f64)).powi(2);
                        k += 1;
                    }
                }
                let (re, rs) = ((se / k as f64).sqrt(), (ss / k as f64).sqrt());
                assert!(re <= 1e-3, "dims {dims:?} n {n}: rms vs bf16 model {re}");
                assert!(rs <= 1.5e-2, "dims {dims:?} n {n}: rms vs f32 {rs}");
                // the pool gives the same bits
                let mut par = vec![f32::NAN; m.out_dim() * n];
                forward(&m, &x, n, &mut par, &mut Exec::pool().with_isa(Isa::Amx));
                assert_eq!(par, got, "dims {dims:?} n {n}: pool differs");
            }
        }
        // a network wider than 32 runs the f32 path (bit-identical to AVX-512)
        let wide = random_mlp(&[40, 50, 2], 2);
        let x = random_input(40, 70, 3);
        let run = |isa| {
            let mut out = vec![0.0; 140];
            forward(&wide, &x, 70, &mut out, &mut Exec::pool().with_isa(isa));
            out
        };
        assert_eq!(run(Isa::Amx), run(Isa::Avx512));
        assert!(amx::Net::new(&wide).is_none());
    }

    #[test]
    fn scratch_grows_for_a_wider_network() {
        let small = random_mlp(&[2, 3, 1], 1);
        let wide = random_mlp(&[40, 50, 2], 2);
        let mut sc = Scratch::for_mlp(&small);
        let x = random_input(40, 20, 3);
        let mut out = vec![0.0; 40];
        forward(&wide, &x, 20, &mut out, &mut Exec::caller(&mut sc));
        assert_eq!(out, {
            let mut r = vec![0.0; 40];
            forward(
                &wide,
                &x,
                20,
                &mut r,
                &mut Exec::caller(&mut Scratch::for_mlp(&wide)),
            );
            r
        });
    }

    #[test]
    fn dot_paths_agree_with_f64() {
        for n in [0usize, 1, 5, 16, 17, 63, 64, 65, 1000, 1024] {
            let a = random_input(1, n, 1 + n as u64);
            let b = random_input(1, n, 1000 + n as u64);
            let want: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            let mag: f64 = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (*x as f64 * *y as f64).abs())
                .sum();
            for isa in Isa::available() {
                let got = dot(isa, &a, &b) as f64;
                assert!(
                    (got - want).abs() <= 1e-6 * (1.0 + mag),
                    "{} n {n}: {got} vs {want}",
                    isa.name()
                );
            }
        }
    }

    #[test]
    fn fma_peak_is_positive_and_finite() {
        let p = fma_peak_gflops_isa(Isa::Scalar);
        assert!(p.is_finite() && p > 0.01, "{p}");
    }
}
