//! The flake state as structure-of-arrays (one `Vec` per attribute, indexed by flake slot).
//!
//! Positions are world units, velocities world units per second, `age` and `life` seconds,
//! `temperature` in the tool's dimensionless scale, `pscale` world units (radius). `id` is stable for
//! the life of a flake and never reused within a run (it is what Houdini's `id` attribute carries).
//!
//! Two groups of columns are optional (docs/physics.md, "Embers"): [`Spin`] (orientation quaternion
//! and angular velocity, when the run tumbles its flakes) and `state` (ember state bits, when the run
//! tracks the life cycle or sticky collisions). `None` means "not tracked": every flake is then
//! un-rotated, not spinning, burning and free, and no cache or checkpoint carries the columns. Every
//! path that adds, removes or reorders flakes ([`Flakes::push`], [`Flakes::extend_from`],
//! [`Flakes::retain_mask`], [`Flakes::select`]) keeps the optional columns in step.

use serde::{Deserialize, Serialize};

/// Ember state bits (the `state` column).
pub mod state {
    /// The flake has gone out: no glow, gravity and drag move it.
    pub const ASH: u8 = 1;
    /// The flake stuck to a collision surface.
    pub const STUCK: u8 = 2;
    /// The flake could not be placed outside a collision surface: it dies this frame.
    pub const DEAD: u8 = 4;
}

/// Orientation and angular velocity per flake (structure of arrays).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Spin {
    /// Orientation: unit quaternion `(x, y, z, w)` (Houdini's `orient` order), rotating the
    /// flake's local frame into world space.
    pub qx: Vec<f32>,
    pub qy: Vec<f32>,
    pub qz: Vec<f32>,
    pub qw: Vec<f32>,
    /// Angular velocity in world space, radians per second (Houdini's `w`).
    pub wx: Vec<f32>,
    pub wy: Vec<f32>,
    pub wz: Vec<f32>,
}

