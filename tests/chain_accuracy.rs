//! The measurement chain (undistort → ORB → match/NMS → PnP-LM → sub-pixel
//! refinement → LM) on rendered frames of known tilt: the errors are small,
//! the refinement cuts them several times, no wrong angle is valid, and a
//! mostly hidden platform is never made valid by the refinement.

mod support;

use std::sync::Arc;
use support::rendered::frames as rendered_frames;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;
use tiltcam::telemetry::ErrorStats;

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
        assert!(
            ex.abs() < 0.5 && ey.abs() < 0.5,
            "frame {i}: valid but wrong: {tilt:?} measured ({}, {})",
            r.outcome.tilt_x_deg,
            r.outcome.tilt_y_deg
        );
        stats.add(ex, ey);
    }
    let rms = stats.rms();
    eprintln!("rms {rms:?} max {:?} over {} valid, {invalid} invalid", stats.max_abs(), stats.count());
    assert!(invalid <= 2, "{invalid} of 40 frames invalid");
    assert!(rms.tilt_x <= 0.1 && rms.tilt_y <= 0.1, "rms {rms:?}");
}

/// The study's camera, the default scene, the default vision settings and
/// the scene's reference keyframe.
fn scene() -> (CameraModel, Renderer, VisionConfig, Arc<tiltcam::reference::ReferenceKeyframe>) {
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let vision = VisionConfig::default();
    let reference = Arc::new(synthetic_reference(&renderer, &vision.orb).unwrap());
    (cam, renderer, vision, reference)
}

/// How many of `pairs` are good matches: the true pose (`rot`, `t`) puts
/// their 3D point within 3 px of their pixel.
fn good_pairs(
    cam: &CameraModel,
    rot: &nalgebra::Rotation3<f64>,
    t: &nalgebra::Vector3<f64>,
    pairs: &[tiltcam::messages::Correspondence],
) -> usize {
    let k = cam.intrinsics();
    pairs.iter().filter(|p| k.project(&(rot * p.point() + t)).is_some_and(|q| (q - p.pixel()).norm() <= 3.0)).count()
}

#[test]
fn refined_keyframes_are_at_least_five_times_more_accurate_than_orb_alone() {
    use tiltcam::measure::chain::RefineVerdict;
    use tiltcam::measure::refine::RefineConfig;
    let (cam, renderer, vision, reference) = scene();
    let mut refined = Chain::new(&cam, reference.clone(), &vision).unwrap();
    let off = RefineConfig { enabled: false, ..RefineConfig::default() };
    let mut orb_only = Chain::with_refine(&cam, reference, &vision, &off).unwrap();
    let (mut fine, mut coarse) = (ErrorStats::default(), ErrorStats::default());
    let mut used = 0;
    for (i, (tilt, img)) in rendered_frames(&renderer, 30, 4242).iter().enumerate() {
        let r = refined.measure(img, i as u64).unwrap();
        assert!(
            r.outcome.valid,
            "frame {i} {tilt:?}: refined keyframe invalid (reason {}, refinement {:?})",
            r.outcome.reason, r.refine.verdict
        );
        let (ex, ey) = (r.outcome.tilt_x_deg - tilt.tilt_x_deg, r.outcome.tilt_y_deg - tilt.tilt_y_deg);
        assert!(
            ex.abs() < 0.5 && ey.abs() < 0.5,
            "frame {i}: valid but wrong: {tilt:?} measured ({}, {})",
            r.outcome.tilt_x_deg,
            r.outcome.tilt_y_deg
        );
        fine.add(ex, ey);
        used += (r.refine.verdict == RefineVerdict::Refined) as usize;
        assert!(r.refine.stats.tracked <= r.refine.stats.attempted);
        let o = orb_only.measure(img, i as u64).unwrap();
        assert_eq!(o.refine.verdict, RefineVerdict::Off);
        if o.outcome.valid {
            coarse.add(o.outcome.tilt_x_deg - tilt.tilt_x_deg, o.outcome.tilt_y_deg - tilt.tilt_y_deg);
        }
    }
    let (rf, rc) = (fine.rms(), coarse.rms());
    eprintln!("refined: rms {rf:?} max {:?} ({used}/30 refined); ORB alone: rms {rc:?}", fine.max_abs());
    assert!(used >= 28, "only {used} of 30 keyframes used their refined pairs");
    assert!(rf.tilt_x <= 0.01 && rf.tilt_y <= 0.01, "refined rms {rf:?}");
    assert!(
        rf.tilt_x * 5.0 <= rc.tilt_x && rf.tilt_y * 5.0 <= rc.tilt_y,
        "refined rms {rf:?} is not well below ORB's {rc:?}"
    );
}

