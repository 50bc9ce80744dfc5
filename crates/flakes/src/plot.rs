//! Line charts with axes, ticks and a legend, drawn on [`Image`] (PNG output there).
//!
//! Used for training curves and `compare --plot`.

use fireflakes_base::error::Result;
pub use fireflakes_base::image::{text_width, Image, Rgb};
use std::path::Path;

/// One curve of a chart.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: Rgb,
}

/// A line chart.
#[derive(Clone, Debug)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Logarithmic y axis (non-positive values are dropped).
    pub log_y: bool,
}

/// Colours for successive series (colour-blind friendly).
pub const PALETTE: [Rgb; 6] = [
    [0, 114, 178],
    [213, 94, 0],
    [0, 158, 115],
    [204, 121, 167],
    [230, 159, 0],
    [86, 180, 233],
];

/// "Nice" tick positions covering [lo, hi].
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let step = mag
        * if norm < 1.5 {
            1.0
        } else if norm < 3.0 {
            2.0
        } else if norm < 7.0 {
            5.0
        } else {
            10.0
        };
    let first = (lo / step).ceil() * step;
    // ticks by index (`first + k·step`), never by repeated addition: on a range below the
    // resolution of its values (a flat curve around 1e6 padded by 1e-10) `v += step` makes no
    // progress and the loop never ends
    let n = ((hi + step * 1e-9 - first) / step).floor();
    if !(n.is_finite() && (0.0..=(100 * target.max(1)) as f64).contains(&n)) {
        return vec![lo, hi];
    }
    let mut t: Vec<f64> = (0..=n as usize)
        .map(|k| first + k as f64 * step)
        .map(|v| if v.abs() < step * 1e-9 { 0.0 } else { v })
        .collect();
    t.dedup();
    t
}

/// Short label for a tick value.
pub fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e6).contains(&a) {
        // mantissa with up to two decimals, trailing zeros dropped: 3.5e-4, 2e-4, 1.25e6
        let s = format!("{v:.2e}");
        let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
        let m = if m.contains('.') {
            m.trim_end_matches('0').trim_end_matches('.')
        } else {
            m
        };
        format!("{m}e{e}")
    } else if a >= 1000.0 {
        format!("{:.0}", v)
    } else {
        let s = format!("{v:.3}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_string()
    }
}

impl Chart {
    pub fn new(title: &str, x_label: &str, y_label: &str) -> Self {
        Chart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            log_y: false,
        }
    }

    /// Add a series; its colour comes from the palette in order.
    pub fn with(mut self, label: &str, points: Vec<(f64, f64)>) -> Self {
        let color = PALETTE[self.series.len() % PALETTE.len()];
        self.series.push(Series {
            label: label.into(),
            points,
            color,
        });
        self
    }

    /// Data range over all finite points (after the log transform, if any).
    fn ranges(&self) -> Option<((f64, f64), (f64, f64))> {
        let mut xr = (f64::INFINITY, f64::NEG_INFINITY);
        let mut yr = (f64::INFINITY, f64::NEG_INFINITY);
        for s in &self.series {
            for &(x, y) in &s.points {
                if let Some(y) = self.ty(y) {
                    if x.is_finite() {
                        xr = (xr.0.min(x), xr.1.max(x));
                        yr = (yr.0.min(y), yr.1.max(y));
                    }
                }
            }
        }
        if !xr.0.is_finite() {
            return None;
        }
        if xr.1 <= xr.0 {
            xr = (xr.0 - 0.5, xr.1 + 0.5);
        }
        if yr.1 <= yr.0 {
            let d = if yr.0 == 0.0 { 1.0 } else { yr.0.abs() * 0.1 };
            yr = (yr.0 - d, yr.1 + d);
        }
        if !self.log_y && yr.0 > 0.0 && yr.0 < 0.5 * yr.1 {
            yr.0 = 0.0; // start counts and speeds at zero when that costs little space
        }
        let pad = (yr.1 - yr.0) * 0.05;
        Some((xr, (yr.0 - if yr.0 == 0.0 { 0.0 } else { pad }, yr.1 + pad)))
    }

    fn ty(&self, y: f64) -> Option<f64> {
        if !y.is_finite() {
            return None;
        }
        if self.log_y {
            (y > 0.0).then(|| y.log10())
        } else {
            Some(y)
        }
    }

    /// Render into an image of the given size.
    pub fn render(&self, width: usize, height: usize) -> Image {
        let bg = [255, 255, 255];
        let ink = [40, 40, 40];
        let grid = [225, 225, 225];
        let mut img = Image::new(width, height, bg);
        let s = 1;
        let (ml, mr, mt, mb) = (70i64, 16i64, 28i64, 44i64);
        let pw = width as i64 - ml - mr;
        let ph = height as i64 - mt - mb;
        img.text(
            ml + (pw - text_width(&self.title, 2)) / 2,
            6,
            &self.title,
            2,
            ink,
        );
        if pw < 10 || ph < 10 {
            return img;
        }
        let Some(((x0, x1), (y0, y1))) = self.ranges() else {
            img.text(ml + 10, mt + ph / 2, "no data", 2, ink);
            return img;
        };
        let px = |x: f64| ml as f64 + (x - x0) / (x1 - x0) * pw as f64;
        let py = |y: f64| (mt + ph) as f64 - (y - y0) / (y1 - y0) * ph as f64;
        for t in nice_ticks(x0, x1, 6) {
            let gx = px(t);
            img.line(gx, mt as f64, gx, (mt + ph) as f64, 1, grid);
            let l = tick_label(t);
            img.text(gx as i64 - text_width(&l, s) / 2, mt + ph + 6, &l, s, ink);
        }
        let yticks = if self.log_y && y1 - y0 >= 1.0 {
            (y0.ceil() as i64..=y1.floor() as i64)
                .map(|e| e as f64)
                .collect()
        } else {
            nice_ticks(y0, y1, 5)
        };
        for t in yticks {
            let gy = py(t);
            img.line(ml as f64, gy, (ml + pw) as f64, gy, 1, grid);
            let l = if self.log_y {
                tick_label(10f64.powf(t))
            } else {
                tick_label(t)
            };
            img.text(ml - 6 - text_width(&l, s), gy as i64 - 3, &l, s, ink);
        }
        img.line(
            ml as f64,
            (mt + ph) as f64,
            (ml + pw) as f64,
            (mt + ph) as f64,
            1,
            ink,
        );
        img.line(ml as f64, mt as f64, ml as f64, (mt + ph) as f64, 1, ink);
        img.text(
            ml + (pw - text_width(&self.x_label, s)) / 2,
            mt + ph + 22,
            &self.x_label,
            s,
            ink,
        );
        img.text_vertical(
            8,
            mt + (ph + text_width(&self.y_label, s)) / 2,
            &self.y_label,
            s,
            ink,
        );
        for series in &self.series {
            let mut last: Option<(f64, f64)> = None;
            for &(x, y) in &series.points {
                match self.ty(y) {
                    Some(ty) if x.is_finite() => {
                        let p = (px(x), py(ty));
                        if let Some(l) = last {
                            img.line(l.0, l.1, p.0, p.1, 2, series.color);
                        } else {
                            img.line(p.0, p.1, p.0, p.1, 2, series.color);
                        }
                        last = Some(p);
                    }
                    _ => last = None,
                }
            }
        }
        // legend, top right inside the plot
        let mut ly = mt + 6;
        for series in &self.series {
            let w = text_width(&series.label, s) + 22;
            let lx = ml + pw - w - 6;
            img.fill_rect(lx - 2, ly - 2, w + 4, 11, bg);
            img.fill_rect(lx, ly + 2, 14, 3, series.color);
            img.text(lx + 18, ly, &series.label, s, ink);
            ly += 12;
        }
        img
    }

    pub fn save_png(&self, path: &Path, width: usize, height: usize) -> Result<()> {
        self.render(width, height).save_png(path)
    }
}

