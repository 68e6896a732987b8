//! `[direct]` of rt-config: the direct (photometric) alignment of keyframes.

use serde::Deserialize;

/// `[direct]`: the photometric alignment that follows the keyframe's point refinement.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DirectConfig {
    /// false: keyframes are measured from the refined points alone. Needs
    /// `[refine] enabled` (the alignment starts from the refined pose). Off
    /// by default until its cost fits every keyframe: a first keyframe that
    /// takes this much longer can, on a loaded host, draw an extra keyframe
    /// at start-up (tests/tracking.rs).
    pub enabled: bool,
    /// The reference is cut into cells of this side (px); each cell gives
    /// its most textured pixel. Smaller: more pixels, more CPU.
    pub cell_px: u32,
    /// A cell's pixel is used only if its gradient is at least this share of
    /// the platform's 90th-percentile cell (flat cells carry only noise).
    pub min_gradient_share: f32,
    /// Gauss–Newton iterations at most; it stops earlier when the rotation
    /// step is below `min_step_rad` (its convergence is linear, the error
    /// left about a tenth of the last step).
    pub max_iterations: u32,
    pub min_step_rad: f64,
    /// Robust weights in units of the frame's robust residual σ: Huber's
    /// width for the first iterations, then Tukey's biweight cut-off.
    pub huber_sigmas: f64,
    pub tukey_sigmas: f64,
    /// Fit the gain as a quadratic field across the image as well (the
    /// lens's vignetting and uneven light are fixed in the image while the
    /// platform moves under them).
    pub gain_ramp: bool,
    /// Side (px) of the blocks of the reference whose residuals are taken
    /// as correlated within, for the covariance.
    pub cluster_px: u32,
    /// Gaussian blur (σ, px) of reference and frame before they are
    /// compared: bilinear interpolation smooths a sample by an amount that
    /// depends on where it falls between pixels; on a blurred image that
    /// difference is small. 0 = off.
    pub blur_sigma: f64,
    /// Also align the keyframes that come with a fresh prior pose (the
    /// periodic keyframes while tracking follows the platform, whose CPU
    /// budget is tight at 60 fps); false: only keyframes without one (the
    /// first, after a lost platform or a failed keyframe, every image of
    /// `tiltcam eval`).
    pub with_prior: bool,
    /// Fewer than this share of the pixels with a weight: the view is not
    /// the reference's (occluded, glare): the refined points' measurement stays.
    pub min_inlier_share: f64,
    /// The direct tilt farther than this from the points' (degrees, either
    /// axis), and farther than 4 σ of the points' tilt: one of them is
    /// wrong, the points' measurement stays.
    pub max_change_deg: f64,
}

impl Default for DirectConfig {
    fn default() -> Self {
        DirectConfig {
            enabled: false,
            cell_px: 3,
            min_gradient_share: 0.15,
            max_iterations: 12,
            min_step_rad: 3e-6,
            huber_sigmas: 1.345,
            tukey_sigmas: 4.685,
            gain_ramp: true,
            cluster_px: 32,
            blur_sigma: 1.0,
            with_prior: false,
            min_inlier_share: 0.5,
            max_change_deg: 0.1,
        }
    }
}

impl DirectConfig {
    /// Checked once at start-up: an error names the key and what to do.
    pub fn check(&self) -> Result<(), String> {
        if !(2..=32).contains(&self.cell_px) {
            return Err(format!("[direct] cell_px = {}: use 2 to 32", self.cell_px));
        }
        if !(0.0..1.0).contains(&self.min_gradient_share) {
            return Err(format!("[direct] min_gradient_share = {}: use 0 to 1", self.min_gradient_share));
        }
        if self.max_iterations == 0 || self.max_iterations > 100 {
            return Err(format!("[direct] max_iterations = {}: use 1 to 100", self.max_iterations));
        }
        if !(self.huber_sigmas > 0.0 && self.tukey_sigmas > self.huber_sigmas) {
            return Err(format!(
                "[direct] huber_sigmas = {}, tukey_sigmas = {}: both > 0, Tukey's wider",
                self.huber_sigmas, self.tukey_sigmas
            ));
        }
        if self.cluster_px < self.cell_px {
            return Err(format!("[direct] cluster_px = {} is below cell_px = {}", self.cluster_px, self.cell_px));
        }
        if !(0.0..=1.0).contains(&self.min_inlier_share) {
            return Err(format!("[direct] min_inlier_share = {}: use 0 to 1", self.min_inlier_share));
        }
        if !(0.0..=3.0).contains(&self.blur_sigma) {
            return Err(format!("[direct] blur_sigma = {}: use 0 (off) to 3 px", self.blur_sigma));
        }
        if self.max_change_deg <= 0.0 {
            return Err(format!("[direct] max_change_deg = {}: use > 0", self.max_change_deg));
        }
        Ok(())
    }
}
