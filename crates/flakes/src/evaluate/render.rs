//! A small orthographic splat renderer for previews.
//!
//! Flakes are emissive discs coloured by a blackbody at a temperature derived from the flake's
//! temperature; optional motion blur spreads each disc along its velocity over the shutter; the fire
//! can be shown behind them as a max- or emission-projection of its temperature and density.
//! Output is linear HDR (EXR, channels `flakes.R/G/B`, `fire.R/G/B`, `A`) and a tone-mapped PNG.
//!
//! Image space: for the front view, world +x is right and world +y is up; pixel (0,0) is the top-left
//! corner; the world bounds map exactly onto the image, pixel centres at half-integers.

use crate::plot::Image;
use fireflakes_base::error::{Error, Result};
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::Flakes;
use std::path::Path;
use std::sync::OnceLock;

/// Which world axes the image shows (the third is the depth).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum View {
    /// x right, y up, looking along -z.
    Front,
    /// z right, y up, looking along +x.
    Side,
    /// x right, z up, looking down -y.
    Top,
}

fireflakes_base::choices!(View { Front = "front": "x right, y up, looking along -z", Side = "side": "z right, y up, looking along +x", Top = "top": "x right, z up, looking down -y" });

impl View {
    /// (horizontal axis, vertical axis, depth axis)
    pub fn axes(self) -> (usize, usize, usize) {
        match self {
            View::Front => (0, 1, 2),
            View::Side => (2, 1, 0),
            View::Top => (0, 2, 1),
        }
    }
}

/// How the fire is drawn behind the flakes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum FireMode {
    None,
    /// Maximum temperature along the depth axis, coloured by blackbody.
    Max,
    /// Emission integrated along depth: Σ density·blackbody(temperature)·Δ.
    Emission,
}

fireflakes_base::choices!(FireMode { None = "none": "no fire behind the flakes", Max = "max": "maximum temperature along the depth axis, coloured by blackbody", Emission = "emission": "emission integrated along depth: density x blackbody(temperature)" });

#[derive(Clone, Debug)]
pub struct RenderParams {
    /// Image width in pixels; the height follows the aspect of the bounds.
    pub width: usize,
    pub view: View,
    /// Multiplies all emission (linear).
    pub exposure: f32,
    /// Shutter as a fraction of the frame time (0 = no motion blur, 0.5 = 180° shutter).
    pub shutter: f32,
    /// Frames per second, for the shutter length in seconds.
    pub fps: f32,
    /// Multiplies each flake's pscale to get the disc radius.
    pub radius_scale: f32,
    /// Minimum disc radius in pixels (flakes stay visible at low resolution).
    pub min_radius_px: f32,
    pub fire: FireMode,
    /// Strength of the fire layer relative to the flakes.
    pub fire_gain: f32,
}

impl Default for RenderParams {
    fn default() -> Self {
        RenderParams {
            width: 480,
            view: View::Front,
            exposure: 1.0,
            shutter: 0.5,
            fps: 24.0,
            radius_scale: 1.0,
            min_radius_px: 0.8,
            fire: FireMode::Emission,
            fire_gain: 0.15,
        }
    }
}

/// A rendered frame: linear RGB layers and the flakes' coverage.
#[derive(Clone, Debug)]
pub struct Render {
    pub width: usize,
    pub height: usize,
    pub flakes: Vec<[f32; 3]>,
    pub fire: Vec<[f32; 3]>,
    pub alpha: Vec<f32>,
}

/// Flake temperature (tool scale: ambient 0, flame ~1–2) to kelvin: 700 K (dull red) at 0,
/// 1900 K (orange-yellow) at 1, capped at 3100 K.
pub fn flake_kelvin(t: f32) -> f32 {
    700.0 + 1200.0 * t.clamp(0.0, 2.0)
}

/// Linear sRGB colour of a blackbody at `kelvin`, normalised so its largest channel is 1.
/// Planck's law integrated against the CIE 1931 2° observer (Wyman–Sloan–Shirley 2013 analytic fit),
/// XYZ → linear sRGB, negative lobes clipped. Tabulated once from 500 K to 12000 K.
pub fn blackbody(kelvin: f32) -> [f32; 3] {
    static LUT: OnceLock<Vec<[f32; 3]>> = OnceLock::new();
    const T0: f32 = 500.0;
    const T1: f32 = 12000.0;
    const N: usize = 1024;
    let lut = LUT.get_or_init(|| {
        (0..N)
            .map(|i| planck_rgb(T0 + (T1 - T0) * i as f32 / (N - 1) as f32))
            .collect()
    });
    let x = ((kelvin.clamp(T0, T1) - T0) / (T1 - T0)) * (N - 1) as f32;
    let i = (x as usize).min(N - 2);
    let f = x - i as f32;
    let (a, b) = (lut[i], lut[i + 1]);
    [0, 1, 2].map(|c| a[c] + (b[c] - a[c]) * f)
}