/// Several charts laid out in a grid of `cols` columns, each `w`×`h` pixels.
pub fn figure(charts: &[Chart], cols: usize, w: usize, h: usize) -> Image {
    let cols = cols.max(1);
    let rows = charts.len().div_ceil(cols).max(1);
    let mut img = Image::new(cols * w, rows * h, [255, 255, 255]);
    for (n, c) in charts.iter().enumerate() {
        let sub = c.render(w, h);
        img.blit(&sub, ((n % cols) * w) as i64, ((n / cols) * h) as i64);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice_and_cover_the_range() {
        let t = nice_ticks(0.0, 97.0, 5);
        assert_eq!(t, vec![0.0, 20.0, 40.0, 60.0, 80.0]);
        let t = nice_ticks(0.013, 0.047, 4);
        assert!((t[0] - 0.02).abs() < 1e-12 && t.len() == 3, "{t:?}");
        // a range below the resolution of its values: a handful of ticks, no endless loop
        let t = nice_ticks(1e6, 1e6 + 1e-10, 5);
        assert!(!t.is_empty() && t.len() <= 6, "{t:?}");
        let t = nice_ticks(0.0, f64::MIN_POSITIVE, 5);
        assert!(!t.is_empty() && t.len() <= 6, "{t:?}");
        assert_eq!(
            nice_ticks(-f64::MAX, f64::MAX, 5),
            vec![-f64::MAX, f64::MAX]
        );
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(tick_label(12000.0), "12000");
        assert_eq!(tick_label(3.5e-4), "3.5e-4");
        assert_eq!(tick_label(2e-4), "2e-4");
        assert_eq!(tick_label(-1.25e6), "-1.25e6");
    }

    #[test]
    fn chart_draws_series_in_their_colours_and_encodes_png() {
        let c = Chart::new("born", "frame", "count")
            .with("physics", (0..50).map(|i| (i as f64, i as f64)).collect())
            .with(
                "neural",
                (0..50).map(|i| (i as f64, 50.0 - i as f64)).collect(),
            );
        let img = c.render(400, 300);
        let count = |col: Rgb| {
            img.rgb
                .chunks_exact(3)
                .filter(|p| p[0] == col[0] && p[1] == col[1] && p[2] == col[2])
                .count()
        };
        assert!(count(PALETTE[0]) > 300, "first series drawn");
        assert!(count(PALETTE[1]) > 300, "second series drawn");
        let png = img.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let dec = png::Decoder::new(std::io::Cursor::new(png));
        let reader = dec.read_info().unwrap();
        assert_eq!(reader.info().width, 400);
        assert_eq!(reader.info().height, 300);
    }

    #[test]
    fn empty_chart_says_no_data() {
        let img = Chart::new("t", "x", "y").render(200, 100);
        assert!(img.rgb.iter().any(|&b| b < 100));
    }
}
