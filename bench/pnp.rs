//! tiltcam's PnP (RANSAC planar start + Levenberg–Marquardt, nalgebra) against
//! OpenCV's solvePnP (ITERATIVE, SQPNP, IPPE) on the same correspondences:
//! accuracy (tilt error over random poses, printed first) and time (criterion).
//!
//!     cargo bench --bench pnp
//!
//! Geometry: the synthetic scene's level pose (camera 0.9 m away, 25° off the
//! platform normal), the study's intrinsics, 300 points on the 0.5 x 0.4 m
//! platform, tilts uniform in ±10°, Gaussian pixel noise σ = 0.5 px, no outliers
//! (OpenCV's solvers here are not robust; RANSAC is tiltcam's extra).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::{Rotation3, Vector3};
use opencv::calib3d;
use opencv::core::{Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use tiltcam::camera::{CameraModel, Intrinsics};
use tiltcam::geometry::tilt::{tilt_between, tilted_pose, Tilt};
use tiltcam::geometry::{ransac_planar_pose, refine_lm, tilt_with_sigma, LmParams, RansacParams};
use tiltcam::messages::Correspondence;
use tiltcam::source::synthetic::SceneConfig;

struct Case {
    pairs: Vec<Correspondence>,
    truth: Tilt,
}

fn cases(n_cases: usize, n_points: usize, noise_px: f64, seed: u64) -> (Vec<Case>, Rotation3<f64>, Intrinsics) {
    let k = CameraModel::study().intrinsics();
    let scene = SceneConfig::default();
    let (r_ref, t_ref) = (scene.level_rotation(), scene.level_translation());
    let pivot = Vector3::from(scene.pivot);
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, noise_px).unwrap();
    let mut out = Vec::new();
    for _ in 0..n_cases {
        let truth = Tilt {
            tilt_x_deg: rng.gen_range(-10.0..10.0),
            tilt_y_deg: rng.gen_range(-10.0..10.0),
            yaw_deg: rng.gen_range(-1.0..1.0),
        };
        let (r, t) = tilted_pose(&r_ref, &t_ref, &pivot, &truth);
        let mut pairs = Vec::with_capacity(n_points);
        while pairs.len() < n_points {
            let p = Vector3::new(rng.gen_range(-0.25..0.25), rng.gen_range(-0.2..0.2), 0.0);
            let Some(px) = k.project(&(r * p + t)) else { continue };
            pairs.push(Correspondence {
                u: (px.x + noise.sample(&mut rng)) as f32,
                v: (px.y + noise.sample(&mut rng)) as f32,
                x: p.x as f32,
                y: p.y as f32,
                z: 0.0,
                score: 1.0,
            });
        }
        out.push(Case { pairs, truth });
    }
    (out, r_ref, k)
}

fn ours(c: &Case, k: &Intrinsics, r_ref: &Rotation3<f64>, mask: &mut [bool]) -> Option<Tilt> {
    let (init, _) = ransac_planar_pose(&c.pairs, k, &RansacParams::default(), mask)?;
    let est = refine_lm(&c.pairs, k, &init, &LmParams::default(), mask)?;
    Some(tilt_with_sigma(r_ref, &est).0)
}

fn opencv_solve(c: &Case, k: &Intrinsics, r_ref: &Rotation3<f64>, flags: i32) -> Option<Tilt> {
    let obj: Vector<Point3d> = c.pairs.iter().map(|p| Point3d::new(p.x as f64, p.y as f64, p.z as f64)).collect();
    let img: Vector<Point2d> = c.pairs.iter().map(|p| Point2d::new(p.u as f64, p.v as f64)).collect();
    let km = Mat::from_slice_2d(&[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]]).ok()?;
    let (mut rvec, mut tvec) = (Mat::default(), Mat::default());
    if !calib3d::solve_pnp(&obj, &img, &km, &Mat::default(), &mut rvec, &mut tvec, false, flags).ok()? {
        return None;
    }
    let rv = Vector3::new(*rvec.at::<f64>(0).ok()?, *rvec.at::<f64>(1).ok()?, *rvec.at::<f64>(2).ok()?);
    Some(tilt_between(r_ref, &Rotation3::new(rv)))
}

fn accuracy_table() {
    let (cs, r_ref, k) = cases(200, 300, 0.5, 42);
    let mut mask = vec![false; 300];
    let solvers: [(&str, Option<i32>); 4] = [
        ("tiltcam ransac+LM", None),
        ("opencv ITERATIVE", Some(calib3d::SOLVEPNP_ITERATIVE)),
        ("opencv SQPNP", Some(calib3d::SOLVEPNP_SQPNP)),
        ("opencv IPPE", Some(calib3d::SOLVEPNP_IPPE)),
    ];
    println!("\naccuracy over {} poses, {} points, σ = 0.5 px (tilt error, degrees)", cs.len(), 300);
    println!("{:<20} {:>10} {:>10} {:>10} {:>10} {:>7}", "solver", "rms x", "rms y", "max x", "max y", "failed");
    for (name, flags) in solvers {
        let (mut sx, mut sy, mut mx, mut my, mut n, mut failed) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0usize, 0usize);
        for c in &cs {
            let t = match flags {
                None => ours(c, &k, &r_ref, &mut mask),
                Some(f) => opencv_solve(c, &k, &r_ref, f),
            };
            let Some(t) = t else {
                failed += 1;
                continue;
            };
            let (ex, ey) = (t.tilt_x_deg - c.truth.tilt_x_deg, t.tilt_y_deg - c.truth.tilt_y_deg);
            sx += ex * ex;
            sy += ey * ey;
            mx = mx.max(ex.abs());
            my = my.max(ey.abs());
            n += 1;
        }
        let n = n.max(1) as f64;
        println!(
            "{:<20} {:>10.5} {:>10.5} {:>10.5} {:>10.5} {:>7}",
            name,
            (sx / n).sqrt(),
            (sy / n).sqrt(),
            mx,
            my,
            failed
        );
    }
    println!();
}

fn timing(c: &mut Criterion) {
    opencv::core::set_num_threads(1).unwrap();
    accuracy_table();
    let (cs, r_ref, k) = cases(1, 300, 0.5, 7);
    let case = &cs[0];
    let mut mask = vec![false; 300];
    c.bench_function("pnp tiltcam ransac+LM+sigma (300 pts)", |b| {
        b.iter(|| ours(black_box(case), &k, &r_ref, &mut mask))
    });
    let (init, _) = ransac_planar_pose(&case.pairs, &k, &RansacParams::default(), &mut mask).unwrap();
    c.bench_function("pnp tiltcam LM only from a prior (300 pts)", |b| {
        b.iter(|| refine_lm(black_box(&case.pairs), &k, &init, &LmParams::default(), &mut mask))
    });
    for (name, f) in [
        ("ITERATIVE", calib3d::SOLVEPNP_ITERATIVE),
        ("SQPNP", calib3d::SOLVEPNP_SQPNP),
        ("IPPE", calib3d::SOLVEPNP_IPPE),
    ] {
        c.bench_function(&format!("pnp opencv {name} (300 pts)"), |b| {
            b.iter(|| opencv_solve(black_box(case), &k, &r_ref, f))
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = timing
}
criterion_main!(benches);
