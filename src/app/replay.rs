//! The replay source: a DATASET.md directory played at a fixed rate, with
//! the ground truth of truth.csv travelling with each frame.

use crate::camera::CameraModel;
use crate::dataset::{Dataset, PngLoader};
use crate::measure::chain::VisionConfig;
use crate::measure::orb::OrbConfig;
use crate::messages::Truth;
use crate::reference::ReferenceKeyframe;
use crate::rt::clock::{monotonic_ns, sleep_until_ns};
use crate::source::{FrameMeta, FrameSource, SourceError};
use anyhow::Result;
use std::path::{Path, PathBuf};

pub struct ReplaySource {
    dir: PathBuf,
    camera: CameraModel,
    /// Every image decoded once at start, so playback does no I/O or decoding.
    frames: Vec<(Vec<u8>, Truth)>,
    period_ns: u64,
    looping: bool,
    next: usize,
    index: u64,
    t0_ns: Option<u64>,
}

impl ReplaySource {
    pub fn open(dir: &Path, fps: f64) -> Result<(Self, Dataset)> {
        let ds = Dataset::open(dir)?;
        anyhow::ensure!(!ds.is_empty(), "{}: the dataset has no images", dir.display());
        let mut loader = PngLoader::new();
        let mut frames = Vec::with_capacity(ds.len());
        for e in ds.iter() {
            let mut buf = vec![0u8; ds.frame_len()];
            loader.load_gray(&e.path, &mut buf)?;
            frames.push((buf, e.truth.as_ref().map(|t| t.truth()).unwrap_or_default()));
        }
        let src = ReplaySource {
            dir: dir.to_path_buf(),
            camera: ds.camera,
            frames,
            period_ns: (1e9 / fps).round() as u64,
            looping: false,
            next: 0,
            index: 0,
            t0_ns: None,
        };
        Ok((src, ds))
    }

    pub fn looping(mut self, on: bool) -> Self {
        self.looping = on;
        self
    }
}

impl FrameSource for ReplaySource {
    fn width(&self) -> u32 {
        self.camera.width
    }
    fn height(&self) -> u32 {
        self.camera.height
    }
    fn period_ns(&self) -> u64 {
        self.period_ns
    }
    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, SourceError> {
        if self.next >= self.frames.len() {
            if !self.looping {
                return Err(SourceError::EndOfStream);
            }
            self.next = 0;
        }
        let t0 = *self.t0_ns.get_or_insert_with(monotonic_ns);
        sleep_until_ns(t0 + self.index * self.period_ns);
        let (pixels, truth) = &self.frames[self.next];
        if out.len() != pixels.len() {
            return Err(SourceError::Corrupt(format!("frame buffer {} bytes, image {}", out.len(), pixels.len())));
        }
        out.copy_from_slice(pixels);
        let meta = FrameMeta { source_seq: self.index, t_capture_ns: monotonic_ns(), truth: *truth };
        self.next += 1;
        self.index += 1;
        Ok(meta)
    }
    fn describe(&self) -> String {
        format!(
            "replay {} ({} images, {:.1} fps{})",
            self.dir.display(),
            self.frames.len(),
            1e9 / self.period_ns as f64,
            if self.looping { ", looping" } else { "" }
        )
    }
}

/// A replay source and the reference keyframe it is measured against: the
/// one `commissioned` gives for the dataset's camera (`[reference] file`),
/// else the dataset's own (built only then).
pub fn open(
    dir: &Path,
    fps: f64,
    looping: bool,
    orb: &OrbConfig,
    commissioned: impl FnOnce(&CameraModel) -> Result<Option<ReferenceKeyframe>>,
) -> Result<(CameraModel, Box<dyn FrameSource>, ReferenceKeyframe)> {
    let (src, ds) = ReplaySource::open(dir, fps)?;
    let reference = match commissioned(&ds.camera)? {
        Some(r) => r,
        None => crate::measure::reference::dataset_reference(
            &ds,
            &VisionConfig { orb: orb.clone(), ..VisionConfig::default() },
        )?,
    };
    Ok((ds.camera, Box::new(src.looping(looping)), reference))
}
