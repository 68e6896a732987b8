//! `[refine]` of rt-config: how keyframes are refined (the grid of points,
//! the LK window, the forward–backward and photometric checks, the limits
//! below which the platform counts as hidden, the LM kernel) and the ORB seed
//! and matching envelope that go with it. Checked once at start-up.

use crate::measure::matcher::MotionEnvelope;
use crate::measure::orb::OrbConfig;
use crate::messages::MAX_CORRESPONDENCES;
use serde::Deserialize;

/// When the forward–backward check runs (`[refine] fb_check`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FbCheck {
    Always,
    Never,
    /// When the forward tracks look contaminated (decided by the caller after its LM: `KeyframeRefiner::check_backward`).
    Auto,
}

/// `[refine]`: the sub-pixel refinement of keyframes.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineConfig {
    /// false: keyframes are measured from the ORB matches alone.
    pub enabled: bool,
    /// Good-to-track points to pick on the reference platform, as a grid (at
    /// most 512; weak cells are left out, so a few less are picked).
    pub points: usize,
    /// A cell's best corner is taken only if its minimum eigenvalue is at
    /// least this share of the strongest cell's (weak texture tracks poorly).
    pub min_quality: f64,
    /// LK window, pixels (odd).
    pub window_px: i32,
    /// LK pyramid levels above full resolution. The ORB seed is within a
    /// pixel or two, inside a full-resolution window's reach: 0. Each level
    /// doubles the template tiles (fewer fit the frame-sized mosaic).
    pub levels: i32,
    pub max_iterations: i32,
    pub epsilon_px: f64,
    /// Forward–backward check: every point is tracked back from the frame
    /// into the template too, and dropped if it does not come back within
    /// `fb_max_px`. Against occluders and glare (the LM's robust kernel
    /// handles the few outliers of a clean view without it); it doubles the
    /// LK cost. `auto`: only when the LM on the forward tracks finds fewer
    /// than `fb_auto_inlier_share` of them inliers (or no valid pose).
    pub fb_check: FbCheck,
    pub fb_auto_inlier_share: f64,
    /// Forward–backward disagreement above this (px): the point is dropped.
    pub fb_max_px: f32,
    /// Mean absolute patch difference (gray levels, after the gain fit) above
    /// this: dropped. 0 = no absolute limit.
    pub max_patch_error: f32,
    /// The per-track photometric check: a point whose final patch difference
    /// (as above) exceeds this many times the frame's median over its points
    /// is dropped. A window the arm or a glare covers in part still
    /// converges somewhere, pulled by the occluder's edge: it is these biased
    /// tracks the check removes (the LM's robust kernel cannot tell a 0.2 px
    /// bias from noise). Relative to the median, so the frame's own noise
    /// and blur set the scale. 0 = off (LK then skips computing the error,
    /// unless `max_patch_error` is set).
    pub patch_error_factor: f32,
    /// Box size (px, odd) of the high-pass against glare and vignetting: the
    /// local mean is subtracted from reference and frame; 0 = off.
    pub highpass_px: i32,
    /// Fit gain and offset per point (its window's moments) instead of one
    /// pair for the frame: follows glare and uneven light that a global fit
    /// leaves in the windows; a window too flat for its own fit uses the frame's.
    pub local_photometry: bool,
    /// Fewer surviving points than this: the platform is hidden (the keyframe
    /// is invalid, `platform_hidden`).
    pub min_points: usize,
    /// Fewer than this share of the attempted points surviving (the rest of
    /// the platform hidden or unrecognisable): the platform is hidden (the
    /// keyframe is invalid, `platform_hidden`). The hard set's arms hide up
    /// to half the platform and leave ≥ 0.58; `occluded_60` leaves ≤ 0.37.
    pub min_coverage: f64,
    /// The frame's gain against the reference outside this range: the view is
    /// not the platform, nothing is refined.
    pub min_gain: f64,
    pub max_gain: f64,
    /// LM on the refined pairs: Huber width and inlier limit (px), in place of
    /// `[pose] huber_px` / `inlier_px`, which are sized for ORB's pixel-level
    /// noise; LK's is a few hundredths of a pixel.
    pub huber_px: f64,
    pub inlier_px: f64,
    /// The refined tilt differing from ORB's by more than this (degrees, either
    /// axis) means one of them is wrong: the ORB measurement is kept.
    pub max_change_deg: f64,
    /// Refinement passes: each warps the reference by the previous pass's pose.
    pub passes: u32,
    /// The ORB seed may have a tilt σ up to this (degrees) and as few
    /// inliers as this and still be refined: it only has to land LK within
    /// its reach. The refined measurement is held to `[pose]` as always, and
    /// so is the ORB measurement when the refinement is not used.
    pub seed_max_sigma_deg: f64,
    pub seed_min_inliers: usize,
    /// ORB features per keyframe when refining; 0 = `[orb] max_features`.
    /// A seed needs fewer than a measurement would: 300 (against 600)
    /// refine to within a few 0.0001° of the same RMS and save ~0.6 ms of
    /// ORB and matching.
    pub seed_features: usize,
    /// Refinement points of a keyframe that comes with a fresh prior pose
    /// (`[matching] prior_*`: a periodic keyframe while tracking follows the
    /// platform, the tracked frames carrying the accuracy between keyframes);
    /// 0 = `points`. Keyframes without a prior (the first, after a lost
    /// platform or a failed keyframe, every image of `tiltcam eval`) take
    /// `points`.
    pub prior_points: usize,
    /// ORB's FAST threshold for the seed when refining (stronger corners
    /// only: fewer candidates to score); 0 = `[orb] fast_threshold`.
    pub seed_fast_threshold: i32,
    /// ORB's candidates per seed feature before grid spreading (ORB orients
    /// every candidate); 0 = `[orb] oversample`.
    pub seed_oversample: usize,
    /// Keyframe matching guided by the platform's range of motion
    /// (`matcher::MotionEnvelope`): tilt up to this about either axis
    /// (degrees), yaw up to `envelope_yaw_deg`, widened by
    /// `envelope_margin_px`. Cheaper than brute force and fewer wrong
    /// matches; a tilt beyond it is refused (too few matches), never
    /// measured wrong. 0 = brute force. Applies with or without `enabled`.
    pub envelope_tilt_deg: f64,
    pub envelope_yaw_deg: f64,
    pub envelope_margin_px: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            enabled: true,
            points: 280,
            min_quality: 0.02,
            window_px: 15,
            levels: 0,
            max_iterations: 10,
            epsilon_px: 0.02,
            fb_check: FbCheck::Auto,
            fb_auto_inlier_share: 0.95,
            fb_max_px: 0.25,
            max_patch_error: 0.0,
            patch_error_factor: 2.0,
            highpass_px: 0,
            local_photometry: true,
            min_points: 60,
            min_coverage: 0.45,
            min_gain: 0.5,
            max_gain: 2.0,
            huber_px: 0.3,
            inlier_px: 0.75,
            max_change_deg: 0.5,
            passes: 1,
            seed_max_sigma_deg: 0.5,
            seed_min_inliers: 12,
            seed_features: 300,
            prior_points: 140,
            seed_fast_threshold: 20,
            seed_oversample: 2,
            envelope_tilt_deg: 12.0,
            envelope_yaw_deg: 3.0,
            envelope_margin_px: 12.0,
        }
    }
}

