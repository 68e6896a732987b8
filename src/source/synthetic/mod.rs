//! The synthetic camera: a rendered platform with a known tilt, delivered
//! like a real camera (lens distortion, lighting drift, sensor noise, a fixed
//! frame rate on CLOCK_MONOTONIC) and with its ground truth attached.
//!
//! - [`SceneConfig`]: where the platform is (its level pose, extent, pivot),
//!   the static floor around it, the textures and the lighting.
//! - [`Renderer`]: renders one frame for a tilt into a caller's buffer.
//! - [`TiltProfile`]: the scripted motion (steps, ramps, sines, vibration).
//! - [`SyntheticSource`]: a [`FrameSource`] that renders ahead on its own
//!   thread and releases frames at their due time.
//! - [`effects`]: hard cases for datasets (a robot arm, glare, vibration,
//!   bad exposure, blur, heavy noise, covered lens, black frames), rendered
//!   on float radiance in physical order.
//!
//! The default scene: camera 0.90 m from the platform centre, optical axis
//! 25° off the platform normal (seen from 4° to the side), so
//! `plane_rvec ≈ [2.70608, -0.00973, -0.04400]`, `plane_tvec = [0, 0, 0.9]`;
//! the 0.5 x 0.4 m platform covers 55 % of the 704x396 view at level (all of
//! it in view), 47–58 % at ±10°; a concrete floor with a safety line and two
//! steel rails lies 0.15 m below it and never moves.

pub mod effects;
pub mod floor;
pub mod hold;
mod markings;
pub mod noise;
pub mod profile;
pub mod render;
pub mod texture;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam::channel::{bounded, Receiver, RecvTimeoutError, Sender};
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::CameraModel;
use crate::messages::Truth;
use crate::rt::clock::{monotonic_ns, sleep_until_ns};
use crate::source::{FrameMeta, FrameSource, SourceError};

pub use effects::{render_hard, Content, Exposure, Glare, HardFrame, Optics, RobotArm, Sensor, Workspace};
pub use hold::TiltHold;
pub use profile::{tilt, Overlay, Segment, TiltProfile};
pub use render::{frame_seed, FrameParams, Renderer};
pub use texture::Texture;

/// Lighting of the scene and its slow drift.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Lighting {
    /// Nominal gain (1 = textures as generated) and offset (gray levels).
    pub gain: f64,
    pub offset: f64,
    /// Relative amplitude of the slow gain drift, and its period.
    pub gain_swing: f64,
    pub gain_period_s: f64,
    /// Amplitude (gray levels) of the slow offset drift, and its period.
    pub offset_swing: f64,
    pub offset_period_s: f64,
    /// Brightness lost in the image corners (0 = no vignetting).
    pub vignetting: f64,
    /// Direction towards the main light, level platform frame (any length).
    pub light_dir: [f64; 3],
    /// Share of ambient light (the rest is directional, Lambertian), so a
    /// tilted platform gets a little brighter or darker, as a real one does.
    pub ambient: f64,
}

impl Default for Lighting {
    fn default() -> Self {
        Lighting {
            gain: 1.0,
            offset: 0.0,
            gain_swing: 0.06,
            gain_period_s: 9.7,
            offset_swing: 3.0,
            offset_period_s: 13.3,
            vignetting: 0.18,
            light_dir: [-0.35, -0.45, 0.82],
            ambient: 0.6,
        }
    }
}

impl Lighting {
    /// Constant, uniform light: no drift, no vignetting, no tilt shading.
    pub fn constant() -> Self {
        Lighting { gain_swing: 0.0, offset_swing: 0.0, vignetting: 0.0, ambient: 1.0, ..Lighting::default() }
    }

    /// (gain, offset) at time `t_s`; the drift's phases come from `seed`.
    pub fn gain_offset_at(&self, t_s: f64, seed: u64) -> (f64, f64) {
        let h = frame_seed(seed, 0xa110_f115);
        let pg = (h & 0xffff) as f64 / 65536.0 * std::f64::consts::TAU;
        let po = ((h >> 16) & 0xffff) as f64 / 65536.0 * std::f64::consts::TAU;
        let tau = std::f64::consts::TAU;
        let g = self.gain * (1.0 + self.gain_swing * (tau * t_s / self.gain_period_s.max(1e-6) + pg).sin());
        let o = self.offset + self.offset_swing * (tau * t_s / self.offset_period_s.max(1e-6) + po).sin();
        (g, o)
    }
}

