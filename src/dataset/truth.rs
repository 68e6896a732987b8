//! truth.csv: one row per image (DATASET.md). Columns are found by their
//! header name, in any order: `file`, `tilt_x_deg`, `tilt_y_deg` (required),
//! `yaw_deg` (0 when absent), `class`, `expect` (`valid` | `invalid`,
//! default valid); other columns are kept as extras and otherwise ignored.

use std::path::Path;

use crate::camera::files::FileError;
use crate::geometry::tilt::Tilt;
use crate::messages::Truth;

/// Should the frame be measured (valid) or refused (invalid)?
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum Expect {
    #[default]
    Valid,
    Invalid,
}

impl Expect {
    pub fn as_str(self) -> &'static str {
        match self {
            Expect::Valid => "valid",
            Expect::Invalid => "invalid",
        }
    }
}

/// One row of truth.csv.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthRow {
    /// 1-based line in truth.csv (0 for rows made in memory).
    pub line: usize,
    /// Image path relative to the dataset directory, as written.
    pub file: String,
    /// The tilt (meaningless, zero, when `expect` is Invalid and the file
    /// left the columns empty).
    pub tilt: Tilt,
    pub class: Option<String>,
    pub expect: Expect,
    /// Other columns (name, value), in file order.
    pub extra: Vec<(String, String)>,
}

impl TruthRow {
    pub fn new(file: impl Into<String>, tilt: Tilt) -> Self {
        TruthRow { line: 0, file: file.into(), tilt, class: None, expect: Expect::Valid, extra: Vec::new() }
    }
    /// The ground truth as it travels with a frame.
    pub fn truth(&self) -> Truth {
        Truth {
            known: 1,
            expect_invalid: (self.expect == Expect::Invalid) as u8,
            reference_moved: 0,
            _pad: [0; 5],
            tilt_x_deg: self.tilt.tilt_x_deg,
            tilt_y_deg: self.tilt.tilt_y_deg,
            yaw_deg: self.tilt.yaw_deg,
        }
    }
    pub fn extra(&self, name: &str) -> Option<&str> {
        self.extra.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }
}

/// Split one CSV record (RFC 4180 quoting with "" escapes). Returns the
/// fields, or an error message.
fn split_record(line: &str) -> Result<Vec<String>, String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut chars = line.chars().peekable();
    let mut quoted = false;
    let mut was_quoted = false;
    while let Some(c) = chars.next() {
        if quoted {
            if c == '"' {
                if chars.peek() == Some(&'"') {
                    chars.next();
                    cur.push('"');
                } else {
                    quoted = false;
                }
            } else {
                cur.push(c);
            }
        } else {
            match c {
                ',' => {
                    out.push(if was_quoted {
                        std::mem::take(&mut cur)
                    } else {
                        std::mem::take(&mut cur).trim().to_string()
                    });
                    was_quoted = false;
                }
                '"' if cur.trim().is_empty() => {
                    cur.clear();
                    quoted = true;
                    was_quoted = true;
                }
                c => {
                    if was_quoted && !c.is_whitespace() {
                        return Err(format!("text after a closing quote in field {}", out.len() + 1));
                    }
                    if !was_quoted {
                        cur.push(c);
                    }
                }
            }
        }
    }
    if quoted {
        return Err(format!("unterminated quote in field {}", out.len() + 1));
    }
    out.push(if was_quoted { cur } else { cur.trim().to_string() });
    Ok(out)
}

