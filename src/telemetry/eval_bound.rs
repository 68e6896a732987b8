//! The accuracy the dataset's texture allows, beside what `tiltcam eval`
//! achieved: the tilt's Cramér–Rao bound (`measure::texture_bound`) for the
//! dataset's reference image, with each frame's own noise.
//!
//! A dataset's reference is one image, so its noise is estimated from that
//! image; each frame's noise is estimated from the frame alike
//! (`measure::noise::single_image_sigma`, which errs high on texture). A
//! frame of noise σ_f compared with the reference (σ_r) has residuals of
//! variance σ_f² + σ_r², so its bound is the reference's (computed for
//! 2σ_r²) scaled by √((σ_f² + σ_r²) / 2σ_r²). The bound reported is the
//! RMS of the frames' bounds over the images the errors are over: the
//! least RMS error an unbiased measurement could have on them. The frames'
//! gain is not taken out (a darker frame has less contrast for its noise).

use super::eval_error::EvalError;
use super::Axes;
use crate::camera::CameraModel;
use crate::measure::noise::single_image_sigma;
use crate::measure::refine::RefineConfig;
use crate::measure::texture_bound::{texture_bound, Noise};
use crate::reference::{ReferenceKeyframe, TextureBound};
use serde::Serialize;

/// What eval reports of the bound.
#[derive(Debug, Clone, Serialize)]
pub struct EvalBound {
    /// Over the refined points' windows, RMS over the frames (degrees).
    pub points_deg: Axes,
    /// Over every pixel of the platform (degrees).
    pub platform_deg: Axes,
    /// The reference image's noise, estimated from it (gray levels).
    pub reference_noise_sigma: f64,
    /// The frames' noise, estimated from each, averaged (gray levels).
    pub frame_noise_sigma: f64,
    /// Frames the bound is over.
    pub frames: usize,
}

/// The reference's bound and the per-frame scaling.
pub struct BoundMeter {
    reference: TextureBound,
    width: usize,
    height: usize,
    /// Σ of each frame's variance factor, and how many.
    sum_factor: f64,
    sum_sigma: f64,
    frames: usize,
}

impl BoundMeter {
    /// The bound of `kf` (a dataset's reference: one image, its noise estimated from it).
    pub fn new(kf: &ReferenceKeyframe, cam: &CameraModel, refine: &RefineConfig) -> Result<Self, EvalError> {
        let img = if kf.sensor_image.len() == kf.image.len() { &kf.sensor_image } else { &kf.image };
        let (width, height) = (kf.width as usize, kf.height as usize);
        let sigma = single_image_sigma(img, width, height).ok_or(EvalError::NoNoise)?;
        let reference = texture_bound(kf, cam, refine, Noise { sigma, frames: 1 }, None)?;
        Ok(BoundMeter { reference, width, height, sum_factor: 0.0, sum_sigma: 0.0, frames: 0 })
    }

    /// Count one frame (as the sensor delivered it) the errors are over.
    pub fn add_frame(&mut self, frame: &[u8]) {
        let Some(s) = single_image_sigma(frame, self.width, self.height) else { return };
        let r = self.reference.noise_sigma;
        self.sum_factor += (s * s + r * r) / (2.0 * r * r);
        self.sum_sigma += s;
        self.frames += 1;
    }

    pub fn report(&self) -> Option<EvalBound> {
        (self.frames > 0).then(|| {
            let k = (self.sum_factor / self.frames as f64).sqrt();
            let axes = |v: [f64; 2]| Axes { tilt_x: v[0] * k, tilt_y: v[1] * k };
            EvalBound {
                points_deg: axes(self.reference.points_deg),
                platform_deg: axes(self.reference.platform_deg),
                reference_noise_sigma: self.reference.noise_sigma,
                frame_noise_sigma: self.sum_sigma / self.frames as f64,
                frames: self.frames,
            }
        })
    }
}
