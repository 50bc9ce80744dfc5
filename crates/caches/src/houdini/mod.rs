//! Houdini JSON geometry: `.bgeo` (binary JSON, magic `\x7fNSJb`) and `.geo` (ASCII JSON), both
//! optionally gzipped. Points only.
//!
//! Modules: `sink` (the token sinks of both encodings), `layout` (the document: [`emit`],
//! [`write()`]), `value` (the JSON value model), `binary` / `ascii` (the two decoders), `points`
//! (point attributes out of a decoded document).
//!
//! One layout routine ([`emit`]) drives a token sink ([`Sink`]) with two encodings, so the two files
//! always hold the same document. The layout follows Houdini 19.5's own files: top-level keys
//! `fileversion, hasindex, pointcount, vertexcount, primitivecount, info, topology, attributes,
//! primitives`; every string in the binary encoding is a defined token (`0x2b id len bytes`,
//! referenced as `0x26 id`); binary attribute values are `pagesize 1024` + `rawpagedata` (uniform
//! array of the interleaved tuples), ASCII values are `tuples` (size > 1) or `arrays` (size 1), as
//! Houdini writes them.
//!
//! The reader decodes either encoding into a small JSON value model ([`Value`]) and takes the point
//! attributes out of it; topology, primitives and anything else are skipped, so Houdini's own files
//! (with polygons) read fine.

use crate::{flake_color, put_f32s, put_f32x3_into, state_flag, CacheMeta, Columns};
use fireflakes_base::error::{Error, Result};
use fireflakes_base::flakes::{state, Flakes};
use std::collections::HashMap;
use std::io::{self, Write};
use std::path::Path;

/// Which JSON encoding to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    /// Binary JSON (`.bgeo`).
    Binary,
    /// ASCII JSON (`.geo`).
    Ascii,
}

/// The Houdini version written as `fileversion` (the layout matches 19.5's files).
pub const FILEVERSION: &str = "19.5.569";
/// Page size of `rawpagedata` (Houdini's `GA_PAGE_SIZE`).
pub const PAGESIZE: usize = 1024;
/// Magic prefix of the binary encoding.
pub const MAGIC: &[u8; 5] = b"\x7fNSJb";

// Binary JSON token ids (Houdini's UT_JID_*).
const JID_NULL: u8 = 0x00;
const JID_MAP_BEGIN: u8 = 0x7b;
const JID_MAP_END: u8 = 0x7d;
const JID_ARRAY_BEGIN: u8 = 0x5b;
const JID_ARRAY_END: u8 = 0x5d;
const JID_BOOL: u8 = 0x10;
const JID_INT8: u8 = 0x11;
const JID_INT16: u8 = 0x12;
const JID_INT32: u8 = 0x13;
const JID_INT64: u8 = 0x14;
const JID_REAL16: u8 = 0x18;
const JID_REAL32: u8 = 0x19;
const JID_REAL64: u8 = 0x1a;
const JID_UINT8: u8 = 0x21;
const JID_UINT16: u8 = 0x22;
const JID_STRING: u8 = 0x27;
const JID_FALSE: u8 = 0x30;
const JID_TRUE: u8 = 0x31;
const JID_TOKENDEF: u8 = 0x2b;
const JID_TOKENREF: u8 = 0x26;
const JID_TOKENUNDEF: u8 = 0x2d;
const JID_UNIFORM_ARRAY: u8 = 0x40;
const JID_KEY_SEPARATOR: u8 = 0x3a;
const JID_VALUE_SEPARATOR: u8 = 0x2c;

mod ascii;
mod binary;
mod layout;
mod points;
mod sink;
mod value;

pub use ascii::decode_ascii;
pub use binary::decode_binary;
pub use layout::{emit, encode, write};
pub use points::{flakes_from, flakes_with_attributes};
pub use sink::{AsciiSink, BinarySink, Sink};
pub use value::{Nums, Value};

/// Maximum container nesting the readers accept (Houdini files nest about 8 deep).
const MAX_DEPTH: usize = 128;

type R<T> = std::result::Result<T, String>;

/// Decode a whole file's bytes (either encoding, already gunzipped).
pub fn decode(d: &[u8]) -> R<Value> {
    if d.starts_with(MAGIC) {
        decode_binary(d)
    } else {
        let start = d
            .iter()
            .position(|c| !c.is_ascii_whitespace())
            .unwrap_or(d.len());
        if d.get(start) != Some(&b'[') && d.get(start) != Some(&b'{') {
            return Err("neither binary JSON (\\x7fNSJb) nor ASCII JSON geometry".into());
        }
        decode_ascii(d)
    }
}

