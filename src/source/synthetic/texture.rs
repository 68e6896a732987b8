//! Procedural, photographic-looking textures for the synthetic scene.
//!
//! The platform is worn painted steel: mottled paint, chipped to brushed bare
//! metal in irregular patches, dirt and rust spots, scratches, dot-matrix
//! markings, targets, a hazard block, a data-matrix-like code, socket-head
//! bolts and a chamfered rim (its markings in `markings.rs`, its noise in
//! `noise.rs`; the floor is `floor.rs`). Everything is generated from a seed
//! (deterministic), in millimetres, and band-limited before use so the
//! renderer's bilinear sampling does not alias at the camera's ~1 mm/pixel.

use std::sync::{Arc, Mutex, OnceLock};

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use super::markings::{in_rect, paint, text_cov, Frame2};
pub use super::noise::{fbm, fbm_warp, gnoise, smoothstep, vnoise};

// -------------------------------------------------------------- texture ---

/// A gray texture on a plane, `texel_m` metres per texel, sampled bilinearly
/// in texel coordinates (texel centres at integers).
#[derive(Debug, Clone)]
pub struct Texture {
    pub width: usize,
    pub height: usize,
    pub texel_m: f64,
    pub data: Vec<u8>,
}

impl Texture {
    /// Bilinear sample at texel coordinates (centres at integers), clamped to
    /// the texture.
    #[inline(always)]
    pub fn sample(&self, tx: f32, ty: f32) -> f32 {
        let maxx = (self.width - 1) as f32 - 1e-3;
        let maxy = (self.height - 1) as f32 - 1e-3;
        let tx = tx.clamp(0.0, maxx);
        let ty = ty.clamp(0.0, maxy);
        let ix = tx as usize;
        let iy = ty as usize;
        let fx = tx - ix as f32;
        let fy = ty - iy as f32;
        let i = iy * self.width + ix;
        // SAFETY-free indexing: ix+1 < width and iy+1 < height by the clamp above.
        let a = self.data[i] as f32;
        let b = self.data[i + 1] as f32;
        let c = self.data[i + self.width] as f32;
        let d = self.data[i + self.width + 1] as f32;
        let top = a + fx * (b - a);
        let bot = c + fx * (d - c);
        top + fy * (bot - top)
    }
}

/// A smooth field sampled every `step` texels and bilinearly interpolated to
/// every texel (for layers far coarser than a texel: 10-20x cheaper).
fn coarse_field(w: usize, h: usize, mm: f32, step: usize, f: impl Fn(f32, f32) -> f32) -> Vec<f32> {
    let gw = w / step + 2;
    let gh = h / step + 2;
    let mut g = vec![0f32; gw * gh];
    for j in 0..gh {
        for i in 0..gw {
            g[j * gw + i] = f((i * step) as f32 * mm + 0.5 * mm, (j * step) as f32 * mm + 0.5 * mm);
        }
    }
    let mut out = vec![0f32; w * h];
    let inv = 1.0 / step as f32;
    for j in 0..h {
        let gj = j / step;
        let fy = (j % step) as f32 * inv;
        for i in 0..w {
            let gi = i / step;
            let fx = (i % step) as f32 * inv;
            let k = gj * gw + gi;
            let a = g[k] + fx * (g[k + 1] - g[k]);
            let b = g[k + gw] + fx * (g[k + gw + 1] - g[k + gw]);
            out[j * w + i] = a + fy * (b - a);
        }
    }
    out
}

impl Texture {
    /// Bilinear sample at a point known to be inside (0 <= t < size - 1).
    #[inline(always)]
    pub fn sample_inside(&self, tx: f32, ty: f32) -> f32 {
        let ix = tx as usize;
        let iy = ty as usize;
        let fx = tx - ix as f32;
        let fy = ty - iy as f32;
        let i = iy * self.width + ix;
        let r0 = &self.data[i..i + 2];
        let r1 = &self.data[i + self.width..i + self.width + 2];
        let top = r0[0] as f32 + fx * (r0[1] as f32 - r0[0] as f32);
        let bot = r1[0] as f32 + fx * (r1[1] as f32 - r1[0] as f32);
        top + fy * (bot - top)
    }
}