/// Relative radiant intensity of a blackbody at `kelvin` vs 1900 K (Stefan–Boltzmann, T⁴).
pub fn blackbody_intensity(kelvin: f32) -> f32 {
    (kelvin / 1900.0).powi(4)
}

fn planck_rgb(t: f32) -> [f32; 3] {
    let g = |x: f64, mu: f64, s1: f64, s2: f64| {
        let s = if x < mu { s1 } else { s2 };
        (-0.5 * ((x - mu) / s).powi(2)).exp()
    };
    let (mut x, mut y, mut z) = (0.0f64, 0.0f64, 0.0f64);
    let t = t as f64;
    let mut l = 380.0;
    while l <= 780.0 {
        let xb = 1.056 * g(l, 599.8, 37.9, 31.0) + 0.362 * g(l, 442.0, 16.0, 26.7)
            - 0.065 * g(l, 501.1, 20.4, 26.2);
        let yb = 0.821 * g(l, 568.8, 46.9, 40.5) + 0.286 * g(l, 530.9, 16.3, 31.1);
        let zb = 1.217 * g(l, 437.0, 11.8, 36.0) + 0.681 * g(l, 459.0, 26.0, 13.8);
        let lm = l * 1e-9;
        // Planck's law up to a constant factor: λ⁻⁵ / (exp(hc/λkT) − 1)
        let b = 1.0 / (lm.powi(5) * ((0.014387769 / (lm * t)).exp() - 1.0));
        x += xb * b;
        y += yb * b;
        z += zb * b;
        l += 5.0;
    }
    let r = 3.2404542 * x - 1.5371385 * y - 0.4985314 * z;
    let gg = -0.9692660 * x + 1.8760108 * y + 0.0415560 * z;
    let b = 0.0556434 * x - 0.2040259 * y + 1.0572252 * z;
    let c = [r.max(0.0), gg.max(0.0), b.max(0.0)];
    let m = c[0].max(c[1]).max(c[2]).max(1e-30);
    [(c[0] / m) as f32, (c[1] / m) as f32, (c[2] / m) as f32]
}

/// The colour of ash in renders (linear RGB, unit luminance scale; `cache::ASH_COLOR` normalised).
pub const ASH_SHADE: [f32; 3] = [1.0, 0.94, 0.89];
/// The radiance of ash (blackbody_intensity scale: 1 at temperature 1, 0.06 at the ember preset's
/// extinguish temperature 0.2): dimmer than any burning flake, lit by the fire, not glowing.
pub const ASH_RADIANCE: f32 = 0.04;

/// Largest image side a render draws (the `--width` limit, and the height's).
pub const MAX_IMAGE_SIDE: usize = 16_384;

/// Image height for `width` and the world bounds seen in `view`: an error (naming the field
/// `bounds`) when the bounds are not finite, not ordered on the two image axes, or so tall for
/// their width that the image would be over [`MAX_IMAGE_SIDE`] pixels high.
pub fn image_height(width: usize, lo: [f32; 3], hi: [f32; 3], view: View) -> Result<usize> {
    let (h, v, _) = view.axes();
    let axis = ["x", "y", "z"];
    for a in [h, v] {
        let (l, u) = (lo[a] as f64, hi[a] as f64);
        if !(l.is_finite() && u.is_finite() && l < u) {
            return Err(Error::param(
                "bounds",
                format!(
                    "the framed {} range [{l}, {u}] must be finite with min below max",
                    axis[a]
                ),
            ));
        }
    }
    // in f64: extents of ±3e38 bounds overflow f32
    let aspect = (hi[v] as f64 - lo[v] as f64) / (hi[h] as f64 - lo[h] as f64);
    let height = (width as f64 * aspect).round().max(1.0);
    if !fireflakes_base::math::at_most(height, MAX_IMAGE_SIDE as f64) {
        return Err(Error::param(
            "bounds",
            format!(
                "the framed bounds are {:.3e} wide ({}) and {:.3e} tall ({}): a {width}-pixel-wide \
                 image would be {height:.0} pixels tall, over {MAX_IMAGE_SIDE}",
                hi[h] as f64 - lo[h] as f64,
                axis[h],
                hi[v] as f64 - lo[v] as f64,
                axis[v]
            ),
        ));
    }
    Ok(height as usize)
}

