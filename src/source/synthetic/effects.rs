//! Hard cases for datasets: what a real cell does to the picture beyond the
//! live camera's noise and slow light drift — a robot arm passing between
//! camera and platform, a specular glare, a vibrating platform, uneven and
//! wrong exposure, defocus and camera shake, heavy sensor noise — and frames
//! that must be refused (a covered lens, a black frame, the platform gone).
//!
//! Rendered in physical order on float radiance, never on bytes:
//!
//! 1. scene radiance: the platform (averaged over the exposure when it
//!    vibrates), or the floor alone, or a covered lens; the glare is a
//!    reflection on the platform, so it goes on before the arm in front;
//! 2. the arm, composited with anti-aliased coverage;
//! 3. exposure and lens: illumination gain and gradient, the lens's
//!    vignetting plus any extra;
//! 4. optics: defocus (a disc, the PSF of an out-of-focus lens), then
//!    camera shake (a line) — both blur radiance, so a glare's core above
//!    full scale stays saturated after the blur;
//! 5. sensor: offset, Gaussian noise, rounding and clipping to 0..=255.
//!
//! For dataset rendering (`tiltcam synth --kind hard|refuse`), not the live
//! camera's hot path: it allocates its scratch once per [`Workspace`].

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use super::noise::{fbm, vnoise};
use super::render::Renderer;
use crate::geometry::tilt::Tilt;

/// What the camera looks at during the exposure.
#[derive(Debug, Clone, PartialEq)]
pub enum Content {
    /// The platform at these tilts, averaged over the exposure: one tilt
    /// is a still platform, several a vibrating one (its motion blur).
    Platform(Vec<Tilt>),
    /// The cell with the platform taken away: only the floor.
    FloorOnly,
    /// Something pressed on the lens: a dark field without structure but
    /// for light leaking in round one edge. `level` is its radiance (gray
    /// levels), `leak` the leak's peak, `seed` picks the leaking edge.
    CoveredLens { level: f64, leak: f64, seed: u64 },
    /// The camera delivers all-zero pixels (no exposure, a dead link).
    Black,
}

/// Light on the scene and the lens's fall-off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Illumination gain (1 = nominal).
    pub gain: f64,
    /// Added at the sensor, gray levels (black level, stray light).
    pub offset: f64,
    /// Extra radial fall-off, 0..1: brightness lost in the farthest corner
    /// on top of the scene's own lens vignetting.
    pub vignetting: f64,
    /// Uneven light: relative change from the left edge to the right one,
    /// and from the top to the bottom (0.2 = 20 % brighter on that side).
    pub gradient: [f64; 2],
}

impl Default for Exposure {
    fn default() -> Self {
        Exposure { gain: 1.0, offset: 0.0, vignetting: 0.0, gradient: [0.0; 2] }
    }
}

/// Blur of the image-forming optics.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Optics {
    /// Radius of the defocus disc, pixels (0 = in focus).
    pub defocus_px: f64,
    /// Length of the camera-shake streak, pixels (0 = none), and its
    /// direction in the image (degrees from +u towards +v).
    pub motion_px: f64,
    pub motion_angle_deg: f64,
}

/// The sensor's noise.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sensor {
    /// One standard deviation, gray levels.
    pub noise_sigma: f64,
    pub noise_seed: u64,
}

/// A specular reflection of a lamp on the platform: an elliptic Gaussian
/// core well above full scale (so it saturates) and a faint wide halo.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Glare {
    /// Centre, pixels.
    pub centre: [f64; 2],
    /// Core size along its long axis (one sigma, pixels), short/long axis
    /// ratio (0..=1], and the long axis' direction (degrees).
    pub sigma_px: f64,
    pub aspect: f64,
    pub angle_deg: f64,
    /// Peak radiance added at the centre, gray levels at gain 1.
    pub peak: f64,
}