fn quote_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) || s.trim() != s {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Shortest text that reads back to exactly `x`.
fn fmt_f64(x: f64) -> String {
    if x == 0.0 {
        "0".into()
    } else {
        format!("{x}")
    }
}

/// Parse truth.csv text; `file` names it in errors.
pub fn parse_truth_csv(text: &str, file: &str) -> Result<Vec<TruthRow>, FileError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines =
        text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r'))).filter(|(_, l)| !l.trim().is_empty());
    let Some((hline, header)) = lines.next() else {
        return Err(FileError::new(
            file,
            None,
            None,
            "empty file (expected a header: file,tilt_x_deg,tilt_y_deg,yaw_deg)",
        ));
    };
    let cols = split_record(header).map_err(|m| FileError::new(file, Some(hline), Some("header"), m))?;
    let cols: Vec<String> = cols.iter().map(|c| c.trim().to_ascii_lowercase()).collect();
    for (i, c) in cols.iter().enumerate() {
        if c.is_empty() {
            return Err(FileError::new(file, Some(hline), Some("header"), format!("column {} has no name", i + 1)));
        }
        if cols[..i].contains(c) {
            return Err(FileError::new(file, Some(hline), Some("header"), format!("column '{c}' appears twice")));
        }
    }
    let idx = |name: &str| cols.iter().position(|c| c == name);
    let need = |name: &str| {
        idx(name).ok_or_else(|| {
            FileError::new(
                file,
                Some(hline),
                Some("header"),
                format!("missing column '{name}' (need file, tilt_x_deg, tilt_y_deg)"),
            )
        })
    };
    let (i_file, i_x, i_y) = (need("file")?, need("tilt_x_deg")?, need("tilt_y_deg")?);
    let (i_yaw, i_class, i_expect) = (idx("yaw_deg"), idx("class"), idx("expect"));
    let known = [Some(i_file), Some(i_x), Some(i_y), i_yaw, i_class, i_expect];

    let mut rows: Vec<TruthRow> = Vec::new();
    let mut seen: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    for (no, line) in lines {
        let f = split_record(line).map_err(|m| FileError::new(file, Some(no), None, m))?;
        if f.len() != cols.len() {
            return Err(FileError::new(
                file,
                Some(no),
                None,
                format!("expected {} fields ({}), found {}", cols.len(), cols.join(","), f.len()),
            ));
        }
        let name = &f[i_file];
        if name.is_empty() {
            return Err(FileError::new(file, Some(no), Some("file"), "is empty"));
        }
        if let Some(first) = seen.insert(name.clone(), no) {
            return Err(FileError::new(
                file,
                Some(no),
                Some("file"),
                format!("'{name}' is listed twice (first on line {first})"),
            ));
        }
        let expect = match i_expect.map(|i| f[i].to_ascii_lowercase()) {
            None => Expect::Valid,
            Some(e) if e.is_empty() || e == "valid" => Expect::Valid,
            Some(e) if e == "invalid" => Expect::Invalid,
            Some(_) => {
                return Err(FileError::new(
                    file,
                    Some(no),
                    Some("expect"),
                    format!("'{}' must be 'valid' or 'invalid'", f[i_expect.unwrap()]),
                ));
            }
        };
        let num = |i: usize, col: &str, required: bool| -> Result<f64, FileError> {
            let s = f[i].as_str();
            if s.is_empty() {
                return if required { Err(FileError::new(file, Some(no), Some(col), "is empty")) } else { Ok(0.0) };
            }
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() && !s.chars().any(|c| c.is_ascii_alphabetic() && c != 'e' && c != 'E') => Ok(v),
                _ if !required => Ok(0.0),
                _ => Err(FileError::new(file, Some(no), Some(col), format!("'{s}' is not a number"))),
            }
        };
        // the tilt of an expect=invalid row is ignored: parse it if it is there
        let strict = expect == Expect::Valid;
        let tilt = Tilt {
            tilt_x_deg: num(i_x, "tilt_x_deg", strict)?,
            tilt_y_deg: num(i_y, "tilt_y_deg", strict)?,
            yaw_deg: match i_yaw {
                Some(i) if !f[i].is_empty() => num(i, "yaw_deg", strict)?,
                _ => 0.0,
            },
        };
        let class = i_class.map(|i| f[i].clone()).filter(|c| !c.is_empty());
        let extra =
            (0..cols.len()).filter(|i| !known.contains(&Some(*i))).map(|i| (cols[i].clone(), f[i].clone())).collect();
        rows.push(TruthRow { line: no, file: name.clone(), tilt, class, expect, extra });
    }
    Ok(rows)
}

pub fn read_truth_csv(path: &Path) -> Result<Vec<TruthRow>, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, &e))?;
    parse_truth_csv(&text, &path.display().to_string())
}

/// truth.csv text: `file,tilt_x_deg,tilt_y_deg,yaw_deg`, then `class` if
/// any row has one, `expect` if any row is invalid, then the extra columns
/// (first-seen order). Numbers are written so they read back exactly.
pub fn truth_csv_string(rows: &[TruthRow]) -> String {
    let has_class = rows.iter().any(|r| r.class.is_some());
    let has_expect = rows.iter().any(|r| r.expect == Expect::Invalid);
    let mut extras: Vec<&str> = Vec::new();
    for r in rows {
        for (k, _) in &r.extra {
            if !extras.contains(&k.as_str()) {
                extras.push(k);
            }
        }
    }
    let mut s = String::from("file,tilt_x_deg,tilt_y_deg,yaw_deg");
    if has_class {
        s.push_str(",class");
    }
    if has_expect {
        s.push_str(",expect");
    }
    for e in &extras {
        s.push(',');
        s.push_str(&quote_field(e));
    }
    s.push('\n');
    for r in rows {
        s.push_str(&quote_field(&r.file));
        for v in [r.tilt.tilt_x_deg, r.tilt.tilt_y_deg, r.tilt.yaw_deg] {
            s.push(',');
            s.push_str(&fmt_f64(v));
        }
        if has_class {
            s.push(',');
            s.push_str(&quote_field(r.class.as_deref().unwrap_or("")));
        }
        if has_expect {
            s.push(',');
            s.push_str(r.expect.as_str());
        }
        for e in &extras {
            s.push(',');
            s.push_str(&quote_field(r.extra(e).unwrap_or("")));
        }
        s.push('\n');
    }
    s
}