#[test]
fn refinement_never_turns_a_mostly_hidden_platform_valid() {
    use tiltcam::geometry::Se3;
    use tiltcam::measure::chain::RefineVerdict;
    use tiltcam::measure::refine::{KeyframeRefiner, RefineConfig};
    use tiltcam::messages::Correspondence;
    use tiltcam::messages::MAX_CORRESPONDENCES;
    let (cam, renderer, vision, reference) = scene();
    let mut chain = Chain::new(&cam, reference.clone(), &vision).unwrap();
    // Seeded with the true pose, the refiner itself must see how little of the platform is left.
    let mut refiner = KeyframeRefiner::new(&reference, &cam, &RefineConfig::default()).unwrap();
    let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
    let w = cam.width as usize;
    let und = tiltcam::measure::undistort::Undistorter::new(&cam).unwrap();
    let mut rect = vec![0u8; w * cam.height as usize];
    let mut verdicts = Vec::new();
    for (i, (tilt, mut img)) in rendered_frames(&renderer, 8, 77).into_iter().enumerate() {
        // A cover over the left 65 % of the view (most of the platform):
        // flat on even frames, textured (blocks of 3 px) on odd ones.
        for (k, p) in img.iter_mut().enumerate() {
            let (x, y) = (k % w, k / w);
            if x < w * 65 / 100 {
                let block = ((x / 3) * 7919 + (y / 3) * 104729) as u64;
                *p = if i % 2 == 0 {
                    90 + (k % 5) as u8
                } else {
                    30 + (block.wrapping_mul(2654435761) >> 7 & 0xbf) as u8
                };
            }
        }
        let r = chain.measure(&img, i as u64).unwrap();
        assert_ne!(
            r.refine.verdict,
            RefineVerdict::Refined,
            "frame {i} {tilt:?}: refined pairs used with 65 % of the view hidden ({:?})",
            r.refine.stats
        );
        if r.outcome.valid {
            // Only the ORB measurement may stand, as it would without refinement.
            assert!(r.refine.seed.valid, "frame {i}: refinement promoted an invalid ORB measurement");
        }
        if r.refine.verdict.platform_hidden() {
            // The refinement saw the platform hidden: that is the reason the PLC gets.
            assert!(!r.outcome.valid, "frame {i}: a hidden platform measured valid");
            assert_eq!(r.outcome.reason, tiltcam::messages::InvalidReason::PlatformHidden.code(), "frame {i}");
        }
        verdicts.push(r.refine.verdict);
        let (rot, t) = renderer.pose(&tilt);
        und.apply(&img, &mut rect).unwrap();
        let st = refiner.refine(&rect, &Se3::new(rot, t), &mut out).unwrap();
        let st = if st.lost || st.fb_checked { st } else { refiner.check_backward(&rect, &mut out).unwrap() };
        let share = st.tracked as f64 / st.attempted.max(1) as f64;
        assert!(
            st.lost || share < RefineConfig::default().min_coverage,
            "frame {i}: {share:.2} of the points found with 65 % of the view hidden ({st:?})"
        );
    }
    eprintln!("hidden platform: {verdicts:?}");
}

#[test]
fn flat_frames_have_nothing_to_refine() {
    use tiltcam::measure::chain::RefineVerdict;
    let (cam, _, vision, reference) = scene();
    let mut chain = Chain::new(&cam, reference, &vision).unwrap();
    for level in [0u8, 128, 255] {
        let r = chain.measure(&vec![level; (cam.width * cam.height) as usize], 1).unwrap();
        assert!(!r.outcome.valid, "a flat {level} frame must be invalid");
        assert_eq!(r.refine.verdict, RefineVerdict::NoSeed);
    }
}

