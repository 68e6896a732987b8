//! The renderer: what the camera sensor delivers, lens distortion included.
//!
//! Built once per (camera, scene): a table of unit-depth rays, one per
//! *distorted* sensor pixel (`CameraModel::ray_of_distorted_pixel`), the
//! static background radiance per pixel (the floor never moves), and the
//! band-limited textures. Per frame: the platform's pose from the tilt, one
//! 3x3 homography per visible face (normalised ray → texel), then per pixel
//! one division, a bilinear texture sample, lighting, vignetting, Gaussian
//! sensor noise, clamp. Edges of the platform are anti-aliased analytically.
//! No allocation per frame.
//!
//! Its cost per frame: `cargo test --release --lib -- --ignored
//! render_cost_report --nocapture`. A renderer builds its textures the first
//! time (then cached per process).

use std::sync::Arc;

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::rngs::SmallRng;
use rand::{RngCore, SeedableRng};

use super::floor;
use super::texture::{self, Texture};
use super::SceneConfig;
use crate::camera::CameraModel;
use crate::geometry::tilt::{relative_rotation, tilted_pose, Tilt};

/// Everything that changes from one frame to the next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameParams {
    pub tilt: Tilt,
    /// Global illumination gain (1 = nominal) and offset (gray levels).
    pub gain: f64,
    pub offset: f64,
    /// Sensor noise, one standard deviation in gray levels.
    pub noise_sigma: f64,
    /// Seed of this frame's noise.
    pub noise_seed: u64,
}

impl FrameParams {
    /// Nominal lighting, no noise.
    pub fn clean(tilt: Tilt) -> Self {
        FrameParams { tilt, gain: 1.0, offset: 0.0, noise_sigma: 0.0, noise_seed: 0 }
    }
}

/// One visible side face of the platform slab, for one frame.
#[derive(Clone, Copy, Default)]
struct Face {
    h: [f32; 9],
    u_lo: f32,
    u_hi: f32,
    v_hi: f32,
    shade: f32,
    /// Pixel box that surely holds the face (u0, u1, v0, v1).
    bbox: [f32; 4],
}

const NOISE_BITS: u32 = 12;
const NOISE_TABLE: usize = 1 << NOISE_BITS;

/// Renders the synthetic scene for one camera. Cheap to share (`&self`
/// rendering, `Sync`), so one renderer can serve several threads.
pub struct Renderer {
    cam: CameraModel,
    scene: SceneConfig,
    w: usize,
    h: usize,
    r_ref: Rotation3<f64>,
    t_ref: Vector3<f64>,
    pivot: Vector3<f64>,
    rays: Vec<[f32; 2]>,
    background: Vec<f32>,
    top: Arc<Texture>,
    side: Arc<Texture>,
    gauss: Vec<f32>,
    vig_k: f32,
}

impl Renderer {
    /// Precompute rays, background and textures (about a second in release
    /// the first time; textures are then cached). Panics on an invalid scene
    /// (see [`Renderer::try_new`]).
    pub fn new(cam: &CameraModel, scene: &SceneConfig) -> Renderer {
        Self::try_new(cam, scene).unwrap_or_else(|e| panic!("{e}"))
    }

    /// As `new`, but an invalid scene or camera is an error naming the field.
    pub fn try_new(cam: &CameraModel, scene: &SceneConfig) -> Result<Renderer, String> {
        scene.validate()?;
        if cam.width == 0
            || cam.height == 0
            || cam.width > 16384
            || cam.height > 16384
            || !(cam.fx > 0.0 && cam.fy > 0.0)
        {
            return Err(format!("camera: unusable model {}x{} fx {} fy {}", cam.width, cam.height, cam.fx, cam.fy));
        }
        Ok(Self::build(cam, scene))
    }

