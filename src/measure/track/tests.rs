//! The tracker on rendered frames: a jump beyond full resolution retried with
//! the pyramid, and the grid seeds tracked to the truth in boxes that move.

use super::tracker::BOX_SLACK_PX;
use super::{SeedPoints, Tracker, TrackingConfig};
use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::messages::{Correspondence, MAX_CORRESPONDENCES};
use nalgebra::Vector3;

/// Tracked pairs within `tol` px (rectified) of where `truth` projects their points.
fn near_truth(cam: &CameraModel, pairs: &[Correspondence], truth: &Se3, tol: f64) -> usize {
    pairs
        .iter()
        .filter(|c| {
            let q =
                cam.intrinsics().project(&truth.transform(&Vector3::new(c.x as f64, c.y as f64, c.z as f64))).unwrap();
            (q.x - c.u as f64).hypot(q.y - c.v as f64) < tol
        })
        .count()
}

/// The first attempt at full resolution holds ordinary motion; a jump
/// beyond its reach (9° from the prediction) is tracked again with the
/// whole pyramid and found where the true pose puts the points.
#[test]
fn a_jump_beyond_full_resolution_is_tracked_with_the_pyramid() {
    use crate::geometry::tilt::Tilt;
    use crate::measure::reference::synthetic_reference;
    use crate::source::synthetic::render::Renderer;
    use crate::source::synthetic::SceneConfig;
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    // The keyframe's inliers as seeds, plain templates, the forward–backward
    // check deciding the pyramid retry.
    let cfg = TrackingConfig::plain_lk();
    let reference = synthetic_reference(&renderer, &crate::measure::orb::OrbConfig::default()).unwrap();
    let pose = |x: f64, y: f64| {
        let (r, t) = renderer.pose(&Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 });
        Se3::new(r, t)
    };
    // Seed with the reference's own features at the level pose.
    let pairs: Vec<Correspondence> = reference
        .pixels
        .iter()
        .zip(&reference.points)
        .map(|(px, p)| Correspondence { u: px[0], v: px[1], x: p[0], y: p[1], z: p[2], score: 1.0 })
        .collect();
    let mask = vec![true; pairs.len()];
    let frame_at = |x: f64, y: f64| {
        let mut f = vec![0u8; (cam.width * cam.height) as usize];
        renderer.render(
            &renderer.frame_params(Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 }, 0.0, 7, 2.0, 1),
            &mut f,
        );
        f
    };
    let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
    let mut tr = Tracker::new(&cfg, &reference, &cam).unwrap();
    tr.seed(&pairs, &mask, &pose(0.0, 0.0), None).unwrap();
    assert_eq!(tr.seeded_points(), cfg.max_tracks);

    // 0.6° from the prediction: full resolution is enough.
    let st = tr.track(&frame_at(0.6, -0.3), &pose(0.0, 0.0), &mut out).unwrap();
    assert!(!st.retried && !st.lost, "{st:?}");
    assert!(st.tracked >= 100, "{st:?}");
    assert!(near_truth(&cam, &out[..st.tracked], &pose(0.6, -0.3), 0.5) * 10 >= st.tracked * 9, "{st:?}");

    // 9° away: most points are beyond a window's reach at full resolution.
    let far = frame_at(9.0, 0.0);
    let st = tr.track(&far, &pose(0.0, 0.0), &mut out).unwrap();
    assert!(st.retried, "{st:?}");
    assert!(st.tracked >= cfg.min_tracks, "{st:?}");
    // Every track tried is kept or refused with the tracker's reason (never the fit's).
    let refused = tr.refused();
    let (all, fit) = (refused.counts.iter().sum::<u32>(), refused.counts[0] + refused.counts[1]);
    assert_eq!((st.tracked + all as usize, fit), (st.attempted, 0), "{st:?} {:?}", refused.counts);
    assert_eq!(refused.points.len(), (all as usize).min(super::REFUSED_POINTS));
    assert!(near_truth(&cam, &out[..st.tracked], &pose(9.0, 0.0), 0.5) * 10 >= st.tracked * 9, "{st:?}");

    // Without the full-resolution attempt: the same jump, tracked in one pass, no retry.
    let whole = TrackingConfig { first_levels: cfg.pyramid_levels, ..cfg.clone() };
    let mut tr = Tracker::new(&whole, &reference, &cam).unwrap();
    tr.seed(&pairs, &mask, &pose(0.0, 0.0), None).unwrap();
    let st = tr.track(&far, &pose(0.0, 0.0), &mut out).unwrap();
    assert!(!st.retried && st.tracked >= cfg.min_tracks, "{st:?}");
}

