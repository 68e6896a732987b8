//! Tilt datasets in the one layout of DATASET.md:
//!
//! ```text
//! DATASET/
//!   camera.yaml      intrinsics + distortion (OpenCV FileStorage YAML)
//!   reference.yaml   the level platform: its image and plane pose
//!   truth.csv        one row per image (may be absent for live captures)
//!   images/          8-bit PNG, gray or colour, still distorted
//! ```
//!
//! [`Dataset::open`] validates all of it up front (every file named in an
//! error, with its line and field), then iterates the images; PNGs load
//! into a caller's buffer as 8-bit gray. [`write_synthetic_dataset`] renders
//! a new one (and, when asked, the photo of a chessboard on its level
//! platform to teach the reference from: [`board`]).

pub mod board;
pub mod hard;
pub mod reference;
pub mod synth;
pub mod truth;

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use crate::camera::files::read_camera_yaml;
pub use crate::camera::files::FileError;
use crate::camera::CameraModel;
pub use reference::{read_reference_yaml, write_reference_yaml, Reference};
pub use synth::{write_synthetic_dataset, Summary, SynthKind, SynthOptions};
pub use truth::{read_truth_csv, write_truth_csv, Expect, TruthRow};

pub const CAMERA_FILE: &str = "camera.yaml";
pub const REFERENCE_FILE: &str = "reference.yaml";
pub const TRUTH_FILE: &str = "truth.csv";
pub const IMAGES_DIR: &str = "images";

/// One image of a dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// Path as written in truth.csv (relative to the dataset directory).
    pub file: String,
    /// Resolved path.
    pub path: PathBuf,
    /// The truth.csv row, when the dataset has one.
    pub truth: Option<TruthRow>,
}

/// An opened, validated dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub camera: CameraModel,
    pub reference: Reference,
    pub entries: Vec<Entry>,
    /// false when truth.csv is absent (entries then come from images/).
    pub has_truth: bool,
}

impl Dataset {
    /// Open and validate `dir`: camera.yaml, reference.yaml (and its image),
    /// truth.csv when present, and that every image exists and is a PNG of
    /// the camera's size.
    pub fn open(dir: &Path) -> Result<Dataset, FileError> {
        let md = std::fs::metadata(dir).map_err(|e| {
            FileError::new(dir.display().to_string(), None, None, format!("dataset directory: {}", io_reason(&e)))
        })?;
        if !md.is_dir() {
            return Err(FileError::new(
                dir.display().to_string(),
                None,
                None,
                "not a directory (a dataset is a directory with camera.yaml, reference.yaml, truth.csv, images/)",
            ));
        }
        let camera = read_camera_yaml(&dir.join(CAMERA_FILE))?;
        let ref_path = dir.join(REFERENCE_FILE);
        let reference = read_reference_yaml(&ref_path)?;
        let ref_img = dir.join(&reference.image);
        check_image(&ref_img, &camera).map_err(|m| {
            let line = std::fs::read_to_string(&ref_path)
                .ok()
                .and_then(|t| t.lines().position(|l| l.trim_start().starts_with("image:")).map(|i| i + 1));
            FileError::new(ref_path.display().to_string(), line, Some("image"), format!("{}: {m}", reference.image))
        })?;

        let truth_path = dir.join(TRUTH_FILE);
        let (entries, has_truth) = if truth_path.exists() {
            let rows = read_truth_csv(&truth_path)?;
            let mut entries = Vec::with_capacity(rows.len());
            for r in rows {
                let path = dir.join(&r.file);
                check_image(&path, &camera).map_err(|m| {
                    FileError::new(
                        truth_path.display().to_string(),
                        Some(r.line),
                        Some("file"),
                        format!("{}: {m}", r.file),
                    )
                })?;
                entries.push(Entry { file: r.file.clone(), path, truth: Some(r) });
            }
            (entries, true)
        } else {
            let img_dir = dir.join(IMAGES_DIR);
            let rd = std::fs::read_dir(&img_dir).map_err(|e| {
                FileError::new(
                    img_dir.display().to_string(),
                    None,
                    None,
                    format!("cannot list the images: {} (and there is no {TRUTH_FILE})", io_reason(&e)),
                )
            })?;
            let mut names: Vec<String> = rd
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.to_ascii_lowercase().ends_with(".png"))
                .map(|n| format!("{IMAGES_DIR}/{n}"))
                .filter(|n| Path::new(n) != Path::new(&reference.image))
                .collect();
            names.sort();
            let mut entries = Vec::with_capacity(names.len());
            for n in names {
                let path = dir.join(&n);
                check_image(&path, &camera).map_err(|m| FileError::new(path.display().to_string(), None, None, m))?;
                entries.push(Entry { file: n, path, truth: None });
            }
            (entries, false)
        };
        Ok(Dataset { dir: dir.to_path_buf(), camera, reference, entries, has_truth })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn iter(&self) -> std::slice::Iter<'_, Entry> {
        self.entries.iter()
    }
    pub fn reference_image_path(&self) -> PathBuf {
        self.dir.join(&self.reference.image)
    }
    /// Bytes of one 8-bit gray frame.
    pub fn frame_len(&self) -> usize {
        self.camera.width as usize * self.camera.height as usize
    }
}

