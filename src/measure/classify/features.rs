//! SIFT keypoints and descriptors of one image (OpenCV), and the platform's
//! box in the reference image, which the spatial histograms divide.
//!
//! Descriptors are kept as bytes: OpenCV's SIFT saturates every element to
//! 0..255 before it stores it, so nothing is lost and an image's 128-byte
//! descriptors take a quarter of the memory.

use super::{cv, ClassifyError, Result};
use crate::camera::CameraModel;
use crate::dataset::Reference;
use opencv::core::{self, KeyPoint, Mat, Point2f, Ptr, Scalar, Vector};
use opencv::features2d::SIFT;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

/// Bytes of one SIFT descriptor.
pub const DESCRIPTOR_LEN: usize = 128;

/// OpenCV's SIFT parameters (`SIFT::create`); the defaults are OpenCV's,
/// but for the keypoint cap.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiftConfig {
    /// Keep the strongest this many keypoints per image (OpenCV's
    /// `nfeatures`); 0 keeps all of them.
    pub max_keypoints: usize,
    pub octave_layers: i32,
    pub contrast_threshold: f64,
    pub edge_threshold: f64,
    pub sigma: f64,
}

impl Default for SiftConfig {
    fn default() -> Self {
        SiftConfig { max_keypoints: 500, octave_layers: 3, contrast_threshold: 0.04, edge_threshold: 10.0, sigma: 1.6 }
    }
}

/// The keypoints of one image: positions (pixels) and descriptors
/// (`points.len() * DESCRIPTOR_LEN` bytes, row by row).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageFeatures {
    pub points: Vec<[f32; 2]>,
    pub descriptors: Vec<u8>,
}

impl ImageFeatures {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    pub fn descriptor(&self, i: usize) -> &[u8] {
        &self.descriptors[i * DESCRIPTOR_LEN..(i + 1) * DESCRIPTOR_LEN]
    }
}

/// OpenCV's SIFT with the buffers it fills kept between images: the frame
/// is copied into one Mat of the camera's size (no Mat header per call),
/// and the keypoints and descriptors land in the same vectors each time.
pub struct SiftExtractor {
    sift: Ptr<SIFT>,
    config: SiftConfig,
    width: usize,
    height: usize,
    frame: Mat,
    keypoints: Vector<KeyPoint>,
    /// The keypoints' positions, converted by OpenCV in place (the opencv
    /// crate would box every KeyPoint read one by one).
    positions: Vector<Point2f>,
    /// Empty: convert every keypoint.
    all_indexes: Vector<i32>,
    descriptors: Mat,
}

impl SiftExtractor {
    pub fn new(config: SiftConfig, width: u32, height: u32) -> Result<Self> {
        let n = i32::try_from(config.max_keypoints)
            .map_err(|_| ClassifyError::Invalid(format!("max_keypoints {} is too large", config.max_keypoints)))?;
        let sift =
            SIFT::create(n, config.octave_layers, config.contrast_threshold, config.edge_threshold, config.sigma)
                .map_err(cv("SIFT::create"))?;
        let frame = Mat::new_rows_cols_with_default(height as i32, width as i32, core::CV_8UC1, Scalar::all(0.0))
            .map_err(cv("frame Mat"))?;
        // room for the cap and the ties SIFT keeps at it
        let room = if config.max_keypoints > 0 { config.max_keypoints + 64 } else { 4096 };
        let (mut keypoints, mut positions) = (Vector::new(), Vector::new());
        keypoints.reserve(room);
        positions.reserve(room);
        Ok(SiftExtractor {
            sift,
            config,
            width: width as usize,
            height: height as usize,
            frame,
            keypoints,
            positions,
            all_indexes: Vector::new(),
            descriptors: Mat::default(),
        })
    }

    pub fn config(&self) -> &SiftConfig {
        &self.config
    }

    /// SIFT over one 8-bit gray frame (`width * height` bytes, row-major)
    /// into `out` (its vectors are cleared and refilled, keeping their
    /// capacity). Returns the number of keypoints.
    pub fn extract_into(&mut self, gray: &[u8], out: &mut ImageFeatures) -> Result<usize> {
        let n = self.width * self.height;
        if gray.len() < n {
            return Err(ClassifyError::Invalid(format!(
                "frame of {} bytes, expected {}x{} = {n}",
                gray.len(),
                self.width,
                self.height
            )));
        }
        self.frame.data_bytes_mut().map_err(cv("frame bytes"))?.copy_from_slice(&gray[..n]);
        self.keypoints.clear();
        self.sift
            .detect_and_compute(&self.frame, &core::no_array(), &mut self.keypoints, &mut self.descriptors, false)
            .map_err(cv("SIFT detect_and_compute"))?;
        out.points.clear();
        out.descriptors.clear();
        let count = self.keypoints.len();
        if count == 0 {
            return Ok(0);
        }
        let cols = self.descriptors.cols() as usize;
        if cols != DESCRIPTOR_LEN || self.descriptors.rows() as usize != count {
            return Err(ClassifyError::Invalid(format!(
                "SIFT gave {}x{} descriptors for {count} keypoints",
                self.descriptors.rows(),
                cols
            )));
        }
        KeyPoint::convert(&self.keypoints, &mut self.positions, &self.all_indexes).map_err(cv("KeyPoint::convert"))?;
        out.points.extend(self.positions.as_slice().iter().map(|p| [p.x, p.y]));
        let d: &[f32] = self.descriptors.data_typed().map_err(cv("SIFT descriptors"))?;
        out.descriptors.extend(d.iter().map(|&v| v.clamp(0.0, 255.0) as u8));
        Ok(count)
    }
}

/// The platform's box in the image (pixels: x0, y0, x1, y1): the bounding
/// box of the platform's outline (`platform_extent` on the level plane of
/// reference.yaml) as the camera sees it, lens distortion included, clipped
/// to the image. The whole image when the extent is absent.
pub fn platform_box(camera: &CameraModel, reference: &Reference) -> [f32; 4] {
    let (w, h) = (camera.width as f64, camera.height as f64);
    let Some([x0, x1, y0, y1]) = reference.platform_extent else {
        return [0.0, 0.0, w as f32, h as f32];
    };
    let (r, t) = (reference.rotation(), reference.translation());
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    // the outline bends under distortion: sample its edges, not only the corners
    const STEPS: usize = 32;
    for i in 0..=STEPS {
        let s = i as f64 / STEPS as f64;
        for (x, y) in
            [(x0 + s * (x1 - x0), y0), (x0 + s * (x1 - x0), y1), (x0, y0 + s * (y1 - y0)), (x1, y0 + s * (y1 - y0))]
        {
            let p = r * nalgebra::Vector3::new(x, y, 0.0) + t;
            if let Some(px) = camera.project_distorted(&p) {
                lo = [lo[0].min(px.x), lo[1].min(px.y)];
                hi = [hi[0].max(px.x), hi[1].max(px.y)];
            }
        }
    }
    let b = [lo[0].clamp(0.0, w), lo[1].clamp(0.0, h), hi[0].clamp(0.0, w), hi[1].clamp(0.0, h)];
    if b[2] - b[0] < 1.0 || b[3] - b[1] < 1.0 {
        // the outline does not reach the image: fall back to the whole of it
        return [0.0, 0.0, w as f32, h as f32];
    }
    b.map(|v| v as f32)
}
