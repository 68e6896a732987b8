//! The measurement chain (undistort → ORB → match/NMS → PnP-LM) on rendered
//! frames of known tilt: the errors are small and no wrong angle is valid.

use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;
use tiltcam::stages::chain::{synthetic_reference, Chain, VisionConfig};
use tiltcam::telemetry::ErrorStats;
use std::sync::Arc;

#[test]
fn tilts_within_ten_degrees_are_measured_to_a_tenth_of_a_degree() {
    let cam = CameraModel::study();
    let scene = SceneConfig::default();
    let renderer = Renderer::new(&cam, &scene);
    let mut img = vec![0u8; (cam.width * cam.height) as usize];
    let reference = Arc::new(synthetic_reference(&renderer, &VisionConfig::default().orb).unwrap());
    let mut chain = Chain::new(&cam, reference, &VisionConfig::default()).unwrap();
    let mut stats = ErrorStats::default();
    let mut invalid = 0;
    let mut rng = 12345u64;
    let mut uniform = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    for i in 0..40u64 {
        let tilt = Tilt { tilt_x_deg: 10.0 * uniform(), tilt_y_deg: 10.0 * uniform(), yaw_deg: 0.5 * uniform() };
        let p = renderer.frame_params(tilt, i as f64 / 30.0, i, 2.0, 99);
        renderer.render(&p, &mut img);
        let r = chain.measure(&img, i).unwrap();
        if !r.outcome.valid {
            invalid += 1;
            eprintln!("frame {i} {tilt:?}: invalid reason {} ({} pairs)", r.outcome.reason, r.matches.screened);
            continue;
        }
        let (ex, ey) = (r.outcome.tilt_x_deg - tilt.tilt_x_deg, r.outcome.tilt_y_deg - tilt.tilt_y_deg);
        assert!(ex.abs() < 0.5 && ey.abs() < 0.5, "frame {i}: valid but wrong: {tilt:?} measured ({}, {})", r.outcome.tilt_x_deg, r.outcome.tilt_y_deg);
        stats.add(ex, ey);
    }
    let rms = stats.rms();
    eprintln!("rms {rms:?} max {:?} over {} valid, {invalid} invalid", stats.max_abs(), stats.count());
    assert!(invalid <= 2, "{invalid} of 40 frames invalid");
    assert!(rms.tilt_x <= 0.1 && rms.tilt_y <= 0.1, "rms {rms:?}");
}
