//! The end-of-frame survival test and slab of every flake ([`Survival`]): the pass the pipeline's
//! compaction sorts by. A scalar loop and an AVX2 one (run-time detected) give the same slab for
//! every input: the same comparisons (ordered: NaN fails each), the same `vx·vx + vy·vy + vz·vz`
//! (multiplies then adds, no FMA) and the same clamped truncation.

use crate::pipeline::Bounds;
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::state as flake_state;

/// Slab of a flake that dies this frame.
pub const DEAD_SLAB: u32 = u32::MAX;

/// The z voxel layer ("slab") of a position in a frame's grid: `floor(z/h − origin + ½)` clamped
/// into `0..=zmax` (NaN → 0, ±inf → the ends) without the libm floor.
#[derive(Clone, Copy, Debug)]
pub struct Slab {
    iz: f32,
    oz: f32,
    zmax: u32,
    zmaxf: f32,
    /// Whether `zmax < 2^24` (every real grid): the clamp then runs in f32 (exact there) before
    /// a signed truncation, the same integer as `(q as u32).min(zmax)` for every `q`.
    exact: bool,
    /// z layers of the grid.
    pub nz: usize,
}

impl Slab {
    pub fn of_frame(fire: &FireFrame) -> Slab {
        let t = &fire.transform;
        Slab::new(
            (1.0 / t.voxel_size[2]) as f32,
            (t.origin[2] / t.voxel_size[2] + fire.bbox.min[2] as f64) as f32,
            fire.dims.as_array()[2],
        )
    }

    /// The slab of `q = z·iz − oz + ½` in a grid of `nz` layers (at least one).
    fn new(iz: f32, oz: f32, nz: usize) -> Slab {
        let nz = nz.max(1);
        let zmax = (nz - 1) as u32;
        Slab {
            iz,
            oz,
            zmax,
            zmaxf: zmax as f32,
            exact: zmax < 1 << 24,
            nz,
        }
    }

    #[inline(always)]
    pub fn of(&self, z: f32) -> u32 {
        let q = (z * self.iz - self.oz + 0.5).max(0.0);
        if self.exact {
            q.min(self.zmaxf) as i32 as u32
        } else {
            (q as u32).min(self.zmax)
        }
    }
}

/// Which flakes survive a frame and the slab of each survivor.
#[derive(Clone, Copy, Debug)]
pub struct Survival {
    /// The domain box (inclusive).
    pub domain: Bounds,
    /// The square of the minimum speed.
    pub min2: f32,
    /// Ash dies (`--ash kill`).
    pub kill_ash: bool,
    pub slab: Slab,
}

