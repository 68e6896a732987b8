//! SIFT's output for a whole dataset in one file, so that several commands
//! on the same images (eval, sweep-k, train) pay for SIFT once.
//!
//! The file: the line `tiltcam-sift-cache 1`, one line of JSON naming what
//! it holds (the dataset's identity and the SIFT parameters), then per image
//! in dataset order: keypoint count (u32), SIFT's CPU time in ms (f64),
//! the positions (count × 2 f32), the descriptors (count × 128 bytes); all
//! little-endian. A cache whose JSON line differs from the dataset and
//! parameters asked for is not used.

use super::features::{ImageFeatures, SiftConfig, DESCRIPTOR_LEN};
use super::model_file::DatasetIdentity;
use super::{ClassifyError, Result};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::Path;

const MAGIC: &str = "tiltcam-sift-cache 1";

/// What a cache holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheKey {
    pub dataset: DatasetIdentity,
    pub sift: SiftConfig,
}

/// Write the features (and SIFT's time per image) of `key`'s dataset.
pub fn write(path: &Path, key: &CacheKey, features: &[ImageFeatures], sift_ms: &[f64]) -> Result<()> {
    let err = |e: std::io::Error| ClassifyError::file(path, format!("cannot write the feature cache: {e}"));
    let mut w = BufWriter::new(std::fs::File::create(path).map_err(err)?);
    let head = serde_json::to_string(key).map_err(|e| ClassifyError::Invalid(e.to_string()))?;
    writeln!(w, "{MAGIC}\n{head}").map_err(err)?;
    for (f, &ms) in features.iter().zip(sift_ms) {
        w.write_all(&(f.len() as u32).to_le_bytes()).map_err(err)?;
        w.write_all(&ms.to_le_bytes()).map_err(err)?;
        for p in &f.points {
            w.write_all(&p[0].to_le_bytes()).map_err(err)?;
            w.write_all(&p[1].to_le_bytes()).map_err(err)?;
        }
        w.write_all(&f.descriptors).map_err(err)?;
    }
    w.flush().map_err(err)
}

/// The cached features when the file holds exactly `key`'s; None when it
/// does not exist or holds something else.
pub fn read(path: &Path, key: &CacheKey) -> Result<Option<(Vec<ImageFeatures>, Vec<f64>)>> {
    let Ok(file) = std::fs::File::open(path) else {
        return Ok(None);
    };
    let bad = |m: String| ClassifyError::file(path, format!("{m} (remove the file to rebuild it)"));
    let mut r = BufReader::new(file);
    let mut line = String::new();
    r.read_line(&mut line).map_err(|e| bad(e.to_string()))?;
    if line.trim_end() != MAGIC {
        return Err(bad("not a tiltcam feature cache".into()));
    }
    line.clear();
    r.read_line(&mut line).map_err(|e| bad(e.to_string()))?;
    let held: CacheKey = serde_json::from_str(line.trim_end()).map_err(|e| bad(format!("its header: {e}")))?;
    if held != *key {
        return Ok(None);
    }
    let (mut features, mut sift_ms) = (Vec::with_capacity(key.dataset.images), Vec::with_capacity(key.dataset.images));
    let mut b4 = [0u8; 4];
    let mut b8 = [0u8; 8];
    for i in 0..key.dataset.images {
        let short = |e: std::io::Error| bad(format!("image {i}: {e}"));
        r.read_exact(&mut b4).map_err(short)?;
        let n = u32::from_le_bytes(b4) as usize;
        r.read_exact(&mut b8).map_err(short)?;
        sift_ms.push(f64::from_le_bytes(b8));
        let mut raw = vec![0u8; n * 8];
        r.read_exact(&mut raw).map_err(short)?;
        let points = raw
            .chunks_exact(8)
            .map(|c| [f32::from_le_bytes([c[0], c[1], c[2], c[3]]), f32::from_le_bytes([c[4], c[5], c[6], c[7]])])
            .collect();
        let mut descriptors = vec![0u8; n * DESCRIPTOR_LEN];
        r.read_exact(&mut descriptors).map_err(short)?;
        features.push(ImageFeatures { points, descriptors });
    }
    Ok(Some((features, sift_ms)))
}
