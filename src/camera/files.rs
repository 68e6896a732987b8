//! Calibration files: `camera.yaml` in OpenCV FileStorage YAML (as
//! `cv::FileStorage` writes it), and ROS `camera_info` YAML, read and written
//! by hand (generic YAML parsers reject `%YAML:1.0` and `!!opencv-matrix`).
//!
//! [`fsyaml`] is a small, careful parser for the YAML subset these files
//! use: directives, block mappings and sequences by indentation, flow
//! sequences and mappings (also spanning lines), plain and quoted scalars,
//! tags (kept, e.g. `!!opencv-matrix`), comments. Every node knows its line,
//! so errors read `camera.yaml:7: camera_matrix: expected 9 numbers, found 8`.

use std::fmt;
use std::path::Path;

use super::model::CameraModel;

/// An error in a file, naming the file, the line and the field when known.
#[derive(Debug, Clone, PartialEq)]
pub struct FileError {
    pub file: String,
    pub line: Option<usize>,
    pub field: Option<String>,
    pub message: String,
}

impl FileError {
    pub fn new(file: impl Into<String>, line: Option<usize>, field: Option<&str>, message: impl Into<String>) -> Self {
        FileError { file: file.into(), line, field: field.map(str::to_owned), message: message.into() }
    }
    /// The file could not be read at all.
    pub fn io(file: &Path, e: &std::io::Error) -> Self {
        let what = match e.kind() {
            std::io::ErrorKind::NotFound => "file not found".to_string(),
            _ => format!("cannot read: {e}"),
        };
        FileError::new(file.display().to_string(), None, None, what)
    }
}

