//! End-to-end tests of the planar PnP: RANSAC start + LM refinement + tilt
//! with sigma, on the study's geometry (camera ~0.8 m above a 0.5 × 0.4 m
//! platform, viewed ~25° off its normal, the study's intrinsics).

use nalgebra::{Rotation3, Vector3};

use super::lm::{refine_lm, tilt_with_sigma, LmParams};
use super::pnp::{ransac_planar_pose, reprojection_rms, Pair64, PointPair, RansacParams, SplitMix64};
use super::se3::Se3;
use super::tilt::{tilt_between, tilted_pose, Tilt};
use crate::camera::Intrinsics;
use crate::messages::Correspondence;

const W: f64 = 704.0;
const H: f64 = 396.0;

fn study_k() -> Intrinsics {
    Intrinsics { fx: 811.17, fy: 811.26, cx: 352.18, cy: 197.85 }
}

/// Level reference: camera 0.8 m above the platform's plane, looking at its
/// centre from 25° off the normal (displaced towards −y_p).
fn reference() -> Se3 {
    let h = 0.8;
    let c = Vector3::new(0.0, -h * 25f64.to_radians().tan(), h); // camera centre, platform frame
    let z = (-c).normalize(); // optical axis towards the platform's origin
    let x = Vector3::x();
    let y = z.cross(&x);
    let r_cam_to_plat = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
    let rot = r_cam_to_plat.inverse();
    Se3 { rot, t: -(rot * c) }
}

const PIVOT: Vector3<f64> = Vector3::new(0.02, -0.01, 0.0);

fn tilted(t: &Tilt) -> Se3 {
    let r = reference();
    let (rot, tv) = tilted_pose(&r.rot, &r.t, &PIVOT, t);
    Se3 { rot, t: tv }
}

/// `n` platform points (uniform over the 0.5 × 0.4 m platform, f32-exact)
/// that `pose` images inside the frame, with Gaussian pixel noise `sigma`.
fn observe64(rng: &mut SplitMix64, k: &Intrinsics, pose: &Se3, n: usize, sigma: f64) -> Vec<Pair64> {
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let x = (rng.uniform() - 0.5) as f32 * 0.5;
        let y = (rng.uniform() - 0.5) as f32 * 0.4;
        let Some(px) = k.project(&pose.transform(&Vector3::new(x as f64, y as f64, 0.0))) else {
            continue;
        };
        if px.x < 2.0 || px.y < 2.0 || px.x > W - 2.0 || px.y > H - 2.0 {
            continue;
        }
        let u = px.x + sigma * rng.gauss();
        let v = px.y + sigma * rng.gauss();
        out.push(Pair64 { pixel: nalgebra::Point2::new(u, v), point: Vector3::new(x as f64, y as f64, 0.0) });
    }
    out
}

/// The same, as the f32 shared-memory pairs the pipeline hands over.
fn observe(rng: &mut SplitMix64, k: &Intrinsics, pose: &Se3, n: usize, sigma: f64) -> Vec<Correspondence> {
    observe64(rng, k, pose, n, sigma).iter().map(Correspondence::from).collect()
}

fn rot_err(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    (a.matrix() - b.matrix()).abs().max()
}

fn solve<C: PointPair>(corrs: &[C], k: &Intrinsics, mask: &mut [bool]) -> Option<super::lm::PoseEstimate> {
    let (init, _) = ransac_planar_pose(corrs, k, &RansacParams::default(), mask)?;
    refine_lm(corrs, k, &init, &LmParams::default(), mask)
}

#[test]
fn scene_is_what_the_brief_says() {
    let r = reference();
    let cam_centre = r.inverse().t;
    assert!((cam_centre.z - 0.8).abs() < 1e-12);
    let normal_in_cam = r.rot * Vector3::z();
    let view_angle = normal_in_cam.dot(&Vector3::z()).abs().acos().to_degrees();
    assert!((view_angle - 25.0).abs() < 1e-9, "{view_angle}");
    // The platform's corners are in view.
    for (x, y) in [(-0.25, -0.2), (0.25, -0.2), (0.25, 0.2), (-0.25, 0.2)] {
        let p = study_k().project(&r.transform(&Vector3::new(x, y, 0.0))).unwrap();
        assert!(p.x > 0.0 && p.x < W && p.y > 0.0 && p.y < H, "corner ({x},{y}) at {p:?}");
    }
}

