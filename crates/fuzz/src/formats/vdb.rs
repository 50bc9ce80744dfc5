//! Format-aware edits of OpenVDB files (volumes and points): the header, file and grid metadata,
//! grid descriptors (type strings, positions), the root node of each tree (tile and child counts,
//! child origins, inserted tiles). Length-changing edits can keep the file consistent by shifting
//! every grid position after the edit ("fixed offsets"), so the edit reaches OpenVDB's tree reader
//! instead of stopping at the header check.
//!
//! Layout (little endian, file version ≥ 222 as OpenVDB 10 writes): `i64 magic`, `u32 version`,
//! `u32 lib major`, `u32 lib minor`, `u8 has offsets`, 36-byte uuid, file metadata (`u32 count`,
//! entries `string name`, `string type`, `u32 size`, bytes), `u32 grid count`, descriptors
//! (`string name`, `string type`, `string parent`, `i64 gridPos`, `i64 blockPos`, `i64 endPos`).
//! At `gridPos`: `u32 compression`, grid metadata (same entry layout), `string map type`, the map
//! (UniformScaleMap 5×vec3d, …), then the topology: `u32 buffer count`, root background value,
//! `u32 tiles`, `u32 children`, tiles (`3×i32 origin`, value, `u8 active`), children (`3×i32
//! origin`, internal node). Leaf buffers start at `blockPos`; the grid ends at `endPos`.

use crate::mutate::{self, find};
use crate::rng::Rng;

/// An integer field of the file.
#[derive(Clone, Debug)]
pub struct Field {
    pub name: String,
    pub off: usize,
    pub width: usize,
}

/// A length-prefixed string.
#[derive(Clone, Debug)]
pub struct Str {
    pub len_off: usize,
    pub off: usize,
    pub len: usize,
    pub text: String,
}

#[derive(Clone, Debug)]
pub struct Meta {
    pub name: String,
    pub type_name: Str,
    pub size_off: usize,
    pub value: (usize, usize),
}

#[derive(Clone, Debug)]
pub struct Topo {
    pub background: (usize, usize),
    pub tiles_off: usize,
    pub children_off: usize,
    pub tiles: u32,
    pub children: u32,
    /// Offset of the first child's origin (when the count fields are plausible).
    pub first_child: Option<usize>,
    pub value_size: usize,
}

#[derive(Clone, Debug)]
pub struct Grid {
    pub name: String,
    pub type_name: Str,
    /// Offsets of the gridPos, blockPos, endPos fields.
    pub pos_fields: [usize; 3],
    pub grid_pos: usize,
    pub block_pos: usize,
    pub end_pos: usize,
    pub meta: Vec<Meta>,
    pub topo: Option<Topo>,
}

#[derive(Clone, Debug, Default)]
pub struct Layout {
    pub version: u32,
    pub fields: Vec<Field>,
    pub strings: Vec<Str>,
    pub file_meta: Vec<Meta>,
    pub grids: Vec<Grid>,
}

impl Layout {
    /// Offsets where a field starts (truncation and overwrite points).
    pub fn boundaries(&self) -> Vec<usize> {
        let mut b: Vec<usize> = self.fields.iter().map(|f| f.off).collect();
        b.extend(self.strings.iter().flat_map(|s| [s.len_off, s.off]));
        for g in &self.grids {
            b.extend([g.grid_pos, g.block_pos, g.end_pos]);
            if let Some(t) = &g.topo {
                b.extend([t.tiles_off, t.children_off]);
            }
        }
        b.sort_unstable();
        b.dedup();
        b
    }
}

struct Cur<'a> {
    d: &'a [u8],
    o: usize,
}

impl Cur<'_> {
    fn u32(&mut self) -> Option<u32> {
        let v = u32::from_le_bytes(self.d.get(self.o..self.o + 4)?.try_into().ok()?);
        self.o += 4;
        Some(v)
    }
    fn i64(&mut self) -> Option<i64> {
        let v = i64::from_le_bytes(self.d.get(self.o..self.o + 8)?.try_into().ok()?);
        self.o += 8;
        Some(v)
    }
    fn string(&mut self) -> Option<Str> {
        let len_off = self.o;
        let n = self.u32()? as usize;
        if n > 1 << 16 {
            return None;
        }
        let b = self.d.get(self.o..self.o + n)?;
        let s = Str {
            len_off,
            off: self.o,
            len: n,
            text: String::from_utf8_lossy(b).into_owned(),
        };
        self.o += n;
        Some(s)
    }
    fn metas(
        &mut self,
        fields: &mut Vec<Field>,
        strings: &mut Vec<Str>,
        what: &str,
    ) -> Option<Vec<Meta>> {
        fields.push(Field {
            name: format!("{what} metadata count"),
            off: self.o,
            width: 4,
        });
        let n = self.u32()?;
        if n > 4096 {
            return None;
        }
        let mut out = Vec::new();
        for _ in 0..n {
            let name = self.string()?;
            let ty = self.string()?;
            let size_off = self.o;
            fields.push(Field {
                name: format!("{what} metadata {} size", name.text),
                off: size_off,
                width: 4,
            });
            let size = self.u32()? as usize;
            let v = (self.o, self.o + size);
            self.d.get(v.0..v.1)?;
            self.o += size;
            strings.push(name.clone());
            strings.push(ty.clone());
            out.push(Meta {
                name: name.text,
                type_name: ty,
                size_off,
                value: v,
            });
        }
        Some(out)
    }
}