impl fmt::Display for FileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
        }
        write!(f, ": ")?;
        if let Some(k) = &self.field {
            write!(f, "{k}: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for FileError {}

pub mod fsyaml {
    //! The YAML subset of OpenCV FileStorage and ROS calibration files.

    use super::FileError;

    #[derive(Debug, Clone, PartialEq)]
    pub enum Kind {
        /// A scalar as written (quotes removed); `quoted` tells it was a string.
        Scalar {
            text: String,
            quoted: bool,
        },
        Seq(Vec<Node>),
        Map(Vec<(String, Node)>),
    }

    #[derive(Debug, Clone, PartialEq)]
    pub struct Node {
        pub kind: Kind,
        /// 1-based line where the node starts.
        pub line: usize,
        /// A tag such as `!!opencv-matrix`, if any.
        pub tag: Option<String>,
    }

    impl Node {
        /// Value of `key` in a mapping (first occurrence).
        pub fn get(&self, key: &str) -> Option<&Node> {
            match &self.kind {
                Kind::Map(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
                _ => None,
            }
        }
        pub fn entries(&self) -> &[(String, Node)] {
            match &self.kind {
                Kind::Map(m) => m,
                _ => &[],
            }
        }
        pub fn as_scalar(&self) -> Option<&str> {
            match &self.kind {
                Kind::Scalar { text, .. } => Some(text),
                _ => None,
            }
        }
        pub fn is_null(&self) -> bool {
            matches!(&self.kind, Kind::Scalar { text, quoted: false } if text.is_empty() || text == "~" || text == "null")
        }
    }

    /// Parse a number as OpenCV and YAML write them (`1.`, `.5`, `1e-3`,
    /// `.Inf`, `.NaN`).
    pub fn parse_number(s: &str) -> Option<f64> {
        let t = s.trim();
        match t {
            ".inf" | ".Inf" | ".INF" | "+.inf" | "+.Inf" => return Some(f64::INFINITY),
            "-.inf" | "-.Inf" | "-.INF" => return Some(f64::NEG_INFINITY),
            ".nan" | ".NaN" | ".Nan" | ".NAN" => return Some(f64::NAN),
            _ => {}
        }
        // Rust's parser accepts "inf"/"nan" words; YAML does not write them so.
        if t.is_empty() || t.chars().any(|c| c.is_ascii_alphabetic() && c != 'e' && c != 'E') {
            return None;
        }
        t.parse::<f64>().ok()
    }

    struct Line {
        no: usize,
        indent: usize,
        text: String,
    }

    /// Strip a comment (a `#` at the start or after a blank, outside quotes).
    fn strip_comment(s: &str) -> &str {
        let b = s.as_bytes();
        let (mut in_s, mut in_d) = (false, false);
        for i in 0..b.len() {
            match b[i] {
                b'\'' if !in_d => in_s = !in_s,
                // a \" inside a double-quoted string does not close it
                b'"' if !in_s => {
                    let escaped = in_d && i > 0 && b[i - 1] == b'\\';
                    if !escaped {
                        in_d = !in_d;
                    }
                }
                b'#' if !in_s && !in_d && (i == 0 || b[i - 1] == b' ' || b[i - 1] == b'\t') => return &s[..i],
                _ => {}
            }
        }
        s
    }

    struct Parser<'a> {
        file: &'a str,
        lines: Vec<Line>,
        pos: usize,
    }

    /// Parse a whole document into its root node (a mapping).
    pub fn parse(text: &str, file: &str) -> Result<Node, FileError> {
        let mut lines = Vec::new();
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        for (i, raw) in text.lines().enumerate() {
            let no = i + 1;
            if raw.contains('\t') && raw.trim_start_matches(' ').starts_with('\t') {
                return Err(FileError::new(file, Some(no), None, "tab used for indentation (YAML allows spaces only)"));
            }
            let body = strip_comment(raw).trim_end();
            let trimmed = body.trim_start();
            if trimmed.is_empty() {
                continue;
            }
            let indent = body.len() - trimmed.len();
            // directives (%YAML:1.0, %YAML 1.2), document markers (a tag such
            // as "--- !!map" on the marker line is ignored)
            if indent == 0
                && (trimmed.starts_with('%') || trimmed == "---" || trimmed.starts_with("--- ") || trimmed == "...")
            {
                continue;
            }
            lines.push(Line { no, indent, text: trimmed.to_string() });
        }
        let mut p = Parser { file, lines, pos: 0 };
        if p.lines.is_empty() {
            return Ok(Node { kind: Kind::Map(Vec::new()), line: 1, tag: None });
        }
        let ind = p.lines[0].indent;
        let root = p.block(ind)?;
        if p.pos < p.lines.len() {
            let l = &p.lines[p.pos];
            return Err(FileError::new(file, Some(l.no), None, format!("unexpected indentation at '{}'", l.text)));
        }
        Ok(root)
    }

    impl<'a> Parser<'a> {
        fn err(&self, line: usize, field: Option<&str>, msg: impl Into<String>) -> FileError {
            FileError::new(self.file, Some(line), field, msg)
        }

        fn block(&mut self, indent: usize) -> Result<Node, FileError> {
            let l = &self.lines[self.pos];
            if l.text == "-" || l.text.starts_with("- ") {
                self.block_seq(indent)
            } else {
                self.block_map(indent)
            }
        }

        fn block_seq(&mut self, indent: usize) -> Result<Node, FileError> {
            let line0 = self.lines[self.pos].no;
            let mut items = Vec::new();
            while self.pos < self.lines.len() {
                let (no, ind, text) = {
                    let l = &self.lines[self.pos];
                    (l.no, l.indent, l.text.clone())
                };
                if ind != indent || !(text == "-" || text.starts_with("- ")) {
                    if ind > indent {
                        return Err(self.err(no, None, format!("unexpected indentation at '{text}'")));
                    }
                    break;
                }
                let rest = text[1..].trim_start().to_string();
                if rest.is_empty() {
                    self.pos += 1;
                    if self.pos < self.lines.len() && self.lines[self.pos].indent > indent {
                        let ni = self.lines[self.pos].indent;
                        items.push(self.block(ni)?);
                    } else {
                        items.push(Node {
                            kind: Kind::Scalar { text: String::new(), quoted: false },
                            line: no,
                            tag: None,
                        });
                    }
                } else if is_map_entry(&rest) {
                    // "- key: value": a mapping whose first line is this one
                    let ni = indent + (text.len() - rest.len());
                    self.lines[self.pos].indent = ni;
                    self.lines[self.pos].text = rest;
                    items.push(self.block_map(ni)?);
                } else {
                    self.pos += 1;
                    items.push(self.inline_value(&rest, no, None)?);
                }
            }
            Ok(Node { kind: Kind::Seq(items), line: line0, tag: None })
        }

        fn block_map(&mut self, indent: usize) -> Result<Node, FileError> {
            let line0 = self.lines[self.pos].no;
            let mut entries: Vec<(String, Node)> = Vec::new();
            while self.pos < self.lines.len() {
                let (no, ind, text) = {
                    let l = &self.lines[self.pos];
                    (l.no, l.indent, l.text.clone())
                };
                if ind < indent {
                    break;
                }
                if ind > indent {
                    return Err(self.err(no, None, format!("unexpected indentation at '{text}'")));
                }
                if text == "-" || text.starts_with("- ") {
                    break;
                }
                let Some((key, rest)) = split_key(&text) else {
                    return Err(self.err(no, None, format!("expected 'key: value', found '{text}'")));
                };
                if entries.iter().any(|(k, _)| *k == key) {
                    return Err(self.err(no, Some(&key), "duplicate key"));
                }
                let (tag, rest) = split_tag(rest);
                self.pos += 1;
                let value = if rest.is_empty() {
                    if self.pos < self.lines.len() && self.lines[self.pos].indent > indent {
                        let ni = self.lines[self.pos].indent;
                        let mut v = self.block(ni)?;
                        v.tag = tag;
                        v
                    } else if self.pos < self.lines.len()
                        && self.lines[self.pos].indent == indent
                        && (self.lines[self.pos].text == "-" || self.lines[self.pos].text.starts_with("- "))
                    {
                        let mut v = self.block_seq(indent)?;
                        v.tag = tag;
                        v
                    } else {
                        Node { kind: Kind::Scalar { text: String::new(), quoted: false }, line: no, tag }
                    }
                } else {
                    self.inline_value(rest.trim(), no, tag)?
                };
                entries.push((key, value));
            }
            Ok(Node { kind: Kind::Map(entries), line: line0, tag: None })
        }

        /// A value on the rest of a line: a scalar, or a flow collection that
        /// may continue on the following lines.
        fn inline_value(&mut self, rest: &str, no: usize, tag: Option<String>) -> Result<Node, FileError> {
            if rest.starts_with('[') || rest.starts_with('{') {
                // gather lines until the brackets balance
                let mut chars: Vec<(char, usize)> = rest.chars().map(|c| (c, no)).collect();
                loop {
                    match balance(&chars) {
                        Ok(true) => break,
                        Ok(false) => {}
                        Err(line) => return Err(self.err(line, None, "unbalanced brackets")),
                    }
                    if self.pos >= self.lines.len() {
                        return Err(self.err(no, None, "unterminated '[' or '{' (missing closing bracket)"));
                    }
                    let l = &self.lines[self.pos];
                    chars.push((' ', l.no));
                    chars.extend(l.text.chars().map(|c| (c, l.no)));
                    self.pos += 1;
                }
                let mut fp = Flow { c: &chars, i: 0, file: self.file };
                let mut v = fp.value(false)?;
                fp.ws();
                if fp.i < chars.len() {
                    let (c, l) = chars[fp.i];
                    return Err(self.err(l, None, format!("unexpected '{c}' after the closing bracket")));
                }
                v.tag = tag;
                return Ok(v);
            }
            let (text, quoted) = unquote(rest).map_err(|m| self.err(no, None, m))?;
            Ok(Node { kind: Kind::Scalar { text, quoted }, line: no, tag })
        }
    }

    /// true when brackets are balanced (outside quotes), Err(line) when a
    /// closing bracket has no opening one.
    fn balance(chars: &[(char, usize)]) -> Result<bool, usize> {
        let mut depth = 0i32;
        let (mut in_s, mut in_d) = (false, false);
        let mut prev = ' ';
        for &(c, l) in chars {
            match c {
                '\'' if !in_d => in_s = !in_s,
                '"' if !in_s && prev != '\\' => in_d = !in_d,
                '[' | '{' if !in_s && !in_d => depth += 1,
                ']' | '}' if !in_s && !in_d => {
                    depth -= 1;
                    if depth < 0 {
                        return Err(l);
                    }
                }
                _ => {}
            }
            prev = c;
        }
        Ok(depth == 0)
    }

    fn is_map_entry(s: &str) -> bool {
        !(s.starts_with('[') || s.starts_with('{') || s.starts_with('"') || s.starts_with('\''))
            && split_key(s).is_some()
    }

    /// "key: rest" → (key, rest). The colon must be followed by a blank or
    /// end the line; the key may be quoted.
    fn split_key(s: &str) -> Option<(String, &str)> {
        if let Some(q) = s.chars().next().filter(|c| *c == '"' || *c == '\'') {
            let end = s[1..].find(q)? + 1;
            let after = s[end + 1..].trim_start();
            let rest = after.strip_prefix(':')?;
            if !(rest.is_empty() || rest.starts_with(' ')) {
                return None;
            }
            return Some((s[1..end].to_string(), rest.trim_start()));
        }
        let b = s.as_bytes();
        for i in 0..b.len() {
            if b[i] == b':' && (i + 1 == b.len() || b[i + 1] == b' ') {
                let key = s[..i].trim_end();
                if key.is_empty() {
                    return None;
                }
                return Some((key.to_string(), s[i + 1..].trim_start()));
            }
        }
        None
    }

    fn split_tag(rest: &str) -> (Option<String>, &str) {
        if rest.starts_with('!') {
            let end = rest.find(' ').unwrap_or(rest.len());
            (Some(rest[..end].to_string()), rest[end..].trim_start())
        } else {
            (None, rest)
        }
    }

    /// A plain or quoted scalar on its own.
    fn unquote(s: &str) -> Result<(String, bool), String> {
        let s = s.trim();
        if let Some(body) = s.strip_prefix('"') {
            let mut out = String::new();
            let mut it = body.chars();
            loop {
                match it.next() {
                    None => return Err("unterminated double-quoted string".into()),
                    Some('"') => break,
                    Some('\\') => match it.next() {
                        Some('n') => out.push('\n'),
                        Some('t') => out.push('\t'),
                        Some('\\') => out.push('\\'),
                        Some('"') => out.push('"'),
                        Some('/') => out.push('/'),
                        Some(c) => {
                            out.push('\\');
                            out.push(c)
                        }
                        None => return Err("unterminated double-quoted string".into()),
                    },
                    Some(c) => out.push(c),
                }
            }
            if !it.as_str().trim().is_empty() {
                return Err(format!("unexpected text after the closing quote: '{}'", it.as_str().trim()));
            }
            return Ok((out, true));
        }
        if let Some(body) = s.strip_prefix('\'') {
            let mut out = String::new();
            let mut it = body.chars().peekable();
            loop {
                match it.next() {
                    None => return Err("unterminated single-quoted string".into()),
                    Some('\'') if it.peek() == Some(&'\'') => {
                        it.next();
                        out.push('\'')
                    }
                    Some('\'') => break,
                    Some(c) => out.push(c),
                }
            }
            let tail: String = it.collect();
            if !tail.trim().is_empty() {
                return Err(format!("unexpected text after the closing quote: '{}'", tail.trim()));
            }
            return Ok((out, true));
        }
        Ok((s.to_string(), false))
    }

    struct Flow<'c> {
        c: &'c [(char, usize)],
        i: usize,
        file: &'c str,
    }

    impl Flow<'_> {
        fn line(&self) -> usize {
            self.c.get(self.i).or(self.c.last()).map(|x| x.1).unwrap_or(0)
        }
        fn peek(&self) -> Option<char> {
            self.c.get(self.i).map(|x| x.0)
        }
        fn ws(&mut self) {
            while matches!(self.peek(), Some(' ') | Some('\t')) {
                self.i += 1;
            }
        }
        fn err(&self, msg: impl Into<String>) -> FileError {
            FileError::new(self.file, Some(self.line()), None, msg)
        }
        fn value(&mut self, in_map: bool) -> Result<Node, FileError> {
            self.ws();
            let line = self.line();
            let mut tag = None;
            if self.peek() == Some('!') {
                let s = self.i;
                while !matches!(self.peek(), None | Some(' ')) {
                    self.i += 1;
                }
                tag = Some(self.c[s..self.i].iter().map(|x| x.0).collect());
                self.ws();
            }
            let mut n = match self.peek() {
                Some('[') => {
                    self.i += 1;
                    let mut items = Vec::new();
                    loop {
                        self.ws();
                        match self.peek() {
                            Some(']') => {
                                self.i += 1;
                                break;
                            }
                            None => return Err(self.err("unterminated '['")),
                            _ => {}
                        }
                        items.push(self.value(false)?);
                        self.ws();
                        match self.peek() {
                            Some(',') => self.i += 1,
                            Some(']') => {}
                            Some(c) => return Err(self.err(format!("expected ',' or ']', found '{c}'"))),
                            None => return Err(self.err("unterminated '['")),
                        }
                    }
                    Node { kind: Kind::Seq(items), line, tag: None }
                }
                Some('{') => {
                    self.i += 1;
                    let mut entries: Vec<(String, Node)> = Vec::new();
                    loop {
                        self.ws();
                        match self.peek() {
                            Some('}') => {
                                self.i += 1;
                                break;
                            }
                            None => return Err(self.err("unterminated '{'")),
                            _ => {}
                        }
                        let kl = self.line();
                        let key = self.scalar(true)?;
                        let Kind::Scalar { text: key, .. } = key.kind else { unreachable!() };
                        self.ws();
                        if self.peek() != Some(':') {
                            return Err(self.err(format!("expected ':' after key '{key}'")));
                        }
                        self.i += 1;
                        let v = self.value(true)?;
                        if entries.iter().any(|(k, _)| *k == key) {
                            return Err(FileError::new(self.file, Some(kl), Some(&key), "duplicate key"));
                        }
                        entries.push((key, v));
                        self.ws();
                        match self.peek() {
                            Some(',') => self.i += 1,
                            Some('}') => {}
                            Some(c) => return Err(self.err(format!("expected ',' or '}}', found '{c}'"))),
                            None => return Err(self.err("unterminated '{'")),
                        }
                    }
                    Node { kind: Kind::Map(entries), line, tag: None }
                }
                _ => self.scalar(in_map)?,
            };
            n.tag = tag;
            Ok(n)
        }
        fn scalar(&mut self, key_or_map_value: bool) -> Result<Node, FileError> {
            self.ws();
            let line = self.line();
            match self.peek() {
                Some(q @ ('"' | '\'')) => {
                    let s = self.i;
                    self.i += 1;
                    let mut prev = q;
                    loop {
                        match self.peek() {
                            None => return Err(self.err("unterminated quoted string")),
                            Some(c) if c == q && !(q == '"' && prev == '\\') => {
                                self.i += 1;
                                break;
                            }
                            Some(c) => {
                                prev = c;
                                self.i += 1
                            }
                        }
                    }
                    let raw: String = self.c[s..self.i].iter().map(|x| x.0).collect();
                    let (text, quoted) = unquote(&raw).map_err(|m| self.err(m))?;
                    Ok(Node { kind: Kind::Scalar { text, quoted }, line, tag: None })
                }
                _ => {
                    let s = self.i;
                    while let Some(c) = self.peek() {
                        if c == ',' || c == ']' || c == '}' || c == '[' || c == '{' {
                            break;
                        }
                        if key_or_map_value && c == ':' {
                            break;
                        }
                        self.i += 1;
                    }
                    let text: String = self.c[s..self.i].iter().map(|x| x.0).collect::<String>().trim().to_string();
                    Ok(Node { kind: Kind::Scalar { text, quoted: false }, line, tag: None })
                }
            }
        }
    }

    // ------------------------------------------------------------ helpers ---

    /// A number field.
    pub fn number(n: &Node, file: &str, field: &str) -> Result<f64, FileError> {
        match &n.kind {
            Kind::Scalar { text, quoted: false } => parse_number(text)
                .ok_or_else(|| FileError::new(file, Some(n.line), Some(field), format!("'{text}' is not a number"))),
            Kind::Scalar { text, quoted: true } => Err(FileError::new(
                file,
                Some(n.line),
                Some(field),
                format!("expected a number, found the string \"{text}\""),
            )),
            _ => Err(FileError::new(file, Some(n.line), Some(field), "expected a number")),
        }
    }

    /// A finite number field.
    pub fn finite(n: &Node, file: &str, field: &str) -> Result<f64, FileError> {
        let v = number(n, file, field)?;
        if !v.is_finite() {
            return Err(FileError::new(file, Some(n.line), Some(field), format!("{v} is not a finite number")));
        }
        Ok(v)
    }

    /// A non-negative integer field.
    pub fn integer(n: &Node, file: &str, field: &str) -> Result<u64, FileError> {
        let v = number(n, file, field)?;
        if !(v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v < 1e15) {
            return Err(FileError::new(
                file,
                Some(n.line),
                Some(field),
                format!("expected a whole number >= 0, found {}", n.as_scalar().unwrap_or("?")),
            ));
        }
        Ok(v as u64)
    }

    /// A string field.
    pub fn string(n: &Node, file: &str, field: &str) -> Result<String, FileError> {
        match &n.kind {
            Kind::Scalar { text, .. } if !text.is_empty() => Ok(text.clone()),
            Kind::Scalar { .. } => Err(FileError::new(file, Some(n.line), Some(field), "is empty")),
            _ => Err(FileError::new(file, Some(n.line), Some(field), "expected a string")),
        }
    }

    /// (numbers, declared (rows, cols), line of the data)
    pub type Numbers = (Vec<f64>, Option<(u64, u64)>, usize);

    /// A list of finite numbers: a flow or block sequence, or an OpenCV /
    /// ROS matrix mapping (`rows`, `cols`, `dt`, `data`). Returns the numbers,
    /// the (rows, cols) the file declares if any, and the line of the data.
    pub fn numbers(n: &Node, file: &str, field: &str) -> Result<Numbers, FileError> {
        let seq_numbers = |s: &[Node]| -> Result<Vec<f64>, FileError> {
            s.iter()
                .enumerate()
                .map(|(i, x)| match &x.kind {
                    Kind::Scalar { text, quoted: false } => {
                        parse_number(text).filter(|v| v.is_finite()).ok_or_else(|| {
                            FileError::new(
                                file,
                                Some(x.line),
                                Some(field),
                                format!("element {} '{}' is not a finite number", i + 1, text),
                            )
                        })
                    }
                    _ => Err(FileError::new(
                        file,
                        Some(x.line),
                        Some(field),
                        format!("element {} is not a number", i + 1),
                    )),
                })
                .collect()
        };
        match &n.kind {
            Kind::Seq(s) => Ok((seq_numbers(s)?, None, n.line)),
            Kind::Map(_) => {
                let data = n
                    .get("data")
                    .ok_or_else(|| FileError::new(file, Some(n.line), Some(field), "matrix has no 'data'"))?;
                let Kind::Seq(s) = &data.kind else {
                    return Err(FileError::new(file, Some(data.line), Some(field), "'data' must be a list [ ... ]"));
                };
                let vals = seq_numbers(s)?;
                let rows = n.get("rows").map(|r| integer(r, file, &format!("{field}.rows"))).transpose()?;
                let cols = n.get("cols").map(|c| integer(c, file, &format!("{field}.cols"))).transpose()?;
                if let Some(dt) = n.get("dt") {
                    let d = dt.as_scalar().unwrap_or("");
                    if !matches!(d, "d" | "f" | "i" | "u" | "s" | "c" | "w") {
                        return Err(FileError::new(
                            file,
                            Some(dt.line),
                            Some(field),
                            format!("unknown matrix type dt: '{d}'"),
                        ));
                    }
                }
                let shape = match (rows, cols) {
                    (Some(r), Some(c)) => {
                        if r * c != vals.len() as u64 {
                            return Err(FileError::new(
                                file,
                                Some(data.line),
                                Some(field),
                                format!("rows x cols = {r} x {c} = {} but data has {} numbers", r * c, vals.len()),
                            ));
                        }
                        Some((r, c))
                    }
                    _ => None,
                };
                Ok((vals, shape, data.line))
            }
            Kind::Scalar { .. } => {
                Err(FileError::new(file, Some(n.line), Some(field), "expected a list of numbers or a matrix"))
            }
        }
    }

    /// Format a number so that it reads back exactly (OpenCV style for whole
    /// numbers: `0.`, `1.`).
    pub fn fmt_number(x: f64) -> String {
        if x.is_nan() {
            ".Nan".into()
        } else if x.is_infinite() {
            if x > 0.0 {
                ".Inf".into()
            } else {
                "-.Inf".into()
            }
        } else if x == x.trunc() && x.abs() < 1e15 {
            if x == 0.0 {
                "0.".into()
            } else {
                format!("{}.", x as i64)
            }
        } else {
            format!("{x:?}")
        }
    }

    /// `[ a, b, c ]`
    pub fn fmt_list(v: &[f64]) -> String {
        let items: Vec<String> = v.iter().map(|&x| fmt_number(x)).collect();
        format!("[ {} ]", items.join(", "))
    }

    /// A string as a YAML scalar: plain when safe, else double-quoted.
    pub fn fmt_string(s: &str) -> String {
        let plain = !s.is_empty()
            && s.chars().all(|c| c.is_ascii_alphanumeric() || "._/-+".contains(c))
            && !s.starts_with(['-', '.'])
            && parse_number(s).is_none();
        if plain {
            s.to_string()
        } else {
            let mut o = String::from("\"");
            for c in s.chars() {
                match c {
                    '"' => o.push_str("\\\""),
                    '\\' => o.push_str("\\\\"),
                    '\n' => o.push_str("\\n"),
                    c => o.push(c),
                }
            }
            o.push('"');
            o
        }
    }
}