impl<'a> IntoIterator for &'a Dataset {
    type Item = &'a Entry;
    type IntoIter = std::slice::Iter<'a, Entry>;
    fn into_iter(self) -> Self::IntoIter {
        self.entries.iter()
    }
}

fn io_reason(e: &std::io::Error) -> String {
    match e.kind() {
        std::io::ErrorKind::NotFound => "not found".into(),
        _ => e.to_string(),
    }
}

/// Check that `path` is a PNG whose size is the camera's; Err(message).
fn check_image(path: &Path, cam: &CameraModel) -> Result<(), String> {
    let (w, h) = png_size(path).map_err(|e| e.message)?;
    if (w, h) != (cam.width, cam.height) {
        return Err(format!("image is {w}x{h} but camera.yaml says {}x{}", cam.width, cam.height));
    }
    Ok(())
}

fn png_err(path: &Path, e: impl std::fmt::Display) -> FileError {
    FileError::new(path.display().to_string(), None, None, format!("not a readable PNG: {e}"))
}

/// Width and height of a PNG (reads the header only).
pub fn png_size(path: &Path) -> Result<(u32, u32), FileError> {
    let f = File::open(path).map_err(|e| FileError::io(path, &e))?;
    let d = png::Decoder::new(BufReader::new(f));
    let r = d.read_info().map_err(|e| png_err(path, e))?;
    Ok(r.info().size())
}

/// Loads PNGs (gray or colour, 1–16 bit, palette, alpha) as 8-bit gray into
/// a caller's buffer; keeps its colour scratch buffer between images.
#[derive(Default)]
pub struct PngLoader {
    scratch: Vec<u8>,
}

impl PngLoader {
    pub fn new() -> Self {
        Self::default()
    }

    /// Decode `path` into `out` (`width*height` bytes, row-major gray).
    /// Colour converts like OpenCV's `cvtColor(BGR2GRAY)` (0.299·R +
    /// 0.587·G + 0.114·B, fixed point). Returns (width, height); `out` must
    /// hold the image (else an error naming the sizes).
    pub fn load_gray(&mut self, path: &Path, out: &mut [u8]) -> Result<(u32, u32), FileError> {
        let f = File::open(path).map_err(|e| FileError::io(path, &e))?;
        let mut d = png::Decoder::new(BufReader::new(f));
        d.set_transformations(png::Transformations::normalize_to_color8());
        let mut r = d.read_info().map_err(|e| png_err(path, e))?;
        let (w, h) = r.info().size();
        let n = w as usize * h as usize;
        if out.len() < n {
            return Err(FileError::new(
                path.display().to_string(),
                None,
                None,
                format!("image is {w}x{h} ({n} bytes) but the buffer holds {}", out.len()),
            ));
        }
        let (ct, _) = r.output_color_type();
        let size = r.output_buffer_size();
        if ct == png::ColorType::Grayscale && size == n {
            r.next_frame(&mut out[..n]).map_err(|e| png_err(path, e))?;
            return Ok((w, h));
        }
        self.scratch.resize(size, 0);
        let info = r.next_frame(&mut self.scratch).map_err(|e| png_err(path, e))?;
        let ch = match info.color_type {
            png::ColorType::GrayscaleAlpha => 2,
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            png::ColorType::Grayscale => 1,
            png::ColorType::Indexed => return Err(png_err(path, "palette was not expanded")),
        };
        for y in 0..h as usize {
            let row = &self.scratch[y * info.line_size..y * info.line_size + w as usize * ch];
            let o = &mut out[y * w as usize..(y + 1) * w as usize];
            if ch <= 2 {
                for (x, px) in o.iter_mut().enumerate() {
                    *px = row[x * ch];
                }
            } else {
                for (x, px) in o.iter_mut().enumerate() {
                    let (r8, g8, b8) = (row[x * ch] as u32, row[x * ch + 1] as u32, row[x * ch + 2] as u32);
                    *px = ((r8 * 4899 + g8 * 9617 + b8 * 1868 + 8192) >> 14) as u8;
                }
            }
        }
        Ok((w, h))
    }
}

/// Read a PNG as 8-bit gray: (width, height, pixels).
pub fn read_png_gray(path: &Path) -> Result<(u32, u32, Vec<u8>), FileError> {
    let (w, h) = png_size(path)?;
    let mut buf = vec![0u8; w as usize * h as usize];
    PngLoader::new().load_gray(path, &mut buf)?;
    Ok((w, h, buf))
}

/// Write 8-bit gray pixels as a PNG.
pub fn write_png_gray(path: &Path, width: u32, height: u32, pixels: &[u8]) -> Result<(), FileError> {
    let err = |e: &dyn std::fmt::Display| {
        FileError::new(path.display().to_string(), None, None, format!("cannot write PNG: {e}"))
    };
    let n = width as usize * height as usize;
    if pixels.len() < n {
        return Err(err(&format!("{} bytes given for {width}x{height}", pixels.len())));
    }
    let f = File::create(path).map_err(|e| err(&e))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| err(&e))?;
    w.write_image_data(&pixels[..n]).map_err(|e| err(&e))?;
    w.finish().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests;
