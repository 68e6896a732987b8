//! The accuracy a reference's texture allows: the tilt's Cramér–Rao bound
//! (`bound::Fisher`) over the pixels a measurement compares with the
//! reference — the refined points' windows, and every pixel of the
//! platform — for the sensor noise measured at commissioning.
//!
//! A measurement compares a frame (noise σ) with the reference image (the
//! mean of N frames: noise σ/√N), so each pixel's residual has variance
//! `σ²(1 + 1/N)`. Each pixel of the platform carries `∇I ∇Iᵀ` of
//! information about its position; the reference's own noise adds
//! `σ_ref²/2` to each gradient component's square (central differences),
//! which is taken off so that noise does not pass for texture.

use super::bound::{Fisher, PixelSpace};
use super::refine::{KeyframeRefiner, RefineConfig};
use crate::camera::CameraModel;
use crate::measure::error::{ensure, MeasureError, Result};
use crate::reference::{ReferenceKeyframe, TextureBound};
use nalgebra::{Matrix2, Matrix6};

/// The sensor noise a bound is computed for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Noise {
    /// One frame's noise, gray levels (1σ).
    pub sigma: f64,
    /// Frames the reference image is the mean of; 0 for a reference
    /// rendered without noise (the synthetic cell's).
    pub frames: u32,
}

impl Noise {
    /// The variance of the reference image's noise.
    fn reference_var(&self) -> f64 {
        if self.frames == 0 {
            0.0
        } else {
            self.sigma * self.sigma / self.frames as f64
        }
    }

    /// The variance of a residual, frame against reference.
    fn residual_var(&self) -> f64 {
        self.sigma * self.sigma + self.reference_var()
    }
}

/// The platform's pixels in the image the bound is taken on, each with its
/// point on the level plane.
pub struct PlatformPixels {
    space: PixelSpace,
    width: usize,
    /// (pixel index, platform point in metres).
    pixels: Vec<(usize, [f64; 2])>,
}

impl PlatformPixels {
    /// The pixels of the reference's sensor image when it has one (the
    /// noise is white there), else of its rectified image, whose rays meet
    /// the platform inside its extent (1 px from the image's edge, for the gradient).
    pub fn of(kf: &ReferenceKeyframe, cam: &CameraModel) -> Self {
        let space = if kf.sensor_image.len() == kf.image.len() { PixelSpace::Sensor } else { PixelSpace::Rectified };
        let (w, h) = (kf.width as usize, kf.height as usize);
        let k = &kf.intrinsics;
        let mut pixels = Vec::new();
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let (u, v) = match space {
                    PixelSpace::Sensor => {
                        let r = cam.ray_of_distorted_pixel(x as f64, y as f64);
                        (r.x * k.fx + k.cx, r.y * k.fy + k.cy)
                    }
                    PixelSpace::Rectified => (x as f64, y as f64),
                };
                if let Some(p) = kf.plane.back_project(k, u, v).filter(|p| kf.plane.inside(p)) {
                    pixels.push((y * w + x, [p.x, p.y]));
                }
            }
        }
        PlatformPixels { space, width: w, pixels }
    }

    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// The image these pixels index: the sensor image or the rectified one.
    pub fn image<'a>(&self, kf: &'a ReferenceKeyframe) -> &'a [u8] {
        match self.space {
            PixelSpace::Sensor => &kf.sensor_image,
            PixelSpace::Rectified => &kf.image,
        }
    }

    /// The pose's information from the pixels `keep` admits, in `img` (the
    /// same size as the reference) whose own noise variance is `img_noise_var`,
    /// for residuals of variance `noise.residual_var()`.
    fn information(
        &self,
        kf: &ReferenceKeyframe,
        cam: &CameraModel,
        img: &[u8],
        img_noise_var: f64,
        noise: Noise,
        keep: impl Fn(usize) -> bool,
    ) -> Fisher {
        let mut f = Fisher::new(cam, self.space, &kf.plane);
        let w = self.width;
        let bias = Matrix2::identity() * (img_noise_var / 2.0);
        let mut info = Matrix6::zeros();
        let mut n = 0;
        for &(i, xy) in self.pixels.iter().filter(|(i, _)| keep(*i)) {
            let gx = (img[i + 1] as f64 - img[i - 1] as f64) / 2.0;
            let gy = (img[i + w] as f64 - img[i - w] as f64) / 2.0;
            let a = nalgebra::Vector2::new(gx, gy);
            let Some(j) = f.pixel_jacobian(xy) else { continue };
            info += j.transpose() * (a * a.transpose() - bias) * j;
            n += 1;
        }
        f.add_information(&(info / noise.residual_var()), n);
        f
    }
}

/// The bound over the refined points' windows and over the whole platform,
/// for the reference `kf` (with the points `refine` picks on it), and, when
/// given, over the whole platform were its texture `speckle` (an image of
/// the platform in the same pixels, without noise).
pub fn texture_bound(
    kf: &ReferenceKeyframe,
    cam: &CameraModel,
    refine: &RefineConfig,
    noise: Noise,
    speckle: Option<&[u8]>,
) -> Result<TextureBound> {
    ensure!(noise.sigma > 0.0 && noise.sigma.is_finite(), MeasureError::BadNoise { sigma: noise.sigma });
    let px = PlatformPixels::of(kf, cam);
    ensure!(!px.is_empty(), MeasureError::NoPlatformPixel { part: "texture bound" });
    let img = px.image(kf);
    let ref_var = noise.reference_var();
    let platform = px.information(kf, cam, img, ref_var, noise, |_| true);
    // The refined points' windows, where the point sits in this image.
    let refiner = KeyframeRefiner::new(kf, cam, refine).map_err(|e| MeasureError::Building {
        what: "the refined points for the texture bound",
        source: Box::new(e),
    })?;
    let (w, h) = (kf.width as i64, kf.height as i64);
    let mut in_window = vec![false; img.len()];
    let half = refine.window_px as i64 / 2;
    for (_, p) in refiner.reference_points() {
        let c = kf.plane.r_ref * nalgebra::Vector3::new(p[0] as f64, p[1] as f64, 0.0) + kf.plane.t_ref;
        let at = match px.space {
            PixelSpace::Sensor => cam.project_distorted(&c),
            PixelSpace::Rectified => kf.intrinsics.project(&c),
        };
        let Some(at) = at else { continue };
        let (cx, cy) = (at.x.round() as i64, at.y.round() as i64);
        for y in (cy - half).max(0)..=(cy + half).min(h - 1) {
            for x in (cx - half).max(0)..=(cx + half).min(w - 1) {
                in_window[(y * w + x) as usize] = true;
            }
        }
    }
    let points = px.information(kf, cam, img, ref_var, noise, |i| in_window[i]);
    let weak = || MeasureError::NoTexture;
    let speckle_deg = match speckle {
        Some(s) => {
            MeasureError::check_len("texture bound", "the speckle image", s.len(), img.len())?;
            px.information(kf, cam, s, 0.0, noise, |_| true).tilt_sigma_deg()
        }
        None => None,
    };
    Ok(TextureBound {
        noise_sigma: noise.sigma,
        frames: noise.frames,
        points_deg: points.tilt_sigma_deg().ok_or_else(weak)?,
        platform_deg: platform.tilt_sigma_deg().ok_or_else(weak)?,
        speckle_deg,
    })
}