use fsyaml::{integer, Kind, Node};

/// Read a camera calibration: OpenCV FileStorage YAML (`camera.yaml`,
/// `cv::FileStorage`/`cv2.FileStorage` output, `%YAML:1.0` or `%YAML 1.2`)
/// or ROS `camera_info` YAML.
pub fn read_camera_yaml(path: &Path) -> Result<CameraModel, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, &e))?;
    parse_camera_yaml(&text, &path.display().to_string())
}

/// Parse the text of a calibration file; `file` names it in errors.
pub fn parse_camera_yaml(text: &str, file: &str) -> Result<CameraModel, FileError> {
    let root = fsyaml::parse(text, file)?;
    if !matches!(root.kind, Kind::Map(_)) {
        return Err(FileError::new(file, Some(root.line), None, "expected a mapping of keys at the top level"));
    }
    let req = |k: &str| -> Result<&Node, FileError> {
        root.get(k).ok_or_else(|| FileError::new(file, None, Some(k), "missing (a camera calibration needs image_width, image_height, camera_matrix, distortion_coefficients)"))
    };
    let width = integer(req("image_width")?, file, "image_width")?;
    let height = integer(req("image_height")?, file, "image_height")?;
    for (k, v) in [("image_width", width), ("image_height", height)] {
        if v == 0 || v > 65535 {
            return Err(FileError::new(file, Some(req(k)?.line), Some(k), format!("{v} is not a usable image size")));
        }
    }

    let km = req("camera_matrix")?;
    let (k, shape, kline) = fsyaml::numbers(km, file, "camera_matrix")?;
    if k.len() != 9 {
        return Err(FileError::new(
            file,
            Some(kline),
            Some("camera_matrix"),
            format!("expected 9 numbers, found {}", k.len()),
        ));
    }
    if let Some((r, c)) = shape {
        if (r, c) != (3, 3) {
            return Err(FileError::new(
                file,
                Some(km.line),
                Some("camera_matrix"),
                format!("expected a 3x3 matrix, found {r}x{c}"),
            ));
        }
    }
    let (fx, skew, cx, z1, fy, cy, z2, z3, one) = (k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]);
    if !(fx > 0.0 && fy > 0.0) {
        return Err(FileError::new(
            file,
            Some(kline),
            Some("camera_matrix"),
            format!("focal lengths must be > 0, found fx {fx}, fy {fy}"),
        ));
    }
    if z1 != 0.0 || z2 != 0.0 || z3 != 0.0 || (one - 1.0).abs() > 1e-12 {
        return Err(FileError::new(
            file,
            Some(kline),
            Some("camera_matrix"),
            "not a camera matrix: expected [ fx, 0, cx, 0, fy, cy, 0, 0, 1 ]",
        ));
    }
    if skew.abs() > 1e-9 * fx {
        return Err(FileError::new(
            file,
            Some(kline),
            Some("camera_matrix"),
            format!("skew {skew} is not supported (element 2 must be 0)"),
        ));
    }

    let model = root.get("distortion_model").map(|m| m.as_scalar().unwrap_or("").to_string());
    if let Some(m) = &model {
        if !matches!(m.as_str(), "plumb_bob" | "rational_polynomial" | "") {
            let line = root.get("distortion_model").map(|n| n.line);
            return Err(FileError::new(
                file,
                line,
                Some("distortion_model"),
                format!("'{m}' is not supported (use plumb_bob: k1 k2 p1 p2 k3)"),
            ));
        }
    }
    let (dkey, dn) = ["distortion_coefficients", "dist_coeffs", "distortion_coeffs"]
        .iter()
        .find_map(|k| root.get(k).map(|n| (*k, n)))
        .ok_or_else(|| FileError::new(file, None, Some("distortion_coefficients"), "missing"))?;
    let (d, _, dline) = fsyaml::numbers(dn, file, dkey)?;
    let mut dist = [0.0; 5];
    match d.len() {
        0 => {}
        4 | 5 => dist[..d.len()].copy_from_slice(&d),
        8 | 12 | 14 => {
            if d[5..].iter().any(|&x| x != 0.0) {
                return Err(FileError::new(
                    file,
                    Some(dline),
                    Some(dkey),
                    format!(
                        "{} coefficients with rational/prism/tilt terms are not supported (only k1 k2 p1 p2 k3)",
                        d.len()
                    ),
                ));
            }
            dist.copy_from_slice(&d[..5]);
        }
        n => {
            return Err(FileError::new(
                file,
                Some(dline),
                Some(dkey),
                format!("expected 4 or 5 numbers (k1 k2 p1 p2 [k3]), found {n}"),
            ))
        }
    }
    Ok(CameraModel { width: width as u32, height: height as u32, fx, fy, cx, cy, dist })
}