#[test]
fn exact_correspondences_give_the_known_pose() {
    let k = study_k();
    let truth = reference();
    let mut rng = SplitMix64::new(1);
    let pairs = observe64(&mut rng, &k, &truth, 300, 0.0);
    let corrs: Vec<Correspondence> = pairs.iter().map(Correspondence::from).collect();
    // f64 pairs: exact to rounding. f32 pairs: exact to the f32 rounding of the pixels.
    let mut mask = vec![false; pairs.len()];
    let (init64, n64) = ransac_planar_pose(&pairs, &k, &RansacParams::default(), &mut mask).unwrap();
    let est64 = refine_lm(&pairs, &k, &init64, &LmParams::default(), &mut mask).unwrap();
    assert!(mask.iter().all(|&m| m));
    let (init32, n32) = ransac_planar_pose(&corrs, &k, &RansacParams::default(), &mut mask).unwrap();
    let est32 = refine_lm(&corrs, &k, &init32, &LmParams::default(), &mut mask).unwrap();
    assert!(mask.iter().all(|&m| m));
    for (name, tol, n, init, est) in [("f64", 1e-9, n64, init64, est64), ("f32", 1e-6, n32, init32, est32)] {
        assert_eq!(n, 300);
        assert!(rot_err(&init.rot, &truth.rot) < tol && (init.t - truth.t).norm() < tol, "{name} ransac: {init:?}");
        let re = rot_err(&est.pose.rot, &truth.rot);
        let te = (est.pose.t - truth.t).norm();
        eprintln!(
            "exact {name}: rotation err {re:.2e}, translation err {te:.2e} m, rms {:.2e} px, {} iters",
            est.rms_px, est.iterations
        );
        assert!(re < tol && te < tol, "{name}");
        assert!(est.converged && est.inliers == 300 && est.rms_px < 1e-3);
    }
}

#[test]
fn tilts_up_to_ten_degrees_are_recovered() {
    let k = study_k();
    let r_ref = reference().rot;
    let mut rng = SplitMix64::new(2);
    let (mut worst64, mut worst32) = (0.0f64, 0.0f64);
    for &(tx, ty, yaw) in &[
        (0.0, 0.0, 0.0),
        (10.0, 0.0, 0.0),
        (-10.0, 0.0, 0.0),
        (0.0, 10.0, 0.0),
        (0.0, -10.0, 0.0),
        (10.0, 10.0, 0.0),
        (-10.0, 10.0, 2.0),
        (10.0, -10.0, -2.0),
        (-10.0, -10.0, 0.5),
        (3.25, -0.125, 0.01),
    ] {
        let t = Tilt { tilt_x_deg: tx, tilt_y_deg: ty, yaw_deg: yaw };
        let truth = tilted(&t);
        let pairs = observe64(&mut rng, &k, &truth, 300, 0.0);
        let mut mask = vec![false; pairs.len()];
        let est = solve(&pairs, &k, &mut mask).unwrap_or_else(|| panic!("no pose for {t:?}"));
        let (got, _, _) = tilt_with_sigma(&r_ref, &est);
        let e = (got.tilt_x_deg - tx).abs().max((got.tilt_y_deg - ty).abs());
        worst64 = worst64.max(e);
        assert!(rot_err(&est.pose.rot, &truth.rot) < 1e-9 && (est.pose.t - truth.t).norm() < 1e-9, "{t:?}");
        assert!(e < 1e-6, "{t:?}: got {got:?}");
        assert!((got.yaw_deg - yaw).abs() < 1e-6);
        // The same through f32 Correspondences: the pixels' f32 rounding
        // (~2·10⁻⁵ px RMS) is the only error left, and the reported σ sees it.
        let corrs: Vec<Correspondence> = pairs.iter().map(Correspondence::from).collect();
        let est = solve(&corrs, &k, &mut mask).unwrap();
        let (got, sx, sy) = tilt_with_sigma(&r_ref, &est);
        let (ex, ey) = ((got.tilt_x_deg - tx).abs(), (got.tilt_y_deg - ty).abs());
        worst32 = worst32.max(ex).max(ey);
        assert!(ex < 5e-6 && ey < 5e-6, "{t:?}: got {got:?} (σ {sx:.1e}, {sy:.1e})");
        assert!(ex < 6.0 * sx && ey < 6.0 * sy, "{t:?}: got {got:?} (σ {sx:.1e}, {sy:.1e})");
    }
    eprintln!(
        "exact tilts ±10°: worst tilt error {worst64:.2e}° with f64 pairs, {worst32:.2e}° with f32 Correspondences"
    );
}