/// Render flakes (and optionally the fire) inside world bounds `lo..hi` (the image size is
/// checked first: [`image_height`]).
pub fn render(
    flakes: &Flakes,
    fire: Option<&FireFrame>,
    lo: [f32; 3],
    hi: [f32; 3],
    p: &RenderParams,
) -> Result<Render> {
    if p.width == 0 || p.width > MAX_IMAGE_SIDE {
        return Err(Error::param(
            "width",
            format!("must be in 1..={MAX_IMAGE_SIDE}, got {}", p.width),
        ));
    }
    let w = p.width;
    let h = image_height(w, lo, hi, p.view)?;
    let (ah, av, _) = p.view.axes();
    let sx = w as f32 / (hi[ah] - lo[ah]).max(1e-12);
    let sy = h as f32 / (hi[av] - lo[av]).max(1e-12);
    let to_px = |x: f32, y: f32| ((x - lo[ah]) * sx, (hi[av] - y) * sy);
    let mut out = Render {
        width: w,
        height: h,
        flakes: vec![[0.0; 3]; w * h],
        fire: vec![[0.0; 3]; w * h],
        alpha: vec![0.0; w * h],
    };
    let pos = [&flakes.px, &flakes.py, &flakes.pz];
    let vel = [&flakes.vx, &flakes.vy, &flakes.vz];
    let shutter_s = if p.fps > 0.0 { p.shutter / p.fps } else { 0.0 };
    for n in 0..flakes.len() {
        let (cx, cy) = to_px(pos[ah][n], pos[av][n]);
        let (dx, dy) = (vel[ah][n] * shutter_s * sx, -vel[av][n] * shutter_s * sy);
        let r = (flakes.pscale[n] * p.radius_scale * sx).max(p.min_radius_px);
        // burning flakes glow (blackbody); ash (gone out, docs/physics.md "Embers") does not: a
        // grey disc lit by the scene, not by itself
        let (col, e) = if flakes.is_ash(n) {
            (ASH_SHADE, ASH_RADIANCE * p.exposure)
        } else {
            let k = flake_kelvin(flakes.temperature[n]);
            (blackbody(k), blackbody_intensity(k) * p.exposure)
        };
        let len = (dx * dx + dy * dy).sqrt();
        let samples = if len > 0.5 {
            (len.ceil() as usize + 1).min(64)
        } else {
            1
        };
        let wgt = 1.0 / samples as f32;
        for s in 0..samples {
            let f = if samples == 1 {
                0.0
            } else {
                s as f32 / (samples - 1) as f32 - 0.5
            };
            splat(&mut out, cx + dx * f, cy + dy * f, r, col, e * wgt, wgt);
        }
    }
    if let (Some(f), true) = (fire, p.fire != FireMode::None) {
        project_fire(&mut out, f, lo, hi, p);
    }
    Ok(out)
}

fn splat(out: &mut Render, cx: f32, cy: f32, r: f32, col: [f32; 3], e: f32, wgt: f32) {
    let x0 = (cx - r - 1.0).floor().max(0.0) as i64;
    let x1 = (cx + r + 1.0).ceil().min(out.width as f32 - 1.0) as i64;
    let y0 = (cy - r - 1.0).floor().max(0.0) as i64;
    let y1 = (cy + r + 1.0).ceil().min(out.height as f32 - 1.0) as i64;
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            let d = ((px - cx).powi(2) + (py - cy).powi(2)).sqrt();
            let cov = (r + 0.5 - d).clamp(0.0, 1.0);
            if cov <= 0.0 {
                continue;
            }
            let o = y as usize * out.width + x as usize;
            for (acc, c) in out.flakes[o].iter_mut().zip(col) {
                *acc += c * e * cov;
            }
            out.alpha[o] = (out.alpha[o] + cov * wgt).min(1.0);
        }
    }
}

