//! Point attributes out of a decoded document (topology and primitives are skipped).

use super::*;

/// A key/value list (`[k, v, k, v, …]`, Houdini's form) or a map as its pairs. A key that
/// appears twice is refused: readers disagree on which one counts (the first here, the last in
/// others), so such a document has no one meaning.
pub(super) fn kv<'v>(v: &'v Value, what: &str) -> R<Vec<(&'v str, &'v Value)>> {
    let pairs: Vec<(&str, &Value)> = match v {
        Value::Array(a) => {
            if a.len() % 2 != 0 {
                return Err(format!("{what} is not a key/value list (odd length)"));
            }
            a.chunks(2)
                .map(|p| match &p[0] {
                    Value::Str(k) => Ok((k.as_str(), &p[1])),
                    _ => Err(format!("{what}: a key is not a string")),
                })
                .collect::<R<_>>()?
        }
        Value::Map(m) => m.iter().map(|(k, v)| (k.as_str(), v)).collect(),
        Value::Nums(n) if n.is_empty() => vec![],
        _ => return Err(format!("{what} is not a key/value list")),
    };
    let mut keys: Vec<&str> = pairs.iter().map(|p| p.0).collect();
    keys.sort_unstable();
    if let Some(w) = keys.windows(2).find(|w| w[0] == w[1]) {
        return Err(format!(
            "{what}: the key {:?} appears more than once (an ambiguous document)",
            w[0]
        ));
    }
    Ok(pairs)
}

fn get<'v>(pairs: &[(&str, &'v Value)], k: &str) -> Option<&'v Value> {
    pairs.iter().find(|p| p.0 == k).map(|p| p.1)
}

fn as_int(v: &Value) -> Option<i64> {
    match v {
        Value::Int(i) => Some(*i),
        Value::Real(d, _) if d.fract() == 0.0 => Some(*d as i64),
        _ => None,
    }
}

/// Element types an attribute decodes to.
trait Elem: Copy + Default + 'static {
    fn from_nums(n: &Nums, i: usize) -> Self;
    fn from_value(v: &Value) -> Option<Self>;
}

impl Elem for f32 {
    #[inline]
    fn from_nums(n: &Nums, i: usize) -> f32 {
        match n {
            Nums::F32(v) => v[i],
            Nums::F64(v) => v[i] as f32,
            Nums::I64(v) => v[i] as f32,
            Nums::Bool(v) => v[i] as u8 as f32,
            Nums::Dec(_, s) => s[i],
        }
    }
    fn from_value(v: &Value) -> Option<f32> {
        match v {
            Value::Int(i) => Some(*i as f32),
            Value::Real(_, s) => Some(*s),
            Value::Bool(b) => Some(*b as u8 as f32),
            _ => None,
        }
    }
}