/// The scene: the platform (plane `z_p = 0`, its level pose, extent, pivot
/// and thickness), the static floor below it, textures and lighting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SceneConfig {
    /// Level pose, platform → camera: `X_c = R_ref X_p + t_ref`, Rodrigues
    /// vector (rad) and translation (m), as in reference.yaml.
    pub plane_rvec: [f64; 3],
    pub plane_tvec: [f64; 3],
    /// Point the platform tilts about, platform frame (m).
    pub pivot: [f64; 3],
    /// xmin, xmax, ymin, ymax of the platform on its plane (m).
    pub platform_extent: [f64; 4],
    /// Thickness of the platform slab (its side faces show), m; 0 = none.
    pub platform_thickness_m: f64,
    /// The floor is the plane `z_p = -floor_depth_m` of the *level*
    /// platform frame; it never moves.
    pub floor_depth_m: f64,
    /// Texture resolution (m per texel) and its band-limiting blur (sigma, m).
    pub texel_m: f64,
    pub texture_blur_m: f64,
    /// Seed of the platform's and the floor's textures (the "part" itself;
    /// per-frame randomness has its own seed).
    pub texture_seed: u64,
    pub lighting: Lighting,
}

impl Default for SceneConfig {
    /// Camera 0.90 m from the platform centre, optical axis 25° off the
    /// platform normal, seen from 4° to the side: the 0.5 m x 0.4 m
    /// platform covers 55 % of the 704x396 view, wholly inside it (>= 7 px
    /// margin at level), with the floor around it.
    fn default() -> Self {
        SceneConfig::from_view(0.90, 25.0, 4.0, 0.0)
    }
}

impl SceneConfig {
    /// The level plane of this scene.
    pub fn plane_pose(&self) -> crate::reference::PlanePose {
        crate::reference::PlanePose::from_rvec_tvec(
            self.plane_rvec,
            self.plane_tvec,
            self.pivot,
            Some(self.platform_extent),
        )
    }

    /// A scene whose camera looks at the platform origin from `distance_m`,
    /// its optical axis `off_normal_deg` away from the platform normal,
    /// `azimuth_deg` round the normal from straight in front (-y_p), with
    /// `roll_deg` about the optical axis. The platform's +y_p points up the
    /// image, +x_p to the right.
    pub fn from_view(distance_m: f64, off_normal_deg: f64, azimuth_deg: f64, roll_deg: f64) -> Self {
        let (rvec, tvec) = level_pose_from_view(distance_m, off_normal_deg, azimuth_deg, roll_deg);
        SceneConfig {
            plane_rvec: rvec,
            plane_tvec: tvec,
            pivot: [0.0; 3],
            platform_extent: [-0.25, 0.25, -0.20, 0.20],
            platform_thickness_m: 0.015,
            floor_depth_m: 0.15,
            texel_m: 0.0005,
            texture_blur_m: 0.0006,
            texture_seed: 0x7117_ca3e,
            lighting: Lighting::default(),
        }
    }

    /// Check the numbers (e.g. after reading a config file); the message
    /// names the field.
    pub fn validate(&self) -> Result<(), String> {
        let all = self.plane_rvec.iter().chain(&self.plane_tvec).chain(&self.pivot).chain(&self.platform_extent);
        if all.clone().any(|v| !v.is_finite()) {
            return Err("scene: plane_rvec, plane_tvec, pivot and platform_extent must be finite numbers".into());
        }
        let [x0, x1, y0, y1] = self.platform_extent;
        if !(x0 < x1 && y0 < y1) {
            return Err(format!(
                "scene.platform_extent: expected xmin < xmax and ymin < ymax, got {:?}",
                self.platform_extent
            ));
        }
        if !(self.texel_m >= 1e-4 && self.texel_m <= 0.01) {
            return Err(format!("scene.texel_m: {} m is outside [0.0001, 0.01]", self.texel_m));
        }
        if (x1 - x0).max(y1 - y0) / self.texel_m > 8000.0 {
            return Err(format!(
                "scene: the platform is over 8000 texels across at texel_m {}; use a coarser texel",
                self.texel_m
            ));
        }
        if self.plane_tvec[2] <= 0.0 {
            return Err(format!(
                "scene.plane_tvec: the platform must be in front of the camera (tz > 0), got {}",
                self.plane_tvec[2]
            ));
        }
        if !(self.platform_thickness_m >= 0.0 && self.floor_depth_m > self.platform_thickness_m) {
            return Err(format!(
                "scene: need 0 <= platform_thickness_m ({}) < floor_depth_m ({})",
                self.platform_thickness_m, self.floor_depth_m
            ));
        }
        if !(self.texture_blur_m >= 0.0 && self.texture_blur_m <= 0.01) {
            return Err(format!("scene.texture_blur_m: {} m is outside [0, 0.01]", self.texture_blur_m));
        }
        let l = &self.lighting;
        if !(l.gain > 0.0
            && l.gain.is_finite()
            && l.offset.is_finite()
            && (0.0..1.0).contains(&l.vignetting)
            && (0.0..=1.0).contains(&l.ambient))
        {
            return Err("scene.lighting: need gain > 0, 0 <= vignetting < 1, 0 <= ambient <= 1".into());
        }
        if !(l.gain_period_s > 0.0 && l.offset_period_s > 0.0 && l.gain_swing.abs() < 1.0 && l.offset_swing.is_finite())
        {
            return Err("scene.lighting: need periods > 0 and |gain_swing| < 1".into());
        }
        if l.light_dir.iter().all(|v| *v == 0.0) || l.light_dir.iter().any(|v| !v.is_finite()) {
            return Err("scene.lighting.light_dir: must be a non-zero direction".into());
        }
        Ok(())
    }