#[test]
fn matching_in_the_motion_envelope_compares_few_reference_features_and_keeps_good_matches() {
    use tiltcam::measure::matcher::Matcher;
    use tiltcam::measure::refine::RefineConfig;
    use tiltcam::messages::MAX_FEATURES;
    let (cam, renderer, vision, reference) = scene();
    let env = RefineConfig::default().envelope().expect("on by default");
    let guided = Matcher::new(&vision.matching, &reference, MAX_FEATURES).with_envelope(Some(&env), &reference);
    let all = reference.len() as f64;
    eprintln!("candidates per frame feature: {:.1} of {all}", guided.mean_candidates());
    assert!(
        guided.mean_candidates() < 0.2 * all,
        "{} of {all} reference features per frame feature",
        guided.mean_candidates()
    );
    // Guided and brute-force chains measure the same frames alike, and the guided one keeps cleaner matches.
    let brute = RefineConfig { envelope_tilt_deg: 0.0, ..RefineConfig::default() };
    let mut g = Chain::new(&cam, reference.clone(), &vision).unwrap();
    let mut b = Chain::with_refine(&cam, reference.clone(), &vision, &brute).unwrap();
    assert!(g.search_bounds().is_some() && b.search_bounds().is_none());
    let (mut good, mut pairs) = ([0usize; 2], [0usize; 2]);
    for (i, (tilt, img)) in rendered_frames(&renderer, 12, 515).iter().enumerate() {
        let (rot, t) = renderer.pose(tilt);
        for (c, chain) in [&mut g, &mut b].into_iter().enumerate() {
            let r = chain.measure(img, i as u64).unwrap();
            assert!(r.outcome.valid, "frame {i} chain {c}: invalid ({})", r.outcome.reason);
            assert!(
                (r.outcome.tilt_x_deg - tilt.tilt_x_deg).abs() < 0.02
                    && (r.outcome.tilt_y_deg - tilt.tilt_y_deg).abs() < 0.02,
                "frame {i} chain {c}"
            );
            pairs[c] += chain.last_pairs().len();
            good[c] += good_pairs(&cam, &rot, &t, chain.last_pairs());
        }
    }
    let ratio = |c: usize| good[c] as f64 / pairs[c].max(1) as f64;
    eprintln!(
        "good-match ratio guided {:.3} ({} pairs), brute force {:.3} ({} pairs)",
        ratio(0),
        pairs[0],
        ratio(1),
        pairs[1]
    );
    assert!(ratio(0) >= 0.98 && ratio(0) >= ratio(1), "guided {:.3}, brute force {:.3}", ratio(0), ratio(1));
}

#[test]
fn matching_near_a_prior_pose_compares_a_few_candidates_and_a_wrong_prior_finds_too_few() {
    use tiltcam::geometry::se3::Se3;
    use tiltcam::measure::keyframe;
    use tiltcam::measure::orb::OrbExtractor;
    use tiltcam::measure::undistort::Undistorter;
    use tiltcam::messages::{Keypoint, MAX_FEATURES};
    let (cam, renderer, vision, reference) = scene();
    let mut matcher = keyframe::matcher(&vision, &reference);
    assert!(matcher.guides_by_prior(), "on by default");
    let und = Undistorter::new(&cam).unwrap();
    let mut orb = OrbExtractor::new(&keyframe::orb_config(&vision)).unwrap();
    orb.set_search_bounds(matcher.search_bounds());
    let mut rect = vec![0u8; (cam.width * cam.height) as usize];
    let (mut kps, mut desc) = (vec![Keypoint::default(); MAX_FEATURES], vec![[0u8; 32]; MAX_FEATURES]);
    let mut pairs = vec![Default::default(); 512];
    // Per search: compared, screened, good (within 3 px of the truth).
    let (mut compared, mut screened, mut good) = ([0usize; 2], [0usize; 2], [0usize; 2]);
    let mut wrong_prior_pairs = Vec::new();
    for (tilt, img) in rendered_frames(&renderer, 10, 717).iter() {
        und.apply(img, &mut rect).unwrap();
        let n = orb.extract(&rect, cam.width, cam.height, &mut kps, &mut desc).unwrap();
        let (rot, t) = renderer.pose(tilt);
        // The appliance's prior: the last tracked pose, within ~0.05° of the frame's.
        let near_tilt = Tilt { tilt_x_deg: tilt.tilt_x_deg + 0.05, tilt_y_deg: tilt.tilt_y_deg - 0.05, ..*tilt };
        let (pr, pt) = renderer.pose(&near_tilt);
        for c in 0..2 {
            let s = if c == 0 {
                matcher.match_frame_near(&reference, &kps[..n], &desc[..n], &mut pairs, &Se3::new(pr, pt))
            } else {
                matcher.match_frame(&reference, &kps[..n], &desc[..n], &mut pairs)
            };
            assert_eq!(s.guided, c == 0);
            compared[c] += s.compared;
            screened[c] += s.screened;
            good[c] += good_pairs(&cam, &rot, &t, &pairs[..s.screened]);
        }
        // A prior 20° off (~25 px here; a step the tracker missed) finds too
        // few pairs, so the stage matches again without it; the few it finds are still right.
        let off = Tilt { tilt_x_deg: tilt.tilt_x_deg + 20.0, tilt_y_deg: tilt.tilt_y_deg + 20.0, ..*tilt };
        let (or, ot) = renderer.pose(&off);
        let s = matcher.match_frame_near(&reference, &kps[..n], &desc[..n], &mut pairs, &Se3::new(or, ot)).screened;
        let g = good_pairs(&cam, &rot, &t, &pairs[..s]);
        wrong_prior_pairs.push((s, g));
    }
    let ratio = |c: usize| good[c] as f64 / screened[c].max(1) as f64;
    eprintln!(
        "near the prior: {} comparisons, {} pairs, good {:.3}; in the envelope: {} comparisons, {} pairs, good {:.3}; a 20° wrong prior: {wrong_prior_pairs:?} (pairs, good)",
        compared[0], screened[0], ratio(0), compared[1], screened[1], ratio(1)
    );
    assert!(compared[0] * 5 <= compared[1], "guided {} vs envelope {} comparisons", compared[0], compared[1]);
    assert!(screened[0] * 10 >= screened[1] * 9, "guided keeps as many pairs: {} vs {}", screened[0], screened[1]);
    assert!(
        ratio(0) >= 0.98 && ratio(0) >= ratio(1),
        "good-match ratio guided {:.3}, envelope {:.3}",
        ratio(0),
        ratio(1)
    );
    let min = vision.matching.prior_min_pairs;
    assert!(
        wrong_prior_pairs.iter().all(|&(p, _)| p < min),
        "a 20° wrong prior must find fewer than {min} pairs: {wrong_prior_pairs:?}"
    );
    let (p, g) = wrong_prior_pairs.iter().fold((0, 0), |a, &(p, g)| (a.0 + p, a.1 + g));
    assert!(g * 10 >= p * 9, "what a wrong prior finds is still mostly right: {g} good of {p}");
}