/// Read `.bgeo`, `.geo` (and gzipped) point attributes.
pub fn read(path: &Path) -> Result<Flakes> {
    read_with_attributes(path).map(|(f, _)| f)
}

/// [`read`], and which optional attributes the file held.
pub fn read_with_attributes(path: &Path) -> Result<(Flakes, crate::Attributes)> {
    let data = crate::read_all(path, false)?;
    flakes_of(&data, path)
}

/// [`read`] of a file's bytes (gzipped or not; `path` names the errors).
pub fn read_bytes(data: &[u8], path: &Path) -> Result<Flakes> {
    let data = crate::gunzip_if(data.to_vec(), path, false)?;
    flakes_of(&data, path).map(|(f, _)| f)
}

fn flakes_of(data: &[u8], path: &Path) -> Result<(Flakes, crate::Attributes)> {
    let doc = decode(data).map_err(|m| Error::invalid(path, m))?;
    let (f, a) = flakes_with_attributes(&doc).map_err(|m| Error::invalid(path, m))?;
    if !data.starts_with(MAGIC) {
        crate::check_text_finite(path, &f)?;
    }
    Ok((f, a))
}

#[cfg(test)]
mod tests {
    use super::binary::f16_to_f32;
    use super::points::kv;
    use super::*;
    use fireflakes_base::flakes::Flake;

    fn sample(n: u32) -> Flakes {
        let mut f = Flakes::new();
        for i in 0..n {
            let x = i as f32;
            f.push(Flake {
                p: [x * 0.1, -x, 1.0 / (x + 3.0)],
                v: [1.5, x.sin(), -2.0],
                temperature: 0.7 + x * 1e-3,
                age: x * 0.04,
                life: 2.5,
                pscale: 0.01,
                id: i * 7 + 1,
            });
        }
        f
    }

    #[test]
    fn binary_and_ascii_round_trip_in_memory() {
        let f = sample(2100); // three pages
        for enc in [Encoding::Binary, Encoding::Ascii] {
            let mut buf = Vec::new();
            encode(&mut buf, &f, &CacheMeta::default(), enc).unwrap();
            let doc = decode(&buf).unwrap();
            assert_eq!(flakes_from(&doc).unwrap(), f, "{enc:?}");
        }
    }

    #[test]
    fn binary_layout_matches_houdini_token_style() {
        let f = sample(3);
        let mut buf = Vec::new();
        encode(&mut buf, &f, &CacheMeta::default(), Encoding::Binary).unwrap();
        // magic, array begin, token 0 defined as "fileversion" and referenced
        assert!(buf.starts_with(b"\x7fNSJb[+\x00\x0bfileversion&\x00"));
        // the key order of the top level
        let doc = decode(&buf).unwrap();
        let keys: Vec<&str> = kv(&doc, "top").unwrap().iter().map(|p| p.0).collect();
        assert_eq!(
            keys,
            [
                "fileversion",
                "hasindex",
                "pointcount",
                "vertexcount",
                "primitivecount",
                "info",
                "topology",
                "attributes",
                "primitives"
            ]
        );
        // P values: pagesize 1024 then a uniform fpreal32 array of 9 values
        let needle = b"&\x00";
        assert!(buf.windows(2).any(|w| w == needle));
        let pos = buf.windows(11).position(|w| w == b"rawpagedata").unwrap();
        assert_eq!(
            &buf[pos + 11..pos + 16],
            &[0x26, buf[pos - 2], 0x40, 0x19, 9]
        );
        assert_eq!(&buf[pos + 16..pos + 20], &f.px[0].to_le_bytes());
    }

    #[test]
    fn length_encodings_and_half_floats() {
        let mut s = BinarySink::new(Vec::new()).unwrap();
        s.length(0xf0).unwrap();
        s.length(0xf1).unwrap();
        s.length(70000).unwrap();
        let b = s.into_inner();
        assert_eq!(
            &b[5..],
            &[0xf0, 0xf2, 0xf1, 0x00, 0xf4, 0x70, 0x11, 0x01, 0x00]
        );
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
    }