impl Elem for i64 {
    #[inline]
    fn from_nums(n: &Nums, i: usize) -> i64 {
        match n {
            Nums::F32(v) => v[i] as i64,
            Nums::F64(v) => v[i] as i64,
            Nums::I64(v) => v[i],
            Nums::Bool(v) => v[i] as i64,
            Nums::Dec(d, _) => d[i] as i64,
        }
    }
    fn from_value(v: &Value) -> Option<i64> {
        match v {
            Value::Int(i) => Some(*i),
            Value::Real(d, _) => Some(*d as i64),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }
}

/// Flatten nested arrays of numbers in order.
fn flatten<T: Elem>(v: &Value, out: &mut Vec<T>, what: &str) -> R<()> {
    match v {
        Value::Nums(n) => {
            if let (Some(o), Nums::F32(src)) = (
                (out as &mut dyn std::any::Any).downcast_mut::<Vec<f32>>(),
                n,
            ) {
                o.extend_from_slice(src);
            } else {
                out.reserve(n.len());
                for i in 0..n.len() {
                    out.push(T::from_nums(n, i));
                }
            }
            Ok(())
        }
        Value::Array(a) => {
            for x in a {
                flatten(x, out, what)?;
            }
            Ok(())
        }
        other => match T::from_value(other) {
            Some(x) => {
                out.push(x);
                Ok(())
            }
            None => Err(format!("{what}: a value is not a number")),
        },
    }
}

fn bools(v: &Value) -> Vec<bool> {
    match v {
        Value::Nums(n) => (0..n.len()).map(|i| i64::from_nums(n, i) != 0).collect(),
        Value::Array(a) => a
            .iter()
            .map(|x| matches!(x, Value::Bool(true)) || as_int(x).is_some_and(|i| i != 0))
            .collect(),
        _ => vec![],
    }
}

/// Decode one attribute's `values` list into `count * size` interleaved components.
fn attr_values<T: Elem + 'static>(
    values: &Value,
    count: usize,
    size: usize,
    name: &str,
) -> R<Vec<T>> {
    let v = kv(values, &format!("attribute {name} values"))?;
    let want = count
        .checked_mul(size)
        .ok_or_else(|| format!("attribute {name}: size overflow"))?;
    if let Some(t) = get(&v, "tuples") {
        // `count` comes from the file: reserve at most 64 Ki values up front and let the vector
        // grow with the values that are really there
        let cap =
            fireflakes_base::bytes::announced_capacity(want as u64, 1 << 16, u64::MAX, "tuples")?;
        let mut out = Vec::with_capacity(cap);
        flatten(t, &mut out, name)?;
        if out.len() != want {
            return Err(format!(
                "attribute {name}: tuples hold {} values, expected {count} x {size}",
                out.len()
            ));
        }
        return Ok(out);
    }
    if let Some(a) = get(&v, "arrays") {
        let comps: Vec<&Value> = match a {
            Value::Array(x) => x.iter().collect(),
            Value::Nums(n) if n.is_empty() => vec![],
            _ => return Err(format!("attribute {name}: arrays is not a list of arrays")),
        };
        if comps.len() != size && !(count == 0 && comps.is_empty()) {
            return Err(format!(
                "attribute {name}: {} component arrays for tuple size {size}",
                comps.len()
            ));
        }
        let mut cols = Vec::with_capacity(size);
        for c in comps {
            let mut col: Vec<T> = Vec::new();
            flatten(c, &mut col, name)?;
            if col.len() != count {
                return Err(format!(
                    "attribute {name}: a component array has {} values for {count} points",
                    col.len()
                ));
            }
            cols.push(col);
        }
        if size == 1 {
            return Ok(cols.pop().unwrap_or_default());
        }
        let mut out = Vec::with_capacity(want);
        for k in 0..count {
            for c in &cols {
                out.push(c[k]);
            }
        }
        return Ok(out);
    }
    if let Some(raw) = get(&v, "rawpagedata") {
        // one number per component, pages and packing groups in turn: never nested (a list of
        // tuples there is no layout Houdini writes, and flattening it would read a paged
        // attribute in the wrong order)
        let flat = match raw {
            Value::Nums(_) => true,
            Value::Array(a) => a
                .iter()
                .all(|x| !matches!(x, Value::Array(_) | Value::Map(_) | Value::Nums(_))),
            _ => false,
        };
        if !flat {
            return Err(format!(
                "attribute {name}: rawpagedata is not a flat list of numbers"
            ));
        }
        let mut data: Vec<T> = Vec::new();
        flatten(raw, &mut data, name)?;
        let pagesize = match get(&v, "pagesize") {
            Some(p) => as_int(p)
                .filter(|&p| p > 0)
                .ok_or_else(|| format!("attribute {name}: bad pagesize"))?
                as usize,
            None => PAGESIZE,
        };
        let packing: Vec<usize> = match get(&v, "packing") {
            Some(p) => {
                let mut x: Vec<i64> = Vec::new();
                flatten(p, &mut x, name)?;
                if x.iter().any(|&w| w <= 0) {
                    return Err(format!("attribute {name}: bad packing"));
                }
                x.into_iter().map(|w| w as usize).collect()
            }
            None => vec![size],
        };
        if packing.iter().sum::<usize>() != size {
            return Err(format!(
                "attribute {name}: packing {packing:?} does not add up to tuple size {size}"
            ));
        }
        let flags: Vec<Vec<bool>> = match get(&v, "constantpageflags") {
            Some(Value::Array(groups)) => groups.iter().map(bools).collect(),
            Some(other) => vec![bools(other)],
            None => vec![],
        };
        if packing.len() == 1 && flags.iter().all(|f| f.iter().all(|b| !b)) {
            if data.len() != want {
                return Err(format!(
                    "attribute {name}: rawpagedata has {} values, expected {count} x {size}",
                    data.len()
                ));
            }
            return Ok(data);
        }
        let mut out = vec![T::default(); want];
        let mut pos = 0usize;
        let pages = count.div_ceil(pagesize);
        for page in 0..pages {
            let n = pagesize.min(count - page * pagesize);
            let mut comp0 = 0;
            for (g, &width) in packing.iter().enumerate() {
                let constant = flags
                    .get(g)
                    .and_then(|f| f.get(page))
                    .copied()
                    .unwrap_or(false);
                let rows = if constant { 1 } else { n };
                if pos + rows * width > data.len() {
                    return Err(format!("attribute {name}: rawpagedata is too short"));
                }
                for r in 0..rows {
                    for c in 0..width {
                        let val = data[pos];
                        pos += 1;
                        if constant {
                            for rr in 0..n {
                                out[(page * pagesize + rr) * size + comp0 + c] = val;
                            }
                        } else {
                            out[(page * pagesize + r) * size + comp0 + c] = val;
                        }
                    }
                }
                comp0 += width;
            }
        }
        if pos != data.len() {
            return Err(format!(
                "attribute {name}: rawpagedata has {} values, the pages use {pos}",
                data.len()
            ));
        }
        return Ok(out);
    }
    Err(format!(
        "attribute {name}: values have none of tuples/arrays/rawpagedata"
    ))
}

fn component(flat: &[f32], size: usize, c: usize) -> Vec<f32> {
    flat.iter().skip(c).step_by(size).copied().collect()
}

