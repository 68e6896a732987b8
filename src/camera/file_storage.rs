//! OpenCV's own `cv::FileStorage` (YAML) for tiltcam's files, read and
//! written through the opencv crate, with errors that name the file, the line
//! and the field.
//!
//! FileStorage knows no line numbers once a file is parsed, so the line of a
//! field is the line of its top-level key in the text (found by [`KeyLines`]);
//! OpenCV's own parse errors carry their line, and name the field whose block
//! holds that line.

use std::path::Path;

use opencv::core::{self, DataType, FileNode, FileStorage, FileStorage_Mode, Mat, Vector};
use opencv::prelude::*;

use super::files::FileError;

/// A value read from a file, with the line its key is on when known.
#[derive(Debug, Clone, PartialEq)]
pub struct Field<T> {
    pub value: T,
    pub line: Option<usize>,
}

/// Numbers of a list or a matrix, with the (rows, cols) the file declares.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    pub values: Vec<f64>,
    pub shape: Option<(usize, usize)>,
}

impl Matrix {
    /// Check that the declared shape holds as many numbers as there are.
    pub fn new(values: Vec<f64>, shape: Option<(usize, usize)>) -> Result<Self, String> {
        if let Some((r, c)) = shape {
            if r * c != values.len() {
                return Err(format!("rows x cols = {r} x {c} = {} but data has {} numbers", r * c, values.len()));
            }
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!("element {} ({}) is not a finite number", i + 1, values[i]));
        }
        Ok(Matrix { values, shape })
    }
}

/// The top-level keys of a YAML text, the lines they are on (1-based) and
/// what follows their colon.
#[derive(Debug, Clone, Default)]
pub struct KeyLines(Vec<(String, usize, String)>);

impl KeyLines {
    pub fn of(text: &str) -> Self {
        let mut keys = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let at_top = line.starts_with(|c: char| !(c.is_whitespace() || "#%-.[{".contains(c)));
            if let Some((key, rest)) = line.split_once(':').filter(|_| at_top) {
                keys.push((key.trim().trim_matches(['"', '\'']).to_string(), i + 1, rest.trim().to_string()));
            }
        }
        KeyLines(keys)
    }
    /// Line of the first occurrence of `key`.
    pub fn line(&self, key: &str) -> Option<usize> {
        self.nth_line(key, 0)
    }
    /// Line of the `n`-th (0-based) occurrence of `key`.
    fn nth_line(&self, key: &str, n: usize) -> Option<usize> {
        self.0.iter().filter(|(k, ..)| k == key).nth(n).map(|&(_, l, _)| l)
    }
    /// What follows the colon of `key` on its line.
    fn rest(&self, key: &str) -> Option<&str> {
        self.0.iter().find(|(k, ..)| k == key).map(|(.., r)| r.as_str())
    }
    /// The value of `key` on `line` when it starts like a number but is none
    /// (`4.6.0`): OpenCV's parser fails on such unquoted text.
    fn unquoted_non_number(&self, key: &str, line: usize) -> Option<&str> {
        let (.., rest) = self.0.iter().find(|(k, l, _)| k == key && *l == line)?;
        let value = rest.split(" #").next().unwrap_or("").trim();
        let numeric_start = value.starts_with(|c: char| c.is_ascii_digit() || "+-.".contains(c));
        (numeric_start && value.parse::<f64>().is_err()).then_some(value)
    }
    /// The key whose block holds `line`.
    pub fn key_at(&self, line: usize) -> Option<&str> {
        self.0.iter().rev().find(|&&(_, l, _)| l <= line).map(|(k, ..)| k.as_str())
    }
}

fn cv_error(file: &str, e: &opencv::Error) -> FileError {
    FileError::new(file, None, None, format!("OpenCV FileStorage: {}", e.message.trim()))
}