impl Glare {
    fn add(&self, rad: &mut [f32], w: usize, h: usize) {
        let (c, s) = (self.angle_deg.to_radians().cos() as f32, self.angle_deg.to_radians().sin() as f32);
        let (sl, ss) = (self.sigma_px.max(0.5) as f32, (self.sigma_px * self.aspect.clamp(0.05, 1.0)).max(0.5) as f32);
        let peak = self.peak as f32;
        // the halo (3x wider) reaches about 5 core sigmas before it is negligible
        let reach = (sl * 3.0 * 4.0) as i64;
        let (cu, cv) = (self.centre[0] as f32, self.centre[1] as f32);
        let v0 = (cv as i64 - reach).max(0) as usize;
        let v1 = ((cv as i64 + reach).max(0) as usize).min(h);
        let u0 = (cu as i64 - reach).max(0) as usize;
        let u1 = ((cu as i64 + reach).max(0) as usize).min(w);
        for v in v0..v1 {
            for u in u0..u1 {
                let (du, dv) = (u as f32 - cu, v as f32 - cv);
                let (a, b) = ((c * du + s * dv) / sl, (-s * du + c * dv) / ss);
                let q = a * a + b * b;
                rad[v * w + u] += peak * ((-0.5 * q).exp() + 0.12 * (-q / 18.0).exp());
            }
        }
    }
}

/// A robot arm passing between the camera and the platform, seen from
/// the camera: an upper arm entering from the edge of the view, an elbow,
/// a forearm, a wrist flange and a two-finger gripper; painted cast metal
/// with round shading, a dark cable along it, bolted joint caps, rubber
/// fingers. Every part scales with `radius_px`, so [`RobotArm::fit`] can
/// size it to cover a requested share of the view or of the platform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotArm {
    /// Where the arm enters (just outside the view), its elbow and its
    /// wrist (pixels).
    pub base: [f64; 2],
    pub elbow: [f64; 2],
    pub wrist: [f64; 2],
    /// Half-width of the upper arm, pixels.
    pub radius_px: f64,
    /// Paint's gray level at nominal light.
    pub paint: f64,
    /// Seed of the paint's mottling and wear.
    pub seed: u64,
}

/// One part of the arm: a capsule (segment a→b, radius r) with its look.
#[derive(Clone, Copy)]
struct Part {
    a: [f32; 2],
    b: [f32; 2],
    r: f32,
    look: Look,
}

#[derive(Clone, Copy, PartialEq)]
enum Look {
    Link,
    Joint,
    Rubber,
}

impl RobotArm {
    /// An arm reaching from a random edge of a `w`x`h` view to `target`
    /// (e.g. a point on the platform), its elbow bent to one side.
    pub fn reaching(rng: &mut SmallRng, w: usize, h: usize, target: [f64; 2]) -> RobotArm {
        let (wf, hf) = (w as f64, h as f64);
        let t: f64 = rng.gen_range(0.15..0.85);
        let base = match rng.gen_range(0..4) {
            0 => [-0.05 * wf, t * hf],
            1 => [1.05 * wf, t * hf],
            2 => [t * wf, -0.08 * hf],
            _ => [t * wf, 1.08 * hf],
        };
        // the elbow: part way along, pushed sideways (the arm is bent)
        let (dx, dy) = (target[0] - base[0], target[1] - base[1]);
        let along: f64 = rng.gen_range(0.4..0.6);
        let side: f64 = rng.gen_range(0.15..0.35) * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        let elbow = [base[0] + along * dx - side * dy, base[1] + along * dy + side * dx];
        RobotArm { base, elbow, wrist: target, radius_px: 30.0, paint: rng.gen_range(125.0..200.0), seed: rng.gen() }
    }

    fn parts(&self) -> Vec<Part> {
        let f = |p: [f64; 2]| [p[0] as f32, p[1] as f32];
        let r = self.radius_px.max(0.0) as f32;
        let (e, wr) = (f(self.elbow), f(self.wrist));
        let (dx, dy) = (wr[0] - e[0], wr[1] - e[1]);
        let l = (dx * dx + dy * dy).sqrt().max(1e-3);
        let (ux, uy) = (dx / l, dy / l); // forearm direction
        let (nx, ny) = (-uy, ux);
        let at = |along: f32, across: f32| [wr[0] + ux * along + nx * across, wr[1] + uy * along + ny * across];
        vec![
            Part { a: f(self.base), b: e, r, look: Look::Link },
            Part { a: e, b: wr, r: 0.72 * r, look: Look::Link },
            Part { a: e, b: e, r: 1.12 * r, look: Look::Joint },
            Part { a: at(0.0, 0.0), b: at(0.35 * r, 0.0), r: 0.62 * r, look: Look::Joint },
            // two fingers beyond the flange, a little apart
            Part { a: at(0.6 * r, 0.42 * r), b: at(1.7 * r, 0.42 * r), r: 0.16 * r, look: Look::Rubber },
            Part { a: at(0.6 * r, -0.42 * r), b: at(1.7 * r, -0.42 * r), r: 0.16 * r, look: Look::Rubber },
        ]
    }