/// Generated textures are kept (the last few) for the whole process, so
/// several renderers of the same scene (tests, a restarted source, a
/// dataset run next to a live source) generate them once.
pub fn cached(kind: &'static str, params: [f64; 4], seed: u64, make: impl FnOnce() -> Texture) -> Arc<Texture> {
    type Key = (&'static str, [u64; 4], u64);
    type Cache = Mutex<Vec<(Key, Arc<Texture>)>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let key: Key = (kind, params.map(f64::to_bits), seed);
    let cache = CACHE.get_or_init(|| Mutex::new(Vec::new()));
    if let Some(t) =
        cache.lock().unwrap_or_else(|e| e.into_inner()).iter().find(|(k, _)| *k == key).map(|(_, t)| t.clone())
    {
        return t;
    }
    let t = Arc::new(make()); // generated outside the lock
    let mut c = cache.lock().unwrap_or_else(|e| e.into_inner());
    if !c.iter().any(|(k, _)| *k == key) {
        if c.len() >= 6 {
            c.remove(0);
        }
        c.push((key, t.clone()));
    }
    t
}

/// A float canvas in millimetres: X to the right (columns), Y down (rows).
pub(super) struct Canvas {
    w: usize,
    h: usize,
    pub(super) mm: f32,
    v: Vec<f32>,
}

impl Canvas {
    fn new(w: usize, h: usize, mm: f32) -> Self {
        Canvas { w, h, mm, v: vec![0.0; w * h] }
    }
    #[inline]
    fn xy(&self, i: usize, j: usize) -> (f32, f32) {
        ((i as f32 + 0.5) * self.mm, (j as f32 + 0.5) * self.mm)
    }
    /// Visit texels whose centre lies in the mm box, giving (index, X, Y).
    pub(super) fn for_box(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, mut f: impl FnMut(usize, &mut f32, f32, f32)) {
        let i0 = ((x0 / self.mm).floor().max(0.0)) as usize;
        let j0 = ((y0 / self.mm).floor().max(0.0)) as usize;
        let i1 = ((x1 / self.mm).ceil().max(0.0) as usize).min(self.w);
        let j1 = ((y1 / self.mm).ceil().max(0.0) as usize).min(self.h);
        for j in j0..j1 {
            for i in i0..i1 {
                let (x, y) = self.xy(i, j);
                let k = j * self.w + i;
                f(k, &mut self.v[k], x, y);
            }
        }
    }
    /// Separable Gaussian blur (sigma in texels), edges clamped.
    fn blur(&mut self, sigma: f32) {
        if sigma <= 0.05 {
            return;
        }
        let r = (sigma * 3.0).ceil() as i32;
        let mut k: Vec<f32> = (-r..=r).map(|d| (-(d * d) as f32 / (2.0 * sigma * sigma)).exp()).collect();
        let s: f32 = k.iter().sum();
        k.iter_mut().for_each(|x| *x /= s);
        let (w, h) = (self.w as i32, self.h as i32);
        let mut tmp = vec![0.0f32; self.v.len()];
        for y in 0..h {
            let row = (y * w) as usize;
            for x in 0..w {
                let mut acc = 0.0;
                for (t, kv) in k.iter().enumerate() {
                    let xx = (x + t as i32 - r).clamp(0, w - 1);
                    acc += kv * self.v[row + xx as usize];
                }
                tmp[row + x as usize] = acc;
            }
        }
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for (t, kv) in k.iter().enumerate() {
                    let yy = (y + t as i32 - r).clamp(0, h - 1);
                    acc += kv * tmp[(yy * w + x) as usize];
                }
                self.v[(y * w + x) as usize] = acc;
            }
        }
    }
    fn into_texture(self, texel_m: f64) -> Texture {
        let data = self.v.iter().map(|&x| (x + 0.5).clamp(0.0, 255.0) as u8).collect();
        Texture { width: self.w, height: self.h, texel_m, data }
    }
}