/// Take the point attributes out of a decoded document.
pub fn flakes_from(doc: &Value) -> R<Flakes> {
    flakes_with_attributes(doc).map(|(f, _)| f)
}

/// [`flakes_from`], and which optional attributes the document held. The id comes from `id`, else
/// from `flake_id`.
pub fn flakes_with_attributes(doc: &Value) -> R<(Flakes, crate::Attributes)> {
    let top = kv(doc, "top level")?;
    let n = get(&top, "pointcount")
        .and_then(as_int)
        .filter(|&n| n >= 0)
        .ok_or("missing or bad pointcount")? as usize;
    let mut cols = Columns::default();
    let attrs = match get(&top, "attributes") {
        Some(a) => kv(a, "attributes")?,
        None => vec![],
    };
    let list: &[Value] = match get(&attrs, "pointattributes") {
        Some(Value::Array(l)) => l,
        Some(Value::Nums(x)) if x.is_empty() => &[],
        Some(_) => return Err("pointattributes is not a list".into()),
        None => &[],
    };
    let mut seen = std::collections::HashSet::new();
    for a in list {
        let pair = match a {
            Value::Array(p) if p.len() == 2 => p,
            _ => return Err("a point attribute is not a [header, body] pair".into()),
        };
        let header = kv(&pair[0], "attribute header")?;
        let name = match get(&header, "name") {
            Some(Value::Str(s)) => s.as_str(),
            _ => return Err("a point attribute has no name".into()),
        };
        if !seen.insert(name.to_owned()) {
            return Err(format!("attribute {name} appears twice"));
        }
        let ty = match get(&header, "type") {
            Some(Value::Str(s)) => s.as_str(),
            _ => "numeric",
        };
        let wanted = matches!(
            name,
            "P" | "v"
                | "id"
                | "flake_id"
                | "age"
                | "life"
                | "pscale"
                | "temperature"
                | "orient"
                | "w"
                | "ash"
                | "stuck"
        );
        if ty != "numeric" {
            continue; // strings and arrays: not carried
        }
        let body = kv(&pair[1], &format!("attribute {name} body"))?;
        let size = match get(&body, "size") {
            Some(s) => as_int(s)
                .filter(|&s| (1..=64).contains(&s))
                .ok_or_else(|| format!("attribute {name}: bad size"))?
                as usize,
            None => 1,
        };
        let values = get(&body, "values").ok_or_else(|| format!("attribute {name}: no values"))?;
        if !wanted {
            // a numeric attribute we do not carry (Cd, …) must still have the values its header
            // claims: a file whose layout lies is refused whichever attribute lies
            attr_values::<f32>(values, n, size, name)?;
            continue;
        }
        let need = |k: usize| -> R<()> {
            if size < k {
                Err(format!(
                    "attribute {name} has tuple size {size}, expected {k}"
                ))
            } else {
                Ok(())
            }
        };
        match name {
            "id" | "flake_id" => {
                if name == "flake_id" && cols.id_name == Some("id") {
                    continue; // `id` wins
                }
                let flat: Vec<i64> = attr_values(values, n, size, name)?;
                let mut id = Vec::with_capacity(n);
                for k in 0..n {
                    let x = flat[k * size];
                    // int32 storage carries u32 ids above i32::MAX as negative bit patterns
                    let u = if (i32::MIN as i64..0).contains(&x) {
                        x as i32 as u32
                    } else {
                        u32::try_from(x)
                            .map_err(|_| format!("id {x} of point {k} is out of range"))?
                    };
                    id.push(u);
                }
                cols.id = Some(id);
                cols.id_name = Some(if name == "id" { "id" } else { "flake_id" });
            }
            _ => {
                let flat: Vec<f32> = attr_values(values, n, size, name)?;
                match name {
                    "P" => {
                        need(3)?;
                        cols.p = Some([0, 1, 2].map(|c| component(&flat, size, c)));
                    }
                    "v" => {
                        need(3)?;
                        cols.v = Some([0, 1, 2].map(|c| component(&flat, size, c)));
                    }
                    "orient" => {
                        need(4)?;
                        cols.orient = Some([0, 1, 2, 3].map(|c| component(&flat, size, c)));
                    }
                    "w" => {
                        need(3)?;
                        cols.w = Some([0, 1, 2].map(|c| component(&flat, size, c)));
                    }
                    _ => {
                        let col = if size == 1 {
                            flat
                        } else {
                            component(&flat, size, 0)
                        };
                        match name {
                            "age" => cols.age = Some(col),
                            "life" => cols.life = Some(col),
                            "pscale" => cols.pscale = Some(col),
                            "ash" => cols.ash = Some(col),
                            "stuck" => cols.stuck = Some(col),
                            _ => cols.temperature = Some(col),
                        }
                    }
                }
            }
        }
    }
    if n > 0 && cols.p.is_none() {
        return Err("points but no P attribute".into());
    }
    cols.into_flakes_with(Path::new(""), n)
        .map_err(|e| match e {
            Error::Invalid { msg, .. } => msg,
            e => e.to_string(),
        })
}