#[test]
fn keyframes_on_sensor_frames_match_and_measure_as_well_as_rectified_ones() {
    // `[orb] sensor_frames`: ORB on the sensor image with its keypoints
    // undistorted, the refinement on rectified windows only; against the
    // whole frame rectified first, on the same frames.
    let (cam, renderer, vision, reference) = scene();
    assert!(vision.orb.sensor_frames, "on by default");
    let rectified = VisionConfig {
        orb: tiltcam::measure::orb::OrbConfig { sensor_frames: false, ..vision.orb.clone() },
        ..vision.clone()
    };
    let mut chains = [
        Chain::new(&cam, reference.clone(), &vision).unwrap(),
        Chain::new(&cam, reference.clone(), &rectified).unwrap(),
    ];
    let (mut good, mut pairs, mut errs) = ([0usize; 2], [0usize; 2], [ErrorStats::default(), ErrorStats::default()]);
    for (i, (tilt, img)) in rendered_frames(&renderer, 24, 9090).iter().enumerate() {
        let (rot, t) = renderer.pose(tilt);
        for (c, chain) in chains.iter_mut().enumerate() {
            let r = chain.measure(img, i as u64).unwrap();
            assert!(
                r.outcome.valid,
                "frame {i} chain {c}: invalid ({}, refinement {:?})",
                r.outcome.reason, r.refine.verdict
            );
            let (ex, ey) = (r.outcome.tilt_x_deg - tilt.tilt_x_deg, r.outcome.tilt_y_deg - tilt.tilt_y_deg);
            assert!(
                ex.abs() < 0.02 && ey.abs() < 0.02,
                "frame {i} chain {c}: {tilt:?} measured ({}, {})",
                r.outcome.tilt_x_deg,
                r.outcome.tilt_y_deg
            );
            errs[c].add(ex, ey);
            pairs[c] += chain.last_pairs().len();
            good[c] += good_pairs(&cam, &rot, &t, chain.last_pairs());
        }
    }
    let ratio = |c: usize| good[c] as f64 / pairs[c].max(1) as f64;
    let (rs, rr) = (errs[0].rms(), errs[1].rms());
    eprintln!(
        "sensor frames: {} pairs, good {:.3}, rms {rs:?}; rectified: {} pairs, good {:.3}, rms {rr:?}",
        pairs[0],
        ratio(0),
        pairs[1],
        ratio(1)
    );
    assert!(ratio(0) >= 0.97, "good-match ratio on sensor frames {:.3}", ratio(0));
    assert!(pairs[0] * 10 >= pairs[1] * 7, "sensor frames keep most pairs: {} vs {}", pairs[0], pairs[1]);
    assert!(
        rs.tilt_x <= 1.3 * rr.tilt_x + 0.0005 && rs.tilt_y <= 1.3 * rr.tilt_y + 0.0005,
        "rms on sensor frames {rs:?} vs rectified {rr:?}"
    );
}
