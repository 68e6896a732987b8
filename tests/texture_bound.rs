//! The texture bound against the measurement itself: on the synthetic cell,
//! frames of a known tilt with sensor noise of known σ, measured by the
//! keyframe chain (ORB seed, refined points). No unbiased measurement can
//! scatter less than the Cramér–Rao bound, so the chain's RMS error must
//! not fall below the bound over the points it refines; and a bound that
//! is right for this texture is not far below what the chain reaches.

use std::sync::Arc;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::measure::texture_bound::{texture_bound, Noise};
use tiltcam::source::synthetic::render::{FrameParams, Renderer};
use tiltcam::source::synthetic::SceneConfig;

#[test]
fn the_chain_does_not_scatter_less_than_the_bound() {
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let vision = VisionConfig::default();
    let reference = synthetic_reference(&renderer, &vision.orb).unwrap();
    let sigma = 3.0;
    // The reference is rendered without noise: frames 0.
    let bound = texture_bound(&reference, &cam, &vision.refine, Noise { sigma, frames: 0 }, None).unwrap();
    let mut chain = Chain::new(&cam, Arc::new(reference), &vision).unwrap();
    let truth = Tilt { tilt_x_deg: 1.0, tilt_y_deg: -0.5, yaw_deg: 0.0 };
    let mut img = vec![0u8; (cam.width * cam.height) as usize];
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0);
    for seed in 0..40u64 {
        let p = FrameParams { noise_sigma: sigma, noise_seed: seed + 1, ..FrameParams::clean(truth) };
        renderer.render(&p, &mut img);
        let o = chain.measure(&img, seed).unwrap().outcome;
        assert!(o.valid, "frame {seed}: refused ({})", o.reason);
        sx += (o.tilt_x_deg - truth.tilt_x_deg).powi(2);
        sy += (o.tilt_y_deg - truth.tilt_y_deg).powi(2);
        n += 1;
    }
    let rms = [(sx / n as f64).sqrt(), (sy / n as f64).sqrt()];
    eprintln!(
        "RMS {:.5}° / {:.5}°, bound over the refined points {:.5}° / {:.5}°, over every pixel {:.5}° / {:.5}°",
        rms[0], rms[1], bound.points_deg[0], bound.points_deg[1], bound.platform_deg[0], bound.platform_deg[1]
    );
    for (axis, (r, b)) in ["x", "y"].iter().zip(rms.iter().zip(bound.points_deg)) {
        // The RMS of 40 Gaussian errors has a standard error of 1/√80 ≈ 11 %: 0.75 is 2.2 of them below.
        assert!(*r >= 0.75 * b, "tilt {axis}: RMS {r:.5}° below the bound {b:.5}°: the bound claims too little");
        assert!(*r <= 10.0 * b, "tilt {axis}: RMS {r:.5}° is over 10× the bound {b:.5}°: the bound claims too much");
    }
    // Every pixel of the platform carries more than the points' windows.
    assert!(bound.platform_deg[0] < bound.points_deg[0] && bound.platform_deg[1] < bound.points_deg[1]);
}