/// OpenCV's parse errors end in `'(LINE): what'` (4.x) or `'NAME(LINE): what'`
/// (5.x): the line and what.
fn parse_error_line(message: &str) -> Option<(usize, String)> {
    let body = message.trim().trim_end_matches('\'');
    let (head, what) = body.rsplit_once("): ")?;
    let (_, digits) = head.rsplit_once('(')?;
    Some((digits.parse().ok()?, what.trim().to_string()))
}

/// A file opened for reading by OpenCV's FileStorage.
pub struct FileStorageReader {
    fs: FileStorage,
    file: String,
    keys: KeyLines,
}

impl FileStorageReader {
    pub fn open(path: &Path) -> Result<Self, FileError> {
        let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, &e))?;
        Self::from_text(&text, &path.display().to_string())
    }

    /// Parse `text` (YAML with a `%YAML` directive); `file` names it in errors.
    pub fn from_text(text: &str, file: &str) -> Result<Self, FileError> {
        let keys = KeyLines::of(text);
        let flags =
            FileStorage_Mode::READ as i32 | FileStorage_Mode::MEMORY as i32 | FileStorage_Mode::FORMAT_YAML as i32;
        let fs = FileStorage::new(text, flags, "").map_err(|e| match parse_error_line(&e.message) {
            Some((line, what)) => {
                let key = keys.key_at(line);
                let hint = key
                    .and_then(|k| keys.unquoted_non_number(k, line))
                    .map(|v| format!(" ('{v}' is text to OpenCV only in double quotes: write \"{v}\")"))
                    .unwrap_or_default();
                FileError::new(file, Some(line), key, format!("not valid OpenCV FileStorage YAML: {what}{hint}"))
            }
            None => cv_error(file, &e),
        })?;
        let reader = FileStorageReader { fs, file: file.to_string(), keys };
        reader.refuse_duplicate_keys()?;
        Ok(reader)
    }

    /// FileStorage keeps the first of two equal keys without a word: refuse them.
    fn refuse_duplicate_keys(&self) -> Result<(), FileError> {
        let names = self.cv(self.fs.root_def().and_then(|root| root.keys()))?.to_vec();
        for (i, name) in names.iter().enumerate() {
            if names[..i].contains(name) {
                let line = self.keys.nth_line(name, 1);
                return Err(FileError::new(&self.file, line, Some(name), "duplicate key (remove one of the two)"));
            }
        }
        Ok(())
    }

    pub fn file(&self) -> &str {
        &self.file
    }
    pub fn line_of(&self, key: &str) -> Option<usize> {
        self.keys.line(key)
    }
    /// An error about `key`, at its line.
    pub fn error(&self, key: &str, message: impl Into<String>) -> FileError {
        FileError::new(&self.file, self.line_of(key), Some(key), message)
    }
    fn cv<T>(&self, r: opencv::Result<T>) -> Result<T, FileError> {
        r.map_err(|e| cv_error(&self.file, &e))
    }
    /// OpenCV's error about the value of `key`.
    fn cv_at<T>(&self, key: &str, r: opencv::Result<T>) -> Result<T, FileError> {
        r.map_err(|e| self.error(key, format!("OpenCV FileStorage: {}", e.message.trim())))
    }

    /// The node of a top-level key; None when the key is absent or has an
    /// empty value.
    pub fn node(&self, key: &str) -> Result<Option<FileNode>, FileError> {
        let n = self.cv(self.fs.get_node(key))?;
        let empty_string = self.cv(n.is_string())? && self.cv(n.string())?.is_empty();
        Ok((!(self.cv(n.is_none())? || empty_string)).then_some(n))
    }

    /// A whole number.
    pub fn integer(&self, key: &str) -> Result<Option<Field<i64>>, FileError> {
        let Some(n) = self.node(key)? else { return Ok(None) };
        let line = self.line_of(key);
        if self.cv(n.is_int())? {
            return Ok(Some(Field { value: self.cv(n.to_i32())? as i64, line }));
        }
        let message = if self.cv(n.is_real())? {
            format!("expected a whole number, found {}", self.cv(n.real())?)
        } else if self.cv(n.is_string())? {
            format!("'{}' is not a number", self.cv(n.string())?)
        } else {
            "expected a number".to_string()
        };
        Err(self.error(key, message))
    }

    /// A string.
    pub fn string(&self, key: &str) -> Result<Option<Field<String>>, FileError> {
        let Some(n) = self.node(key)? else { return Ok(None) };
        if !self.cv(n.is_string())? {
            return Err(self.error(key, "expected a string (write it in double quotes)"));
        }
        let mut value = self.cv(n.string())?;
        // OpenCV keeps a comment after an unquoted string as part of it; YAML
        // (and DATASET.md's example) end the string before " #".
        let quoted = self.keys.rest(key).is_some_and(|r| r.starts_with(['"', '\'']));
        if let Some(i) = value.find(" #").or_else(|| value.find("\t#")).filter(|_| !quoted) {
            value = value[..i].trim_end().to_string();
        }
        Ok(Some(Field { value, line: self.line_of(key) }))
    }

    /// The numbers of a sequence, each checked to be a number.
    fn seq_numbers(&self, key: &str, seq: &FileNode) -> Result<Vec<f64>, FileError> {
        let len = self.cv(seq.size())?;
        let mut values = Vec::with_capacity(len);
        for i in 0..len {
            let x = self.cv(seq.at(i as i32))?;
            if !(self.cv(x.is_int())? || self.cv(x.is_real())?) {
                let what = if self.cv(x.is_string())? { format!(" '{}'", self.cv(x.string())?) } else { String::new() };
                return Err(self.error(key, format!("element {}{what} is not a number", i + 1)));
            }
            values.push(self.cv(x.real())?);
        }
        Ok(values)
    }

    /// Numbers: a list `[ a, b, c ]`, or a matrix (`rows`, `cols`, `dt`,
    /// `data`; `!!opencv-matrix` is read by OpenCV's own `FileNode::mat`).
    pub fn matrix(&self, key: &str) -> Result<Option<Field<Matrix>>, FileError> {
        let Some(n) = self.node(key)? else { return Ok(None) };
        let line = self.line_of(key);
        if self.cv(n.is_seq())? {
            let m = Matrix::new(self.seq_numbers(key, &n)?, None).map_err(|m| self.error(key, m))?;
            return Ok(Some(Field { value: m, line }));
        }
        if !self.cv(n.is_map())? {
            return Err(self.error(key, "expected a list of numbers [ ... ] or a matrix"));
        }
        let data = self.cv(n.get("data"))?;
        if self.cv(data.is_none())? {
            return Err(self.error(key, "matrix has no 'data'"));
        }
        if !self.cv(data.is_seq())? {
            return Err(self.error(key, "'data' must be a list [ ... ]"));
        }
        let mut dims = [None, None];
        for (dim, name) in dims.iter_mut().zip(["rows", "cols"]) {
            let d = self.cv(n.get(name))?;
            if self.cv(d.is_none())? {
                continue;
            }
            if !self.cv(d.is_int())? || self.cv(d.to_i32())? < 0 {
                return Err(self.error(key, format!("{name} must be a whole number >= 0")));
            }
            *dim = Some(self.cv(d.to_i32())? as usize);
        }
        let shape = match dims {
            [Some(r), Some(c)] => Some((r, c)),
            _ => None,
        };
        let listed = self.seq_numbers(key, &data)?;
        let dt = self.cv(n.get("dt"))?;
        let values = if self.cv(dt.is_none())? {
            listed
        } else {
            let dt = self.cv(dt.string())?;
            if !matches!(dt.as_str(), "d" | "f" | "i" | "u" | "s" | "c" | "w") {
                return Err(self.error(
                    key,
                    format!("unknown matrix type dt: '{dt}' (tiltcam reads one-channel matrices: d, f, i, u, s, c, w)"),
                ));
            }
            // checked first: FileNode::mat only asserts on a wrong count
            Matrix::new(listed, shape).map_err(|m| self.error(key, m))?;
            let mat = self.cv_at(key, n.mat())?;
            self.mat_values(key, &mat)?
        };
        let m = Matrix::new(values, shape).map_err(|m| self.error(key, m))?;
        Ok(Some(Field { value: m, line }))
    }

    fn mat_values(&self, key: &str, mat: &Mat) -> Result<Vec<f64>, FileError> {
        let mut as_f64 = Mat::default();
        self.cv_at(key, mat.convert_to(&mut as_f64, core::CV_64F, 1.0, 0.0))?;
        if as_f64.empty() {
            return Ok(Vec::new());
        }
        Ok(self.cv_at(key, as_f64.data_typed::<f64>())?.to_vec())
    }
}