    /// `R_ref` (platform → camera) of the level platform.
    pub fn level_rotation(&self) -> Rotation3<f64> {
        Rotation3::new(Vector3::from(self.plane_rvec))
    }
    /// `t_ref` (m).
    pub fn level_translation(&self) -> Vector3<f64> {
        Vector3::from(self.plane_tvec)
    }
    /// Camera centre in the level platform frame (m).
    pub fn camera_center(&self) -> Vector3<f64> {
        -(self.level_rotation().inverse() * self.level_translation())
    }
}

/// Level pose (rvec, tvec) of a camera looking at the platform origin; see
/// [`SceneConfig::from_view`].
pub fn level_pose_from_view(
    distance_m: f64,
    off_normal_deg: f64,
    azimuth_deg: f64,
    roll_deg: f64,
) -> ([f64; 3], [f64; 3]) {
    let (a, b, r) = (off_normal_deg.to_radians(), azimuth_deg.to_radians(), roll_deg.to_radians());
    // camera centre in the platform frame
    let c = Vector3::new(a.sin() * b.sin(), -a.sin() * b.cos(), a.cos()) * distance_m;
    let zc = (-c).normalize();
    let ey = Vector3::y();
    let yc0 = -(ey - zc * ey.dot(&zc)).normalize();
    let xc0 = yc0.cross(&zc);
    // roll about the optical axis
    let (xc, yc) = (xc0 * r.cos() + yc0 * r.sin(), -xc0 * r.sin() + yc0 * r.cos());
    // rows of R_ref are the camera axes in platform coordinates
    let m = Matrix3::from_rows(&[xc.transpose(), yc.transpose(), zc.transpose()]);
    let rot = Rotation3::from_matrix_unchecked(m);
    let rv = rot.scaled_axis();
    // t_ref = -R_ref·c: the origin lies on the optical axis, `distance_m` ahead
    // (written exactly instead of with the rounding of the product)
    ([rv.x, rv.y, rv.z], [0.0, 0.0, distance_m])
}

/// What to do when the consumer falls behind the frame clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LatePolicy {
    /// Like a camera: a frame whose successor is already due is skipped
    /// (the sequence number jumps), so the consumer always gets the newest.
    #[default]
    SkipStale,
    /// Deliver every frame, late ones at once (catching up in a burst).
    DeliverAll,
}

/// Options of a [`SyntheticSource`] beyond camera, scene and profile.
#[derive(Debug, Clone)]
pub struct SyntheticOptions {
    pub fps: f64,
    /// Sensor noise, gray levels (one sigma).
    pub noise_sigma: f64,
    /// Seed of the per-frame randomness (noise, lighting phase).
    pub seed: u64,
    /// Stop after this many frames (EndOfStream), or run forever.
    pub frame_limit: Option<u64>,
    /// Frames rendered ahead (buffers in the ring), at least 2.
    pub ring: usize,
    pub late_policy: LatePolicy,
    /// How long `next_frame` waits for the render thread before Timeout.
    pub timeout: Duration,
    /// Scripted occlusions, `(start_s, end_s)` of profile time: the lens is
    /// covered (a dark, flat, noisy frame), and the truth says the frame must
    /// be refused (`expect_invalid`). None by default.
    pub occlusions: Vec<(f64, f64)>,
    /// The platform held at a tilt, and the moved-reference mark (the fault drill's).
    pub hold: Arc<TiltHold>,
}