/// Bytes of one tree value for a grid type name such as `Tree_vec3s_5_4_3_HalfFloat`.
pub fn value_size(type_name: &str) -> usize {
    let t = type_name.strip_prefix("Tree_").unwrap_or(type_name);
    let v = t.split('_').next().unwrap_or("");
    match v {
        "float" | "int32" | "uint32" | "ptdataidx32" => 4,
        "double" | "int64" | "ptdataidx64" => 8,
        "vec3s" | "vec3i" | "vec3f" => 12,
        "vec3d" => 24,
        "bool" | "mask" => 1,
        _ => 4,
    }
}

fn map_size(name: &str) -> Option<usize> {
    Some(match name {
        "UniformScaleMap" | "ScaleMap" => 120,
        "UniformScaleTranslateMap" | "ScaleTranslateMap" => 144,
        "TranslationMap" => 24,
        "AffineMap" | "UnitaryMap" => 128,
        _ => return None,
    })
}

/// Parse as much of the layout as the bytes allow (a truncated or odd file gives a partial one).
pub fn layout(d: &[u8]) -> Layout {
    let mut l = Layout::default();
    let _ = parse(d, &mut l);
    l
}

fn parse(d: &[u8], l: &mut Layout) -> Option<()> {
    let mut c = Cur { d, o: 0 };
    l.fields.push(Field {
        name: "magic".into(),
        off: 0,
        width: 8,
    });
    c.i64()?;
    l.fields.push(Field {
        name: "file version".into(),
        off: 8,
        width: 4,
    });
    l.version = c.u32()?;
    l.fields.push(Field {
        name: "library major".into(),
        off: 12,
        width: 4,
    });
    l.fields.push(Field {
        name: "library minor".into(),
        off: 16,
        width: 4,
    });
    c.o = 20;
    l.fields.push(Field {
        name: "has grid offsets".into(),
        off: 20,
        width: 1,
    });
    c.o += 1;
    if (220..222).contains(&l.version) {
        l.fields.push(Field {
            name: "compression".into(),
            off: c.o,
            width: 1,
        });
        c.o += 1;
    }
    l.fields.push(Field {
        name: "uuid".into(),
        off: c.o,
        width: 4,
    });
    c.o += if l.version >= 218 { 36 } else { 16 };
    let (mut fields, mut strings) = (Vec::new(), Vec::new());
    let fm = c.metas(&mut fields, &mut strings, "file");
    l.fields.append(&mut fields);
    l.strings.append(&mut strings);
    l.file_meta = fm?;
    l.fields.push(Field {
        name: "grid count".into(),
        off: c.o,
        width: 4,
    });
    let ng = c.u32()?;
    if ng > 1024 {
        return None;
    }
    for _ in 0..ng {
        let name = c.string()?;
        let ty = c.string()?;
        l.strings.push(name.clone());
        l.strings.push(ty.clone());
        if l.version >= 216 {
            l.strings.push(c.string()?);
        }
        let pf = [c.o, c.o + 8, c.o + 16];
        for (k, n) in ["gridPos", "blockPos", "endPos"].iter().enumerate() {
            l.fields.push(Field {
                name: format!("grid {} {n}", name.text),
                off: pf[k],
                width: 8,
            });
        }
        let gp = c.i64()?;
        let bp = c.i64()?;
        let ep = c.i64()?;
        if !(0 <= gp && gp <= bp && bp <= ep && ep as usize <= d.len()) {
            return None;
        }
        let mut g = Grid {
            name: name.text.clone(),
            type_name: ty,
            pos_fields: pf,
            grid_pos: gp as usize,
            block_pos: bp as usize,
            end_pos: ep as usize,
            meta: Vec::new(),
            topo: None,
        };
        // the grid itself
        let mut gc = Cur { d, o: g.grid_pos };
        if l.version >= 222 {
            l.fields.push(Field {
                name: format!("grid {} compression", g.name),
                off: gc.o,
                width: 4,
            });
            gc.u32();
        }
        let mut f2 = Vec::new();
        let mut s2 = Vec::new();
        if let Some(m) = gc.metas(&mut f2, &mut s2, &format!("grid {}", g.name)) {
            g.meta = m;
            l.fields.append(&mut f2);
            l.strings.append(&mut s2);
            if let Some(map) = gc.string() {
                l.strings.push(map.clone());
                if let Some(sz) = map_size(&map.text) {
                    gc.o += sz;
                    let vs = value_size(&g.type_name.text);
                    let buf_off = gc.o;
                    l.fields.push(Field {
                        name: format!("grid {} buffer count", g.name),
                        off: buf_off,
                        width: 4,
                    });
                    let bg = (buf_off + 4, buf_off + 4 + vs);
                    let tiles_off = bg.1;
                    let children_off = tiles_off + 4;
                    if children_off + 4 <= d.len() {
                        let rd = |o: usize| u32::from_le_bytes(d[o..o + 4].try_into().unwrap());
                        let (tiles, children) = (rd(tiles_off), rd(children_off));
                        let first = children_off + 4 + tiles as usize * (12 + vs + 1);
                        let first_child =
                            (tiles < 1 << 16 && children > 0 && first + 12 <= d.len())
                                .then_some(first);
                        l.fields.push(Field {
                            name: format!("grid {} root tiles", g.name),
                            off: tiles_off,
                            width: 4,
                        });
                        l.fields.push(Field {
                            name: format!("grid {} root children", g.name),
                            off: children_off,
                            width: 4,
                        });
                        g.topo = Some(Topo {
                            background: bg,
                            tiles_off,
                            children_off,
                            tiles,
                            children,
                            first_child,
                            value_size: vs,
                        });
                    }
                }
            }
        }
        c.o = g.end_pos;
        l.grids.push(g);
    }
    Some(())
}