    /// Signed distance to a part's outline (negative inside), and the
    /// position along (0..1) and across (-1..1) it.
    #[inline]
    fn part_distance(p: &Part, x: f32, y: f32) -> (f32, f32, f32) {
        let (vx, vy) = (p.b[0] - p.a[0], p.b[1] - p.a[1]);
        let (wx, wy) = (x - p.a[0], y - p.a[1]);
        let ll = vx * vx + vy * vy;
        let t = if ll > 0.0 { ((wx * vx + wy * vy) / ll).clamp(0.0, 1.0) } else { 0.0 };
        let (qx, qy) = (wx - t * vx, wy - t * vy);
        let d = (qx * qx + qy * qy).sqrt();
        let across = if ll > 0.0 { (qx * -vy + qy * vx) / ll.sqrt() } else { d };
        (d - p.r, t, across / p.r.max(1e-3))
    }

    /// Coverage (0..1, anti-aliased over about one pixel) at pixel centre
    /// (u, v), and the part that is nearest.
    #[inline]
    fn coverage_at(parts: &[Part], u: f32, v: f32) -> (f32, usize, f32, f32) {
        let mut best = (f32::MAX, 0usize, 0.0f32, 0.0f32);
        for (k, p) in parts.iter().enumerate() {
            let (sd, t, across) = Self::part_distance(p, u, v);
            if sd < best.0 {
                best = (sd, k, t, across);
            }
        }
        ((0.5 - best.0).clamp(0.0, 1.0), best.1, best.2, best.3)
    }

    /// Share of the pixels the arm covers: of the whole view, or of the
    /// pixels where `mask` is true; every `step`-th pixel in both directions.
    pub fn coverage(&self, w: usize, h: usize, mask: Option<&[bool]>, step: usize) -> f64 {
        let parts = self.parts();
        let step = step.max(1);
        let (mut sum, mut n) = (0.0f64, 0usize);
        for v in (0..h).step_by(step) {
            for u in (0..w).step_by(step) {
                if mask.is_some_and(|m| !m[v * w + u]) {
                    continue;
                }
                sum += Self::coverage_at(&parts, u as f32, v as f32).0 as f64;
                n += 1;
            }
        }
        if n == 0 {
            0.0
        } else {
            sum / n as f64
        }
    }

    /// Size the arm (its radius; the path stays) so that it covers
    /// `target` (0..1) of the view, or of the `mask` pixels. Returns the
    /// share reached at full resolution.
    pub fn fit(&mut self, target: f64, w: usize, h: usize, mask: Option<&[bool]>) -> f64 {
        let (mut lo, mut hi) = (0.0f64, (w + h) as f64);
        // coarse grid first: the share grows with the radius
        for _ in 0..22 {
            self.radius_px = 0.5 * (lo + hi);
            if self.coverage(w, h, mask, 3) < target {
                lo = self.radius_px;
            } else {
                hi = self.radius_px;
            }
        }
        self.radius_px = 0.5 * (lo + hi);
        self.coverage(w, h, mask, 1)
    }

