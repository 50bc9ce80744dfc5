//! The ASCII JSON decoder.

use super::*;

struct Asc<'a> {
    d: &'a [u8],
    i: usize,
}

impl<'a> Asc<'a> {
    fn ws(&mut self) {
        while self.i < self.d.len() && matches!(self.d[self.i], b' ' | b'\t' | b'\n' | b'\r') {
            self.i += 1;
        }
    }
    fn peek(&mut self) -> R<u8> {
        self.ws();
        self.d
            .get(self.i)
            .copied()
            .ok_or_else(|| format!("unexpected end of file at byte {}", self.i))
    }
    fn expect(&mut self, c: u8) -> R<()> {
        let p = self.peek()?;
        if p != c {
            return Err(format!(
                "expected '{}' at byte {}, found '{}'",
                c as char, self.i, p as char
            ));
        }
        self.i += 1;
        Ok(())
    }
    fn number_text(&mut self) -> R<&'a str> {
        let s = self.i;
        while self.i < self.d.len()
            && matches!(
                self.d[self.i],
                b'-' | b'+' | b'.' | b'e' | b'E' | b'0'..=b'9'
            )
        {
            self.i += 1;
        }
        let t = &self.d[s..self.i];
        // JSON's grammar, which Houdini writes: a damaged "-0.5" → "-0." (or "1.", ".5",
        // "+1", "01") is no JSON number, and reading it as -0 would be a plausible wrong value
        if !json_number(t) {
            return Err(format!(
                "bad number {:?} at byte {s} (not a JSON number)",
                String::from_utf8_lossy(t)
            ));
        }
        std::str::from_utf8(t).map_err(|_| format!("bad number at byte {s}"))
    }
    fn number(&mut self) -> R<Value> {
        let at = self.i;
        let t = self.number_text()?;
        if !t.contains(['.', 'e', 'E']) {
            if let Ok(v) = t.parse::<i64>() {
                return Ok(Value::Int(v));
            }
        }
        match (t.parse::<f64>(), t.parse::<f32>()) {
            (Ok(d), Ok(s)) => Ok(Value::Real(d, s)),
            _ => Err(format!("bad number {t:?} at byte {at}")),
        }
    }
    fn string(&mut self) -> R<String> {
        self.expect(b'"')?;
        let start = self.i;
        let mut out = String::new();
        let mut run = start;
        loop {
            let c = *self
                .d
                .get(self.i)
                .ok_or_else(|| format!("unterminated string starting at byte {start}"))?;
            match c {
                b'"' => {
                    out.push_str(
                        std::str::from_utf8(&self.d[run..self.i])
                            .map_err(|_| format!("string at byte {start} is not UTF-8"))?,
                    );
                    self.i += 1;
                    return Ok(out);
                }
                b'\\' => {
                    out.push_str(
                        std::str::from_utf8(&self.d[run..self.i])
                            .map_err(|_| format!("string at byte {start} is not UTF-8"))?,
                    );
                    let e = *self
                        .d
                        .get(self.i + 1)
                        .ok_or_else(|| format!("unterminated string starting at byte {start}"))?;
                    self.i += 2;
                    match e {
                        b'n' => out.push('\n'),
                        b't' => out.push('\t'),
                        b'r' => out.push('\r'),
                        b'b' => out.push('\u{8}'),
                        b'f' => out.push('\u{c}'),
                        b'/' => out.push('/'),
                        b'\\' => out.push('\\'),
                        b'"' => out.push('"'),
                        b'u' => {
                            let h = self
                                .d
                                .get(self.i..self.i + 4)
                                .and_then(|h| std::str::from_utf8(h).ok())
                                .and_then(|h| u32::from_str_radix(h, 16).ok())
                                .ok_or_else(|| format!("bad \\u escape at byte {}", self.i))?;
                            self.i += 4;
                            out.push(char::from_u32(h).unwrap_or('\u{fffd}'));
                        }
                        _ => return Err(format!("bad escape at byte {}", self.i - 1)),
                    }
                    run = self.i;
                }
                // JSON strings hold no raw control characters (a NUL or a newline inside one is
                // a corrupt file, not text)
                c if c < 0x20 => {
                    return Err(format!(
                        "control character {c:#04x} inside the string starting at byte {start}"
                    ))
                }
                _ => self.i += 1,
            }
        }
    }
    fn word(&mut self, w: &[u8], v: Value) -> R<Value> {
        if self.d[self.i..].starts_with(w) {
            self.i += w.len();
            Ok(v)
        } else {
            Err(format!("unexpected character at byte {}", self.i))
        }
    }
    fn value(&mut self, depth: usize) -> R<Value> {
        if depth > MAX_DEPTH {
            return Err(format!("containers nested deeper than {MAX_DEPTH}"));
        }
        match self.peek()? {
            b'"' => Ok(Value::Str(self.string()?)),
            b'-' | b'0'..=b'9' => self.number(),
            b't' => self.word(b"true", Value::Bool(true)),
            b'f' => self.word(b"false", Value::Bool(false)),
            b'n' => self.word(b"null", Value::Null),
            b'{' => {
                self.i += 1;
                let mut out = Vec::new();
                if self.peek()? == b'}' {
                    self.i += 1;
                    return Ok(Value::Map(out));
                }
                loop {
                    let k = self.string()?;
                    self.expect(b':')?;
                    let v = self.value(depth + 1)?;
                    out.push((k, v));
                    match self.peek()? {
                        b',' => self.i += 1,
                        b'}' => {
                            self.i += 1;
                            return Ok(Value::Map(out));
                        }
                        c => {
                            return Err(format!(
                                "expected ',' or '}}' at byte {}, found '{}'",
                                self.i, c as char
                            ))
                        }
                    }
                }
            }
            b'[' => {
                self.i += 1;
                if self.peek()? == b']' {
                    self.i += 1;
                    return Ok(Value::Array(vec![]));
                }
                // numeric fast path: an array of numbers becomes `Nums::Dec`
                let mut d = Vec::new();
                let mut s = Vec::new();
                let mut vals: Vec<Value> = Vec::new();
                let mut numeric = true;
                loop {
                    let c = self.peek()?;
                    if numeric && matches!(c, b'-' | b'0'..=b'9') {
                        let at = self.i;
                        let t = self.number_text()?;
                        match (t.parse::<f64>(), t.parse::<f32>()) {
                            (Ok(x), Ok(y)) => {
                                d.push(x);
                                s.push(y);
                            }
                            _ => return Err(format!("bad number {t:?} at byte {at}")),
                        }
                    } else {
                        if numeric {
                            numeric = false;
                            vals = d
                                .iter()
                                .zip(&s)
                                .map(|(&x, &y)| {
                                    if x.fract() == 0.0 && x.abs() < 9.0e15 {
                                        Value::Int(x as i64)
                                    } else {
                                        Value::Real(x, y)
                                    }
                                })
                                .collect();
                        }
                        vals.push(self.value(depth + 1)?);
                    }
                    match self.peek()? {
                        b',' => self.i += 1,
                        b']' => {
                            self.i += 1;
                            return Ok(if numeric {
                                Value::Nums(Nums::Dec(d, s))
                            } else {
                                Value::Array(vals)
                            });
                        }
                        c => {
                            return Err(format!(
                                "expected ',' or ']' at byte {}, found '{}'",
                                self.i, c as char
                            ))
                        }
                    }
                }
            }
            c => Err(format!(
                "unexpected character '{}' at byte {}",
                c as char, self.i
            )),
        }
    }
}

/// Decode ASCII JSON.
pub fn decode_ascii(d: &[u8]) -> R<Value> {
    let mut a = Asc { d, i: 0 };
    let v = a.value(0)?;
    a.ws();
    if a.i != d.len() {
        return Err(format!("{} bytes after the document", d.len() - a.i));
    }
    Ok(v)
}

/// `-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?` (RFC 8259 §6).
fn json_number(t: &[u8]) -> bool {
    let digits = |i: &mut usize| {
        let s = *i;
        while *i < t.len() && t[*i].is_ascii_digit() {
            *i += 1;
        }
        *i > s
    };
    let mut i = 0;
    if t.first() == Some(&b'-') {
        i += 1;
    }
    match t.get(i) {
        Some(b'0') => i += 1,
        Some(b'1'..=b'9') => {
            digits(&mut i);
        }
        _ => return false,
    }
    if t.get(i) == Some(&b'.') {
        i += 1;
        if !digits(&mut i) {
            return false;
        }
    }
    if matches!(t.get(i), Some(b'e' | b'E')) {
        i += 1;
        if matches!(t.get(i), Some(b'+' | b'-')) {
            i += 1;
        }
        if !digits(&mut i) {
            return false;
        }
    }
    i == t.len()
}