/// Grid value-type names to swap in (same length as the common ones where possible, so a swap
/// can stay consistent without moving offsets: vec3s↔vec3d, float↔int32…).
const TREE_TYPES: &[&str] = &[
    "Tree_float_5_4_3",
    "Tree_double_5_4_3",
    "Tree_vec3s_5_4_3",
    "Tree_vec3d_5_4_3",
    "Tree_int32_5_4_3",
    "Tree_int64_5_4_3",
    "Tree_bool_5_4_3",
    "Tree_vec3i_5_4_3",
    "Tree_float_5_4_3_HalfFloat",
    "Tree_vec3s_5_4_3_HalfFloat",
    "Tree_ptdataidx32_5_4_3",
    "Tree_float_4_4_3",
    "Tree_float_5_4_3_XX",
    "Tree_mask_5_4_3",
    "",
];

const META_TYPES: &[&str] = &[
    "string",
    "int32",
    "int64",
    "float",
    "double",
    "vec3i",
    "vec3d",
    "vec3s",
    "bool",
    "__delayedload",
    "mat4d",
    "bogus",
];

/// Splice `ins` over `d[at..at + del]`; with `fix`, shift every grid position field beyond `at`
/// by the length change so the descriptors still describe the file.
pub fn splice_fixed(d: &mut Vec<u8>, l: &Layout, at: usize, del: usize, ins: &[u8], fix: bool) {
    let delta = ins.len() as i64 - del as i64;
    d.splice(at..at + del, ins.iter().copied());
    if !fix || delta == 0 {
        return;
    }
    for g in &l.grids {
        for &f in &g.pos_fields {
            let nf = if f >= at + del {
                (f as i64 + delta) as usize
            } else {
                f
            };
            if nf + 8 > d.len() || (f >= at && f < at + del) {
                continue;
            }
            let v = i64::from_le_bytes(d[nf..nf + 8].try_into().unwrap());
            if v > at as i64 {
                d[nf..nf + 8].copy_from_slice(&(v + delta).to_le_bytes());
            }
        }
    }
}

fn put_u32(d: &mut [u8], o: usize, v: u32) {
    if o + 4 <= d.len() {
        d[o..o + 4].copy_from_slice(&v.to_le_bytes());
    }
}

/// Origins near the ±2³¹ edges (multiples of 4096 where the tree wants aligned origins).
const EDGE_COORDS: &[i32] = &[
    i32::MIN,
    i32::MIN + 4096,
    -0x4000_0000,
    0x7fff_f000,
    0x7fff_e000,
    i32::MAX,
    1,
    -4096,
    0x4000_0000,
];

