use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::reference::PlanePose;
use tiltcam::source::synthetic::render::{FrameParams, Renderer};
use tiltcam::source::synthetic::SceneConfig;
use tiltcam::stages::chain::{build_reference, Chain, VisionConfig};
use tiltcam::telemetry::ErrorStats;
use std::sync::Arc;
fn env<T: std::str::FromStr>(k: &str, d: T) -> T { std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d) }
#[test]
fn tune() {
    let cam = CameraModel::study();
    let scene = SceneConfig::default();
    let renderer = Renderer::new(&cam, &scene);
    let mut img = vec![0u8; (cam.width * cam.height) as usize];
    renderer.render(&FrameParams::clean(Tilt::default()), &mut img);
    let mut v = VisionConfig::default();
    v.orb.levels = env("LEVELS", 3); v.orb.max_features = env("NF", 600); v.orb.reference_features = env("NREF", 1000);
    v.orb.fast_threshold = env("FAST", 12); v.matching.ratio = env("RATIO", 0.8); v.matching.max_distance = env("MAXD", 64);
    v.orb.grid_cols = env("GC", 8); v.orb.grid_rows = env("GR", 5); v.pose.max_sigma_deg = 1.0;
    let plane = PlanePose::from_rvec_tvec(scene.plane_rvec, scene.plane_tvec, scene.pivot, Some(scene.platform_extent));
    let reference = Arc::new(build_reference(&cam, &img, plane, &v.orb).unwrap());
    eprintln!("reference features {}", reference.len());
    let mut chain = Chain::new(&cam, reference, &v).unwrap();
    let mut stats = ErrorStats::default();
    let mut rng = 12345u64;
    let mut uniform = || { rng ^= rng << 13; rng ^= rng >> 7; rng ^= rng << 17; (rng >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0 };
    let (mut raw, mut scr, mut inl, mut sig) = (0usize, 0usize, 0usize, 0f64);
    let t0 = std::time::Instant::now();
    for i in 0..40u64 {
        let tilt = Tilt { tilt_x_deg: 10.0 * uniform(), tilt_y_deg: 10.0 * uniform(), yaw_deg: 0.5 * uniform() };
        let p = renderer.frame_params(tilt, i as f64 / 30.0, i, 2.0, 99);
        renderer.render(&p, &mut img);
        let r = chain.measure(&img, i).unwrap();
        raw += r.matches.raw; scr += r.matches.screened; inl += r.outcome.inliers; sig += r.outcome.sigma_x_deg.max(r.outcome.sigma_y_deg);
        if r.outcome.valid { stats.add(r.outcome.tilt_x_deg - tilt.tilt_x_deg, r.outcome.tilt_y_deg - tilt.tilt_y_deg); }
    }
    eprintln!("TUNE raw {} screened {} inliers {} sigma {:.4} rms {:?} max {:?} n {} ms/frame {:.2}", raw/40, scr/40, inl/40, sig/40.0, stats.rms(), stats.max_abs(), stats.count(), t0.elapsed().as_secs_f64()*1000.0/40.0);
}