impl Spin {
    fn columns(&mut self) -> [&mut Vec<f32>; 7] {
        [
            &mut self.qx,
            &mut self.qy,
            &mut self.qz,
            &mut self.qw,
            &mut self.wx,
            &mut self.wy,
            &mut self.wz,
        ]
    }
    /// The column names, in [`Spin::named_columns`] order (the checkpoint's column names).
    pub const NAMES: [&'static str; 7] = ["qx", "qy", "qz", "qw", "wx", "wy", "wz"];

    fn columns_ref(&self) -> [&Vec<f32>; 7] {
        [
            &self.qx, &self.qy, &self.qz, &self.qw, &self.wx, &self.wy, &self.wz,
        ]
    }

    /// Every column with its name ([`Spin::NAMES`]).
    pub fn named_columns(&self) -> [(&'static str, &Vec<f32>); 7] {
        let c = self.columns_ref();
        std::array::from_fn(|k| (Self::NAMES[k], c[k]))
    }
    fn lens_are(&self, n: usize) -> bool {
        self.columns_ref().iter().all(|c| c.len() == n)
    }
    /// `n` flakes with the identity orientation and no spin.
    pub fn identity(n: usize) -> Spin {
        Spin {
            qx: vec![0.0; n],
            qy: vec![0.0; n],
            qz: vec![0.0; n],
            qw: vec![1.0; n],
            wx: vec![0.0; n],
            wy: vec![0.0; n],
            wz: vec![0.0; n],
        }
    }
    fn push(&mut self, q: [f32; 4], w: [f32; 3]) {
        self.qx.push(q[0]);
        self.qy.push(q[1]);
        self.qz.push(q[2]);
        self.qw.push(q[3]);
        self.wx.push(w[0]);
        self.wy.push(w[1]);
        self.wz.push(w[2]);
    }
    /// Orientation `(x, y, z, w)` of flake `n`.
    #[inline]
    pub fn orient(&self, n: usize) -> [f32; 4] {
        [self.qx[n], self.qy[n], self.qz[n], self.qw[n]]
    }
    /// Angular velocity of flake `n`.
    #[inline]
    pub fn w(&self, n: usize) -> [f32; 3] {
        [self.wx[n], self.wy[n], self.wz[n]]
    }
}

/// The optional per-flake ember columns of one flake, for pushing and for tests.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ember {
    /// Unit quaternion `(x, y, z, w)`.
    pub orient: [f32; 4],
    /// Angular velocity, radians per second (world space).
    pub w: [f32; 3],
    /// [`state`] bits.
    pub state: u8,
}

impl Default for Ember {
    fn default() -> Self {
        Ember {
            orient: [0.0, 0.0, 0.0, 1.0],
            w: [0.0; 3],
            state: 0,
        }
    }
}

/// Spare columns of [`Flakes::gather_order_with`], kept between frames: one f32 column, one u32
/// (`id`, which a caller may also use as a u32 buffer between calls: its contents are not kept)
/// and one u8.
#[derive(Clone, Debug, Default)]
pub struct GatherScratch {
    f: Vec<f32>,
    pub id: Vec<u32>,
    state: Vec<u8>,
}

/// Values per parallel chunk of the column copies and gathers ([`Flakes::copy_from`],
/// [`Flakes::gather_order_with`]): large enough that a chunk's work outweighs handing it to a
/// thread, small enough that two threads share a column of a few thousand flakes.
pub const COPY_CHUNK: usize = 1 << 14;

/// `d` becomes a copy of `s` (its buffer reused), copied in parallel chunks.
fn par_copy<T: Copy + Default + Send + Sync>(d: &mut Vec<T>, s: &[T]) {
    use rayon::prelude::*;
    // every value is written below: `resize` only cuts, or grows once
    d.resize(s.len(), T::default());
    d.par_chunks_mut(COPY_CHUNK)
        .zip(s.par_chunks(COPY_CHUNK))
        .for_each(|(d, s)| d.copy_from_slice(s));
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Flakes {
    pub px: Vec<f32>,
    pub py: Vec<f32>,
    pub pz: Vec<f32>,
    pub vx: Vec<f32>,
    pub vy: Vec<f32>,
    pub vz: Vec<f32>,
    pub temperature: Vec<f32>,
    pub age: Vec<f32>,
    pub life: Vec<f32>,
    pub pscale: Vec<f32>,
    pub id: Vec<u32>,
    /// Orientation and angular velocity; `None` when the run does not tumble its flakes.
    #[serde(default)]
    pub spin: Option<Spin>,
    /// Ember [`state`] bits; `None` when the run tracks no life cycle (every flake burning, free).
    #[serde(default)]
    pub state: Option<Vec<u8>>,
}

/// A chunk of every column of [`Flakes`] ([`Flakes::chunks_mut`]).
#[derive(Debug)]
pub struct ChunkMut<'a> {
    pub px: &'a mut [f32],
    pub py: &'a mut [f32],
    pub pz: &'a mut [f32],
    pub vx: &'a mut [f32],
    pub vy: &'a mut [f32],
    pub vz: &'a mut [f32],
    pub temperature: &'a mut [f32],
    pub age: &'a mut [f32],
    pub life: &'a mut [f32],
    pub pscale: &'a mut [f32],
    pub id: &'a [u32],
    pub spin: Option<SpinMut<'a>>,
    pub state: Option<&'a mut [u8]>,
}

/// A chunk of the [`Spin`] columns.
#[derive(Debug)]
pub struct SpinMut<'a> {
    pub qx: &'a mut [f32],
    pub qy: &'a mut [f32],
    pub qz: &'a mut [f32],
    pub qw: &'a mut [f32],
    pub wx: &'a mut [f32],
    pub wy: &'a mut [f32],
    pub wz: &'a mut [f32],
}

impl SpinMut<'_> {
    /// Orientation `(x, y, z, w)` of flake `n` of the chunk.
    #[inline]
    pub fn orient(&self, n: usize) -> [f32; 4] {
        [self.qx[n], self.qy[n], self.qz[n], self.qw[n]]
    }
}

/// One flake, for pushing and for tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Flake {
    pub p: [f32; 3],
    pub v: [f32; 3],
    pub temperature: f32,
    pub age: f32,
    pub life: f32,
    pub pscale: f32,
    pub id: u32,
}