/// A file written by OpenCV's FileStorage, in memory: [`finish`](Self::finish)
/// gives the text (`%YAML:1.0`, as `cv::FileStorage` writes it).
pub struct FileStorageWriter {
    fs: FileStorage,
    file: String,
}

impl FileStorageWriter {
    /// `file` names the file in errors.
    pub fn new(file: &str) -> Result<Self, FileError> {
        let flags =
            FileStorage_Mode::WRITE as i32 | FileStorage_Mode::MEMORY as i32 | FileStorage_Mode::FORMAT_YAML as i32;
        let fs = FileStorage::new(".yaml", flags, "").map_err(|e| cv_error(file, &e))?;
        Ok(FileStorageWriter { fs, file: file.to_string() })
    }
    fn cv(&self, key: &str, r: opencv::Result<()>) -> Result<(), FileError> {
        r.map_err(|e| {
            FileError::new(
                &self.file,
                None,
                Some(key),
                format!("OpenCV FileStorage cannot write it: {}", e.message.trim()),
            )
        })
    }
    pub fn integer(&mut self, key: &str, value: i32) -> Result<(), FileError> {
        let r = self.fs.write_i32(key, value);
        self.cv(key, r)
    }
    pub fn real(&mut self, key: &str, value: f64) -> Result<(), FileError> {
        let r = self.fs.write_f64(key, value);
        self.cv(key, r)
    }
    pub fn string(&mut self, key: &str, value: &str) -> Result<(), FileError> {
        let r = self.fs.write_str(key, value);
        self.cv(key, r)
    }
    /// A list of strings (a block sequence).
    pub fn strings(&mut self, key: &str, values: &[String]) -> Result<(), FileError> {
        let v: Vector<String> = values.iter().map(String::as_str).collect();
        let r = self.fs.write_str_vec(key, &v);
        self.cv(key, r)
    }
    /// An `!!opencv-matrix` of doubles (`dt: d`), row-major `data`.
    pub fn matrix(&mut self, key: &str, rows: usize, cols: usize, data: &[f64]) -> Result<(), FileError> {
        self.typed_matrix(key, rows, cols, data)
    }
    /// An `!!opencv-matrix` of whole numbers (`dt: i`), row-major `data`.
    pub fn int_matrix(&mut self, key: &str, rows: usize, cols: usize, data: &[i32]) -> Result<(), FileError> {
        self.typed_matrix(key, rows, cols, data)
    }
    /// An `!!opencv-matrix` whose `dt` is OpenCV's name of `T`, row-major `data`.
    fn typed_matrix<T: DataType>(&mut self, key: &str, rows: usize, cols: usize, data: &[T]) -> Result<(), FileError> {
        assert_eq!(rows * cols, data.len(), "{key}: {rows} x {cols} matrix from {} numbers", data.len());
        let r = Mat::from_slice(data)
            .and_then(|m| m.reshape(1, rows as i32)?.try_clone())
            .and_then(|m| self.fs.write_mat(key, &m));
        self.cv(key, r)
    }
    /// A flow list of numbers, `key: [ a, b, c ]`.
    pub fn list(&mut self, key: &str, values: &[f64]) -> Result<(), FileError> {
        let r = (|| {
            self.fs.start_write_struct(key, core::FileNode_SEQ | core::FileNode_FLOW, "")?;
            for &v in values {
                self.fs.write_f64("", v)?;
            }
            self.fs.end_write_struct()
        })();
        self.cv(key, r)
    }
    /// The text OpenCV wrote.
    pub fn finish(mut self) -> Result<String, FileError> {
        let r = self.fs.release_and_get_string();
        r.map_err(|e| cv_error(&self.file, &e))
    }
}