fn project_fire(out: &mut Render, f: &FireFrame, lo: [f32; 3], hi: [f32; 3], p: &RenderParams) {
    let (ah, av, ad) = p.view.axes();
    let d = f.dims.as_array();
    // 2-D map over the grid's (ah, av) voxels
    let (mw, mh) = (d[ah], d[av]);
    let mut map = vec![[0.0f32; 3]; mw * mh];
    let mut ijk = [0usize; 3];
    let dz = 1.0 / d[ad].max(1) as f32;
    for b in 0..mh {
        for a in 0..mw {
            let mut acc = [0.0f32; 3];
            for c in 0..d[ad] {
                ijk[ah] = a;
                ijk[av] = b;
                ijk[ad] = c;
                let n = f.dims.idx(ijk[0], ijk[1], ijk[2]);
                let t = f.temperature[n];
                if t <= 0.0 {
                    continue;
                }
                let k = 700.0 + 1000.0 * t.clamp(0.0, 2.5);
                let col = blackbody(k);
                match p.fire {
                    FireMode::Max => {
                        let e = blackbody_intensity(k);
                        for q in 0..3 {
                            acc[q] = acc[q].max(col[q] * e);
                        }
                    }
                    _ => {
                        let e = blackbody_intensity(k) * f.density[n].max(0.0) * 8.0 * dz;
                        for q in 0..3 {
                            acc[q] += col[q] * e;
                        }
                    }
                }
            }
            map[b * mw + a] = acc;
        }
    }
    // resample to the image: pixel centre → world → grid local coordinate, bilinear
    let (sx, sy) = (
        (hi[ah] - lo[ah]) / out.width as f32,
        (hi[av] - lo[av]) / out.height as f32,
    );
    for y in 0..out.height {
        for x in 0..out.width {
            let mut wpos = [0.0f32; 3];
            wpos[ah] = lo[ah] + (x as f32 + 0.5) * sx;
            wpos[av] = hi[av] - (y as f32 + 0.5) * sy;
            let q = f.world_to_local(wpos);
            let (qa, qb) = (q[ah], q[av]);
            if qa < -0.5 || qb < -0.5 || qa > mw as f32 - 0.5 || qb > mh as f32 - 0.5 {
                continue;
            }
            let qa = qa.clamp(0.0, (mw - 1) as f32);
            let qb = qb.clamp(0.0, (mh - 1) as f32);
            let (a0, b0) = (qa as usize, qb as usize);
            let (a1, b1) = ((a0 + 1).min(mw - 1), (b0 + 1).min(mh - 1));
            let (fa, fb) = (qa - a0 as f32, qb - b0 as f32);
            let m = |a: usize, b: usize| map[b * mw + a];
            let o = y * out.width + x;
            for c in 0..3 {
                let v = (1.0 - fa) * (1.0 - fb) * m(a0, b0)[c]
                    + fa * (1.0 - fb) * m(a1, b0)[c]
                    + (1.0 - fa) * fb * m(a0, b1)[c]
                    + fa * fb * m(a1, b1)[c];
                out.fire[o][c] = v * p.fire_gain * p.exposure;
            }
        }
    }
}

/// Write the linear layers as a 32-bit float EXR (atomically).
pub fn write_exr(path: &Path, r: &Render) -> Result<()> {
    use exr::prelude::*;
    let plane = |f: &dyn Fn(usize) -> f32| -> FlatSamples {
        FlatSamples::F32((0..r.width * r.height).map(f).collect())
    };
    let channels = vec![
        AnyChannel::new("flakes.R", plane(&|i| r.flakes[i][0])),
        AnyChannel::new("flakes.G", plane(&|i| r.flakes[i][1])),
        AnyChannel::new("flakes.B", plane(&|i| r.flakes[i][2])),
        AnyChannel::new("fire.R", plane(&|i| r.fire[i][0])),
        AnyChannel::new("fire.G", plane(&|i| r.fire[i][1])),
        AnyChannel::new("fire.B", plane(&|i| r.fire[i][2])),
        AnyChannel::new("A", plane(&|i| r.alpha[i])),
    ];
    // Increasing line order: the tiles are still compressed in parallel, but written in one
    // fixed order (with the default "unspecified" order they land as the threads finish, so two
    // identical renders gave different bytes)
    let encoding = Encoding {
        line_order: LineOrder::Increasing,
        ..Encoding::FAST_LOSSLESS
    };
    let image = exr::image::Image::from_encoded_channels(
        (r.width, r.height),
        encoding,
        AnyChannels::sort(SmallVec::from_vec(channels)),
    );
    let mut buf = std::io::Cursor::new(Vec::new());
    image.write().to_buffered(&mut buf).map_err(|e| {
        fireflakes_base::error::Error::invalid(path, format!("EXR encoding failed: {e}"))
    })?;
    fireflakes_base::atomic::write_bytes(path, buf.get_ref())
}

