//! Per-stage benchmarks on rendered frames of the study's camera (704x396):
//! undistort, ORB, match/NMS (brute force and in the motion envelope), pose
//! (RANSAC + LM), and the whole chain (refined keyframe, the defaults).
//!
//!     cargo bench --bench stages
//!
//! Criterion prints each stage's time; compare stages side by side in one run.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use std::sync::Arc;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::measure::matcher::Matcher;
use tiltcam::measure::orb::OrbExtractor;
use tiltcam::measure::pose::PoseSolver;
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::measure::undistort::Undistorter;
use tiltcam::messages::Correspondence;
use tiltcam::messages::{Keypoint, MAX_CORRESPONDENCES, MAX_FEATURES};
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;

fn stages(c: &mut Criterion) {
    opencv::core::set_num_threads(1).unwrap();
    let cam = CameraModel::study();
    let scene = SceneConfig::default();
    let renderer = Renderer::new(&cam, &scene);
    let n = (cam.width * cam.height) as usize;
    let vision = VisionConfig::default();
    let reference = Arc::new(synthetic_reference(&renderer, &vision.orb).unwrap());
    let tilt = Tilt { tilt_x_deg: 4.0, tilt_y_deg: -3.0, yaw_deg: 0.2 };
    let mut frame = vec![0u8; n];
    renderer.render(&renderer.frame_params(tilt, 0.0, 1, 2.0, 5), &mut frame);

    let und = Undistorter::new(&cam).unwrap();
    let mut rect = vec![0u8; n];
    c.bench_function("undistort remap 704x396", |b| b.iter(|| und.apply(black_box(&frame), &mut rect).unwrap()));
    und.apply(&frame, &mut rect).unwrap();
    let rr = tiltcam::measure::undistort::RegionRectifier::new(&und).unwrap();
    let mut rect2 = vec![0u8; n];
    c.bench_function("undistort in Rust (RegionRectifier, whole frame)", |b| {
        b.iter(|| rr.apply_box(black_box(&frame), &mut rect2, 0, 0, cam.width as i32, cam.height as i32))
    });

    let mut orb = OrbExtractor::new(&vision.orb).unwrap();
    let mut kps = vec![Keypoint::default(); MAX_FEATURES];
    let mut desc = vec![[0u8; 32]; MAX_FEATURES];
    c.bench_function("orb detect+spread+describe ([orb]: 600, FAST 8, whole image)", |b| {
        b.iter(|| orb.extract(black_box(&rect), cam.width, cam.height, &mut kps, &mut desc).unwrap())
    });
    // The keyframe seed as the refined chain detects it ([refine] seed_*), in the envelope's search box.
    let env = tiltcam::measure::refine::RefineConfig::default();
    let mut seed_orb = OrbExtractor::new(&env.seed_orb(&vision.orb)).unwrap();
    seed_orb.set_search_bounds(
        Matcher::new(&vision.matching, &reference, MAX_FEATURES)
            .with_envelope(env.envelope().as_ref(), &reference)
            .search_bounds(),
    );
    c.bench_function("orb seed (300, FAST 20, search box)", |b| {
        b.iter(|| seed_orb.extract(black_box(&rect), cam.width, cam.height, &mut kps, &mut desc).unwrap())
    });
    let nf = orb.extract(&rect, cam.width, cam.height, &mut kps, &mut desc).unwrap();

    let mut matcher = Matcher::new(&vision.matching, &reference, MAX_FEATURES);
    let env = env.envelope();
    let mut pairs = vec![Correspondence::default(); MAX_CORRESPONDENCES];
    c.bench_function("match brute-force hamming + ratio + NMS", |b| {
        b.iter(|| matcher.match_frame(&reference, &kps[..nf], &desc[..nf], &mut pairs))
    });
    let np = matcher.match_frame(&reference, &kps[..nf], &desc[..nf], &mut pairs).screened;
    // Guided by the platform's range of motion, as keyframes are matched by default ([refine] envelope_*).
    let mut guided = Matcher::new(&vision.matching, &reference, MAX_FEATURES).with_envelope(env.as_ref(), &reference);
    c.bench_function("match in the motion envelope + ratio + NMS", |b| {
        b.iter(|| guided.match_frame(&reference, &kps[..nf], &desc[..nf], &mut pairs))
    });
    // Near a prior pose, as the appliance's periodic keyframes are ([matching] prior_radius_px):
    // the last pose, a frame old, here the frame's own 0.05° off.
    let (pr, pt) = renderer.pose(&Tilt { tilt_x_deg: tilt.tilt_x_deg + 0.05, ..tilt });
    let prior = tiltcam::geometry::se3::Se3::new(pr, pt);
    c.bench_function("match near a prior pose + ratio + NMS", |b| {
        b.iter(|| guided.match_frame_near(&reference, &kps[..nf], &desc[..nf], &mut pairs, black_box(&prior)))
    });

    let mut solver = PoseSolver::new(
        &vision.pose,
        cam.intrinsics(),
        reference.plane.r_ref,
        cam.width,
        cam.height,
        MAX_CORRESPONDENCES,
    );
    c.bench_function("pose ransac + LM + tilt sigma", |b| b.iter(|| solver.solve(black_box(&pairs[..np]), false, 7)));

    let mut chain = Chain::new(&cam, reference.clone(), &vision).unwrap();
    c.bench_function("whole chain per keyframe", |b| b.iter(|| chain.measure(black_box(&frame), 3).unwrap()));
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = stages
}
criterion_main!(benches);