/// The columns [`Survival::pass`] reads (equal lengths).
pub struct Cols<'a> {
    pub p: [&'a [f32]; 3],
    pub v: [&'a [f32]; 3],
    pub age: &'a [f32],
    pub life: &'a [f32],
    pub temperature: &'a [f32],
    pub state: Option<&'a [u8]>,
}

impl Survival {
    /// One flake: its slab when it lives on (inside the domain, moving or stuck, not dead, not
    /// killed ash, younger than its life, finite temperature), else [`DEAD_SLAB`].
    #[inline(always)]
    fn one(&self, c: &Cols, i: usize, st: u8) -> u32 {
        let (x, y, z) = (c.p[0][i], c.p[1][i], c.p[2][i]);
        let (vx, vy, vz) = (c.v[0][i], c.v[1][i], c.v[2][i]);
        let s2 = vx * vx + vy * vy + vz * vz;
        // stuck flakes rest on their surface: they die by age, not by speed
        let moving = (s2 >= self.min2) | (st & flake_state::STUCK != 0);
        let gone = (st & flake_state::DEAD != 0) | (self.kill_ash & (st & flake_state::ASH != 0));
        // NaN state never survives
        let keep = self.domain.contains([x, y, z])
            & moving
            & !gone
            & (c.age[i] < c.life[i])
            & c.temperature[i].is_finite();
        if keep {
            self.slab.of(z)
        } else {
            DEAD_SLAB
        }
    }

    /// The slab (or [`DEAD_SLAB`]) of every flake of `c` into `out` (same length), on the AVX2
    /// loop where the CPU has it (`vector`), else the scalar one.
    pub fn pass(&self, c: &Cols, out: &mut [u32], vector: bool) {
        let n = out.len();
        assert!(
            c.p.iter().chain(&c.v).all(|s| s.len() == n)
                && [c.age, c.life, c.temperature].iter().all(|s| s.len() == n)
                && c.state.is_none_or(|s| s.len() == n)
        );
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if vector && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 detected; every column holds n values (asserted)
            done = unsafe { self.pass_avx2(c, out) };
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = vector;
        match c.state {
            Some(st) => {
                for (i, o) in out.iter_mut().enumerate().skip(done) {
                    *o = self.one(c, i, st[i]);
                }
            }
            None => {
                for (i, o) in out.iter_mut().enumerate().skip(done) {
                    *o = self.one(c, i, 0);
                }
            }
        }
    }

    /// [`Survival::pass`]'s full groups of 8 (returns how many flakes it did). `vmaxps(q, 0)`
    /// gives 0 for NaN as `f32::max` does; `vminps(q, zmax)` then the truncation is the exact
    /// clamp (only used when `slab.exact`: else the scalar loop does every flake).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn pass_avx2(&self, c: &Cols, out: &mut [u32]) -> usize {
        use std::arch::x86_64::*;
        if !self.slab.exact {
            return 0;
        }
        let n = out.len();
        let full = n / 8 * 8;
        // a macro, not a closure: a closure does not inherit `target_feature` (its intrinsics
        // would be calls)
        macro_rules! ld {
            ($s:expr, $i:expr) => {
                _mm256_loadu_ps($s.as_ptr().add($i))
            };
        }
        // `Bounds::contains` as ordered comparisons (NaN fails each)
        let (b0, b1) = (self.domain.min, self.domain.max);
        let lo = [
            _mm256_set1_ps(b0[0]),
            _mm256_set1_ps(b0[1]),
            _mm256_set1_ps(b0[2]),
        ];
        let hi = [
            _mm256_set1_ps(b1[0]),
            _mm256_set1_ps(b1[1]),
            _mm256_set1_ps(b1[2]),
        ];
        let min2 = _mm256_set1_ps(self.min2);
        let abs = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
        let inf = _mm256_set1_ps(f32::INFINITY);
        let (iz, oz, half) = (
            _mm256_set1_ps(self.slab.iz),
            _mm256_set1_ps(self.slab.oz),
            _mm256_set1_ps(0.5),
        );
        let (zero, zmaxf) = (_mm256_setzero_ps(), _mm256_set1_ps(self.slab.zmaxf));
        let dead = _mm256_set1_epi32(DEAD_SLAB as i32);
        let stuck = _mm256_set1_epi32(flake_state::STUCK as i32);
        let gone_bits = _mm256_set1_epi32(if self.kill_ash {
            (flake_state::DEAD | flake_state::ASH) as i32
        } else {
            flake_state::DEAD as i32
        });
        let zi = _mm256_setzero_si256();
        let mut i = 0;
        while i < full {
            let (x, y, z) = (ld!(c.p[0], i), ld!(c.p[1], i), ld!(c.p[2], i));
            let (vx, vy, vz) = (ld!(c.v[0], i), ld!(c.v[1], i), ld!(c.v[2], i));
            let s2 = _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(vx, vx), _mm256_mul_ps(vy, vy)),
                _mm256_mul_ps(vz, vz),
            );
            let mut keep = _mm256_cmp_ps::<_CMP_GE_OQ>(x, lo[0]);
            keep = _mm256_and_ps(keep, _mm256_cmp_ps::<_CMP_LE_OQ>(x, hi[0]));
            keep = _mm256_and_ps(keep, _mm256_cmp_ps::<_CMP_GE_OQ>(y, lo[1]));
            keep = _mm256_and_ps(keep, _mm256_cmp_ps::<_CMP_LE_OQ>(y, hi[1]));
            keep = _mm256_and_ps(keep, _mm256_cmp_ps::<_CMP_GE_OQ>(z, lo[2]));
            keep = _mm256_and_ps(keep, _mm256_cmp_ps::<_CMP_LE_OQ>(z, hi[2]));
            keep = _mm256_and_ps(
                keep,
                _mm256_cmp_ps::<_CMP_LT_OQ>(ld!(c.age, i), ld!(c.life, i)),
            );
            let t = ld!(c.temperature, i);
            keep = _mm256_and_ps(
                keep,
                _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(t, abs), inf),
            );
            let mut moving = _mm256_cmp_ps::<_CMP_GE_OQ>(s2, min2);
            if let Some(st) = c.state {
                let b = _mm256_cvtepu8_epi32(_mm_loadl_epi64(st.as_ptr().add(i) as *const __m128i));
                let is_stuck = _mm256_cmpgt_epi32(_mm256_and_si256(b, stuck), zi);
                moving = _mm256_or_ps(moving, _mm256_castsi256_ps(is_stuck));
                let gone = _mm256_cmpgt_epi32(_mm256_and_si256(b, gone_bits), zi);
                keep = _mm256_andnot_ps(_mm256_castsi256_ps(gone), keep);
            }
            keep = _mm256_and_ps(keep, moving);
            let q = _mm256_max_ps(
                _mm256_add_ps(_mm256_sub_ps(_mm256_mul_ps(z, iz), oz), half),
                zero,
            );
            let slab = _mm256_cvttps_epi32(_mm256_min_ps(q, zmaxf));
            let r = _mm256_blendv_epi8(dead, slab, _mm256_castps_si256(keep));
            _mm256_storeu_si256(out.as_mut_ptr().add(i) as *mut __m256i, r);
            i += 8;
        }
        full
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every input the pass can meet (NaN and ±inf anywhere, speeds at the threshold, every state
    /// bit, both ash rules, tails of 0..7): the AVX2 loop gives the scalar loop's slabs.
    #[test]
    fn the_vector_pass_gives_the_scalar_slabs() {
        let special = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            0.0,
            -0.0,
            1e-30,
            f32::MAX,
        ];
        let mut s = 0x1234_5678_u32;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s
        };
        let slab = Slab::new(10.0, 0.25, 64);
        let mut checked = 0;
        for n in [0usize, 1, 7, 8, 9, 31, 64, 203] {
            for round in 0..30 {
                // the domain's faces and the speed threshold themselves, so the ordered
                // comparisons meet equality
                let edges = [0.0f32, -0.1, 1.5, 1.4, 6.0, 0.2, -0.2, 0.6];
                let mut col = |scale: f32| -> Vec<f32> {
                    (0..n)
                        .map(|_| {
                            let r = next();
                            if r % 11 == 0 {
                                special[(r >> 8) as usize % special.len()]
                            } else if r % 7 == 0 {
                                edges[(r >> 8) as usize % edges.len()]
                            } else {
                                ((r >> 8) % 20001) as f32 / 10000.0 * scale - scale * 0.3
                            }
                        })
                        .collect()
                };
                let p = [col(2.0), col(2.0), col(8.0)];
                let mut v = [col(1.0), col(1.0), col(1.0)];
                // flakes exactly at the speed threshold (0.2, 0, 0)
                for i in (0..n).step_by(6) {
                    v[0][i] = 0.2;
                    v[1][i] = 0.0;
                    v[2][i] = 0.0;
                }
                let (mut age, life, temp) = (col(3.0), col(3.0), col(2.0));
                // flakes exactly at their life
                for i in (0..n).step_by(5) {
                    age[i] = life[i];
                }
                let st: Vec<u8> = (0..n).map(|_| (next() % 8) as u8).collect();
                for (state, kill_ash) in
                    [(None, false), (Some(&st[..]), false), (Some(&st[..]), true)]
                {
                    let rule = Survival {
                        domain: Bounds {
                            min: [0.0, -0.1, 0.0],
                            max: [1.5, 1.4, 6.0],
                        },
                        min2: if round % 3 == 0 { 0.0 } else { 0.2f32 * 0.2 },
                        kill_ash,
                        slab,
                    };
                    let c = Cols {
                        p: [&p[0], &p[1], &p[2]],
                        v: [&v[0], &v[1], &v[2]],
                        age: &age,
                        life: &life,
                        temperature: &temp,
                        state,
                    };
                    let mut want = vec![7u32; n];
                    let mut got = vec![9u32; n];
                    rule.pass(&c, &mut want, false);
                    rule.pass(&c, &mut got, true);
                    assert_eq!(got, want, "n {n} round {round} kill_ash {kill_ash}");
                    // the scalar pass is the definition, spelled out once more
                    for i in 0..n {
                        let b = state.map_or(0, |s| s[i]);
                        let q = [p[0][i], p[1][i], p[2][i]];
                        let s2 = v[0][i] * v[0][i] + v[1][i] * v[1][i] + v[2][i] * v[2][i];
                        let keep = (0..3)
                            .all(|a| q[a] >= rule.domain.min[a] && q[a] <= rule.domain.max[a])
                            && (s2 >= rule.min2 || b & flake_state::STUCK != 0)
                            && b & flake_state::DEAD == 0
                            && !(kill_ash && b & flake_state::ASH != 0)
                            && age[i] < life[i]
                            && temp[i].is_finite();
                        let sl = ((q[2] * 10.0 - 0.25 + 0.5).max(0.0) as u32).min(63);
                        assert_eq!(want[i], if keep { sl } else { DEAD_SLAB });
                    }
                    checked += n;
                }
            }
        }
        assert!(checked > 20_000);
    }

    /// The f32 clamp gives `(q as u32).min(zmax)` for every q (below 2^24 layers), and a grid of
    /// more layers takes the integer clamp.
    #[test]
    fn the_slab_clamp_is_the_unsigned_truncation() {
        for zmax in [
            0u32,
            1,
            63,
            1000,
            (1 << 24) - 1,
            1 << 24,
            (1 << 24) + 1,
            u32::MAX / 2,
        ] {
            let sl = Slab::new(1.0, 0.5, zmax as usize + 1);
            assert_eq!(sl.exact, zmax < 1 << 24);
            for z in [
                f32::NAN,
                f32::NEG_INFINITY,
                -1.0,
                -0.0,
                0.0,
                0.49,
                0.5,
                1.99,
                62.5,
                63.0,
                1e7,
                16_777_215.0,
                16_777_216.0,
                16_777_218.0,
                3e9,
                f32::INFINITY,
            ] {
                let q = (z * 1.0 - 0.5 + 0.5).max(0.0);
                assert_eq!(sl.of(z), (q as u32).min(zmax), "zmax {zmax} z {z}");
            }
        }
    }
}