impl RefineConfig {
    /// The `[orb]` settings keyframes are seeded with: `orb` with
    /// `seed_features`, `seed_fast_threshold` and `seed_oversample` when refining (the
    /// reference keeps `orb`'s). The threaded pipeline's ORB stage must be
    /// built with the same, so both paths measure alike.
    pub fn seed_orb(&self, orb: &OrbConfig) -> OrbConfig {
        let mut o = orb.clone();
        if self.enabled {
            if self.seed_features > 0 {
                o.max_features = self.seed_features;
            }
            if self.seed_fast_threshold > 0 {
                o.fast_threshold = self.seed_fast_threshold;
            }
            if self.seed_oversample > 0 {
                o.oversample = self.seed_oversample;
            }
        }
        o
    }

    /// The refinement of keyframes near a prior pose (`prior_points`), if lighter than `points`.
    pub fn prior_refine(&self) -> Option<RefineConfig> {
        (self.prior_points > 0 && self.prior_points < self.points).then(|| RefineConfig {
            points: self.prior_points,
            min_points: self.min_points.min(self.prior_points / 2).max(8),
            ..self.clone()
        })
    }

    /// The motion envelope keyframe matching is guided by (None: brute force).
    /// The threaded pipeline's match stage must use the same
    /// (`Matcher::with_envelope`), so both paths match alike.
    pub fn envelope(&self) -> Option<MotionEnvelope> {
        (self.envelope_tilt_deg > 0.0).then_some(MotionEnvelope {
            tilt_deg: self.envelope_tilt_deg,
            yaw_deg: self.envelope_yaw_deg,
            margin_px: self.envelope_margin_px,
        })
    }