    /// Numbers are JSON's (fuzz seed 20, geo-0579: Houdini's box.geo with "-0.5" cut to "-0.",
    /// which this reader took as -0).
    #[test]
    fn ascii_numbers_follow_the_json_grammar() {
        for good in [
            "0", "-0", "10", "-12", "0.5", "-0.5", "1.5e-3", "-12E+4", "3e7", "1e309",
        ] {
            let doc = format!("[{good}]");
            assert!(decode_ascii(doc.as_bytes()).is_ok(), "{good}");
        }
        for bad in [
            "-0.", "1.", ".5", "+1", "01", "-", "1e", "1e+", "1.e5", "--1", "1-2", "0x1",
        ] {
            let doc = format!("[{bad}]");
            let e = decode_ascii(doc.as_bytes()).unwrap_err();
            assert!(
                e.contains("not a JSON number")
                    || e.contains("bad number")
                    || e.contains("expected"),
                "{bad}: {e}"
            );
        }
    }

    /// A key twice in one key/value list (fuzz seed 18, geo-gz-0365: Houdini's box.geo with its
    /// "info" key renamed "pointcount"): this reader took the first, others the last; refused.
    #[test]
    fn a_key_twice_in_one_list_is_refused() {
        let one =
            br#"["pointcount",1,"attributes",["pointattributes",[[["name","P","type","numeric"],
            ["size",3,"storage","fpreal32","values",["size",3,"storage","fpreal32",
            "tuples",[[1,2,3]]]]]]]]"#;
        assert_eq!(flakes_from(&decode_ascii(one).unwrap()).unwrap().px, [1.0]);
        let twice =
            br#"["pointcount",1,"attributes",["pointattributes",[[["name","P","type","numeric"],
            ["size",3,"storage","fpreal32","values",["size",3,"storage","fpreal32",
            "tuples",[[1,2,3]]]]]]],"pointcount",{"a":1}]"#;
        let e = flakes_from(&decode_ascii(twice).unwrap()).unwrap_err();
        assert!(
            e.contains("top level") && e.contains("\"pointcount\" appears more than once"),
            "{e}"
        );
        let in_values =
            br#"["pointcount",1,"attributes",["pointattributes",[[["name","P","type","numeric"],
            ["size",3,"storage","fpreal32","values",["size",3,"storage","fpreal32",
            "tuples",[[1,2,3]],"tuples",[[4,5,6]]]]]]]]"#;
        let e = flakes_from(&decode_ascii(in_values).unwrap()).unwrap_err();
        assert!(e.contains("\"tuples\" appears more than once"), "{e}");
    }

    #[test]
    fn paged_layout_with_packing_and_constant_pages() {
        // 3 points, pagesize 2, packing [1,2]; group 0 page 1 constant
        let doc = decode_ascii(
            br#"["pointcount",3,"attributes",["pointattributes",[[["name","P","type","numeric"],
            ["size",3,"storage","fpreal32","values",["size",3,"storage","fpreal32","pagesize",2,
            "packing",[1,2],"constantpageflags",[[false,true],[false,false]],
            "rawpagedata",[1,2, 10,11,20,21, 3, 30,31]]]]]]]"#,
        )
        .unwrap();
        let f = flakes_from(&doc).unwrap();
        assert_eq!(f.px, [1.0, 2.0, 3.0]);
        assert_eq!(f.py, [10.0, 20.0, 30.0]);
        assert_eq!(f.pz, [11.0, 21.0, 31.0]);
        assert_eq!(f.pscale, [1.0; 3]);
        assert_eq!(f.id, [0, 1, 2]);
    }

    /// `rawpagedata` is one flat list of numbers: tuples nested in it (fuzz seed 26: "tuples"
    /// renamed "rawpagedata" in a .geo.gz) are refused, not flattened, as the independent
    /// reader refuses them; the flat list of the same values reads.
    #[test]
    fn nested_rawpagedata_is_refused() {
        let doc = |raw: &str| {
            let text = format!(
                r#"["pointcount",2,"attributes",["pointattributes",[[["name","P","type","numeric"],
                ["size",3,"storage","fpreal32","values",["size",3,"storage","fpreal32",
                "rawpagedata",{raw}]]]]]]"#
            );
            decode_ascii(text.as_bytes()).unwrap()
        };
        let f = flakes_from(&doc("[1,2,3,4,5,6]")).unwrap();
        assert_eq!(
            (f.px, f.py, f.pz),
            (vec![1.0, 4.0], vec![2.0, 5.0], vec![3.0, 6.0])
        );
        for raw in [
            "[[1,2,3],[4,5,6]]",
            "[1,2,3,[4,5,6]]",
            "[1,2,3,4,5,{\"a\":6}]",
            "7",
        ] {
            let e = flakes_from(&doc(raw)).unwrap_err();
            assert!(
                e.contains("attribute P: rawpagedata is not a flat list of numbers"),
                "{raw}: {e}"
            );
        }
    }
}