/// camera.yaml text exactly as OpenCV's FileStorage writes it (numbers read
/// back bit-exactly).
pub fn camera_yaml_string(cam: &CameraModel) -> String {
    let k = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0];
    format!(
        "%YAML:1.0\n---\nimage_width: {}\nimage_height: {}\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: {}\ndistortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: {}\n",
        cam.width,
        cam.height,
        fsyaml::fmt_list(&k),
        fsyaml::fmt_list(&cam.dist)
    )
}

/// Write camera.yaml (OpenCV FileStorage YAML).
pub fn write_camera_yaml(path: &Path, cam: &CameraModel) -> Result<(), FileError> {
    std::fs::write(path, camera_yaml_string(cam))
        .map_err(|e| FileError::new(path.display().to_string(), None, None, format!("cannot write: {e}")))
}

/// A number as YAML 1.1 (PyYAML, rospy) reads it as a float: always with a
/// `.`, exponents signed (`1.0e-20`, not `1e-20`, which PyYAML takes for a
/// string). Reads back exactly.
fn ros_number(x: f64) -> String {
    let s = fsyaml::fmt_number(x);
    if s.starts_with('.') || s.starts_with("-.") {
        return s; // .Inf / .Nan
    }
    match s.split_once('e') {
        Some((m, e)) => {
            let m = if m.contains('.') { m.to_string() } else { format!("{m}.0") };
            let e = if e.starts_with('-') || e.starts_with('+') { e.to_string() } else { format!("+{e}") };
            format!("{m}e{e}")
        }
        None => s,
    }
}