    // `!(x > 0.0)` on purpose: a NaN must fail the checks too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.points < 8 || self.points > MAX_CORRESPONDENCES {
            return Err(format!("refine.points = {}: use 8..={MAX_CORRESPONDENCES}", self.points));
        }
        if self.window_px < 5 || self.window_px % 2 == 0 {
            return Err(format!("refine.window_px = {}: use an odd size of at least 5", self.window_px));
        }
        if !(0..=4).contains(&self.levels) {
            return Err(format!("refine.levels = {}: use 0..=4", self.levels));
        }
        if self.highpass_px != 0 && (self.highpass_px < 3 || self.highpass_px % 2 == 0) {
            return Err(format!("refine.highpass_px = {}: use 0 (off) or an odd size of at least 3", self.highpass_px));
        }
        if self.min_points < 8 {
            return Err(format!("refine.min_points = {}: use at least 8 (the pose has 6 unknowns)", self.min_points));
        }
        if !(0.0..=1.0).contains(&self.min_coverage) {
            return Err(format!("refine.min_coverage = {}: a share, 0..=1", self.min_coverage));
        }
        if !(self.min_gain > 0.0 && self.min_gain < self.max_gain) {
            return Err(format!(
                "refine: min_gain = {} must be positive and below max_gain = {}",
                self.min_gain, self.max_gain
            ));
        }
        if !(1..=3).contains(&self.passes) {
            return Err(format!("refine.passes = {}: use 1..=3", self.passes));
        }
        if !(self.huber_px > 0.0 && self.inlier_px >= self.huber_px) {
            return Err(format!(
                "refine: huber_px = {} must be positive and inlier_px = {} at least as large",
                self.huber_px, self.inlier_px
            ));
        }
        if !(self.seed_max_sigma_deg > 0.0) {
            return Err(format!("refine.seed_max_sigma_deg = {}: must be positive", self.seed_max_sigma_deg));
        }
        if self.seed_min_inliers < 8 {
            return Err(format!(
                "refine.seed_min_inliers = {}: use at least 8 (a homography seed needs a margin over its 4 points)",
                self.seed_min_inliers
            ));
        }
        if !(0..=100).contains(&self.seed_fast_threshold) {
            return Err(format!(
                "refine.seed_fast_threshold = {}: use 0 ([orb] fast_threshold) or 1..=100",
                self.seed_fast_threshold
            ));
        }
        if self.seed_oversample > 10 {
            return Err(format!(
                "refine.seed_oversample = {}: use 0 ([orb] oversample) or 1..=10",
                self.seed_oversample
            ));
        }
        if self.prior_points != 0 && self.prior_points < 16 {
            return Err(format!("refine.prior_points = {}: use 0 (refine.points) or at least 16", self.prior_points));
        }
        if self.seed_features != 0 && self.seed_features < 50 {
            return Err(format!(
                "refine.seed_features = {}: use 0 ([orb] max_features) or at least 50",
                self.seed_features
            ));
        }
        if !(0.0..=45.0).contains(&self.envelope_tilt_deg)
            || !(0.0..=45.0).contains(&self.envelope_yaw_deg)
            || !(0.0..=200.0).contains(&self.envelope_margin_px)
        {
            return Err(format!(
                "refine: envelope_tilt_deg = {}, envelope_yaw_deg = {} (use 0..=45, tilt 0 = brute-force matching) and envelope_margin_px = {} (use 0..=200)",
                self.envelope_tilt_deg, self.envelope_yaw_deg, self.envelope_margin_px
            ));
        }
        if !(self.patch_error_factor == 0.0 || self.patch_error_factor >= 1.0) || !(self.max_patch_error >= 0.0) {
            return Err(format!(
                "refine: patch_error_factor = {} (use 0 = off, or at least 1) and max_patch_error = {} (0 = off) ",
                self.patch_error_factor, self.max_patch_error
            ));
        }
        if !(0.0..=1.0).contains(&self.fb_auto_inlier_share) {
            return Err(format!("refine.fb_auto_inlier_share = {}: a share, 0..=1", self.fb_auto_inlier_share));
        }
        if !(self.fb_max_px > 0.0) || !(self.epsilon_px > 0.0) || self.max_iterations < 1 {
            return Err("refine: fb_max_px and epsilon_px must be positive, max_iterations at least 1".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_checks_name_the_bad_key() {
        let bad = RefineConfig { window_px: 10, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.window_px"));
        let bad = RefineConfig { points: 2000, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.points"));
        let bad = RefineConfig { patch_error_factor: 0.5, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("patch_error_factor"));
        let bad = RefineConfig { envelope_tilt_deg: 90.0, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("envelope_tilt_deg"));
        let bad = RefineConfig { seed_oversample: 50, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.seed_oversample"));
        let bad = RefineConfig { prior_points: 4, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.prior_points"));
        assert!(RefineConfig::default().check().is_ok());
        // Keyframes near a prior: fewer points, the hidden-platform floor scaled with them.
        let light = RefineConfig::default().prior_refine().expect("lighter by default");
        assert_eq!((light.points, light.min_points), (140, 60));
        assert!(RefineConfig { prior_points: 0, ..RefineConfig::default() }.prior_refine().is_none());
        assert!(RefineConfig { prior_points: 400, ..RefineConfig::default() }.prior_refine().is_none());
        // 0 turns the envelope off: brute-force matching.
        assert!(RefineConfig { envelope_tilt_deg: 0.0, ..RefineConfig::default() }.envelope().is_none());
    }
    #[test]
    fn the_config_parses_with_defaults_and_refuses_typos() {
        let c: RefineConfig = toml::from_str("points = 300\n").unwrap();
        assert_eq!(c.points, 300);
        assert!(c.enabled);
        assert!(toml::from_str::<RefineConfig>("pionts = 300\n").is_err());
    }
}