impl Default for SyntheticOptions {
    fn default() -> Self {
        SyntheticOptions {
            fps: 30.0,
            noise_sigma: 2.0,
            seed: 1,
            frame_limit: None,
            ring: 4,
            late_policy: LatePolicy::SkipStale,
            timeout: Duration::from_secs(2),
            occlusions: Vec::new(),
            hold: Arc::default(),
        }
    }
}

struct Rendered {
    index: u64,
    truth: Truth,
    pixels: Vec<u8>,
}

/// A [`FrameSource`] that renders the scene ahead on a background thread
/// (a ring of pre-allocated buffers recycled through two bounded channels,
/// no allocation per frame) and releases frame `k` at `t0 + k·period` on
/// CLOCK_MONOTONIC, `t0` being the first `next_frame` call.
pub struct SyntheticSource {
    width: u32,
    height: u32,
    period_ns: u64,
    full_rx: Receiver<Rendered>,
    free_tx: Option<Sender<Vec<u8>>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    t0_ns: Option<u64>,
    delivered: u64,
    skipped: u64,
    limit: Option<u64>,
    late_policy: LatePolicy,
    timeout: Duration,
    fps: f64,
    noise_sigma: f64,
    renderer: Arc<Renderer>,
    hold: Arc<TiltHold>,
}

impl SyntheticSource {
    /// A synthetic camera. Builds the renderer here (a few hundred ms).
    pub fn new(
        camera: CameraModel,
        scene: SceneConfig,
        profile: TiltProfile,
        fps: f64,
        noise_sigma: f64,
        seed: u64,
        frame_limit: Option<u64>,
    ) -> Result<Self, SourceError> {
        let opts = SyntheticOptions { fps, noise_sigma, seed, frame_limit, ..SyntheticOptions::default() };
        let renderer = Renderer::try_new(&camera, &scene).map_err(|e| SourceError::Other(format!("synthetic: {e}")))?;
        Self::with_renderer(Arc::new(renderer), profile, opts)
    }

    /// A synthetic camera on an existing renderer (share one between sources).
    pub fn with_renderer(
        renderer: Arc<Renderer>,
        profile: TiltProfile,
        opts: SyntheticOptions,
    ) -> Result<Self, SourceError> {
        if !(opts.fps.is_finite() && opts.fps > 0.0 && opts.fps <= 10_000.0) {
            return Err(SourceError::Other(format!("synthetic: fps must be in (0, 10000], got {}", opts.fps)));
        }
        if !(opts.noise_sigma.is_finite() && opts.noise_sigma >= 0.0) {
            return Err(SourceError::Other(format!("synthetic: noise sigma must be >= 0, got {}", opts.noise_sigma)));
        }
        let (w, h) = (renderer.width(), renderer.height());
        let n = w as usize * h as usize;
        let ring = opts.ring.max(2);
        let (free_tx, free_rx) = bounded::<Vec<u8>>(ring);
        let (full_tx, full_rx) = bounded::<Rendered>(ring);
        for _ in 0..ring {
            free_tx.send(vec![0u8; n]).expect("fresh channel has room");
        }
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        let keep = renderer.clone();
        let (fps, sigma, seed, limit) = (opts.fps, opts.noise_sigma, opts.seed, opts.frame_limit);
        let occlusions = opts.occlusions.clone();
        let hold = opts.hold.clone();
        let thread = std::thread::Builder::new()
            .name("synth-render".into())
            .spawn(move || {
                let mut index = 0u64;
                while limit.is_none_or(|l| index < l) && !stop2.load(Ordering::Relaxed) {
                    let Ok(mut pixels) = free_rx.recv() else { break };
                    let t = index as f64 / fps;
                    let tl = match hold.held() {
                        Some((x, y)) => crate::geometry::tilt::Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 },
                        None => profile.at(t),
                    };
                    let covered = occlusions.iter().any(|&(a, b)| t >= a && t < b);
                    if covered {
                        cover(&mut pixels, frame_seed(seed, index), sigma);
                    } else {
                        let p = renderer.frame_params(tl, t, index, sigma, seed);
                        renderer.render(&p, &mut pixels);
                    }
                    let truth = Truth {
                        known: 1,
                        expect_invalid: covered as u8,
                        reference_moved: hold.reference_moved() as u8,
                        _pad: [0; 5],
                        tilt_x_deg: tl.tilt_x_deg,
                        tilt_y_deg: tl.tilt_y_deg,
                        yaw_deg: tl.yaw_deg,
                    };
                    if full_tx.send(Rendered { index, truth, pixels }).is_err() {
                        break;
                    }
                    index += 1;
                }
            })
            .map_err(|e| SourceError::Other(format!("synthetic: cannot start the render thread: {e}")))?;
        Ok(SyntheticSource {
            width: w,
            height: h,
            period_ns: (1e9 / opts.fps).round() as u64,
            full_rx,
            free_tx: Some(free_tx),
            stop,
            thread: Some(thread),
            t0_ns: None,
            delivered: 0,
            skipped: 0,
            limit: opts.frame_limit,
            late_policy: opts.late_policy,
            timeout: opts.timeout,
            fps: opts.fps,
            noise_sigma: opts.noise_sigma,
            renderer: keep,
            hold: opts.hold,
        })
    }

    /// The renderer (camera, scene, level pose): e.g. to render the
    /// reference image of the level platform for commissioning.
    pub fn renderer(&self) -> &Arc<Renderer> {
        &self.renderer
    }

    /// Frames delivered so far.
    pub fn delivered(&self) -> u64 {
        self.delivered
    }
    /// Frames skipped because the consumer was late (LatePolicy::SkipStale).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    fn recycle(&self, pixels: Vec<u8>) {
        if let Some(tx) = &self.free_tx {
            let _ = tx.send(pixels);
        }
    }

    fn recv(&self) -> Result<Rendered, SourceError> {
        match self.full_rx.recv_timeout(self.timeout) {
            Ok(f) => Ok(f),
            Err(RecvTimeoutError::Timeout) => Err(SourceError::Timeout(self.timeout.as_millis() as u64)),
            Err(RecvTimeoutError::Disconnected) => {
                if self.limit.is_some() {
                    Err(SourceError::EndOfStream)
                } else {
                    Err(SourceError::Disconnected("synthetic render thread stopped".into()))
                }
            }
        }
    }
}