/// Composite flakes over fire and tone-map to 8-bit sRGB (exposure already applied):
/// `c / (1 + c)` per channel (Reinhard), then the sRGB transfer curve.
pub fn tonemap(r: &Render) -> Image {
    let mut img = Image::new(r.width, r.height, [0, 0, 0]);
    for y in 0..r.height {
        for x in 0..r.width {
            let o = y * r.width + x;
            let c = [0, 1, 2].map(|q| {
                let v = r.flakes[o][q] + r.fire[o][q];
                let v = v / (1.0 + v);
                (srgb_oetf(v) * 255.0 + 0.5).clamp(0.0, 255.0) as u8
            });
            img.put(x as i64, y as i64, c);
        }
    }
    img
}

/// The sRGB transfer function (linear → encoded), both in [0, 1].
pub fn srgb_oetf(v: f32) -> f32 {
    let v = v.clamp(0.0, 1.0);
    if v <= 0.0031308 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::flakes::Flake;

    #[test]
    fn blackbody_is_red_when_cool_and_bluish_white_when_hot() {
        let c = blackbody(1000.0);
        assert!(
            (c[0] - 1.0).abs() < 1e-6 && c[1] < 0.3 && c[2] < 0.02,
            "{c:?}"
        );
        let c = blackbody(6504.0);
        // D65 is close to (but not exactly) a 6504 K blackbody: all channels near 1
        assert!(c.iter().all(|&v| v > 0.85), "{c:?}");
        let c = blackbody(11000.0);
        assert!((c[2] - 1.0).abs() < 1e-6 && c[0] < 0.9, "{c:?}");
    }

    #[test]
    fn single_flake_lands_on_its_pixel_with_its_colour() {
        let mut f = Flakes::new();
        f.push(Flake {
            p: [0.25, 0.75, 0.5],
            v: [0.0; 3],
            temperature: 1.0,
            pscale: 0.0,
            ..Default::default()
        });
        let p = RenderParams {
            width: 100,
            fire: FireMode::None,
            min_radius_px: 0.5,
            ..Default::default()
        };
        let r = render(&f, None, [0.0; 3], [1.0; 3], &p).unwrap();
        assert_eq!((r.width, r.height), (100, 100));
        // x = 0.25 → column 25 boundary; y = 0.75 → row 25 boundary: the disc centre sits on the
        // corner shared by pixels (24|25, 24|25); pick the brightest pixel
        let (best, _) = r
            .flakes
            .iter()
            .enumerate()
            .max_by(|a, b| a.1[0].partial_cmp(&b.1[0]).unwrap())
            .unwrap();
        let (bx, by) = (best % 100, best / 100);
        assert!(
            (24..=25).contains(&bx) && (24..=25).contains(&by),
            "{bx},{by}"
        );
        let col = blackbody(flake_kelvin(1.0));
        let px = r.flakes[best];
        let m = px[0];
        for c in 0..3 {
            assert!((px[c] / m - col[c] / col[0]).abs() < 1e-5);
        }
        // nothing far away
        assert_eq!(r.flakes[80 * 100 + 80], [0.0; 3]);
        assert!(r.alpha[best] > 0.0);
    }

    #[test]
    fn image_sizes_are_capped_and_bounds_checked() {
        let p = RenderParams::default();
        let f = Flakes::new();
        // a tall extent (1 wide, 1e6 tall) would draw 480 x 480,000,000 pixels
        let e = render(&f, None, [0.0; 3], [1.0, 1e6, 1.0], &p).unwrap_err();
        let s = e.to_string();
        assert!(s.starts_with("bounds: ") && s.contains("over 16384"), "{s}");
        for (lo, hi) in [
            ([0.0, 0.0, 0.0], [f32::INFINITY, 1.0, 1.0]),
            ([f32::NAN, 0.0, 0.0], [1.0, 1.0, 1.0]),
            ([0.0, 1.0, 0.0], [1.0, 1.0, 1.0]),
            ([-3e38, -3e38, 0.0], [3e38, 3e38, 1.0]),
        ] {
            let r = render(&f, None, lo, hi, &p);
            if lo[0] == -3e38 {
                // huge but finite and square: a 480 x 480 image of nothing
                let r = r.unwrap();
                assert_eq!((r.width, r.height), (480, 480));
            } else {
                assert!(
                    r.unwrap_err().to_string().starts_with("bounds: "),
                    "{lo:?} {hi:?}"
                );
            }
        }
        let wide = RenderParams { width: 16_385, ..p };
        assert!(render(&f, None, [0.0; 3], [1.0; 3], &wide).is_err());
        assert_eq!(
            image_height(480, [0.0; 3], [1.0, 0.5, 1.0], View::Front).unwrap(),
            240
        );
    }

    #[test]
    fn ash_is_a_dim_grey_disc_and_burning_flakes_glow() {
        use fireflakes_base::flakes::{state, Ember};
        let mut f = Flakes::new();
        f.track_state();
        for (x, st) in [(0.25, 0), (0.75, state::ASH)] {
            f.push_ember(
                Flake {
                    p: [x, 0.5, 0.5],
                    temperature: 0.3,
                    pscale: 0.05,
                    ..Default::default()
                },
                Ember {
                    state: st,
                    ..Ember::default()
                },
            );
        }
        let p = RenderParams {
            width: 100,
            fire: FireMode::None,
            ..Default::default()
        };
        let r = render(&f, None, [0.0; 3], [1.0; 3], &p).unwrap();
        let (glow, ash) = (r.flakes[50 * 100 + 25], r.flakes[50 * 100 + 75]);
        let k = flake_kelvin(0.3);
        let want = blackbody(k).map(|c| c * blackbody_intensity(k));
        for c in 0..3 {
            assert!((glow[c] - want[c]).abs() < 1e-5, "{glow:?} vs {want:?}");
            assert!(
                (ash[c] - ASH_SHADE[c] * ASH_RADIANCE).abs() < 1e-6,
                "{ash:?}"
            );
        }
        assert!(glow[0] > 2.0 * glow[2], "burning is red-orange: {glow:?}");
        assert!(ash[0] < glow[0], "ash is dimmer than the ember");
    }

    #[test]
    fn motion_blur_spreads_energy_along_velocity_and_keeps_it() {
        let mut f = Flakes::new();
        f.push(Flake {
            p: [0.5, 0.5, 0.5],
            v: [2.4, 0.0, 0.0],
            temperature: 1.0,
            pscale: 0.0,
            ..Default::default()
        });
        let still = RenderParams {
            width: 100,
            fire: FireMode::None,
            shutter: 0.0,
            ..Default::default()
        };
        let blur = RenderParams {
            shutter: 0.5,
            ..still.clone()
        };
        let a = render(&f, None, [0.0; 3], [1.0; 3], &still).unwrap();
        let b = render(&f, None, [0.0; 3], [1.0; 3], &blur).unwrap();
        let sum = |r: &Render| r.flakes.iter().map(|p| p[0] as f64).sum::<f64>();
        let lit = |r: &Render| r.flakes.iter().filter(|p| p[0] > 0.0).count();
        assert!((sum(&a) - sum(&b)).abs() / sum(&a) < 0.05);
        // 2.4 units/s * 0.5/24 s = 0.05 units = 5 px streak
        assert!(lit(&b) > lit(&a) + 4, "{} vs {}", lit(&b), lit(&a));
        let row = 50 * 100;
        assert!(b.flakes[row + 47][0] > 0.0 && b.flakes[row + 52][0] > 0.0);
    }

    #[test]
    fn exr_reopens_with_named_channels() {
        let mut f = Flakes::new();
        f.push(Flake {
            p: [0.5, 0.25, 0.5],
            temperature: 1.5,
            pscale: 0.02,
            ..Default::default()
        });
        let r = render(
            &f,
            None,
            [0.0; 3],
            [1.0, 0.5, 1.0],
            &RenderParams::default(),
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.exr");
        write_exr(&path, &r).unwrap();
        use exr::prelude::*;
        let img = read_all_flat_layers_from_file(&path).unwrap();
        let layer = &img.layer_data[0];
        assert_eq!(layer.size, Vec2(480, 240));
        let names: Vec<String> = layer
            .channel_data
            .list
            .iter()
            .map(|c| c.name.to_string())
            .collect();
        for want in [
            "A", "fire.B", "fire.G", "fire.R", "flakes.B", "flakes.G", "flakes.R",
        ] {
            assert!(names.contains(&want.to_string()), "{names:?}");
        }
        let fr = layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.to_string() == "flakes.R")
            .unwrap();
        let vals = fr.sample_data.values_as_f32().collect::<Vec<f32>>();
        let centre = 120 * 480 + 240;
        assert!(
            (vals[centre] - r.flakes[centre][0]).abs() < 1e-6 && vals[centre] > 0.0,
            "{} vs {}",
            vals[centre],
            r.flakes[centre][0]
        );
        let png = tonemap(&r);
        assert!(png.get(240, 120)[0] > 100);
    }
}