#[test]
fn lm_converges_from_a_rough_start() {
    // Tracking case: the previous frame's pose, a few degrees and cm off.
    let k = study_k();
    let truth = tilted(&Tilt { tilt_x_deg: 4.0, tilt_y_deg: -3.0, yaw_deg: 1.0 });
    let mut rng = SplitMix64::new(3);
    let corrs = observe(&mut rng, &k, &truth, 200, 0.0);
    let init = Se3::exp(&nalgebra::Vector6::new(0.02, -0.015, 0.01, 0.005, -0.004, 0.01)) * truth;
    let mut mask = vec![false; corrs.len()];
    let p = LmParams { gate_px: 200.0, ..LmParams::default() };
    let est = refine_lm(&corrs, &k, &init, &p, &mut mask).unwrap();
    assert!(est.converged, "{est:?}");
    assert!(rot_err(&est.pose.rot, &truth.rot) < 1e-6 && (est.pose.t - truth.t).norm() < 1e-6);
}

#[test]
fn half_pixel_noise_small_error_and_consistent_sigma() {
    let k = study_k();
    let r_ref = reference().rot;
    let mut rng = SplitMix64::new(4);
    let trials = 200;
    let (mut se_x, mut se_y, mut sz_x, mut sz_y, mut ss_x, mut ss_y) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let mut rms_px = 0.0;
    for _ in 0..trials {
        let t = Tilt {
            tilt_x_deg: 20.0 * rng.uniform() - 10.0,
            tilt_y_deg: 20.0 * rng.uniform() - 10.0,
            yaw_deg: 2.0 * rng.uniform() - 1.0,
        };
        let corrs = observe(&mut rng, &k, &tilted(&t), 300, 0.5);
        let mut mask = vec![false; corrs.len()];
        let est = solve(&corrs, &k, &mut mask).expect("pose");
        let (got, sx, sy) = tilt_with_sigma(&r_ref, &est);
        let (ex, ey) = (got.tilt_x_deg - t.tilt_x_deg, got.tilt_y_deg - t.tilt_y_deg);
        se_x += ex * ex;
        se_y += ey * ey;
        sz_x += (ex / sx).powi(2);
        sz_y += (ey / sy).powi(2);
        ss_x += sx;
        ss_y += sy;
        rms_px += est.rms_px;
    }
    let n = trials as f64;
    let (rms_x, rms_y) = ((se_x / n).sqrt(), (se_y / n).sqrt());
    let (z_x, z_y) = ((sz_x / n).sqrt(), (sz_y / n).sqrt());
    eprintln!(
        "σ=0.5 px, 300 pts, {trials} trials: tilt RMS error x {rms_x:.4}° y {rms_y:.4}°; mean reported σ x {:.4}° y {:.4}°; \
         RMS(err/σ) x {z_x:.3} y {z_y:.3}; mean reprojection RMS {:.3} px",
        ss_x / n,
        ss_y / n,
        rms_px / n
    );
    assert!(rms_x < 0.2 && rms_y < 0.2);
    assert!((0.7..1.4).contains(&z_x) && (0.7..1.4).contains(&z_y), "σ not consistent: {z_x} {z_y}");
}