    /// Composite the arm over `rad` (radiance at gain 1).
    fn paint_over(&self, rad: &mut [f32], w: usize, h: usize) {
        let parts = self.parts();
        let seed = self.seed as u32;
        let paint = self.paint as f32;
        let r = self.radius_px.max(1.0) as f32;
        // only the parts' bounding box can change
        let (mut bu0, mut bu1, mut bv0, mut bv1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
        for p in &parts {
            bu0 = bu0.min(p.a[0].min(p.b[0]) - p.r - 2.0);
            bu1 = bu1.max(p.a[0].max(p.b[0]) + p.r + 2.0);
            bv0 = bv0.min(p.a[1].min(p.b[1]) - p.r - 2.0);
            bv1 = bv1.max(p.a[1].max(p.b[1]) + p.r + 2.0);
        }
        let clampi = |x: f32, n: usize| (x.max(0.0) as usize).min(n);
        for v in clampi(bv0, h)..clampi(bv1 + 1.0, h) {
            for u in clampi(bu0, w)..clampi(bu1 + 1.0, w) {
                let (uf, vf) = (u as f32, v as f32);
                let (alpha, k, t, across) = Self::coverage_at(&parts, uf, vf);
                if alpha <= 0.0 {
                    continue;
                }
                let p = &parts[k];
                // round shading across a cylinder lit from above
                let round = (1.0 - across * across).max(0.0).sqrt();
                let mottle = 1.0
                    + 0.07 * fbm(uf / (0.6 * r), vf / (0.6 * r), 4, seed)
                    + 0.05 * (vnoise(uf * 0.35, vf * 0.35, seed ^ 0x5eed) - 0.5);
                let val = match p.look {
                    Look::Link => {
                        let mut s = paint * (0.5 + 0.5 * round) * mottle;
                        // a cable along the link, off its centre line
                        if (across - 0.55).abs() < 0.09 {
                            s = 28.0 + 10.0 * round;
                        }
                        // worn edges show bare metal
                        let wear = fbm(uf / 9.0, vf / 9.0, 3, seed ^ 0xa11).max(0.0);
                        if across.abs() > 0.8 && wear > 0.35 {
                            s = 170.0 * (0.7 + 0.3 * round);
                        }
                        // a seam line across the link near both ends
                        if (t - 0.08).abs() < 0.006 || (t - 0.92).abs() < 0.006 {
                            s *= 0.55;
                        }
                        s
                    }
                    Look::Joint => {
                        let (dx, dy) = (uf - p.a[0], vf - p.a[1]);
                        let rr = (dx * dx + dy * dy).sqrt() / p.r.max(1e-3);
                        // a ring of six socket-head bolts on the cap: nearest bolt centre
                        let sector = std::f32::consts::TAU / 6.0;
                        let ang = ((dy.atan2(dx) / sector).round()) * sector;
                        let (bx, by) = (p.a[0] + 0.7 * p.r * ang.cos(), p.a[1] + 0.7 * p.r * ang.sin());
                        let bd = ((uf - bx).powi(2) + (vf - by).powi(2)).sqrt() / p.r.max(1e-3);
                        let cap = 0.8 * paint * (0.55 + 0.45 * (1.0 - rr * rr).max(0.0).sqrt()) * mottle;
                        if bd < 0.05 {
                            30.0
                        } else if bd < 0.09 {
                            200.0
                        } else {
                            cap
                        }
                    }
                    Look::Rubber => 35.0 + 25.0 * round,
                };
                let i = v * w + u;
                rad[i] = alpha * val + (1.0 - alpha) * rad[i];
            }
        }
    }
}

/// Everything that makes one hard frame.
#[derive(Debug, Clone, PartialEq)]
pub struct HardFrame {
    pub content: Content,
    pub glare: Option<Glare>,
    pub arm: Option<RobotArm>,
    pub exposure: Exposure,
    pub optics: Optics,
    pub sensor: Sensor,
}

impl HardFrame {
    /// The platform still at `tilt`, nominal light, no blur, no noise.
    pub fn plain(tilt: Tilt) -> Self {
        HardFrame {
            content: Content::Platform(vec![tilt]),
            glare: None,
            arm: None,
            exposure: Exposure::default(),
            optics: Optics::default(),
            sensor: Sensor::default(),
        }
    }
}

/// Scratch buffers of one image size, kept between frames.
pub struct Workspace {
    w: usize,
    h: usize,
    rad: Vec<f32>,
    acc: Vec<f32>,
    tmp: Vec<f32>,
}

impl Workspace {
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Workspace { w: width as usize, h: height as usize, rad: vec![0.0; n], acc: vec![0.0; n], tmp: vec![0.0; n] }
    }
}

/// A sparse convolution kernel: (du, dv, weight), weights summing to 1.
type Kernel = Vec<(i32, i32, f32)>;