/// A covered lens: a dark flat frame with sensor noise (no allocation).
fn cover(pixels: &mut [u8], seed: u64, sigma: f64) {
    let mut x = seed | 1;
    let amp = (sigma * 1.7).max(0.0) as u64 + 1;
    for p in pixels.iter_mut() {
        // xorshift64: uniform noise of about the sensor's sigma around 12 gray levels
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *p = (12 + (x >> 40) % (2 * amp + 1)) as u8 - amp as u8;
    }
}

impl FrameSource for SyntheticSource {
    fn width(&self) -> u32 {
        self.width
    }
    fn height(&self) -> u32 {
        self.height
    }
    fn period_ns(&self) -> u64 {
        self.period_ns
    }

    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, SourceError> {
        let n = self.width as usize * self.height as usize;
        if out.len() < n {
            return Err(SourceError::Corrupt(format!("output buffer has {} bytes, frame needs {}", out.len(), n)));
        }
        let mut frame = self.recv()?;
        let t0 = *self.t0_ns.get_or_insert_with(monotonic_ns);
        let due = |k: u64| t0 + k * self.period_ns;
        if self.late_policy == LatePolicy::SkipStale {
            // The successor is due already: this frame would be stale, skip it
            // as a camera would (only frames already rendered are skipped).
            while monotonic_ns() >= due(frame.index + 1) && !self.full_rx.is_empty() {
                let next = self.recv()?;
                self.recycle(std::mem::replace(&mut frame, next).pixels);
                self.skipped += 1;
            }
        }
        let d = due(frame.index);
        if monotonic_ns() < d {
            sleep_until_ns(d);
        }
        let t_capture_ns = monotonic_ns();
        out[..n].copy_from_slice(&frame.pixels[..n]);
        let meta = FrameMeta { source_seq: frame.index, t_capture_ns, truth: frame.truth };
        self.recycle(frame.pixels);
        self.delivered += 1;
        Ok(meta)
    }

    fn tilt_hold(&self) -> Option<Arc<TiltHold>> {
        Some(self.hold.clone())
    }

    fn describe(&self) -> String {
        format!("synthetic {}x{} @ {} fps, noise {} gray", self.width, self.height, self.fps, self.noise_sigma)
    }
}

impl Drop for SyntheticSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.free_tx = None; // the render thread's recv fails once the ring drains
        while self.full_rx.try_recv().is_ok() {}
        // There are only `ring` buffers for a `ring`-deep channel, so the
        // thread never blocks in send; it finishes its frame and stops.
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests;