fn ros_list(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|&x| ros_number(x)).collect();
    format!("[{}]", items.join(", "))
}

/// ROS `camera_info` YAML (camera_calibration_parsers' layout, plumb_bob).
/// Monocular: R = I, and P = [K | 0], because tiltcam rectifies into the
/// same camera matrix (its undistort stage keeps K).
pub fn ros_camera_info_string(cam: &CameraModel, camera_name: &str) -> String {
    let k = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0];
    let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let p = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: {}\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {}\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: {}\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: {}\n",
        cam.width,
        cam.height,
        fsyaml::fmt_string(camera_name),
        ros_list(&k),
        ros_list(&cam.dist),
        ros_list(&r),
        ros_list(&p)
    )
}

/// Write ROS camera_info YAML.
pub fn write_ros_camera_info(path: &Path, cam: &CameraModel, camera_name: &str) -> Result<(), FileError> {
    std::fs::write(path, ros_camera_info_string(cam, camera_name))
        .map_err(|e| FileError::new(path.display().to_string(), None, None, format!("cannot write: {e}")))
}

#[cfg(test)]
mod ros_writer_tests {
    use super::*;

    #[test]
    fn ros_camera_info_round_trips_and_is_yaml11_safe() {
        let cam = CameraModel {
            width: 720,
            height: 480,
            fx: 1087.741910162058,
            fy: 1087.8491069326187,
            cx: 364.39985766766665,
            cy: 240.58796822091008,
            dist: [
                -0.087_222_752_500_863_84,
                1.157_786_174_454_315_4,
                1e-20,
                0.007_313_352_736_858_611,
                -46.300_752_493_472_66,
            ],
        };
        let text = ros_camera_info_string(&cam, "cell 3 camera");
        assert!(text.contains("distortion_model: plumb_bob\n"), "{text}");
        assert!(text.contains("camera_name: \"cell 3 camera\"\n"), "{text}");
        assert!(text.contains("1.0e-20"), "{text}");
        assert!(text.contains("projection_matrix:\n  rows: 3\n  cols: 4\n  data: [1087.741910162058, 0., 364.39985766766665, 0., 0., 1087.8491069326187"), "{text}");
        assert_eq!(parse_camera_yaml(&text, "camera_info.yaml").unwrap(), cam);
        for (x, want) in [(1e-20, "1.0e-20"), (1.5e300, "1.5e+300"), (-2.0, "-2."), (0.25, "0.25")] {
            assert_eq!(ros_number(x), want);
            assert_eq!(fsyaml::parse_number(want), Some(x));
        }
    }
}

