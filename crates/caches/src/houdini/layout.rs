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

/// `[xmin, xmax, ymin, ymax, zmin, zmax]` over finite positions (Houdini's `info.bounds` order).
fn bounds(f: &Flakes) -> [f32; 6] {
    let mut b = [
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
    ];
    // 16 lanes per column so the loop vectorizes; a non-finite value becomes NaN, which min and
    // max skip (the same extremes as skipping it)
    const L: usize = 16;
    let fin = |v: f32| if v.is_finite() { v } else { f32::NAN };
    for (k, col) in [&f.px, &f.py, &f.pz].into_iter().enumerate() {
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
        b[2 * k] = lo.iter().fold(f32::INFINITY, |a, &v| a.min(v));
        b[2 * k + 1] = hi.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
    }
    if !b[0].is_finite() {
        return [0.0; 6];
    }
    b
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