/// Write `text` to `path`; errors name the path.
pub fn write_text(path: &Path, text: &str) -> Result<(), FileError> {
    std::fs::write(path, text)
        .map_err(|e| FileError::new(path.display().to_string(), None, None, format!("cannot write: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_lines_and_parse_error_lines() {
        let k = KeyLines::of("%YAML:1.0\n---\n# a comment\nimage_width: 4\nm: !!opencv-matrix\n   rows: 1\n   data: [ 1,\n     2 ]\n\"q\": 1\n");
        assert_eq!(
            (k.line("image_width"), k.line("m"), k.line("q"), k.line("rows")),
            (Some(4), Some(5), Some(9), None)
        );
        assert_eq!((k.key_at(8), k.key_at(3), k.key_at(9)), (Some("m"), None, Some("q")));
        let m4 = "OpenCV(4.6.0) ./modules/core/src/persistence_yml.cpp:764: error: (-212:Parsing error) parseValue in function '(7): Incorrect indentation'\n";
        let m5 = "OpenCV(5.1.0) /io/opencv/modules/core/src/persistence_yml.cpp:794: error: (-212:Parsing error) parseValue in function 'base.yaml(24): Incorrect indentation'";
        assert_eq!(parse_error_line(m4), Some((7, "Incorrect indentation".to_string())));
        assert_eq!(parse_error_line(m5), Some((24, "Incorrect indentation".to_string())));
        assert_eq!(parse_error_line("OpenCV(4.6.0) persistence.cpp:694: error: (-5:Bad argument) Unsupported file storage format in function 'open'"), None);
    }

    #[test]
    fn writer_and_reader_round_trip_exactly() {
        let mut w = FileStorageWriter::new("t.yaml").unwrap();
        let k =
            [1087.741910162058, 0.0, 364.39985766766665, 0.0, 1087.8491069326187, 240.58796822091008, 0.0, 0.0, 1.0];
        w.integer("n", 14).unwrap();
        w.matrix("k", 3, 3, &k).unwrap();
        w.list("v", &[1e-20, -46.300_752_493_472_66, 0.0]).unwrap();
        w.real("r", 0.024).unwrap();
        w.string("s", "my images/ref 1.png").unwrap();
        w.strings("names", &["left01.jpg".into(), "a b.png".into()]).unwrap();
        let text = w.finish().unwrap();
        assert!(
            text.starts_with(
                "%YAML:1.0\n---\nn: 14\nk: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ "
            ),
            "{text}"
        );
        assert!(text.contains("\nv: [ "), "{text}");
        let r = FileStorageReader::from_text(&text, "t.yaml").unwrap();
        assert_eq!(r.integer("n").unwrap().unwrap(), Field { value: 14, line: Some(3) });
        assert_eq!(r.matrix("k").unwrap().unwrap().value, Matrix { values: k.to_vec(), shape: Some((3, 3)) });
        assert_eq!(r.matrix("v").unwrap().unwrap().value.values, [1e-20, -46.300_752_493_472_66, 0.0]);
        assert_eq!(
            r.matrix("r").unwrap_err().to_string(),
            format!("t.yaml:{}: r: expected a list of numbers [ ... ] or a matrix", r.line_of("r").unwrap())
        );
        assert_eq!(r.string("s").unwrap().unwrap().value, "my images/ref 1.png");
        assert_eq!((r.node("absent").unwrap().is_none(), r.integer("absent").unwrap()), (true, None));
    }
}