#[cfg(test)]
#[allow(clippy::excessive_precision)]
mod tests {
    use super::*;

    const DATASET_MD_EXAMPLE: &str = "%YAML:1.0
---
image_width: 704
image_height: 396
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 811.17, 0., 352.18, 0., 811.26, 197.85, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.25, 3.84, 0., 0., 0. ]
";

    #[test]
    fn writes_exactly_the_dataset_md_layout() {
        assert_eq!(camera_yaml_string(&CameraModel::study()), DATASET_MD_EXAMPLE);
    }

    #[test]
    fn camera_yaml_round_trip_is_exact() {
        let cam = CameraModel {
            width: 1280,
            height: 720,
            fx: 1087.741910162058,
            fy: 1087.8491069326187,
            cx: 364.39985766766665,
            cy: 240.58796822091008,
            dist: [
                -0.087222752500863837,
                1.1577861744543154,
                0.0016784024803369183,
                0.007313352736858611,
                -46.300752493472658,
            ],
        };
        let back = parse_camera_yaml(&camera_yaml_string(&cam), "camera.yaml").unwrap();
        assert_eq!(back, cam);
        let dir = std::env::temp_dir().join(format!("tiltcam-camfile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("camera.yaml");
        write_camera_yaml(&p, &CameraModel::study()).unwrap();
        assert_eq!(read_camera_yaml(&p).unwrap(), CameraModel::study());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn reads_the_real_opencv_calibration_file() {
        let p = crate::repo_dir().join("../shared/data/chessboard/opencv_calibration.yaml");
        let p = if p.exists() {
            p
        } else {
            Path::new("/work/shared/data/chessboard/opencv_calibration.yaml").to_path_buf()
        };
        if !p.exists() {
            eprintln!("skipped: {} not present", p.display());
            return;
        }
        let cam = read_camera_yaml(&p).unwrap();
        assert_eq!((cam.width, cam.height), (720, 480));
        assert_eq!(cam.fx, 1087.741910162058);
        assert_eq!(cam.fy, 1087.8491069326187);
        assert_eq!(cam.cx, 364.39985766766665);
        assert_eq!(cam.cy, 240.58796822091008);
        assert_eq!(
            cam.dist,
            [
                -0.087222752500863837,
                1.1577861744543154,
                0.0016784024803369183,
                0.007313352736858611,
                -46.300752493472658
            ]
        );
        // the OpenCV 4.6 file (%YAML:1.0, exponent notation) reads too
        let p46 = p.with_file_name("opencv_calibration_opencv460.yaml");
        if p46.exists() {
            let c = read_camera_yaml(&p46).unwrap();
            assert_eq!(c.fx, 1.0877394187485681e+03);
            assert_eq!(c.dist[4], -4.6371064103862153e+01);
        }
    }

    #[test]
    fn reads_ros_camera_info() {
        let ros = "image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [500.5, 0, 320.25, 0, 501.5, 240.75, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.02, 0.001, -0.002, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [500, 0, 320, 0, 0, 500, 240, 0, 0, 0, 1, 0]
";
        let c = parse_camera_yaml(ros, "left.yaml").unwrap();
        assert_eq!((c.width, c.height, c.fx, c.fy, c.cx, c.cy), (640, 480, 500.5, 501.5, 320.25, 240.75));
        assert_eq!(c.dist, [-0.1, 0.02, 0.001, -0.002, 0.0]);
        // flow-mapping form of the same
        let flow = "image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [500.5, 0, 320.25, 0, 501.5, 240.75, 0, 0, 1]}\ndistortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [-0.1, 0.02, 0.001, -0.002, 0]}\n";
        assert_eq!(parse_camera_yaml(flow, "f.yaml").unwrap(), c);
        // an unsupported model is refused by name
        let fish = ros.replace("plumb_bob", "equidistant");
        let e = parse_camera_yaml(&fish, "left.yaml").unwrap_err().to_string();
        assert!(e.starts_with("left.yaml:8: distortion_model: 'equidistant' is not supported"), "{e}");
    }

    #[test]
    fn malformed_files_name_file_line_and_field() {
        let bad = DATASET_MD_EXAMPLE.replace("0., 0., 1. ]\ndist", "0., 1. ]\ndist");
        let e = parse_camera_yaml(&bad, "camera.yaml").unwrap_err().to_string();
        assert_eq!(e, "camera.yaml:9: camera_matrix: rows x cols = 3 x 3 = 9 but data has 8 numbers");
        // without rows/cols the count itself is checked
        let bad = "%YAML:1.0\n---\nimage_width: 704\nimage_height: 396\ncamera_matrix: [ 811.17, 0., 352.18, 0., 811.26, 197.85, 0., 1. ]\ndistortion_coefficients: [ 0, 0, 0, 0, 0 ]\n";
        let e = parse_camera_yaml(bad, "camera.yaml").unwrap_err().to_string();
        assert_eq!(e, "camera.yaml:5: camera_matrix: expected 9 numbers, found 8");
        // a non-number on a continuation line names that line
        let bad = DATASET_MD_EXAMPLE.replace(
            "data: [ 811.17, 0., 352.18, 0., 811.26, 197.85, 0., 0., 1. ]",
            "data: [ 811.17, 0., 352.18,\n       0., 81x.26, 197.85, 0., 0., 1. ]",
        );
        let e = parse_camera_yaml(&bad, "camera.yaml").unwrap_err().to_string();
        assert_eq!(e, "camera.yaml:10: camera_matrix: element 5 '81x.26' is not a finite number");
        let bad = DATASET_MD_EXAMPLE.replace("image_height: 396\n", "");
        let e = parse_camera_yaml(&bad, "camera.yaml").unwrap_err().to_string();
        assert!(e.starts_with("camera.yaml: image_height: missing"), "{e}");
        let bad = DATASET_MD_EXAMPLE.replace("image_width: 704", "image_width: wide");
        let e = parse_camera_yaml(&bad, "camera.yaml").unwrap_err().to_string();
        assert_eq!(e, "camera.yaml:3: image_width: 'wide' is not a number");
        let bad = DATASET_MD_EXAMPLE.replace("data: [ -0.25, 3.84, 0., 0., 0. ]", "data: [ -0.25, 3.84, 0. ]");
        let e = parse_camera_yaml(&bad, "camera.yaml").unwrap_err().to_string();
        assert_eq!(e, "camera.yaml:14: distortion_coefficients: rows x cols = 1 x 5 = 5 but data has 3 numbers");
        let bad = DATASET_MD_EXAMPLE.replace("data: [ -0.25, 3.84, 0., 0., 0. ]", "data: [ -0.25, 3.84, 0., 0., 0.");
        let e = parse_camera_yaml(&bad, "camera.yaml").unwrap_err().to_string();
        assert_eq!(e, "camera.yaml:14: unterminated '[' or '{' (missing closing bracket)");
        let bad = DATASET_MD_EXAMPLE.replace("   cols: 3\n", "      cols: 3\n");
        let e = parse_camera_yaml(&bad, "camera.yaml").unwrap_err().to_string();
        assert_eq!(e, "camera.yaml:7: unexpected indentation at 'cols: 3'");
        let e = read_camera_yaml(Path::new("/nonexistent/dir/camera.yaml")).unwrap_err().to_string();
        assert_eq!(e, "/nonexistent/dir/camera.yaml: file not found");
    }

    #[test]
    fn yaml_subset_details() {
        let t = "%YAML 1.2\n---\n# comment\na: \"x # not a comment\"  # a comment\nb: 'it''s'\nlist:\n  - \"one\"\n  - two\nnested:\n  - k: 1\n    j: [1, 2,\n        3]\nempty:\n";
        let r = fsyaml::parse(t, "t.yaml").unwrap();
        assert_eq!(r.get("a").unwrap().as_scalar(), Some("x # not a comment"));
        assert_eq!(r.get("b").unwrap().as_scalar(), Some("it's"));
        match &r.get("list").unwrap().kind {
            Kind::Seq(s) => assert_eq!(s.iter().map(|n| n.as_scalar().unwrap()).collect::<Vec<_>>(), ["one", "two"]),
            k => panic!("{k:?}"),
        }
        let nested = r.get("nested").unwrap();
        let Kind::Seq(items) = &nested.kind else { panic!() };
        let (v, _, line) = fsyaml::numbers(items[0].get("j").unwrap(), "t.yaml", "j").unwrap();
        assert_eq!((v, line), (vec![1.0, 2.0, 3.0], 11));
        assert!(r.get("empty").unwrap().is_null());
        for (s, v) in [("1.", 1.0), (".5", 0.5), ("-2.5e-3", -2.5e-3), ("1.0877394187485681e+03", 1087.7394187485681)] {
            assert_eq!(fsyaml::parse_number(s), Some(v));
        }
        assert_eq!(fsyaml::parse_number("inf"), None);
        for x in [0.0, 1.0, -3.0, 811.17, 1e-20, -46.300752493472658, 1.5e300] {
            assert_eq!(fsyaml::parse_number(&fsyaml::fmt_number(x)), Some(x));
        }
    }
}