/// seed_points = "grid": the tracks are the tracker's own reference
/// points, about as many as asked for whatever pairs the keyframe brings
/// (none here), placed by the keyframe's pose; the default tracking settings
/// (warped templates in rectified boxes) find them where the true pose
/// puts them.
#[test]
fn grid_seeds_give_max_tracks_points_tracked_to_the_truth() {
    use crate::geometry::tilt::Tilt;
    use crate::measure::reference::synthetic_reference;
    use crate::source::synthetic::render::Renderer;
    use crate::source::synthetic::SceneConfig;
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let cfg = TrackingConfig::default();
    assert_eq!(cfg.seed_points, SeedPoints::Grid);
    let reference = synthetic_reference(&renderer, &crate::measure::orb::OrbConfig::default()).unwrap();
    let pose = |x: f64, y: f64| {
        let (r, t) = renderer.pose(&Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 });
        Se3::new(r, t)
    };
    let mut tr = Tracker::new(&cfg, &reference, &cam).unwrap();
    assert!(!tr.is_seeded());
    tr.seed(&[], &[], &pose(1.0, 0.5), None).unwrap();
    // Weak cells are left out of the grid: a few less than asked for.
    assert!(tr.grid.len() * 10 >= cfg.max_tracks * 9, "the grid holds {} points", tr.grid.len());
    assert_eq!(tr.seeded_points(), tr.grid.len().min(cfg.max_tracks));
    let mut frame = vec![0u8; (cam.width * cam.height) as usize];
    let truth = pose(1.2, 0.4);
    renderer.render(
        &renderer.frame_params(Tilt { tilt_x_deg: 1.2, tilt_y_deg: 0.4, yaw_deg: 0.0 }, 0.0, 3, 2.0, 1),
        &mut frame,
    );
    let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
    let st = tr.track(&frame, &pose(1.0, 0.5), &mut out).unwrap();
    assert!(!st.lost && st.tracked * 10 >= tr.seeded_points() * 9, "{st:?}");
    let near = near_truth(&cam, &out[..st.tracked], &truth, 0.2);
    assert!(near * 100 >= st.tracked * 95, "{near} of {} within 0.2 px of the truth", st.tracked);

    // A prediction several pixels off: windows leave their 1-px-slack
    // boxes, the boxes move with them, and the tracks still land on the
    // truth at full resolution (no pyramid retry).
    let (tx, ty) = (2.6, 0.4);
    let truth = pose(tx, ty);
    let pred = pose(1.0, 0.5);
    let shift = tr.points.iter().map(|p| {
        let (a, b) = (tr.project(&pred, p).unwrap(), tr.project(&truth, p).unwrap());
        (a[0] - b[0]).hypot(a[1] - b[1])
    });
    let max_shift = shift.fold(0f32, f32::max);
    assert!(max_shift > BOX_SLACK_PX as f32 + 1.5, "the test wants a prediction beyond the box slack: {max_shift} px");
    renderer.render(
        &renderer.frame_params(Tilt { tilt_x_deg: tx, tilt_y_deg: ty, yaw_deg: 0.0 }, 0.0, 4, 2.0, 1),
        &mut frame,
    );
    let st = tr.track(&frame, &pred, &mut out).unwrap();
    assert!(!st.lost && !st.retried && st.boxes_moved > 0, "{st:?}");
    assert!(st.tracked * 10 >= tr.seeded_points() * 9, "{st:?}");
    let near = near_truth(&cam, &out[..st.tracked], &truth, 0.2);
    assert!(
        near * 100 >= st.tracked * 95,
        "{near} of {} within 0.2 px of the truth after moving {} boxes (largest shift {max_shift} px)",
        st.tracked,
        st.boxes_moved
    );
}