pub fn write_truth_csv(path: &Path, rows: &[TruthRow]) -> Result<(), FileError> {
    std::fs::write(path, truth_csv_string(rows))
        .map_err(|e| FileError::new(path.display().to_string(), None, None, format!("cannot write: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(x: f64, y: f64, z: f64) -> Tilt {
        Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: z }
    }

    #[test]
    fn truth_csv_round_trip() {
        let mut a = TruthRow::new("images/000123.png", t(3.25, -0.125, 0.01));
        a.class = Some("x+3".into());
        a.extra = vec![("noise".into(), "2.0".into())];
        let mut b = TruthRow::new("images/with, comma.png", t(-9.876543210987654, 1e-7, 0.0));
        b.expect = Expect::Invalid;
        b.extra = vec![("note".into(), "said \"hi\"".into())];
        let rows = vec![a, b];
        let text = truth_csv_string(&rows);
        assert!(text.starts_with("file,tilt_x_deg,tilt_y_deg,yaw_deg,class,expect,noise,note\nimages/000123.png,3.25,-0.125,0.01,x+3,valid,2.0,\n"), "{text}");
        let back = parse_truth_csv(&text, "truth.csv").unwrap();
        assert_eq!(back.len(), 2);
        for (r, w) in back.iter().zip(&rows) {
            assert_eq!((&r.file, r.tilt, &r.class, r.expect), (&w.file, w.tilt, &w.class, w.expect));
            for (k, v) in &w.extra {
                assert_eq!(r.extra(k), Some(v.as_str()));
            }
        }
        assert_eq!(back[0].line, 2);
        assert_eq!(back[1].truth().expect_invalid, 1);
    }

    #[test]
    fn reads_the_dataset_md_example_and_variants() {
        let r = parse_truth_csv(
            "file,tilt_x_deg,tilt_y_deg,yaw_deg,class\nimages/000123.png,3.2500,-0.1250,0.0100,x+3\n",
            "truth.csv",
        )
        .unwrap();
        assert_eq!(r[0].tilt, t(3.25, -0.125, 0.01));
        assert_eq!(r[0].class.as_deref(), Some("x+3"));
        // any column order, no yaw, CRLF, BOM, blank lines, extra columns
        let r = parse_truth_csv(
            "\u{feff}tilt_y_deg,file,occlusion,tilt_x_deg,expect\r\n\r\n1.5,a.png,0.3,-2,\r\n,b.png,0.9,,invalid\r\n",
            "truth.csv",
        )
        .unwrap();
        assert_eq!((r[0].tilt, r[0].expect, r[0].extra("occlusion")), (t(-2.0, 1.5, 0.0), Expect::Valid, Some("0.3")));
        assert_eq!((r[1].file.as_str(), r[1].expect, r[1].line), ("b.png", Expect::Invalid, 4));
    }

    #[test]
    fn malformed_truth_names_line_and_field() {
        let h = "file,tilt_x_deg,tilt_y_deg,yaw_deg\n";
        let mut body = String::from(h);
        for i in 0..10 {
            body.push_str(&format!("images/{i:06}.png,1,2,0\n"));
        }
        let cases = [
            (format!("{body}images/x.png,abc,2,0\n"), "truth.csv:12: tilt_x_deg: 'abc' is not a number"),
            (format!("{body}images/x.png,1,,0\n"), "truth.csv:12: tilt_y_deg: is empty"),
            (
                format!("{body}images/x.png,1,2\n"),
                "truth.csv:12: expected 4 fields (file,tilt_x_deg,tilt_y_deg,yaw_deg), found 3",
            ),
            (
                format!("{body}images/000003.png,1,2,0\n"),
                "truth.csv:12: file: 'images/000003.png' is listed twice (first on line 5)",
            ),
            (format!("{body}images/x.png,1,2,inf\n"), "truth.csv:12: yaw_deg: 'inf' is not a number"),
            (format!("{body}\"images/x.png,1,2,0\n"), "truth.csv:12: unterminated quote in field 1"),
            (
                "file,tilt_x_deg,yaw_deg\na.png,1,2\n".to_string(),
                "truth.csv:1: header: missing column 'tilt_y_deg' (need file, tilt_x_deg, tilt_y_deg)",
            ),
            (
                "file,tilt_x_deg,tilt_y_deg,expect\na.png,1,2,maybe\n".to_string(),
                "truth.csv:2: expect: 'maybe' must be 'valid' or 'invalid'",
            ),
            (String::new(), "truth.csv: empty file (expected a header: file,tilt_x_deg,tilt_y_deg,yaw_deg)"),
        ];
        for (text, want) in cases {
            assert_eq!(parse_truth_csv(&text, "truth.csv").unwrap_err().to_string(), want);
        }
    }
}
