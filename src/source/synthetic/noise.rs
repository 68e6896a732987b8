//! Deterministic 2-D noise for the procedural textures and effects:
//! gradient noise, value noise, their fractal sums (rotated octaves, so no
//! grid direction shows) and a domain-warped variant, all from integer
//! hashes of the cell (no tables, no state).

#[inline]
fn hash2(ix: i32, iy: i32, seed: u32) -> u32 {
    let mut h =
        (ix as u32).wrapping_mul(0x27d4_eb2d) ^ (iy as u32).wrapping_mul(0x1656_67b1) ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    h
}

#[inline]
fn fade(t: f32) -> f32 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// 16 unit gradient directions.
const C8: f32 = 0.923_879_5; // cos(pi/8)
const S8: f32 = 0.382_683_43; // sin(pi/8)
const H: f32 = std::f32::consts::FRAC_1_SQRT_2;
const GRAD: [(f32, f32); 16] = [
    (1.0, 0.0),
    (C8, S8),
    (H, H),
    (S8, C8),
    (0.0, 1.0),
    (-S8, C8),
    (-H, H),
    (-C8, S8),
    (-1.0, 0.0),
    (-C8, -S8),
    (-H, -H),
    (-S8, -C8),
    (0.0, -1.0),
    (S8, -C8),
    (H, -H),
    (C8, -S8),
];

/// 2-D gradient noise, roughly in [-1, 1], zero mean, one feature per unit.
/// floor() without a libm call (inputs stay well inside i32).
#[inline(always)]
fn ffloor(x: f32) -> i32 {
    let i = x as i32;
    i - (x < i as f32) as i32
}

#[inline]
pub fn gnoise(x: f32, y: f32, seed: u32) -> f32 {
    let (ix, iy) = (ffloor(x), ffloor(y));
    let (x0, y0) = (ix as f32, iy as f32);
    let (fx, fy) = (x - x0, y - y0);
    let dot = |gx: i32, gy: i32, dx: f32, dy: f32| {
        let g = GRAD[(hash2(gx, gy, seed) & 15) as usize];
        g.0 * dx + g.1 * dy
    };
    let n00 = dot(ix, iy, fx, fy);
    let n10 = dot(ix + 1, iy, fx - 1.0, fy);
    let n01 = dot(ix, iy + 1, fx, fy - 1.0);
    let n11 = dot(ix + 1, iy + 1, fx - 1.0, fy - 1.0);
    let (u, v) = (fade(fx), fade(fy));
    let a = n00 + u * (n10 - n00);
    let b = n01 + u * (n11 - n01);
    1.4 * (a + v * (b - a))
}

/// Value noise in [0, 1] (cell values interpolated), used for speckle fields.
#[inline]
pub fn vnoise(x: f32, y: f32, seed: u32) -> f32 {
    let (ix, iy) = (ffloor(x), ffloor(y));
    let (x0, y0) = (ix as f32, iy as f32);
    let (u, v) = (fade(x - x0), fade(y - y0));
    let h = |gx, gy| (hash2(gx, gy, seed) >> 8) as f32 * (1.0 / 16_777_216.0);
    let a = h(ix, iy) + u * (h(ix + 1, iy) - h(ix, iy));
    let b = h(ix, iy + 1) + u * (h(ix + 1, iy + 1) - h(ix, iy + 1));
    a + v * (b - a)
}

/// Fractal sum of gradient noise; octaves are rotated against each other so
/// no grid direction shows. Roughly in [-1, 1].
#[inline]
pub fn fbm(x: f32, y: f32, octaves: u32, seed: u32) -> f32 {
    let (c, s) = (0.8f32, 0.6f32); // rotation by ~36.87 deg per octave
    let (mut px, mut py) = (x, y);
    let (mut amp, mut sum, mut norm) = (1.0f32, 0.0f32, 0.0f32);
    for o in 0..octaves {
        sum += amp * gnoise(px, py, seed.wrapping_add(o * 1013));
        norm += amp;
        amp *= 0.5;
        let nx = (c * px - s * py) * 2.03 + 17.3;
        let ny = (s * px + c * py) * 2.03 - 7.1;
        px = nx;
        py = ny;
    }
    sum / norm * 1.6
}

/// fbm with domain warping: organic, non-repeating, edge-rich shapes.
#[inline]
pub fn fbm_warp(x: f32, y: f32, octaves: u32, warp: f32, seed: u32) -> f32 {
    let qx = fbm(x * 0.8 + 3.1, y * 0.8 - 1.7, 3, seed ^ 0x51ed);
    let qy = fbm(x * 0.8 - 4.2, y * 0.8 + 2.9, 3, seed ^ 0x2a9b);
    fbm(x + warp * qx, y + warp * qy, octaves, seed)
}

#[inline]
pub fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Inverse of the standard normal CDF (Acklam's rational approximation,
/// relative error < 1.2e-9), for the noise table.
#[allow(clippy::excessive_precision)]
pub(super) fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e+01,
        2.209460984245205e+02,
        -2.759285104469687e+02,
        1.383577518672690e+02,
        -3.066479806614716e+01,
        2.506628277459239e+00,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e+01,
        1.615858368580409e+02,
        -1.556989798598866e+02,
        6.680131188771972e+01,
        -1.328068155288572e+01,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e+00,
        -2.549732539343734e+00,
        4.374664141464968e+00,
        2.938163982698783e+00,
    ];
    const D: [f64; 4] = [7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00, 3.754408661907416e+00];
    let pl = 0.02425;
    if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -inverse_normal_cdf(1.0 - p)
    }
}
