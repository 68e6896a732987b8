//! Rendered frames of known tilt for the accuracy tests.

use tiltcam::geometry::tilt::Tilt;
use tiltcam::source::synthetic::render::Renderer;

/// `n` frames of `renderer`'s scene: tilts uniform in ±10°, small yaw,
/// sensor noise σ 3 gray levels; `seed` picks the tilts and the noise.
pub fn frames(renderer: &Renderer, n: usize, seed: u64) -> Vec<(Tilt, Vec<u8>)> {
    let cam = renderer.camera();
    let mut rng = seed | 1;
    let mut uniform = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    (0..n as u64)
        .map(|i| {
            let tilt = Tilt { tilt_x_deg: 10.0 * uniform(), tilt_y_deg: 10.0 * uniform(), yaw_deg: 0.5 * uniform() };
            let mut img = vec![0u8; (cam.width * cam.height) as usize];
            renderer.render(&renderer.frame_params(tilt, i as f64 / 30.0, i, 3.0, seed), &mut img);
            (tilt, img)
        })
        .collect()
}