#[test]
fn thirty_percent_gross_outliers_are_rejected() {
    let k = study_k();
    let r_ref = reference().rot;
    let mut rng = SplitMix64::new(5);
    let (mut worst_z, mut worst_err, mut missed_outliers, mut lost_inliers) = (0.0f64, 0.0f64, 0usize, 0usize);
    let trials = 20;
    for trial in 0..trials {
        let t = Tilt { tilt_x_deg: 20.0 * rng.uniform() - 10.0, tilt_y_deg: 20.0 * rng.uniform() - 10.0, yaw_deg: 0.0 };
        let truth = tilted(&t);
        let mut corrs = observe(&mut rng, &k, &truth, 300, 0.5);
        // 90 of 300 become wrong matches: a random pixel anywhere in the frame,
        // at least 10 px from where the point really is.
        let mut is_out = vec![false; corrs.len()];
        let mut made = 0;
        while made < 90 {
            let i = rng.below(corrs.len());
            if is_out[i] {
                continue;
            }
            let true_px = k.project(&truth.transform(&corrs[i].point())).unwrap();
            let (u, v) = (rng.uniform() * W, rng.uniform() * H);
            if (true_px - nalgebra::Point2::new(u, v)).norm() < 10.0 {
                continue;
            }
            corrs[i].u = u as f32;
            corrs[i].v = v as f32;
            is_out[i] = true;
            made += 1;
        }
        let mut mask = vec![false; corrs.len()];
        let p = RansacParams { seed: 1000 + trial, ..RansacParams::default() };
        let (init, _) = ransac_planar_pose(&corrs, &k, &p, &mut mask).expect("ransac");
        let est = refine_lm(&corrs, &k, &init, &LmParams::default(), &mut mask).expect("lm");
        let (got, sx, sy) = tilt_with_sigma(&r_ref, &est);
        let (ex, ey) = ((got.tilt_x_deg - t.tilt_x_deg).abs(), (got.tilt_y_deg - t.tilt_y_deg).abs());
        worst_err = worst_err.max(ex).max(ey);
        worst_z = worst_z.max(ex / sx).max(ey / sy);
        for i in 0..corrs.len() {
            if is_out[i] && mask[i] {
                // Only an outlier that landed within inlier_px of its true
                // position by chance may be accepted; with ≥ 10 px none can.
                missed_outliers += 1;
            }
            if !is_out[i] && !mask[i] {
                lost_inliers += 1;
            }
        }
        assert!(est.inliers >= 200 && est.inliers <= 210, "{}", est.inliers);
        assert!(est.rms_px < 1.0);
    }
    eprintln!(
        "30% outliers, {trials} trials: worst tilt error {worst_err:.4}°, worst |err|/σ {worst_z:.2}, \
         outliers accepted {missed_outliers}, inliers lost {lost_inliers} of {}",
        trials * 210
    );
    assert_eq!(missed_outliers, 0);
    assert!(lost_inliers <= trials as usize); // 3 px = 6σ: essentially none
    assert!(worst_z < 4.5 && worst_err < 0.5);
}

#[test]
fn degenerate_inputs_give_none_without_panicking() {
    let k = study_k();
    let truth = reference();
    let mut rng = SplitMix64::new(6);
    let corrs = observe(&mut rng, &k, &truth, 50, 0.0);
    let mut mask = vec![true; 64];
    let rp = RansacParams::default();
    let lp = LmParams::default();
    // Nothing, and fewer than four.
    assert!(ransac_planar_pose(&[] as &[Correspondence], &k, &rp, &mut mask).is_none());
    assert!(refine_lm(&[] as &[Correspondence], &k, &truth, &lp, &mut mask).is_none());
    for n in 1..4 {
        assert!(ransac_planar_pose(&corrs[..n], &k, &rp, &mut mask).is_none());
        assert!(refine_lm(&corrs[..n], &k, &truth, &lp, &mut mask).is_none());
    }
    // A mask shorter than the input.
    assert!(ransac_planar_pose(&corrs, &k, &rp, &mut mask[..10]).is_none());
    assert!(refine_lm(&corrs, &k, &truth, &lp, &mut mask[..10]).is_none());
    // All points on one line of the platform.
    let line: Vec<Correspondence> = (0..40)
        .map(|i| {
            let s = i as f64 / 39.0 - 0.5;
            let (x, y) = ((0.4 * s) as f32, (0.1 + 0.2 * s) as f32);
            let px = k.project(&truth.transform(&Vector3::new(x as f64, y as f64, 0.0))).unwrap();
            Correspondence { u: px.x as f32, v: px.y as f32, x, y, z: 0.0, score: 1.0 }
        })
        .collect();
    assert!(ransac_planar_pose(&line, &k, &rp, &mut mask).is_none());
    assert!(refine_lm(&line, &k, &truth, &lp, &mut mask).is_none());
    assert!(mask[..line.len()].iter().all(|&m| !m));
    // Every pair the same point.
    let same = vec![corrs[0]; 30];
    assert!(ransac_planar_pose(&same, &k, &rp, &mut mask).is_none());
    assert!(refine_lm(&same, &k, &truth, &lp, &mut mask).is_none());
    // NaNs and points far off the plane are not sampled.
    let mut bad = corrs.clone();
    for c in bad.iter_mut() {
        c.u = f32::NAN;
    }
    assert!(ransac_planar_pose(&bad, &k, &rp, &mut mask).is_none());
    let mut off = corrs.clone();
    for c in off.iter_mut() {
        c.z = 0.3;
    }
    assert!(ransac_planar_pose(&off, &k, &rp, &mut mask).is_none());
    // Pure noise: no consensus reaches min_inliers.
    let noise: Vec<Correspondence> = corrs
        .iter()
        .map(|c| Correspondence { u: (rng.uniform() * W) as f32, v: (rng.uniform() * H) as f32, ..*c })
        .collect();
    let r = ransac_planar_pose(&noise, &k, &RansacParams { threshold_px: 1.0, min_inliers: 20, ..rp }, &mut mask);
    assert!(r.is_none(), "{r:?}");
}