/// One format-aware VDB edit; `None` when the layout has nothing for the chosen edit.
pub fn mutate(rng: &mut Rng, d: &mut Vec<u8>, l: &Layout) -> Option<String> {
    let fix = rng.chance(2, 3);
    let fixs = if fix { " (fixed offsets)" } else { "" };
    match rng.weighted(&[4, 2, 3, 2, 5, 2, 5]) {
        0 => {
            // a header / descriptor / metadata integer field
            let f = rng.pick_opt(&l.fields)?.clone();
            if f.off + f.width > d.len() {
                return None;
            }
            let mut cur = [0u8; 8];
            cur[..f.width].copy_from_slice(&d[f.off..f.off + f.width]);
            let (b, v) = mutate::interesting_bytes(rng, f.width, u64::from_le_bytes(cur));
            d[f.off..f.off + f.width].copy_from_slice(&b);
            Some(format!("vdb field {} = {v}", f.name))
        }
        1 => {
            // a string length lies
            let s = rng.pick_opt(&l.strings)?.clone();
            if s.len_off + 4 > d.len() {
                return None;
            }
            let (b, v) = mutate::interesting_bytes(rng, 4, s.len as u64);
            d[s.len_off..s.len_off + 4].copy_from_slice(&b);
            Some(format!("vdb string {:?} length = {v}", s.text))
        }
        2 => {
            // grid type swap (vec3s labelled vec3d, float labelled int32, …)
            let g = rng.pick_opt(&l.grids)?.clone();
            let new = *rng.pick(TREE_TYPES);
            let s = &g.type_name;
            if s.off + s.len > d.len() {
                return None;
            }
            let mut ins = (new.len() as u32).to_le_bytes().to_vec();
            ins.extend_from_slice(new.as_bytes());
            splice_fixed(d, l, s.len_off, 4 + s.len, &ins, true);
            Some(format!("vdb grid {} type {:?} → {new:?}", g.name, s.text))
        }
        3 => {
            // metadata: a type swap or an extreme value (file_bbox_min/max, voxel counts)
            let mut all: Vec<Meta> = l.file_meta.clone();
            for g in &l.grids {
                all.extend(g.meta.iter().cloned());
            }
            let m = rng.pick_opt(&all)?.clone();
            if rng.chance(1, 2) && m.value.1 > m.value.0 {
                let w = m.value.1 - m.value.0;
                for k in (0..w / 4).take(6) {
                    let o = m.value.0 + 4 * k;
                    let v = *rng.pick(EDGE_COORDS) as u32;
                    put_u32(d, o, v);
                }
                Some(format!("vdb metadata {} value edges", m.name))
            } else {
                let new = *rng.pick(META_TYPES);
                let s = &m.type_name;
                if s.off + s.len > d.len() {
                    return None;
                }
                let mut ins = (new.len() as u32).to_le_bytes().to_vec();
                ins.extend_from_slice(new.as_bytes());
                splice_fixed(d, l, s.len_off, 4 + s.len, &ins, fix);
                Some(format!(
                    "vdb metadata {} type {:?} → {new:?}{fixs}",
                    m.name, s.text
                ))
            }
        }
        4 => {
            // root node: counts, child origin near ±2³¹, background NaN, an inserted tile
            let gs: Vec<&Grid> = l.grids.iter().filter(|g| g.topo.is_some()).collect();
            let g = *rng.pick_opt(&gs)?;
            let t = g.topo.as_ref().unwrap();
            if t.children_off + 4 > d.len() {
                return None;
            }
            match rng.below(5) {
                0 => {
                    let (b, v) = mutate::interesting_bytes(rng, 4, t.tiles as u64);
                    d[t.tiles_off..t.tiles_off + 4].copy_from_slice(&b);
                    Some(format!("vdb grid {} root tile count = {v}", g.name))
                }
                1 => {
                    let (b, v) = mutate::interesting_bytes(rng, 4, t.children as u64);
                    d[t.children_off..t.children_off + 4].copy_from_slice(&b);
                    Some(format!("vdb grid {} root child count = {v}", g.name))
                }
                2 => {
                    let o = t.first_child?;
                    let axes = rng.range(1, 3);
                    let mut set = Vec::new();
                    for a in 0..axes {
                        let v = *rng.pick(EDGE_COORDS);
                        put_u32(d, o + 4 * a, v as u32);
                        set.push(v);
                    }
                    Some(format!("vdb grid {} first child origin = {set:?}", g.name))
                }
                3 => {
                    for k in 0..t.value_size / 4 {
                        put_u32(d, t.background.0 + 4 * k, 0x7fc0_0000);
                    }
                    Some(format!("vdb grid {} background NaN", g.name))
                }
                _ => {
                    // an active root tile at an extreme origin (4096³ voxels), count + 1
                    let mut rec = Vec::new();
                    let origin = [*rng.pick(EDGE_COORDS) & !4095, 0, 0];
                    for c in origin {
                        rec.extend_from_slice(&c.to_le_bytes());
                    }
                    let val = if t.value_size >= 4 {
                        1.0f32.to_le_bytes().to_vec()
                    } else {
                        vec![1]
                    };
                    for k in 0..t.value_size {
                        rec.push(val[k % val.len()]);
                    }
                    rec.push(1);
                    let at = t.children_off + 4;
                    put_u32(d, t.tiles_off, t.tiles + 1);
                    splice_fixed(d, l, at, 0, &rec, true);
                    Some(format!(
                        "vdb grid {} insert active root tile at {origin:?}",
                        g.name
                    ))
                }
            }
        }
        5 => {
            // descriptor positions pointing elsewhere
            let g = rng.pick_opt(&l.grids)?.clone();
            let k = rng.below_usize(3);
            let f = g.pos_fields[k];
            let cur = [g.grid_pos, g.block_pos, g.end_pos][k] as u64;
            if f + 8 > d.len() {
                return None;
            }
            let (b, v) = mutate::interesting_bytes(rng, 8, cur);
            d[f..f + 8].copy_from_slice(&b);
            Some(format!("vdb grid {} position {k} = {v}", g.name))
        }
        _ => {
            // a byte edit inside one grid's topology or buffers
            let g = rng.pick_opt(&l.grids)?.clone();
            let (lo, hi) = if rng.chance(1, 2) {
                (g.grid_pos, g.block_pos)
            } else {
                (g.block_pos, g.end_pos)
            };
            if hi <= lo || hi > d.len() {
                return None;
            }
            let mut sub = d[lo..hi].to_vec();
            let n = sub.len();
            let what = mutate::byte_op(rng, &mut sub, (0, n), &[]);
            splice_fixed(d, l, lo, hi - lo, &sub, fix);
            Some(format!(
                "vdb grid {} bytes {lo}..{hi}: {what}{fixs}",
                g.name
            ))
        }
    }
}