/// The defocus PSF: a uniform disc of `radius` pixels, its rim
/// anti-aliased.
fn disc_kernel(radius: f64) -> Kernel {
    let r = radius as f32;
    let n = r.ceil() as i32 + 1;
    let mut k = Vec::new();
    for dv in -n..=n {
        for du in -n..=n {
            let d = ((du * du + dv * dv) as f32).sqrt();
            let wt = (r + 0.5 - d).clamp(0.0, 1.0);
            if wt > 0.0 {
                k.push((du, dv, wt));
            }
        }
    }
    normalise(k)
}

/// Camera shake during the exposure: a straight streak of `len` pixels at
/// `angle_deg`, uniform speed, sampled bilinearly every half pixel.
fn line_kernel(len: f64, angle_deg: f64) -> Kernel {
    let (c, s) = (angle_deg.to_radians().cos(), angle_deg.to_radians().sin());
    let steps = ((len * 2.0).ceil() as usize).max(1);
    let mut map: std::collections::BTreeMap<(i32, i32), f32> = std::collections::BTreeMap::new();
    for i in 0..=steps {
        let t = (i as f64 / steps as f64 - 0.5) * len;
        let (x, y) = (t * c, t * s);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (ix, iy) = (x0 as i32, y0 as i32);
        for (du, dv, wt) in
            [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)]
        {
            if wt > 0.0 {
                *map.entry((ix + du, iy + dv)).or_insert(0.0) += wt;
            }
        }
    }
    normalise(map.into_iter().map(|((du, dv), wt)| (du, dv, wt)).collect())
}

fn normalise(mut k: Kernel) -> Kernel {
    let sum: f32 = k.iter().map(|t| t.2).sum();
    k.iter_mut().for_each(|t| t.2 /= sum);
    k
}

/// `dst = src ⊛ kernel`, edges clamped (the scene continues past the view).
fn convolve(src: &[f32], dst: &mut [f32], w: usize, h: usize, kernel: &Kernel) {
    let reach = kernel.iter().map(|t| t.0.abs().max(t.1.abs())).max().unwrap_or(0) as usize;
    let offsets: Vec<(isize, f32)> =
        kernel.iter().map(|&(du, dv, wt)| (dv as isize * w as isize + du as isize, wt)).collect();
    for v in 0..h {
        let inner_v = v >= reach && v + reach < h;
        for u in 0..w {
            let i = v * w + u;
            let mut acc = 0.0f32;
            if inner_v && u >= reach && u + reach < w {
                for &(off, wt) in &offsets {
                    acc += wt * src[(i as isize + off) as usize];
                }
            } else {
                for &(du, dv, wt) in kernel {
                    let uu = (u as i64 + du as i64).clamp(0, w as i64 - 1) as usize;
                    let vv = (v as i64 + dv as i64).clamp(0, h as i64 - 1) as usize;
                    acc += wt * src[vv * w + uu];
                }
            }
            dst[i] = acc;
        }
    }
}