#[test]
fn ransac_is_deterministic_given_the_seed() {
    let k = study_k();
    let truth = tilted(&Tilt { tilt_x_deg: 2.0, tilt_y_deg: 5.0, yaw_deg: 0.0 });
    let mut rng = SplitMix64::new(7);
    let mut corrs = observe(&mut rng, &k, &truth, 150, 0.5);
    for c in corrs.iter_mut().step_by(3) {
        c.u = (rng.uniform() * W) as f32;
    }
    let mut m1 = vec![false; corrs.len()];
    let mut m2 = vec![false; corrs.len()];
    let a = ransac_planar_pose(&corrs, &k, &RansacParams::default(), &mut m1).unwrap();
    let b = ransac_planar_pose(&corrs, &k, &RansacParams::default(), &mut m2).unwrap();
    assert_eq!(a, b);
    assert_eq!(m1, m2);
}

#[test]
fn off_plane_points_are_used_by_lm() {
    // A few reference features slightly above the plane (e.g. a bolt head):
    // RANSAC ignores them for sampling, LM uses their true 3D position.
    let k = study_k();
    let truth = tilted(&Tilt { tilt_x_deg: -6.0, tilt_y_deg: 1.5, yaw_deg: 0.0 });
    let mut rng = SplitMix64::new(8);
    let mut corrs = observe(&mut rng, &k, &truth, 120, 0.0);
    for c in corrs.iter_mut().step_by(4) {
        c.z = 0.02;
        let px = k.project(&truth.transform(&c.point())).unwrap();
        c.u = px.x as f32;
        c.v = px.y as f32;
    }
    let mut mask = vec![false; corrs.len()];
    let est = solve(&corrs, &k, &mut mask).unwrap();
    assert_eq!(est.inliers, corrs.len());
    assert!(rot_err(&est.pose.rot, &truth.rot) < 1e-6);
}

#[test]
fn reprojection_rms_helper() {
    let k = study_k();
    let truth = reference();
    let mut rng = SplitMix64::new(9);
    let mut corrs = observe(&mut rng, &k, &truth, 10, 0.0);
    assert!(reprojection_rms(&corrs, &k, &truth, None) < 1e-3);
    corrs[0].u += 3.0;
    corrs[0].v += 4.0;
    let all = reprojection_rms(&corrs, &k, &truth, None);
    assert!((all - (25.0f64 / 10.0).sqrt()).abs() < 1e-3, "{all}");
    let mut mask = [true; 10];
    mask[0] = false;
    assert!(reprojection_rms(&corrs, &k, &truth, Some(&mask)) < 1e-3);
    assert_eq!(reprojection_rms(&corrs, &k, &truth, Some(&[false; 10])), f64::INFINITY);
}

#[test]
fn sigma_shrinks_with_more_points_and_tilt_jacobian_is_sane() {
    let k = study_k();
    let r_ref = reference().rot;
    let truth = tilted(&Tilt { tilt_x_deg: 1.0, tilt_y_deg: -1.0, yaw_deg: 0.0 });
    let mut rng = SplitMix64::new(10);
    let mut sig = [0.0; 2];
    for (i, n) in [100usize, 900].into_iter().enumerate() {
        let corrs = observe(&mut rng, &k, &truth, n, 0.5);
        let mut mask = vec![false; n];
        let est = solve(&corrs, &k, &mut mask).unwrap();
        let (_, sx, sy) = tilt_with_sigma(&r_ref, &est);
        sig[i] = sx.hypot(sy);
        // The tilt equals tilt_between on the estimate.
        let (t, _, _) = tilt_with_sigma(&r_ref, &est);
        assert_eq!(t, tilt_between(&r_ref, &est.pose.rot));
    }
    // σ ∝ 1/√n: 9× the points, ~3× smaller.
    let ratio = sig[0] / sig[1];
    assert!((2.3..3.9).contains(&ratio), "{ratio}");
}