// ------------------------------------------------------------ platform ---

/// The platform's top texture: `w_m` x `h_m` metres at `texel_m`; row 0 is
/// the platform's far edge (y = ymax), column 0 its x = xmin edge.
/// `blur_texels` is the band-limiting Gaussian.
pub fn platform_texture(w_m: f64, h_m: f64, texel_m: f64, seed: u64, blur_texels: f64) -> Texture {
    let w = ((w_m / texel_m).round() as usize).max(8);
    let h = ((h_m / texel_m).round() as usize).max(8);
    let mm = (texel_m * 1000.0) as f32;
    let (wmm, hmm) = (w as f32 * mm, h as f32 * mm);
    let s = (seed as u32) ^ ((seed >> 32) as u32).wrapping_mul(0x85eb_ca6b);
    let mut rng = SmallRng::seed_from_u64(seed ^ 0x7a11_c0de);
    let mut cv = Canvas::new(w, h, mm);
    let mut bare = vec![0.0f32; w * h];

    // 1. Paint with large-scale mottling, and chipped patches of brushed metal.
    let brush_angle: f32 = rng.gen_range(-0.25..0.25);
    let (bc, bs) = (brush_angle.cos(), brush_angle.sin());
    // low-frequency layers on coarse grids (2 mm, 1 mm)
    let c_step = ((2.0 / mm).round() as usize).max(1);
    let f_step = ((1.0 / mm).round() as usize).max(1);
    let paint_mottle = coarse_field(w, h, mm, c_step, |x, y| 16.0 * fbm_warp(x / 70.0, y / 70.0, 5, 1.6, s ^ 0x1111));
    let wear_bias = coarse_field(w, h, mm, c_step, |x, y| {
        // more wear towards the rim and in a few worn zones
        let rim = (x.min(wmm - x).min(y).min(hmm - y) / 60.0).min(1.0);
        0.35 * fbm(x / 160.0, y / 160.0, 2, s ^ 0x3333) + 0.30 * (1.0 - rim)
    });
    let metal_low = coarse_field(w, h, mm, c_step, |x, y| 6.0 * fbm(x / 40.0, y / 40.0, 2, s ^ 0x8888));
    let grime = coarse_field(w, h, mm, f_step, |x, y| 11.0 * fbm_warp(x / 13.0, y / 13.0, 4, 1.0, s ^ 0x1212));
    let wear_main = coarse_field(w, h, mm, f_step, |x, y| fbm_warp(x / 22.0, y / 22.0, 5, 1.3, s ^ 0x4444));
    for j in 0..h {
        for i in 0..w {
            let (x, y) = cv.xy(i, j);
            let k = j * w + i;
            let paint = 108.0 + paint_mottle[k] + grime[k] + 9.0 * fbm(x / 4.0, y / 4.0, 3, s ^ 0x2222);
            // large worn patches and many small chips
            let m = wear_main[k] + 0.3 * fbm(x / 3.0, y / 3.0, 3, s ^ 0x5555) + wear_bias[k];
            let t = 0.52;
            let a_big = smoothstep(t - 0.012, t + 0.012, m);
            let chips = fbm(x / 4.5 + 31.0, y / 4.5 - 17.0, 3, s ^ 0x5656) + 0.5 * wear_bias[k];
            let a_chip = smoothstep(0.74, 0.78, chips);
            let a = a_big.max(a_chip);
            // brushed bare metal: streaks along the brush direction
            let (u, v) = (bc * x + bs * y, -bs * x + bc * y);
            let metal = 150.0
                + 12.0 * fbm(u / 45.0, v / 0.7, 3, s ^ 0x6666)
                + 7.0 * fbm(x / 2.5, y / 2.5, 2, s ^ 0x7777)
                + metal_low[k];
            // the paint edge around a chip is a little darker (its thickness)
            let rim_dark = 16.0 * smoothstep(t - 0.07, t - 0.012, m).max(smoothstep(0.66, 0.74, chips)) * (1.0 - a);
            // pits and spatter, 1-2 mm: dark and light dots
            let (pu, pv) = (0.87 * x + 0.49 * y, -0.49 * x + 0.87 * y);
            let pit = -40.0 * smoothstep(0.84, 0.95, vnoise(pu / 1.4, pv / 1.4, s ^ 0x7a7a))
                + 32.0 * smoothstep(0.87, 0.97, vnoise(pv / 1.7 + 5.0, pu / 1.7, s ^ 0x7b7b));
            let idx = j * w + i;
            cv.v[idx] = paint * (1.0 - a) + metal * a - rim_dark + pit;
            bare[idx] = a;
        }
    }

    // 2. Dirt / rust spots (dark) and a few grease sheens (bright).
    for k in 0..30 {
        let (cx, cy) = (rng.gen_range(0.0..wmm), rng.gen_range(0.0..hmm));
        let r: f32 = rng.gen_range(2.0..12.0);
        let dark = k % 5 != 0;
        let strength: f32 = if dark { rng.gen_range(0.15..0.40) } else { rng.gen_range(0.10..0.22) };
        let seed_k = s ^ (0x9000 + k as u32);
        let ext = r * 1.6;
        cv.for_box(cx - ext, cy - ext, cx + ext, cy + ext, |_, val, x, y| {
            let d =
                ((x - cx).powi(2) + (y - cy).powi(2)).sqrt() / r + 0.45 * fbm(x / (r * 0.5), y / (r * 0.5), 3, seed_k);
            let m = 1.0 - smoothstep(0.75, 1.0, d);
            if m > 0.0 {
                let inner = 0.7 + 0.3 * fbm(x / 1.5, y / 1.5, 2, seed_k ^ 0xabc);
                let f = strength * m * inner;
                *val = if dark { *val * (1.0 - f) } else { *val + (235.0 - *val) * f };
            }
        });
    }

    // 3. Printed markings, worn where the paint is worn.
    let wear_seed = s ^ 0xbeef;
    let bare_ref = bare.clone();
    let opacity = move |i: usize, x: f32, y: f32| {
        let holes = smoothstep(-0.55, -0.25, fbm(x / 1.8, y / 1.8, 3, wear_seed));
        (1.0 - bare_ref[i]) * holes * 0.92
    };
    let labels = ["TC-4172", "MAX 250 KG", "P4/0371", "LH-08", "ST 12", "B7-5536", "RTN 2", "AX-19"];
    let mut placed: Vec<(f32, f32, f32)> = Vec::new(); // (x, y, radius) to avoid overlaps
    let place = |rng: &mut SmallRng, rad: f32, placed: &mut Vec<(f32, f32, f32)>| -> (f32, f32) {
        let margin = rad + 30.0;
        let mut best = (wmm * 0.5, hmm * 0.5);
        for _ in 0..60 {
            let p = (
                rng.gen_range(margin..(wmm - margin).max(margin + 1.0)),
                rng.gen_range(margin..(hmm - margin).max(margin + 1.0)),
            );
            if placed.iter().all(|&(x, y, r)| (x - p.0).hypot(y - p.1) > r + rad + 4.0) {
                best = p;
                break;
            }
            best = p;
        }
        placed.push((best.0, best.1, rad));
        best
    };
    // bolt positions are reserved first
    let bolt_inset = 24.0f32;
    let bolts = [
        (bolt_inset, bolt_inset),
        (wmm - bolt_inset, bolt_inset),
        (bolt_inset, hmm - bolt_inset),
        (wmm - bolt_inset, hmm - bolt_inset),
        (wmm * 0.5, bolt_inset),
        (wmm * 0.5, hmm - bolt_inset),
    ];
    for &(x, y) in &bolts {
        placed.push((x, y, 10.0));
    }
    // centre pivot boss is left clear for a target
    placed.push((wmm * 0.5, hmm * 0.5, 14.0));

    for (n, text) in labels.iter().enumerate() {
        let cell: f32 = rng.gen_range(1.1..1.9);
        let len = text.chars().count() as f32 * 6.0 * cell;
        let (x, y) = place(&mut rng, len * 0.5 + 2.0, &mut placed);
        let angle = if n % 3 == 2 { std::f32::consts::FRAC_PI_2 } else { 0.0 } + rng.gen_range(-0.04..0.04);
        let ink = if n % 2 == 0 { 28.0 } else { 222.0 };
        paint(&mut cv, Frame2::new(x, y, angle), len * 0.6 + 8.0, ink, text_cov(text, cell), &opacity);
    }
    // targets: ring + cross, one at the centre
    for k in 0..4 {
        let r: f32 = rng.gen_range(6.0..10.0);
        let (x, y) = if k == 0 { (wmm * 0.5, hmm * 0.5) } else { place(&mut rng, r + 3.0, &mut placed) };
        let ink = if k % 2 == 0 { 30.0 } else { 215.0 };
        let lw = 0.9f32;
        paint(
            &mut cv,
            Frame2::new(x, y, 0.3 * k as f32),
            r + 4.0,
            ink,
            move |a, b| {
                let d = a.hypot(b);
                let ring = (d - r).abs() < lw;
                let cross = (a.abs() < lw * 0.5 || b.abs() < lw * 0.5) && d < r + 3.5 && d > r * 0.35;
                if ring || cross {
                    1.0
                } else {
                    0.0
                }
            },
            &opacity,
        );
    }
    // arrows
    for _ in 0..3 {
        let l: f32 = rng.gen_range(25.0..45.0);
        let (x, y) = place(&mut rng, l * 0.55, &mut placed);
        let angle = rng.gen_range(0.0..std::f32::consts::TAU);
        paint(
            &mut cv,
            Frame2::new(x, y, angle),
            l * 0.6,
            215.0,
            move |a, b| {
                let shaft = in_rect(a, b, -l * 0.5, l * 0.15, -l * 0.07, l * 0.07);
                let t = (l * 0.5 - a) / (l * 0.35); // 0 at the tip, 1 at the head base
                let head = if (0.0..=1.0).contains(&t) && b.abs() < t * l * 0.2 { 1.0 } else { 0.0 };
                shaft.max(head)
            },
            &opacity,
        );
    }
    // hazard block (diagonal black/light stripes in a frame)
    {
        let (bw, bh) = (rng.gen_range(50.0..70.0f32), rng.gen_range(14.0..20.0f32));
        let (x, y) = place(&mut rng, bw * 0.55, &mut placed);
        let angle = rng.gen_range(-0.1..0.1);
        paint(
            &mut cv,
            Frame2::new(x, y, angle),
            bw * 0.6,
            200.0,
            move |a, b| in_rect(a, b, -bw / 2.0, bw / 2.0, -bh / 2.0, bh / 2.0),
            &opacity,
        );
        paint(
            &mut cv,
            Frame2::new(x, y, angle),
            bw * 0.6,
            25.0,
            move |a, b| {
                if in_rect(a, b, -bw / 2.0, bw / 2.0, -bh / 2.0, bh / 2.0) == 0.0 {
                    return 0.0;
                }
                let p = (a + b).rem_euclid(10.0);
                if p < 5.0 {
                    1.0
                } else {
                    0.0
                }
            },
            &opacity,
        );
    }
    // data-matrix-like codes
    for k in 0..2 {
        let n = 12usize;
        let cell: f32 = rng.gen_range(1.3..1.8);
        let half = n as f32 * cell * 0.5;
        let (x, y) = place(&mut rng, half * 1.5, &mut placed);
        let bits: Vec<bool> = (0..n * n)
            .map(|q| {
                let (r, c) = (q / n, q % n);
                if c == 0 || r == n - 1 {
                    true // the solid "L" finder
                } else if r == 0 || c == n - 1 {
                    (r + c) % 2 == 0 // the clock track
                } else {
                    rng.gen_bool(0.5)
                }
            })
            .collect();
        let angle = rng.gen_range(-0.3..0.3) + k as f32 * 0.7;
        paint(
            &mut cv,
            Frame2::new(x, y, angle),
            half * 1.5,
            26.0,
            move |a, b| {
                let (u, v) = ((a + half) / cell, (b + half) / cell);
                if u < 0.0 || v < 0.0 || u >= n as f32 || v >= n as f32 {
                    return 0.0;
                }
                if bits[v as usize * n + u as usize] {
                    1.0
                } else {
                    0.0
                }
            },
            &|_, _, _| 0.95,
        );
    }

    // 4. Scratches (through paint and print): thin, slightly curved.
    for k in 0..160 {
        let (x0, y0) = (rng.gen_range(0.0..wmm), rng.gen_range(0.0..hmm));
        let len: f32 = rng.gen_range(6.0..80.0);
        let dir: f32 = if k % 3 == 0 {
            rng.gen_range(0.0..std::f32::consts::TAU)
        } else {
            brush_angle + rng.gen_range(-0.5..0.5) + if k % 2 == 0 { 0.0 } else { std::f32::consts::PI }
        };
        let bend: f32 = rng.gen_range(-0.25..0.25);
        let width: f32 = rng.gen_range(0.20..0.55);
        let amp: f32 = if k % 4 == 0 { -rng.gen_range(15.0..30.0) } else { rng.gen_range(15.0..50.0) };
        let segs = 8;
        let mut pts = Vec::with_capacity(segs + 1);
        for q in 0..=segs {
            let t = q as f32 / segs as f32;
            let a = dir + bend * (t - 0.5);
            pts.push((x0 + a.cos() * len * t, y0 + a.sin() * len * t));
        }
        let (mut bx0, mut by0, mut bx1, mut by1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for &(x, y) in &pts {
            bx0 = bx0.min(x);
            by0 = by0.min(y);
            bx1 = bx1.max(x);
            by1 = by1.max(y);
        }
        let pad = width * 3.0;
        let sk = s ^ (0x5c00 + k as u32);
        cv.for_box(bx0 - pad, by0 - pad, bx1 + pad, by1 + pad, |_, val, x, y| {
            let mut d2 = f32::MAX;
            let mut tpos = 0.0;
            for q in 0..segs {
                let (ax, ay) = pts[q];
                let (bx, by) = pts[q + 1];
                let (ex, ey) = (bx - ax, by - ay);
                let l2 = ex * ex + ey * ey;
                let t = (((x - ax) * ex + (y - ay) * ey) / l2).clamp(0.0, 1.0);
                let (px, py) = (ax + t * ex - x, ay + t * ey - y);
                let dd = px * px + py * py;
                if dd < d2 {
                    d2 = dd;
                    tpos = (q as f32 + t) / segs as f32;
                }
            }
            // scratches fade in and out along their length and are broken
            let along = (std::f32::consts::PI * tpos).sin().max(0.0).sqrt();
            let broken = smoothstep(-0.3, 0.1, fbm(x / 4.0, y / 4.0, 2, sk));
            let prof = (-d2 / (2.0 * width * width)).exp();
            *val += amp * prof * along * broken;
        });
    }

    // 5. Socket-head cap screws in counterbores.
    for (k, &(bx, by)) in bolts.iter().enumerate() {
        let rot = 0.4 * k as f32 + rng.gen_range(0.0..1.0);
        let f = Frame2::new(bx, by, rot);
        let ext = 9.0;
        cv.for_box(bx - ext, by - ext, bx + ext, by + ext, |_, val, x, y| {
            let (a, b) = f.local(x, y);
            let d = a.hypot(b);
            let v = if d > 7.6 {
                return;
            } else if d > 6.8 {
                200.0 // bright chamfer of the counterbore
            } else if d > 5.2 {
                40.0 // dark gap around the head
            } else {
                // head, lit from one side; hex socket in the middle
                let ang = (a.atan2(b) * 3.0).cos();
                let hex = {
                    let mut m = 0.0f32;
                    for q in 0..3 {
                        let th = q as f32 * std::f32::consts::PI / 3.0;
                        m = m.max((a * th.cos() + b * th.sin()).abs());
                    }
                    m
                };
                if hex < 2.2 {
                    22.0
                } else {
                    150.0 + 25.0 * (a - b) / 5.0 + 4.0 * ang + 8.0 * (d / 5.2).powi(4)
                }
            };
            *val = v;
        });
    }

    // 6. Chamfered rim: a bright chamfer and a dark outer edge.
    for j in 0..h {
        for i in 0..w {
            let (x, y) = cv.xy(i, j);
            let e = x.min(wmm - x).min(y).min(hmm - y);
            let idx = j * w + i;
            if e < 0.5 {
                cv.v[idx] = 45.0;
            } else if e < 2.0 {
                cv.v[idx] = 210.0 + 10.0 * fbm(x / 8.0, y / 8.0, 2, s ^ 0xcafe);
            } else if e < 2.6 {
                cv.v[idx] *= 0.8;
            }
        }
    }

    // 7. Grain and speckle.
    let mut g = SmallRng::seed_from_u64(seed ^ 0x9a11);
    for v in cv.v.iter_mut() {
        let n: f32 = g.gen::<f32>() + g.gen::<f32>() + g.gen::<f32>() - 1.5; // ~N(0, 0.5)
        *v += 7.0 * n;
        if g.gen::<f32>() < 0.004 {
            *v += if g.gen::<bool>() { 45.0 } else { -45.0 };
        }
    }

    cv.blur(blur_texels as f32);
    cv.into_texture(texel_m)
}

/// The platform's side faces (machined, horizontal tool marks): `len_m`
/// long (the whole perimeter), `thick_m` high; row 0 is the top edge.
pub fn side_texture(len_m: f64, thick_m: f64, texel_m: f64, seed: u64, blur_texels: f64) -> Texture {
    let w = ((len_m / texel_m).round() as usize).max(8);
    let h = ((thick_m / texel_m).round() as usize).max(4);
    let mm = (texel_m * 1000.0) as f32;
    let s = (seed as u32) ^ 0x51de;
    let mut cv = Canvas::new(w, h, mm);
    let mut g = SmallRng::seed_from_u64(seed ^ 0x51de);
    for j in 0..h {
        for i in 0..w {
            let (x, y) = cv.xy(i, j);
            let marks = 14.0 * fbm(x / 60.0, y / 0.5, 3, s);
            let mottle = 10.0 * fbm(x / 25.0, y / 25.0, 3, s ^ 0x77);
            let dirt = 30.0 * smoothstep(0.3, 0.8, fbm(x / 12.0, y / 6.0, 3, s ^ 0x99));
            let n: f32 = g.gen::<f32>() - 0.5;
            cv.v[j * w + i] = 118.0 + marks + mottle - dirt + 8.0 * n;
        }
    }
    cv.blur(blur_texels as f32);
    cv.into_texture(texel_m)
}

#[cfg(test)]
#[path = "texture_tests.rs"]
mod tests;