/// Render one hard frame into `out` (`width*height` bytes).
pub fn render_hard(renderer: &Renderer, frame: &HardFrame, ws: &mut Workspace, out: &mut [u8]) {
    let (w, h) = (renderer.width() as usize, renderer.height() as usize);
    assert!(ws.w == w && ws.h == h, "render_hard: workspace is {}x{}, renderer {}x{}", ws.w, ws.h, w, h);
    let n = w * h;
    assert!(out.len() >= n, "render_hard: output buffer has {} bytes, need {}", out.len(), n);
    let out = &mut out[..n];
    if frame.content == Content::Black {
        out.fill(0);
        return;
    }

    // 1. scene radiance
    let covered = matches!(frame.content, Content::CoveredLens { .. });
    match &frame.content {
        Content::Platform(tilts) => {
            assert!(!tilts.is_empty(), "render_hard: Content::Platform needs at least one tilt");
            if tilts.len() == 1 {
                renderer.render_radiance(&tilts[0], &mut ws.rad);
            } else {
                ws.acc.fill(0.0);
                for t in tilts {
                    renderer.render_radiance(t, &mut ws.tmp);
                    ws.acc.iter_mut().zip(&ws.tmp).for_each(|(a, b)| *a += *b);
                }
                let k = 1.0 / tilts.len() as f32;
                ws.rad.iter_mut().zip(&ws.acc).for_each(|(r, a)| *r = a * k);
            }
        }
        Content::FloorOnly => ws.rad.copy_from_slice(&renderer.floor_radiance()[..n]),
        Content::CoveredLens { level, leak, seed } => {
            covered_lens(&mut ws.rad, w, h, *level as f32, *leak as f32, *seed)
        }
        Content::Black => unreachable!("handled above"),
    }
    // 2. what is in front of the platform (nothing reaches a covered lens)
    if !covered {
        if let Some(g) = &frame.glare {
            g.add(&mut ws.rad, w, h);
        }
        if let Some(arm) = &frame.arm {
            arm.paint_over(&mut ws.rad, w, h);
        }
    }
    // 3. exposure and lens fall-off (a covered lens has no scene light)
    let e = &frame.exposure;
    let extra_k = {
        let (cu, cv) = (renderer.camera().cx, renderer.camera().cy);
        let rc2 = [(0.0, 0.0), (w as f64 - 1.0, 0.0), (0.0, h as f64 - 1.0), (w as f64 - 1.0, h as f64 - 1.0)]
            .iter()
            .map(|&(u, v)| (u - cu).powi(2) + (v - cv).powi(2))
            .fold(1.0f64, f64::max);
        (e.vignetting / rc2) as f32
    };
    let (cu, cv) = (renderer.camera().cx as f32, renderer.camera().cy as f32);
    let (gx, gy) = (e.gradient[0] as f32, e.gradient[1] as f32);
    let gain = e.gain as f32;
    for v in 0..h {
        let fy = v as f32 / (h - 1).max(1) as f32 - 0.5;
        for u in 0..w {
            let i = v * w + u;
            let fx = u as f32 / (w - 1).max(1) as f32 - 0.5;
            let (du, dv) = (u as f32 - cu, v as f32 - cv);
            let lens = if covered { 1.0 } else { renderer.vignetting_at(u, v) * (1.0 - extra_k * (du * du + dv * dv)) };
            let light = if covered { 1.0 } else { (1.0 + gx * fx + gy * fy).max(0.0) };
            ws.rad[i] *= gain * lens * light;
        }
    }
    // 4. optics
    let o = &frame.optics;
    if o.defocus_px >= 0.3 {
        convolve(&ws.rad, &mut ws.tmp, w, h, &disc_kernel(o.defocus_px));
        std::mem::swap(&mut ws.rad, &mut ws.tmp);
    }
    if o.motion_px >= 0.5 {
        convolve(&ws.rad, &mut ws.tmp, w, h, &line_kernel(o.motion_px, o.motion_angle_deg));
        std::mem::swap(&mut ws.rad, &mut ws.tmp);
    }
    // 5. sensor
    let mut rng = SmallRng::seed_from_u64(frame.sensor.noise_seed);
    let sigma = frame.sensor.noise_sigma as f32;
    let offset = e.offset as f32;
    for (o, &r) in out.iter_mut().zip(&ws.rad) {
        let noise = if sigma > 0.0 { sigma * Distribution::<f32>::sample(&StandardNormal, &mut rng) } else { 0.0 };
        *o = (r + offset + noise).round().clamp(0.0, 255.0) as u8;
    }
}

/// A covered lens: nothing is in focus, so a smooth dark field; light
/// leaks in round one edge of the cover and falls off across the view.
fn covered_lens(rad: &mut [f32], w: usize, h: usize, level: f32, leak: f32, seed: u64) {
    let edge = seed % 4;
    let s = seed as u32;
    let scale = 0.35 * w.max(h) as f32;
    for v in 0..h {
        for u in 0..w {
            let d = match edge {
                0 => u as f32,
                1 => (w - 1 - u) as f32,
                2 => v as f32,
                _ => (h - 1 - v) as f32,
            };
            let blotch = 1.0 + 0.25 * fbm(u as f32 / 180.0, v as f32 / 180.0, 2, s);
            rad[v * w + u] = level * blotch + leak * (-d / scale).exp();
        }
    }
}