impl Flakes {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn with_capacity(n: usize) -> Self {
        Flakes {
            px: Vec::with_capacity(n),
            py: Vec::with_capacity(n),
            pz: Vec::with_capacity(n),
            vx: Vec::with_capacity(n),
            vy: Vec::with_capacity(n),
            vz: Vec::with_capacity(n),
            temperature: Vec::with_capacity(n),
            age: Vec::with_capacity(n),
            life: Vec::with_capacity(n),
            pscale: Vec::with_capacity(n),
            id: Vec::with_capacity(n),
            spin: None,
            state: None,
        }
    }
    /// Start tracking orientation and spin (existing flakes: identity, no spin). No-op if tracked.
    pub fn track_spin(&mut self) {
        if self.spin.is_none() {
            self.spin = Some(Spin::identity(self.len()));
        }
    }
    /// Start tracking ember state bits (existing flakes: 0, burning and free). No-op if tracked.
    pub fn track_state(&mut self) {
        if self.state.is_none() {
            self.state = Some(vec![0; self.len()]);
        }
    }
    /// The state bits of flake `n` (0 when not tracked).
    #[inline]
    pub fn state_of(&self, n: usize) -> u8 {
        self.state.as_ref().map_or(0, |s| s[n])
    }
    /// Whether flake `n` is ash (gone out).
    #[inline]
    pub fn is_ash(&self, n: usize) -> bool {
        self.state_of(n) & state::ASH != 0
    }
    /// Flakes that are ash (0 when the state is not tracked).
    pub fn ash_count(&self) -> usize {
        self.state
            .as_ref()
            .map_or(0, |s| s.iter().filter(|&&b| b & state::ASH != 0).count())
    }
    #[inline]
    pub fn len(&self) -> usize {
        self.id.len()
    }
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.id.is_empty()
    }
    pub fn clear(&mut self) {
        self.for_each_column(|c| c.clear());
        self.id.clear();
        if let Some(s) = &mut self.state {
            s.clear();
        }
    }
    /// Append one flake; tracked optional columns get their defaults (identity, no spin, burning).
    pub fn push(&mut self, f: Flake) {
        self.push_ember(f, Ember::default());
    }
    /// Append one flake with its ember columns (ignored where the column is not tracked).
    pub fn push_ember(&mut self, f: Flake, e: Ember) {
        if let Some(s) = &mut self.spin {
            s.push(e.orient, e.w);
        }
        if let Some(s) = &mut self.state {
            s.push(e.state);
        }
        self.px.push(f.p[0]);
        self.py.push(f.p[1]);
        self.pz.push(f.p[2]);
        self.vx.push(f.v[0]);
        self.vy.push(f.v[1]);
        self.vz.push(f.v[2]);
        self.temperature.push(f.temperature);
        self.age.push(f.age);
        self.life.push(f.life);
        self.pscale.push(f.pscale);
        self.id.push(f.id);
    }
    pub fn get(&self, n: usize) -> Flake {
        Flake {
            p: [self.px[n], self.py[n], self.pz[n]],
            v: [self.vx[n], self.vy[n], self.vz[n]],
            temperature: self.temperature[n],
            age: self.age[n],
            life: self.life[n],
            pscale: self.pscale[n],
            id: self.id[n],
        }
    }
    /// The ember columns of flake `n` (defaults where not tracked).
    pub fn get_ember(&self, n: usize) -> Ember {
        let mut e = Ember::default();
        if let Some(s) = &self.spin {
            e.orient = s.orient(n);
            e.w = s.w(n);
        }
        e.state = self.state_of(n);
        e
    }
    /// Append all flakes of `other` (keeps order). A column tracked by either side is tracked by
    /// the result (defaults for the flakes of the side without it).
    pub fn extend_from(&mut self, other: &Flakes) {
        let n_other = other.len();
        if other.spin.is_some() {
            self.track_spin();
        }
        if other.state.is_some() {
            self.track_state();
        }
        match (&mut self.spin, &other.spin) {
            (Some(a), Some(b)) => {
                for (d, s) in a
                    .columns()
                    .into_iter()
                    .zip([&b.qx, &b.qy, &b.qz, &b.qw, &b.wx, &b.wy, &b.wz])
                {
                    d.extend_from_slice(s);
                }
            }
            (Some(a), None) => {
                for _ in 0..n_other {
                    a.push([0.0, 0.0, 0.0, 1.0], [0.0; 3]);
                }
            }
            _ => {}
        }
        match (&mut self.state, &other.state) {
            (Some(a), Some(b)) => a.extend_from_slice(b),
            (Some(a), None) => a.resize(a.len() + n_other, 0),
            _ => {}
        }
        self.px.extend_from_slice(&other.px);
        self.py.extend_from_slice(&other.py);
        self.pz.extend_from_slice(&other.pz);
        self.vx.extend_from_slice(&other.vx);
        self.vy.extend_from_slice(&other.vy);
        self.vz.extend_from_slice(&other.vz);
        self.temperature.extend_from_slice(&other.temperature);
        self.age.extend_from_slice(&other.age);
        self.life.extend_from_slice(&other.life);
        self.pscale.extend_from_slice(&other.pscale);
        self.id.extend_from_slice(&other.id);
    }
    /// The ten `f32` columns every flake has, in declaration order.
    fn f32_columns(&self) -> [&Vec<f32>; 10] {
        [
            &self.px,
            &self.py,
            &self.pz,
            &self.vx,
            &self.vy,
            &self.vz,
            &self.temperature,
            &self.age,
            &self.life,
            &self.pscale,
        ]
    }
    /// [`Flakes::f32_columns`], mutable.
    fn f32_columns_mut(&mut self) -> [&mut Vec<f32>; 10] {
        self.split_mut().0
    }
    /// Every column as disjoint borrows: the ten f32 columns (in [`Flakes::f32_columns_mut`]'s
    /// order), spin, the ids and the state column.
    #[allow(clippy::type_complexity)]
    fn split_mut(
        &mut self,
    ) -> (
        [&mut Vec<f32>; 10],
        Option<&mut Spin>,
        &mut Vec<u32>,
        Option<&mut Vec<u8>>,
    ) {
        let Flakes {
            px,
            py,
            pz,
            vx,
            vy,
            vz,
            temperature,
            age,
            life,
            pscale,
            id,
            spin,
            state,
        } = self;
        (
            [px, py, pz, vx, vy, vz, temperature, age, life, pscale],
            spin.as_mut(),
            id,
            state.as_mut(),
        )
    }
    /// Make `self` a copy of `src`, reusing `self`'s buffers (no allocation once they are large
    /// enough): a snapshot for a writer thread without a fresh allocation per frame.
    /// The columns are copied in parallel chunks of [`COPY_CHUNK`] values (a memory copy: the
    /// same bytes for any thread count).
    pub fn copy_from(&mut self, src: &Flakes) {
        for (d, s) in self.f32_columns_mut().into_iter().zip(src.f32_columns()) {
            par_copy(d, s);
        }
        par_copy(&mut self.id, &src.id);
        match (&mut self.spin, &src.spin) {
            (Some(d), Some(s)) => {
                for (dc, sc) in d.columns().into_iter().zip(s.columns_ref()) {
                    par_copy(dc, sc);
                }
            }
            (d, s) => d.clone_from(s),
        }
        // `Option::clone_from` reuses the vector when both sides hold one
        self.state.clone_from(&src.state);
    }
    /// Replace the flakes by the ones at `order` (each index at most once, any order): one gather
    /// pass per column. With `order` the kept flakes of a compaction in their new order, this is
    /// compaction and re-ordering in one pass. Allocates a spare column per call:
    /// [`Flakes::gather_order_with`] keeps them between calls.
    pub fn gather_order(&mut self, order: &[u32]) {
        self.gather_order_with(order, &mut GatherScratch::default());
    }

    /// [`Flakes::gather_order`] through the spare columns of `scratch`: each column is gathered
    /// into a spare, then the two swap, so the old column becomes the spare of the next one — no
    /// allocation per column or frame once the spares are as long as the columns (memory: one
    /// spare column of each type instead of a fresh vector per column per frame). Each column is
    /// gathered in parallel chunks of [`COPY_CHUNK`] flakes of the new order. The result is the
    /// same as [`Flakes::gather_order`]'s, for any thread count.
    pub fn gather_order_with(&mut self, order: &[u32], scratch: &mut GatherScratch) {
        self.gather_order_inner(order, scratch, None);
    }

    /// [`Flakes::gather_order_with`] that also makes `copy` a copy of the result (its buffers
    /// reused, as [`Flakes::copy_from`] would after the gather): each value is read once and
    /// written to both, so a writer's snapshot costs no second pass over the columns. `self` and
    /// `copy` end the same as after `gather_order_with` then `copy.copy_from(self)`.
    pub fn gather_order_copy(
        &mut self,
        order: &[u32],
        scratch: &mut GatherScratch,
        copy: &mut Flakes,
    ) {
        self.gather_order_inner(order, scratch, Some(copy));
    }

    fn gather_order_inner(
        &mut self,
        order: &[u32],
        scratch: &mut GatherScratch,
        copy: Option<&mut Flakes>,
    ) {
        // each column gathered into its spare (and the copy's column) in parallel chunks of the
        // new order (a pure gather: the same values for any thread count), then column and spare
        // swap
        fn pick<T: Copy + Default + Send + Sync>(
            v: &mut Vec<T>,
            order: &[u32],
            spare: &mut Vec<T>,
            copy: Option<&mut Vec<T>>,
        ) {
            use rayon::prelude::*;
            // every value below is written: a longer spare (the previous column) is cut, a
            // shorter one (the first call, or more flakes than before) grows once
            spare.resize(order.len(), T::default());
            let src = &v[..];
            match copy {
                None => spare
                    .par_chunks_mut(COPY_CHUNK)
                    .zip(order.par_chunks(COPY_CHUNK))
                    .for_each(|(d, o)| {
                        for (d, &k) in d.iter_mut().zip(o) {
                            *d = src[k as usize];
                        }
                    }),
                Some(c) => {
                    c.resize(order.len(), T::default());
                    spare
                        .par_chunks_mut(COPY_CHUNK)
                        .zip(c.par_chunks_mut(COPY_CHUNK))
                        .zip(order.par_chunks(COPY_CHUNK))
                        .for_each(|((d, c), o)| {
                            for ((d, c), &k) in d.iter_mut().zip(c).zip(o) {
                                let x = src[k as usize];
                                *d = x;
                                *c = x;
                            }
                        })
                }
            }
            std::mem::swap(v, spare);
        }
        // the copy takes the shape of `self` (spin columns, a state column or none)
        let mut copy = copy;
        if let Some(c) = copy.as_deref_mut() {
            if c.spin.is_some() != self.spin.is_some() {
                c.spin = self.spin.as_ref().map(|_| Spin::default());
            }
            if c.state.is_some() != self.state.is_some() {
                c.state = self.state.as_ref().map(|_| Vec::new());
            }
        }
        let (cols, id, state) = self.parts_mut();
        let (mut dst, did, dstate) = match copy {
            Some(cp) => {
                let (c, i, s) = cp.parts_mut();
                (c.into_iter().map(Some).collect(), Some(i), s)
            }
            None => (Vec::new(), None, None),
        };
        let sf = &mut scratch.f;
        for (k, c) in cols.into_iter().enumerate() {
            pick(c, order, sf, dst.get_mut(k).and_then(Option::take));
        }
        pick(id, order, &mut scratch.id, did);
        if let Some(s) = state {
            pick(s, order, &mut scratch.state, dstate);
        }
    }

    /// Every f32 column (spin's included), the ids and the state column, as disjoint borrows.
    fn parts_mut(&mut self) -> (Vec<&mut Vec<f32>>, &mut Vec<u32>, Option<&mut Vec<u8>>) {
        let (f32s, spin, id, state) = self.split_mut();
        let mut cols = Vec::from(f32s);
        if let Some(s) = spin {
            cols.extend(s.columns());
        }
        (cols, id, state)
    }
    /// Keep the flakes for which `keep[n]` is true, preserving order (stable compaction).
    pub fn retain_mask(&mut self, keep: &[bool]) {
        assert_eq!(keep.len(), self.len());
        fn compact<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut w = 0;
            for r in 0..v.len() {
                if keep[r] {
                    v[w] = v[r];
                    w += 1;
                }
            }
            v.truncate(w);
        }
        self.for_each_column(|c| compact(c, keep));
        compact(&mut self.id, keep);
        if let Some(s) = &mut self.state {
            compact(s, keep);
        }
    }
    /// The flakes at `order` (any indices, in that order), every tracked column included.
    pub fn select(&self, order: &[usize]) -> Flakes {
        let pick = |c: &Vec<f32>| order.iter().map(|&k| c[k]).collect::<Vec<f32>>();
        Flakes {
            px: pick(&self.px),
            py: pick(&self.py),
            pz: pick(&self.pz),
            vx: pick(&self.vx),
            vy: pick(&self.vy),
            vz: pick(&self.vz),
            temperature: pick(&self.temperature),
            age: pick(&self.age),
            life: pick(&self.life),
            pscale: pick(&self.pscale),
            id: order.iter().map(|&k| self.id[k]).collect(),
            spin: self.spin.as_ref().map(|s| Spin {
                qx: pick(&s.qx),
                qy: pick(&s.qy),
                qz: pick(&s.qz),
                qw: pick(&s.qw),
                wx: pick(&s.wx),
                wy: pick(&s.wy),
                wz: pick(&s.wz),
            }),
            state: self
                .state
                .as_ref()
                .map(|s| order.iter().map(|&k| s[k]).collect()),
        }
    }
    /// The f32 columns by name, in a fixed order. This table is the one list of per-flake float
    /// attributes: checkpoints store every column it names (by name, so a new attribute is added
    /// here once and old checkpoints stay readable) and the golden gate checks every one for
    /// non-finite values. A vector attribute is one column per component (`px`, `py`, `pz`).
    pub fn float_columns(&self) -> Vec<(&'static str, &Vec<f32>)> {
        vec![
            ("px", &self.px),
            ("py", &self.py),
            ("pz", &self.pz),
            ("vx", &self.vx),
            ("vy", &self.vy),
            ("vz", &self.vz),
            ("temperature", &self.temperature),
            ("age", &self.age),
            ("life", &self.life),
            ("pscale", &self.pscale),
        ]
    }
    /// [`Flakes::float_columns`], mutable.
    pub fn float_columns_mut(&mut self) -> Vec<(&'static str, &mut Vec<f32>)> {
        vec![
            ("px", &mut self.px),
            ("py", &mut self.py),
            ("pz", &mut self.pz),
            ("vx", &mut self.vx),
            ("vy", &mut self.vy),
            ("vz", &mut self.vz),
            ("temperature", &mut self.temperature),
            ("age", &mut self.age),
            ("life", &mut self.life),
            ("pscale", &mut self.pscale),
        ]
    }
    /// The first non-finite value of a column where only finite values are meaningful (`life`
    /// may be +∞: no age limit), as (column, flake slot, value), and how many there are. The
    /// ember columns (orientation, angular velocity) count when tracked.
    pub fn non_finite(&self) -> Option<(&'static str, usize, f32, usize)> {
        let mut first = None;
        let mut count = 0;
        let spin = self.spin.as_ref().map(Spin::named_columns);
        for (name, col) in self
            .float_columns()
            .into_iter()
            .chain(spin.into_iter().flatten())
        {
            for (n, &v) in col.iter().enumerate() {
                let ok = if name == "life" {
                    !v.is_nan() && v != f32::NEG_INFINITY
                } else {
                    v.is_finite()
                };
                if !ok {
                    count += 1;
                    first.get_or_insert((name, n, v));
                }
            }
        }
        first.map(|(c, n, v)| (c, n, v, count))
    }
    /// Apply `f` to every f32 column.
    fn for_each_column(&mut self, f: impl FnMut(&mut Vec<f32>)) {
        self.parts_mut().0.into_iter().for_each(f);
    }
    /// Every column split into chunks of `size` flakes (the last one shorter), for parallel loops
    /// over whole flakes (`into_par_iter()` on the result). Optional columns are `Some` exactly when
    /// tracked.
    pub fn chunks_mut(&mut self, size: usize) -> Vec<ChunkMut<'_>> {
        let n = self.len();
        let size = size.max(1);
        let (f32s, spin, id, state) = self.split_mut();
        let mut it = f32s.map(|c| c.chunks_mut(size));
        let mut ids = id.chunks(size);
        let mut sp = spin.map(|s| s.columns().map(|c| c.chunks_mut(size)));
        let mut st = state.map(|s| s.chunks_mut(size));
        let mut out = Vec::with_capacity(n.div_ceil(size));
        for _ in 0..n.div_ceil(size) {
            let mut c = it.iter_mut().map(|c| c.next().expect("columns in step"));
            let mut take = || c.next().expect("ten columns");
            let (px, py, pz, vx, vy, vz) = (take(), take(), take(), take(), take(), take());
            let (temperature, age, life, pscale) = (take(), take(), take(), take());
            let spin = sp.as_mut().map(|s| {
                let mut k = s
                    .iter_mut()
                    .map(|c| c.next().expect("spin columns in step"));
                let mut t = || k.next().expect("seven spin columns");
                SpinMut {
                    qx: t(),
                    qy: t(),
                    qz: t(),
                    qw: t(),
                    wx: t(),
                    wy: t(),
                    wz: t(),
                }
            });
            out.push(ChunkMut {
                px,
                py,
                pz,
                vx,
                vy,
                vz,
                temperature,
                age,
                life,
                pscale,
                id: ids.next().expect("id column in step"),
                spin,
                state: st.as_mut().map(|s| s.next().expect("state column in step")),
            });
        }
        out
    }
    /// Consistency check: every column has the same length.
    pub fn check(&self) -> bool {
        let n = self.len();
        self.f32_columns().iter().all(|c| c.len() == n)
            && self.spin.as_ref().is_none_or(|s| s.lens_are(n))
            && self.state.as_ref().is_none_or(|s| s.len() == n)
    }
    /// Mean speed (world units per second); 0 for no flakes.
    pub fn mean_speed(&self) -> f64 {
        if self.is_empty() {
            return 0.0;
        }
        let s: f64 = (0..self.len())
            .map(|n| {
                let (a, b, c) = (self.vx[n] as f64, self.vy[n] as f64, self.vz[n] as f64);
                (a * a + b * b + c * c).sqrt()
            })
            .sum();
        s / self.len() as f64
    }
    /// Mean temperature; 0 for no flakes.
    pub fn mean_temperature(&self) -> f64 {
        if self.is_empty() {
            return 0.0;
        }
        self.temperature.iter().map(|&t| t as f64).sum::<f64>() / self.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flake(id: u32) -> Flake {
        Flake {
            p: [id as f32, 0.0, 0.0],
            v: [3.0, 4.0, 0.0],
            temperature: 1.0,
            age: 0.5,
            life: 2.0,
            pscale: 0.01,
            id,
        }
    }

    #[test]
    fn push_get_retain() {
        let mut f = Flakes::new();
        for i in 0..5 {
            f.push(flake(i));
        }
        assert_eq!(f.get(3), flake(3));
        f.retain_mask(&[true, false, true, false, true]);
        assert_eq!(f.len(), 3);
        assert!(f.check());
        assert_eq!(f.id, vec![0, 2, 4]);
        assert_eq!(f.px, vec![0.0, 2.0, 4.0]);
        assert!((f.mean_speed() - 5.0).abs() < 1e-9);
        let mut g = Flakes::new();
        g.extend_from(&f);
        assert_eq!(g, f);
        assert!(g.spin.is_none() && g.state.is_none());
    }

    #[test]
    fn copy_from_gives_an_equal_copy_whatever_the_target_held() {
        let mut plain = Flakes::new();
        for i in 0..4 {
            plain.push(flake(i));
        }
        let mut ember = plain.clone();
        ember.track_spin();
        ember.track_state();
        ember.spin.as_mut().unwrap().wz[2] = 7.0;
        ember.state.as_mut().unwrap()[1] = state::ASH;
        ember.push(flake(9));
        // into an empty target, a longer one with the optional columns, and back to plain
        let mut dst = Flakes::new();
        for src in [&ember, &plain, &ember, &ember] {
            dst.copy_from(src);
            assert_eq!(&dst, src);
            assert!(dst.check());
        }
        dst.copy_from(&plain);
        assert_eq!(dst, plain);
        assert!(dst.spin.is_none() && dst.state.is_none());
    }

    /// Spares reused across calls of growing and shrinking sets (with and without the optional
    /// columns) give what `select` gives, every column moving with its id.
    #[test]
    fn gather_order_with_reused_spares_equals_select() {
        let mut sc = GatherScratch::default();
        for (n, order, ember) in [
            (9usize, vec![8u32, 0, 3, 4], true),
            (3, vec![2, 1, 0], false),
            (12, vec![11, 10, 9, 1, 2, 3, 4, 5, 6], true),
            (5, vec![], true),
            (6, vec![5], false),
        ] {
            let mut f = Flakes::new();
            for i in 0..n as u32 {
                f.push(flake(i));
            }
            if ember {
                f.track_spin();
                f.track_state();
                for i in 0..n {
                    f.spin.as_mut().unwrap().wx[i] = i as f32 * 0.5;
                    f.state.as_mut().unwrap()[i] = (i % 3) as u8;
                }
            }
            let want = f.select(&order.iter().map(|&k| k as usize).collect::<Vec<_>>());
            let mut g = f.clone();
            g.gather_order(&order);
            assert_eq!(g, want);
            // the gather with a copy: into copies of the other shape (spin and state tracked or
            // not) and of other lengths, each ends equal to the result
            for mut cp in [Flakes::new(), {
                let mut c = f.clone();
                c.push(flake(99));
                if !ember {
                    c.track_spin();
                    c.track_state();
                }
                c
            }] {
                let mut h = f.clone();
                h.gather_order_copy(&order, &mut sc, &mut cp);
                assert_eq!(h, want, "{n} {order:?}");
                assert_eq!(cp, want, "copy {n} {order:?}");
            }
            f.gather_order_with(&order, &mut sc);
            assert_eq!(f, want, "{n} {order:?}");
            assert!(f.check());
        }
    }

    /// Columns of several parallel chunks: the gather and the snapshot copy on 1 and 2 threads
    /// give what `select` and `clone` give (chunk edges, a short last chunk, a spare that grows
    /// and one that is cut).
    #[test]
    fn chunked_gather_and_copy_match_the_serial_results_on_any_thread_count() {
        let n = 3 * COPY_CHUNK + 5;
        let mut f = Flakes::new();
        for i in 0..n as u32 {
            let mut k = flake(i);
            k.v = [i as f32 * 0.25, -(i as f32), 1.0 / (1.0 + i as f32)];
            k.age = (i % 97) as f32;
            f.push(k);
        }
        f.track_spin();
        f.track_state();
        for i in 0..n {
            f.spin.as_mut().unwrap().qw[i] = i as f32;
            f.state.as_mut().unwrap()[i] = (i % 5) as u8;
        }
        // survivors: every third flake dropped, the rest in an order that crosses chunk edges
        let mut order: Vec<u32> = (0..n as u32).filter(|i| i % 3 != 1).collect();
        order.reverse();
        order[..COPY_CHUNK + 7].sort_unstable();
        let want = f.select(&order.iter().map(|&k| k as usize).collect::<Vec<_>>());
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut sc = GatherScratch::default();
                let mut g = f.clone();
                g.gather_order_with(&order, &mut sc);
                assert_eq!(g, want, "{threads} threads");
                // again with spares longer than the new columns
                let mut h = f.clone();
                h.gather_order_with(&order[..order.len() / 2], &mut sc);
                assert_eq!(h, want.select(&(0..order.len() / 2).collect::<Vec<_>>()));
                let mut snap = Flakes::new();
                snap.copy_from(&f);
                assert_eq!(snap, f);
                snap.copy_from(&want);
                assert_eq!(snap, want);
                assert!(snap.check());
                // the gather with its copy, into a longer copy (cut) and an empty one (grown)
                for mut cp in [f.clone(), Flakes::new()] {
                    let mut g = f.clone();
                    g.gather_order_copy(&order, &mut sc, &mut cp);
                    assert_eq!(g, want, "{threads} threads");
                    assert_eq!(cp, want, "copy, {threads} threads");
                }
            });
        }
    }

    #[test]
    fn optional_columns_follow_every_path() {
        let e = |i: u32| Ember {
            orient: [0.6, 0.0, 0.0, 0.8],
            w: [i as f32, 0.0, -1.0],
            state: (i % 2) as u8 * state::ASH,
        };
        let mut f = Flakes::new();
        f.push(flake(0));
        f.track_spin();
        f.track_state();
        assert_eq!(f.get_ember(0), Ember::default());
        for i in 1..6 {
            f.push_ember(flake(i), e(i));
        }
        assert!(f.check());
        assert_eq!(f.get_ember(3), e(3));
        assert_eq!(f.ash_count(), 3);
        // retain keeps the optional columns in step
        f.retain_mask(&[true, false, true, true, false, true]);
        assert_eq!(f.id, vec![0, 2, 3, 5]);
        assert_eq!(f.get_ember(2), e(3));
        assert!(f.check());
        // select reorders every column
        let s = f.select(&[3, 0]);
        assert_eq!(s.id, vec![5, 0]);
        assert_eq!(s.get_ember(0), e(5));
        assert_eq!(s.get_ember(1), Ember::default());
        // extending an untracked set by a tracked one tracks it (defaults for the old flakes)
        let mut g = Flakes::new();
        g.push(flake(9));
        g.extend_from(&f);
        assert!(g.check() && g.spin.is_some());
        assert_eq!(g.get_ember(0), Ember::default());
        assert_eq!(g.get_ember(3), e(3));
        // and the other way round
        let mut h = f.clone();
        let mut plain = Flakes::new();
        plain.push(flake(7));
        h.extend_from(&plain);
        assert!(h.check());
        assert_eq!(h.get_ember(4), Ember::default());
        // untracked sets ignore ember values
        let mut u = Flakes::new();
        u.push_ember(flake(1), e(1));
        assert_eq!(u.get_ember(0), Ember::default());
        assert!(!u.is_ash(0));
        h.clear();
        assert!(h.check() && h.is_empty() && h.spin.is_some());
        // chunks cover every flake and column
        let mut k = f.clone();
        let cs = k.chunks_mut(3);
        assert_eq!(cs.len(), 2);
        assert_eq!(cs[1].id, &[5]);
        assert_eq!(cs[1].spin.as_ref().unwrap().orient(0), e(5).orient);
        assert_eq!(cs[0].state.as_ref().unwrap().len(), 3);
        for mut c in cs {
            c.vx.iter_mut().for_each(|v| *v = -1.0);
            if let Some(s) = c.state.as_mut() {
                s.iter_mut().for_each(|b| *b |= state::STUCK);
            }
        }
        assert!(k.vx.iter().all(|&v| v == -1.0));
        assert!(k
            .state
            .as_ref()
            .unwrap()
            .iter()
            .all(|b| b & state::STUCK != 0));
        assert!(Flakes::new().chunks_mut(8).is_empty());
        // a JSON round trip keeps them (and old JSON without them reads as untracked)
        let back: Flakes = serde_json::from_str(&serde_json::to_string(&f).unwrap()).unwrap();
        assert_eq!(back, f);
    }
}
