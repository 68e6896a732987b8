//! The static floor around the platform: speckled concrete with a worn
//! safety line and two bolted steel rails, evaluated per pixel (its
//! low-frequency part once, its detail at 2x2 sub-samples).

use nalgebra::{Rotation3, Vector3};

use super::noise::{fbm, fbm_warp, smoothstep, vnoise};
use super::SceneConfig;
use crate::camera::CameraModel;

/// Parameters of the static background (floor), in the level platform frame.
#[derive(Debug, Clone, Copy)]
pub struct FloorLayout {
    pub extent: [f64; 4],
    pub seed: u32,
}

/// Low-frequency part of the floor radiance at floor point (x, y) in mm
/// (level platform frame): evaluated once per pixel.
#[inline]
pub fn floor_low(x: f32, y: f32, lay: &FloorLayout) -> f32 {
    let s = lay.seed;
    let base =
        82.0 + 14.0 * fbm_warp(x / 160.0, y / 160.0, 4, 1.4, s ^ 0x0f10) + 6.0 * fbm(x / 25.0, y / 25.0, 3, s ^ 0x0f11);
    let stain = 22.0 * smoothstep(0.25, 0.7, fbm(x / 110.0 + 7.0, y / 110.0 - 3.0, 4, s ^ 0x0f12));
    // soft occlusion shadow under the platform and its fixture
    let [x0, x1, y0, y1] = lay.extent.map(|v| (v * 1000.0) as f32);
    let dx = (x0 - 15.0 - x).max(x - x1 - 15.0).max(0.0);
    let dy = (y0 - 15.0 - y).max(y - y1 - 15.0).max(0.0);
    let d = dx.hypot(dy);
    let shadow = 1.0 - 0.55 * (1.0 - smoothstep(0.0, 90.0, d));
    (base - stain) * shadow
}

/// High-frequency part (aggregate speckle, safety line, rails with bolts) on
/// top of `low`: evaluated at 2x2 sub-samples per pixel and averaged.
#[inline]
pub fn floor_high(x: f32, y: f32, low: f32, lay: &FloorLayout) -> f32 {
    let s = lay.seed;
    let [_, _, y0, y1] = lay.extent.map(|v| (v * 1000.0) as f32);
    // aggregate: small light and dark stones
    let a = vnoise(x / 3.2, y / 3.2, s ^ 0x0a01);
    let b = vnoise(x / 5.5 + 11.0, y / 5.5 - 4.0, s ^ 0x0a02);
    let mut v = low + 26.0 * smoothstep(0.78, 0.9, a) - 22.0 * smoothstep(0.8, 0.92, b)
        + 5.0 * (vnoise(x, y, s ^ 0x0a03) - 0.5);
    // a worn painted safety line across the floor (along y), off to one side
    let line_x = -330.0f32;
    let lx = (x - line_x).abs();
    if lx < 40.0 {
        let edge = 1.0 - smoothstep(35.0, 40.0, lx + 3.0 * fbm(y / 6.0, x / 6.0, 2, s ^ 0x0a04));
        let worn = smoothstep(-0.2, 0.25, fbm(x / 14.0, y / 14.0, 4, s ^ 0x0a05));
        let w = edge * worn * 0.9;
        v += (185.0 + 10.0 * fbm(x / 5.0, y / 5.0, 2, s ^ 0x0a06) - v) * w;
    }
    // two steel rails along x, beside the platform, bolted every 110 mm
    for (k, ry) in [y0 - 75.0, y1 + 75.0].into_iter().enumerate() {
        let dy = (y - ry).abs();
        if dy < 22.0 {
            let rail = 150.0
                + 12.0 * fbm(x / 50.0, y / 0.8, 3, s ^ (0x0b00 + k as u32))
                + 8.0 * fbm(x / 4.0, y / 4.0, 2, s ^ 0x0b10);
            v = if dy > 20.5 { 35.0 } else { rail };
            let bx = (x / 110.0).round() * 110.0;
            let d = (x - bx).hypot(y - ry);
            if d < 7.0 {
                v = if d > 5.8 { 40.0 } else { 175.0 - 30.0 * ((x - bx) + (y - ry)) / 7.0 };
            }
        }
    }
    v
}

/// Static floor radiance per pixel, 2x2 supersampled.
pub(super) fn floor_radiance(
    cam: &CameraModel,
    scene: &SceneConfig,
    r_ref: &Rotation3<f64>,
    t_ref: &Vector3<f64>,
    rays: &[[f32; 2]],
) -> Vec<f32> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let c = -(r_ref.inverse() * t_ref);
    let rt = r_ref.inverse();
    let zf = -scene.floor_depth_m;
    let lay = FloorLayout { extent: scene.platform_extent, seed: (scene.texture_seed as u32) ^ 0xf100_0000 };
    // floor point (mm) of each pixel centre; None above the horizon
    let pts: Vec<Option<[f64; 2]>> = rays
        .iter()
        .map(|&[x, y]| {
            let d = rt * Vector3::new(x as f64, y as f64, 1.0);
            if d.z >= -1e-9 {
                return None;
            }
            let lam = (zf - c.z) / d.z;
            if lam <= 0.0 {
                return None;
            }
            Some([(c.x + lam * d.x) * 1000.0, (c.y + lam * d.y) * 1000.0])
        })
        .collect();
    let mut bg = vec![0f32; w * h];
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let Some(p) = pts[i] else {
                bg[i] = 55.0; // far wall in shadow
                continue;
            };
            let nb = |j: usize| pts[j].unwrap_or(p);
            let (l, r) = (nb(if u > 0 { i - 1 } else { i }), nb(if u + 1 < w { i + 1 } else { i }));
            let (t, b) = (nb(if v > 0 { i - w } else { i }), nb(if v + 1 < h { i + w } else { i }));
            let su = if u > 0 && u + 1 < w { 0.5 } else { 1.0 };
            let sv = if v > 0 && v + 1 < h { 0.5 } else { 1.0 };
            let dpu = [(r[0] - l[0]) * su, (r[1] - l[1]) * su];
            let dpv = [(b[0] - t[0]) * sv, (b[1] - t[1]) * sv];
            let low = floor_low(p[0] as f32, p[1] as f32, &lay);
            let mut acc = 0.0;
            for (a, bq) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                let sx = p[0] + a * dpu[0] + bq * dpv[0];
                let sy = p[1] + a * dpu[1] + bq * dpv[1];
                acc += floor_high(sx as f32, sy as f32, low, &lay);
            }
            bg[i] = acc * 0.25;
        }
    }
    bg
}