/// The uuid field: 36 ASCII characters (not hex-checked by everyone).
pub fn uuid_offset(d: &[u8]) -> Option<usize> {
    find(&d[..d.len().min(64)], b"-").map(|p| p.saturating_sub(8))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn real() -> Option<Vec<u8>> {
        let p = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../fixtures/valid/mantaflow/fire_0001.vdb"
        );
        std::fs::read(p).ok()
    }

    #[test]
    fn layout_of_the_mantaflow_file() {
        let Some(d) = real() else {
            panic!("fixtures/valid/mantaflow/fire_0001.vdb is missing: this test needs the repository fixtures");
        };
        let l = layout(&d);
        assert_eq!(l.version, 224);
        let names: Vec<&str> = l.grids.iter().map(|g| g.name.as_str()).collect();
        assert_eq!(names, ["density", "flame", "fuel", "heat", "vel"]);
        // measured with an independent parse: density topology at byte 678, vel at 58998
        let t = l.grids[0].topo.as_ref().unwrap();
        assert_eq!(t.tiles_off, 678 + 8);
        assert_eq!((t.tiles, t.children), (0, 1));
        let v = l.grids[4].topo.as_ref().unwrap();
        assert_eq!(v.value_size, 12);
        assert_eq!(v.tiles_off, 58998 + 16);
        assert_eq!(l.grids[4].end_pos, d.len());
    }

    #[test]
    fn fixed_offsets_follow_an_insertion() {
        let Some(d) = real() else {
            panic!("fixtures/valid/mantaflow/fire_0001.vdb is missing");
        };
        let l = layout(&d);
        let mut m = d.clone();
        let at = l.grids[1].grid_pos + 10;
        splice_fixed(&mut m, &l, at, 0, &[0u8; 100], true);
        let l2 = layout(&m);
        assert_eq!(l2.grids.len(), 5);
        assert_eq!(l2.grids[1].grid_pos, l.grids[1].grid_pos);
        assert_eq!(l2.grids[1].end_pos, l.grids[1].end_pos + 100);
        assert_eq!(l2.grids[4].grid_pos, l.grids[4].grid_pos + 100);
        assert_eq!(l2.grids[4].end_pos, m.len());
    }
}