    fn build(cam: &CameraModel, scene: &SceneConfig) -> Renderer {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let r_ref = scene.level_rotation();
        let t_ref = scene.level_translation();
        let pivot = Vector3::from(scene.pivot);

        let mut rays = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let r = cam.ray_of_distorted_pixel(u as f64, v as f64);
                rays.push([r.x as f32, r.y as f32]);
            }
        }

        let [x0, x1, y0, y1] = scene.platform_extent;
        let texel = scene.texel_m;
        let blur = scene.texture_blur_m / texel;
        let top = texture::cached("top", [x1 - x0, y1 - y0, texel, blur], scene.texture_seed, || {
            texture::platform_texture(x1 - x0, y1 - y0, texel, scene.texture_seed, blur)
        });
        let perimeter = 2.0 * ((x1 - x0) + (y1 - y0));
        let thick = scene.platform_thickness_m.max(texel * 4.0);
        let side = texture::cached("side", [perimeter, thick, texel, blur], scene.texture_seed, || {
            texture::side_texture(perimeter, thick, texel, scene.texture_seed, blur)
        });

        let background = floor::floor_radiance(cam, scene, &r_ref, &t_ref, &rays);

        // Unit-variance Gaussian by inverse CDF at the table's quantiles.
        let mut gauss: Vec<f32> = (0..NOISE_TABLE)
            .map(|i| super::noise::inverse_normal_cdf((i as f64 + 0.5) / NOISE_TABLE as f64) as f32)
            .collect();
        let var = gauss.iter().map(|&g| (g as f64) * (g as f64)).sum::<f64>() / NOISE_TABLE as f64;
        let k = (1.0 / var.sqrt()) as f32;
        gauss.iter_mut().for_each(|g| *g *= k);

        let rc2 = [(0.0, 0.0), (w as f64 - 1.0, 0.0), (0.0, h as f64 - 1.0), (w as f64 - 1.0, h as f64 - 1.0)]
            .iter()
            .map(|&(u, v)| (u - cam.cx).powi(2) + (v - cam.cy).powi(2))
            .fold(1.0f64, f64::max);
        let vig_k = (scene.lighting.vignetting / rc2) as f32;

        Renderer {
            cam: *cam,
            scene: scene.clone(),
            w,
            h,
            r_ref,
            t_ref,
            pivot,
            rays,
            background,
            top,
            side,
            gauss,
            vig_k,
        }
    }

    pub fn width(&self) -> u32 {
        self.w as u32
    }
    pub fn height(&self) -> u32 {
        self.h as u32
    }
    pub fn camera(&self) -> &CameraModel {
        &self.cam
    }
    pub fn scene(&self) -> &SceneConfig {
        &self.scene
    }
    /// The platform's texture (row 0 = far edge y = ymax, column 0 = x = xmin).
    pub fn platform_texture(&self) -> &Texture {
        &self.top
    }

    /// Pose (platform → camera) of the platform at `tilt`.
    pub fn pose(&self, tilt: &Tilt) -> (Rotation3<f64>, Vector3<f64>) {
        tilted_pose(&self.r_ref, &self.t_ref, &self.pivot, tilt)
    }

    /// Frame parameters of frame `index` at `t_s` on the scene's lighting
    /// schedule: deterministic for (seed, index).
    pub fn frame_params(&self, tilt: Tilt, t_s: f64, index: u64, noise_sigma: f64, seed: u64) -> FrameParams {
        let (gain, offset) = self.scene.lighting.gain_offset_at(t_s, seed);
        FrameParams { tilt, gain, offset, noise_sigma, noise_seed: frame_seed(seed, index) }
    }

    /// The level platform under nominal light (gain 1, offset 0) as
    /// commissioning records it: the mean of `frames` exposures, each with
    /// `noise_sigma` of sensor noise (`tiltcam reference --image …` averages
    /// the frames it is given the same way; the mean's noise is σ/√frames).
    pub fn render_reference(&self, noise_sigma: f64, seed: u64, frames: u32, out: &mut [u8]) {
        let frames = frames.max(1);
        let mut sum = vec![0u32; out.len()];
        for k in 0..frames as u64 {
            let p = FrameParams {
                tilt: Tilt::default(),
                gain: 1.0,
                offset: 0.0,
                noise_sigma,
                noise_seed: frame_seed(seed, u64::MAX - k),
            };
            self.render(&p, out);
            sum.iter_mut().zip(out.iter()).for_each(|(s, &v)| *s += v as u32);
        }
        out.iter_mut().zip(&sum).for_each(|(o, &s)| *o = ((s + frames / 2) / frames) as u8);
    }

    /// Share of the image covered by the platform's top face at `tilt`.
    pub fn platform_fraction(&self, tilt: &Tilt) -> f64 {
        let hm = self.top_homography(tilt);
        let (tw, th) = (self.top.width as f32, self.top.height as f32);
        let n = self
            .rays
            .iter()
            .filter(|&&[x, y]| {
                let wz = hm[6] * x + hm[7] * y + hm[8];
                if wz <= 0.0 {
                    return false;
                }
                let ex = (hm[0] * x + hm[1] * y + hm[2]) / wz;
                let ey = (hm[3] * x + hm[4] * y + hm[5]) / wz;
                ex >= 0.0 && ex <= tw && ey >= 0.0 && ey <= th
            })
            .count();
        n as f64 / self.rays.len() as f64
    }

    /// Normalised image coords (x, y, 1) → top-face texel edge coords
    /// (ex in [0, W], ey in [0, H]), third component = 1/depth > 0.
    fn top_homography(&self, tilt: &Tilt) -> [f32; 9] {
        let (r, t) = self.pose(tilt);
        let m = r.matrix();
        let g = Matrix3::from_columns(&[m.column(0).into_owned(), m.column(1).into_owned(), t]);
        let hinv = g.try_inverse().unwrap_or_else(Matrix3::zeros);
        let [x0, _, _, y1] = self.scene.platform_extent;
        let tau = self.scene.texel_m;
        let tm = Matrix3::new(1.0 / tau, 0.0, -x0 / tau, 0.0, -1.0 / tau, y1 / tau, 0.0, 0.0, 1.0);
        to_f32(&(tm * hinv))
    }

    /// Render one frame into `out` (`width*height` bytes, row-major).
    /// Panics if `out` is smaller than the image.
    pub fn render(&self, p: &FrameParams, out: &mut [u8]) {
        let n = self.w * self.h;
        assert!(out.len() >= n, "render: output buffer has {} bytes, need {}", out.len(), n);
        self.render_core::<false>(p, &mut out[..n], &mut []);
    }

    /// The scene's radiance at `tilt` into `out` (`width*height` floats, gray
    /// levels at gain 1): shading and textures only, before the lens
    /// (no vignetting), the exposure (no gain, offset) and the sensor (no
    /// noise, no clipping). The hard-case renderer (`effects`) composes
    /// occluders and glare on it, then applies optics and sensor in
    /// physical order.
    pub fn render_radiance(&self, tilt: &Tilt, out: &mut [f32]) {
        let n = self.w * self.h;
        assert!(out.len() >= n, "render_radiance: output buffer has {} floats, need {}", out.len(), n);
        self.render_core::<true>(&FrameParams::clean(*tilt), &mut [], &mut out[..n]);
    }

    /// The static floor's radiance alone (the cell with the platform taken
    /// away), as `render_radiance` gives it.
    pub fn floor_radiance(&self) -> &[f32] {
        &self.background
    }

    /// Which pixels see the platform's top face at `tilt` (row-major).
    pub fn platform_mask(&self, tilt: &Tilt) -> Vec<bool> {
        let hm = self.top_homography(tilt);
        let (tw, th) = (self.top.width as f32, self.top.height as f32);
        self.rays
            .iter()
            .map(|&[x, y]| {
                let wz = hm[6] * x + hm[7] * y + hm[8];
                wz > 0.0 && {
                    let ex = (hm[0] * x + hm[1] * y + hm[2]) / wz;
                    let ey = (hm[3] * x + hm[4] * y + hm[5]) / wz;
                    ex >= 0.0 && ex <= tw && ey >= 0.0 && ey <= th
                }
            })
            .collect()
    }

    /// Radial vignetting factor of the scene's lens at pixel (u, v): 1 at
    /// the principal point, 1 - vignetting in the farthest corner.
    pub fn vignetting_at(&self, u: usize, v: usize) -> f32 {
        let (du, dv) = (u as f32 - self.cam.cx as f32, v as f32 - self.cam.cy as f32);
        1.0 - self.vig_k * (du * du + dv * dv)
    }

    /// One pass for both outputs, so the live frames and the hard cases see
    /// the same scene: RADIANCE = false writes sensor bytes into `out`
    /// (lighting, vignetting, noise, clamp), true writes the bare radiance
    /// into `rad` and skips the lighting and noise work.
    fn render_core<const RADIANCE: bool>(&self, p: &FrameParams, out: &mut [u8], rad: &mut [f32]) {
        let tilt = &p.tilt;
        let (r_t, t_t) = self.pose(tilt);
        let hm = self.top_homography(tilt);

        // Lambertian + ambient shading of each face, relative to the level top.
        let light = &self.scene.lighting;
        let ldir = Vector3::from(light.light_dir).normalize();
        let amb = light.ambient;
        let lam = |nrm: Vector3<f64>| amb + (1.0 - amb) * nrm.dot(&ldir).max(0.0);
        let level = lam(Vector3::z());
        let r_rel = relative_rotation(tilt);
        let shade_top = (lam(r_rel * Vector3::z()) / level) as f32;

        // Visible side faces (camera on their outer side).
        let [x0, x1, y0, y1] = self.scene.platform_extent;
        let thick = self.scene.platform_thickness_m;
        let tau = self.scene.texel_m;
        let cam_p = -(r_t.inverse() * t_t);
        let mut faces = [Face::default(); 2];
        let mut nf = 0;
        if thick > 0.0 {
            let m = r_t.matrix();
            let (c1, c2, c3) = (m.column(0).into_owned(), m.column(1).into_owned(), m.column(2).into_owned());
            let (wx, wy) = (x1 - x0, y1 - y0);
            // (visible, along-axis column, its length, fixed-axis column, fixed value,
            //  along sign, along origin, offset in the texture strip, outward normal)
            let cands = [
                (cam_p.y < y0, c1, wx, c2, y0, 1.0, x0, 0.0, -Vector3::y()),
                (cam_p.x > x1, c2, wy, c1, x1, 1.0, y0, wx, Vector3::x()),
                (cam_p.y > y1, c1, wx, c2, y1, -1.0, x1, wx + wy, Vector3::y()),
                (cam_p.x < x0, c2, wy, c1, x0, -1.0, y1, 2.0 * wx + wy, -Vector3::x()),
            ];
            for (vis, along, len, fixed, fv, sign, origin, off, normal) in cands {
                if !vis || nf == 2 {
                    continue;
                }
                let g = Matrix3::from_columns(&[along, c3, fixed * fv + t_t]);
                let Some(hinv) = g.try_inverse() else { continue };
                // eu = (sign*(q - origin) + off)/tau, ev = -z/tau
                let tm =
                    Matrix3::new(sign / tau, 0.0, (off - sign * origin) / tau, 0.0, -1.0 / tau, 0.0, 0.0, 0.0, 1.0);
                // pixel box of the face: its corners and edge midpoints,
                // projected with distortion, grown for the lines' curvature
                let mut bb = [f32::MAX, f32::MIN, f32::MAX, f32::MIN];
                let mut all_in_front = true;
                for q in [0.0, 0.25, 0.5, 0.75, 1.0] {
                    for z in [0.0, -thick] {
                        let pc = along * (origin + sign * q * len) + c3 * z + fixed * fv + t_t;
                        match self.cam.project_distorted(&pc) {
                            Some(px) => {
                                bb = [
                                    bb[0].min(px.x as f32),
                                    bb[1].max(px.x as f32),
                                    bb[2].min(px.y as f32),
                                    bb[3].max(px.y as f32),
                                ];
                            }
                            None => all_in_front = false,
                        }
                    }
                }
                let grow = 6.0 + 0.05 * (bb[1] - bb[0]).max(bb[3] - bb[2]);
                let bbox = if all_in_front {
                    [bb[0] - grow, bb[1] + grow, bb[2] - grow, bb[3] + grow]
                } else {
                    [f32::MIN, f32::MAX, f32::MIN, f32::MAX]
                };
                faces[nf] = Face {
                    bbox,
                    h: to_f32(&(tm * hinv)),
                    u_lo: (off / tau) as f32,
                    u_hi: ((off + len) / tau) as f32,
                    v_hi: (thick / tau) as f32,
                    shade: (lam(r_rel * normal) / level) as f32,
                };
                nf += 1;
            }
        }
        let faces = &faces[..nf];

        let (tw, th) = (self.top.width as f32, self.top.height as f32);
        // texels: pixels nearer the border than this take the anti-aliased
        // path (a pixel is at most ~3 texels wide at 0.5 mm and the coverage
        // ramp is +-0.5 px, so 4 texels is safe)
        let margin = 4.0f32;
        let gain = p.gain as f32;
        let offset = p.offset as f32 + 0.5; // + 0.5: round on the cast
        let sigma = p.noise_sigma as f32;
        let (cx, cy) = (self.cam.cx as f32, self.cam.cy as f32);
        let mut rng = SmallRng::seed_from_u64(p.noise_seed);
        let (mut bits, mut nbits) = (0u64, 0u32);
        let gauss = &self.gauss[..];

        // Blocks of pixels: a branch-free, vectorisable pass (homography,
        // vignetting, noise), then the per-pixel shading pass.
        const B: usize = 64;
        let (mut exb, mut eyb, mut wzb, mut mulb, mut addb) = ([0f32; B], [0f32; B], [0f32; B], [0f32; B], [0f32; B]);
        let ok =
            |ex: f32, ey: f32, wz: f32| wz > 0.0 && ex > margin && ex < tw - margin && ey > margin && ey < th - margin;
        for v in 0..self.h {
            let dv = v as f32 - cy;
            let dv2 = dv * dv;
            let row = v * self.w;
            let mut u0 = 0;
            while u0 < self.w {
                let nb = B.min(self.w - u0);
                let rays = &self.rays[row + u0..row + u0 + nb];
                for (k, &[x, y]) in rays.iter().enumerate() {
                    let wz = hm[6] * x + hm[7] * y + hm[8];
                    let iw = 1.0 / wz;
                    exb[k] = (hm[0] * x + hm[1] * y + hm[2]) * iw;
                    eyb[k] = (hm[3] * x + hm[4] * y + hm[5]) * iw;
                    wzb[k] = wz;
                    if !RADIANCE {
                        let du = (u0 + k) as f32 - cx;
                        mulb[k] = gain * (1.0 - self.vig_k * (du * du + dv2));
                    }
                }
                for a in addb[..nb].iter_mut().filter(|_| !RADIANCE) {
                    if nbits < NOISE_BITS {
                        bits = rng.next_u64();
                        nbits = 64;
                    }
                    *a = offset + sigma * gauss[(bits as usize) & (NOISE_TABLE - 1)];
                    bits >>= NOISE_BITS;
                    nbits -= NOISE_BITS;
                }
                // one of the two outputs is empty (RADIANCE picks which)
                let outb: &mut [u8] = if RADIANCE { &mut [] } else { &mut out[row + u0..row + u0 + nb] };
                let radb: &mut [f32] = if RADIANCE { &mut rad[row + u0..row + u0 + nb] } else { &mut [] };
                for k in 0..nb {
                    let (ex, ey, wz) = (exb[k], eyb[k], wzb[k]);
                    let val = if ok(ex, ey, wz) {
                        shade_top * self.top.sample_inside(ex - 0.5, ey - 0.5)
                    } else {
                        let (i, u) = (row + u0 + k, u0 + k);
                        if wz <= 0.0 || ex < -margin || ex > tw + margin || ey < -margin || ey > th + margin {
                            self.behind(i, u, v, faces)
                        } else {
                            self.edge_pixel(i, u, v, &hm, ex, ey, 1.0 / wz, shade_top, faces)
                        }
                    };
                    if RADIANCE {
                        radb[k] = val;
                    } else {
                        outb[k] = (mulb[k] * val + addb[k]) as u8; // saturating cast: clamps to 0..=255
                    }
                }
                u0 += nb;
            }
        }
    }

    /// d(ray)/du and d(ray)/dv at pixel i (central differences on the table;
    /// includes the lens distortion's local scale).
    #[inline]
    fn ray_jacobian(&self, i: usize, u: usize, v: usize) -> [f32; 4] {
        let (l, r) = (if u > 0 { i - 1 } else { i }, if u + 1 < self.w { i + 1 } else { i });
        let (t, b) = (if v > 0 { i - self.w } else { i }, if v + 1 < self.h { i + self.w } else { i });
        let su = 1.0 / (r - l).max(1) as f32;
        let sv = 1.0 / ((b - t) / self.w).max(1) as f32;
        let (a, c) = (self.rays[l], self.rays[r]);
        let (d, e) = (self.rays[t], self.rays[b]);
        [(c[0] - a[0]) * su, (c[1] - a[1]) * su, (e[0] - d[0]) * sv, (e[1] - d[1]) * sv]
    }

    /// Pixel length (in pixels) of a unit step in a homography output
    /// coordinate: returns |grad_uv q| for q = row k of `h` / w.
    #[inline]
    fn grad_len(h: &[f32; 9], k: usize, q: f32, iw: f32, j: &[f32; 4]) -> f32 {
        let dqx = (h[3 * k] - q * h[6]) * iw;
        let dqy = (h[3 * k + 1] - q * h[7]) * iw;
        let du = dqx * j[0] + dqy * j[1];
        let dv = dqx * j[2] + dqy * j[3];
        (du * du + dv * dv).sqrt().max(1e-6)
    }

    #[allow(clippy::too_many_arguments)]
    #[cold]
    fn edge_pixel(
        &self,
        i: usize,
        u: usize,
        v: usize,
        hm: &[f32; 9],
        ex: f32,
        ey: f32,
        iw: f32,
        shade: f32,
        faces: &[Face],
    ) -> f32 {
        let (tw, th) = (self.top.width as f32, self.top.height as f32);
        let j = self.ray_jacobian(i, u, v);
        let gx = Self::grad_len(hm, 0, ex, iw, &j);
        let gy = Self::grad_len(hm, 1, ey, iw, &j);
        let cov_x = (0.5 + ex.min(tw - ex) / gx).clamp(0.0, 1.0);
        let cov_y = (0.5 + ey.min(th - ey) / gy).clamp(0.0, 1.0);
        let cov = cov_x * cov_y;
        if cov <= 0.0 {
            return self.behind(i, u, v, faces);
        }
        let top = shade * self.top.sample(ex - 0.5, ey - 0.5);
        if cov >= 1.0 {
            return top;
        }
        top * cov + self.behind(i, u, v, faces) * (1.0 - cov)
    }

    /// What is seen where the top face is not: side faces, else the floor.
    #[inline]
    fn behind(&self, i: usize, u: usize, v: usize, faces: &[Face]) -> f32 {
        let floor = self.background[i];
        if faces.is_empty() {
            return floor;
        }
        let [x, y] = self.rays[i];
        self.face_or(i, u, v, x, y, faces, floor)
    }

    #[allow(clippy::too_many_arguments)]
    fn face_or(&self, i: usize, u: usize, v: usize, x: f32, y: f32, faces: &[Face], floor: f32) -> f32 {
        let Some((f, rest)) = faces.split_first() else { return floor };
        let (uf, vf) = (u as f32, v as f32);
        if uf < f.bbox[0] || uf > f.bbox[1] || vf < f.bbox[2] || vf > f.bbox[3] {
            return self.face_or(i, u, v, x, y, rest, floor);
        }
        let h = &f.h;
        let wz = h[6] * x + h[7] * y + h[8];
        if wz <= 0.0 {
            return self.face_or(i, u, v, x, y, rest, floor);
        }
        let iw = 1.0 / wz;
        let eu = (h[0] * x + h[1] * y + h[2]) * iw;
        let ev = (h[3] * x + h[4] * y + h[5]) * iw;
        // cheap reject well outside the face (3 texels ~ 1.5 px margin)
        if eu < f.u_lo - 4.0 || eu > f.u_hi + 4.0 || ev > f.v_hi + 4.0 || ev < -4.0 {
            return self.face_or(i, u, v, x, y, rest, floor);
        }
        let j = self.ray_jacobian(i, u, v);
        let gu = Self::grad_len(h, 0, eu, iw, &j);
        let gv = Self::grad_len(h, 1, ev, iw, &j);
        let cov_u = (0.5 + (eu - f.u_lo).min(f.u_hi - eu) / gu).clamp(0.0, 1.0);
        let cov_v = (0.5 + (f.v_hi - ev) / gv).clamp(0.0, 1.0);
        let cov = cov_u * cov_v;
        if cov <= 0.0 {
            return self.face_or(i, u, v, x, y, rest, floor);
        }
        let sw = self.side.width as f32;
        let su = (eu - 0.5).rem_euclid(sw);
        let val = f.shade * self.side.sample(su, ev.max(0.0) - 0.5);
        if cov >= 1.0 {
            return val;
        }
        val * cov + self.face_or(i, u, v, x, y, rest, floor) * (1.0 - cov)
    }
}

fn to_f32(m: &Matrix3<f64>) -> [f32; 9] {
    let mut h = [0f32; 9];
    for r in 0..3 {
        for c in 0..3 {
            h[3 * r + c] = m[(r, c)] as f32;
        }
    }
    h
}

/// Seed of frame `index`'s noise (SplitMix64 of seed and index).
pub fn frame_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(0x632b_e59b_d9b4_e019);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
