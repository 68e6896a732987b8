use super::*;
use crate::geometry::tilt::Tilt;

/// The study camera at a quarter of the resolution: fast in debug builds.
fn small_camera() -> CameraModel {
    let c = CameraModel::study();
    let s = 0.25;
    CameraModel { width: 176, height: 99, fx: c.fx * s, fy: c.fy * s, cx: (c.cx + 0.5) * s - 0.5, cy: (c.cy + 0.5) * s - 0.5, dist: c.dist }
}

fn coarse_scene() -> SceneConfig {
    SceneConfig { texel_m: 0.002, texture_blur_m: 0.0025, ..SceneConfig::default() }
}

fn clean_scene() -> SceneConfig {
    SceneConfig { lighting: Lighting::constant(), ..SceneConfig::default() }
}

#[test]
fn render_matches_independent_ray_casting() {
    let cam = CameraModel::study();
    let scene = clean_scene();
    let r = Renderer::new(&cam, &scene);
    let t = tilt(3.0, -2.0, 1.0);
    let mut img = vec![0u8; 704 * 396];
    r.render(&FrameParams::clean(t), &mut img);
    let (rt, tt) = r.pose(&t);
    let n = rt * Vector3::z();
    let d = n.dot(&tt);
    let [x0, _, _, y1] = scene.platform_extent;
    let tex = r.platform_texture();
    let mut checked = 0;
    let mut worst = 0.0f64;
    for v in (10..386).step_by(13) {
        for u in (10..694).step_by(17) {
            let ray = cam.ray_of_distorted_pixel(u as f64, v as f64);
            let s = d / n.dot(&ray);
            let p = rt.inverse() * (ray * s - tt);
            let (ex, ey) = ((p.x - x0) / scene.texel_m, (y1 - p.y) / scene.texel_m);
            if ex < 20.0 || ey < 20.0 || ex > tex.width as f64 - 20.0 || ey > tex.height as f64 - 20.0 {
                continue;
            }
            let want = tex.sample(ex as f32 - 0.5, ey as f32 - 0.5) as f64;
            let got = img[v * 704 + u] as f64;
            worst = worst.max((want - got).abs());
            checked += 1;
        }
    }
    assert!(checked > 500, "only {checked} pixels on the platform");
    assert!(worst <= 1.0, "rendered pixel differs from ray casting by {worst} gray levels");
}

#[test]
fn bolt_sockets_appear_where_the_distorted_camera_projects_them() {
    // Independent of the renderer's homographies: project the bolt centres
    // with CameraModel::project_distorted and find the dark hex socket there.
    let cam = CameraModel::study();
    let scene = clean_scene();
    let r = Renderer::new(&cam, &scene);
    let [x0, x1, y0, y1] = scene.platform_extent;
    let i = 0.024;
    let bolts = [(x0 + i, y1 - i), (x1 - i, y1 - i), (x0 + i, y0 + i), (x1 - i, y0 + i), (0.0, y1 - i), (0.0, y0 + i)];
    let mut img = vec![0u8; 704 * 396];
    for t in [tilt(0.0, 0.0, 0.0), tilt(-6.0, 5.0, 0.5)] {
        r.render(&FrameParams::clean(t), &mut img);
        let (rt, tt) = r.pose(&t);
        let mut seen = 0;
        for &(bx, by) in &bolts {
            let pc = rt * Vector3::new(bx, by, 0.0) + tt;
            let px = cam.project_distorted(&pc).unwrap();
            let (u, v) = (px.x.round() as i64, px.y.round() as i64);
            if u < 8 || v < 8 || u > 695 || v > 387 {
                continue;
            }
            let at = |du: i64, dv: i64| img[((v + dv) * 704 + u + du) as usize] as i32;
            let centre = at(0, 0);
            // the head around the socket (about 3.5 mm = 3 px out) is bright
            let ring = [(3, 0), (-3, 0), (0, 3), (0, -3)].iter().map(|&(a, b)| at(a, b)).sum::<i32>() / 4;
            assert!(centre < 80 && ring > centre + 40, "bolt ({bx},{by}) at tilt {t:?}: centre {centre}, ring {ring}, pixel ({u},{v})");
            seen += 1;
        }
        assert!(seen >= 4, "only {seen} bolts in view");
    }
}

#[test]
fn frames_are_deterministic_per_seed_and_index() {
    let cam = small_camera();
    let r = Renderer::new(&cam, &coarse_scene());
    let n = 176 * 99;
    let (mut a, mut b, mut c) = (vec![0u8; n], vec![0u8; n], vec![0u8; n]);
    let t = tilt(1.0, 2.0, 0.0);
    r.render(&r.frame_params(t, 0.5, 15, 2.0, 7), &mut a);
    r.render(&r.frame_params(t, 0.5, 15, 2.0, 7), &mut b);
    r.render(&r.frame_params(t, 0.5, 16, 2.0, 7), &mut c);
    assert_eq!(a, b);
    assert_ne!(a, c);
    // a second renderer of the same scene renders the same bytes
    let r2 = Renderer::new(&cam, &coarse_scene());
    r2.render(&r2.frame_params(t, 0.5, 15, 2.0, 7), &mut c);
    assert_eq!(a, c);
}

#[test]
fn noise_has_the_requested_sigma() {
    let cam = small_camera();
    let r = Renderer::new(&cam, &coarse_scene());
    let n = 176 * 99;
    let (mut a, mut b) = (vec![0u8; n], vec![0u8; n]);
    let p = FrameParams { tilt: Tilt::default(), gain: 1.0, offset: 0.0, noise_sigma: 0.0, noise_seed: 3 };
    r.render(&p, &mut a);
    r.render(&FrameParams { noise_sigma: 2.0, ..p }, &mut b);
    let d: Vec<f64> = a.iter().zip(&b).filter(|(x, _)| **x > 10 && **x < 245).map(|(x, y)| *y as f64 - *x as f64).collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
    // sigma 2 noise plus the rounding of both images (2 x 1/12 variance)
    let want = (4.0f64 + 2.0 / 12.0).sqrt();
    assert!(mean.abs() < 0.05 && (sd - want).abs() < 0.08, "noise mean {mean}, sd {sd}, want {want}");
}

#[test]
fn platform_fills_most_of_the_view_at_every_tilt() {
    let cam = CameraModel::study();
    let r = Renderer::new(&cam, &SceneConfig { texel_m: 0.002, ..SceneConfig::default() });
    let level = r.platform_fraction(&Tilt::default());
    assert!((0.5..0.85).contains(&level), "level platform covers {level}");
    for t in [tilt(10.0, 0.0, 0.0), tilt(-10.0, 0.0, 0.0), tilt(0.0, 10.0, 0.0), tilt(0.0, -10.0, 0.0), tilt(10.0, 10.0, 0.0)] {
        let f = r.platform_fraction(&t);
        assert!(f > 0.45, "tilt {t:?}: platform covers only {f}");
    }
}

/// Shi–Tomasi response (smaller eigenvalue of the 5x5 structure tensor of
/// central-difference gradients) at (u, v).
fn min_eig(img: &[u8], w: usize, u: usize, v: usize) -> f64 {
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for y in v - 2..=v + 2 {
        for x in u - 2..=u + 2 {
            let gx = (img[y * w + x + 1] as f64 - img[y * w + x - 1] as f64) * 0.5;
            let gy = (img[(y + 1) * w + x] as f64 - img[(y - 1) * w + x] as f64) * 0.5;
            sxx += gx * gx;
            syy += gy * gy;
            sxy += gx * gy;
        }
    }
    let tr = (sxx + syy) / 2.0;
    tr - (tr * tr - (sxx * syy - sxy * sxy)).max(0.0).sqrt()
}

#[test]
fn good_corners_are_spread_over_the_whole_platform() {
    let cam = CameraModel::study();
    let scene = clean_scene();
    let r = Renderer::new(&cam, &scene);
    let mut img = vec![0u8; 704 * 396];
    r.render(&FrameParams::clean(Tilt::default()), &mut img);
    let (rt, tt) = r.pose(&Tilt::default());
    let [x0, x1, y0, y1] = scene.platform_extent;
    // 8 x 6 cells over the platform (inset 15 mm); each needs strong corners
    let (nx, ny) = (8, 6);
    let mut weak = Vec::new();
    for cy in 0..ny {
        for cx in 0..nx {
            let px = |fx: f64, fy: f64| {
                let x = x0 + 0.015 + (x1 - x0 - 0.03) * fx;
                let y = y0 + 0.015 + (y1 - y0 - 0.03) * fy;
                cam.project_distorted(&(rt * Vector3::new(x, y, 0.0) + tt)).unwrap()
            };
            let a = px(cx as f64 / nx as f64, cy as f64 / ny as f64);
            let b = px((cx + 1) as f64 / nx as f64, (cy + 1) as f64 / ny as f64);
            let (u0, u1) = (a.x.min(b.x).max(4.0) as usize, a.x.max(b.x).min(699.0) as usize);
            let (v0, v1) = (a.y.min(b.y).max(4.0) as usize, a.y.max(b.y).min(391.0) as usize);
            let mut strong = 0;
            for v in (v0..v1).step_by(2) {
                for u in (u0..u1).step_by(2) {
                    if min_eig(&img, 704, u, v) > 400.0 {
                        strong += 1;
                    }
                }
            }
            if strong < 40 {
                weak.push((cx, cy, strong));
            }
        }
    }
    assert!(weak.is_empty(), "cells with few strong corners (cx, cy, count): {weak:?}");
}

#[test]
fn synthetic_source_delivers_frames_with_truth_on_time() {
    let cam = small_camera();
    let profile = TiltProfile::demo();
    let fps = 100.0;
    let mut src = SyntheticSource::new(cam, coarse_scene(), profile.clone(), fps, 2.0, 5, Some(12)).unwrap();
    assert_eq!((src.width(), src.height()), (176, 99));
    assert_eq!(src.period_ns(), 10_000_000);
    assert!(src.describe().contains("synthetic"));
    let mut out = vec![0u8; 176 * 99];
    let mut last: Option<FrameMeta> = None;
    let mut first_t = 0;
    let mut got = 0;
    loop {
        match src.next_frame(&mut out) {
            Ok(m) => {
                let want = profile.at(m.source_seq as f64 / fps);
                assert_eq!(m.truth.known, 1);
                assert_eq!(m.truth.expect_invalid, 0);
                assert_eq!((m.truth.tilt_x_deg, m.truth.tilt_y_deg, m.truth.yaw_deg), (want.tilt_x_deg, want.tilt_y_deg, want.yaw_deg));
                if let Some(p) = last {
                    assert!(m.source_seq > p.source_seq, "sequence must increase");
                    assert!(m.t_capture_ns > p.t_capture_ns, "capture times must increase");
                    // never released before its due time (frame 0 was due at
                    // the first call, a hair before `first_t`)
                    assert!(m.t_capture_ns + 200_000 >= first_t + m.source_seq * src.period_ns());
                } else {
                    first_t = m.t_capture_ns;
                }
                assert!(out.iter().any(|&x| x > 0), "frame is black");
                last = Some(m);
                got += 1;
            }
            Err(SourceError::EndOfStream) => break,
            Err(e) => panic!("unexpected error {e}"),
        }
    }
    assert_eq!(got + src.skipped(), 12);
    assert!(matches!(src.next_frame(&mut out), Err(SourceError::EndOfStream)));
    // too small a buffer is refused, not written past
    let mut small = vec![0u8; 10];
    assert!(matches!(src.next_frame(&mut small), Err(SourceError::Corrupt(_))));
}

#[test]
fn late_consumer_skips_stale_frames_and_accounting_adds_up() {
    let cam = small_camera();
    let opts = SyntheticOptions { fps: 200.0, frame_limit: Some(40), ..SyntheticOptions::default() };
    let r = Arc::new(Renderer::new(&cam, &coarse_scene()));
    let mut src = SyntheticSource::with_renderer(r, TiltProfile::static_level(), opts).unwrap();
    let mut out = vec![0u8; 176 * 99];
    let mut last_seq = None;
    let mut n = 0u64;
    while let Ok(m) = src.next_frame(&mut out) {
        if let Some(s) = last_seq {
            assert!(m.source_seq > s);
        }
        last_seq = Some(m.source_seq);
        n += 1;
        if n == 3 {
            std::thread::sleep(Duration::from_millis(30)); // ~6 periods late
        }
    }
    assert_eq!(n, src.delivered());
    assert_eq!(src.delivered() + src.skipped(), 40);
}

#[test]
fn level_pose_from_view_looks_at_the_pivot() {
    let s = SceneConfig::default();
    let r = s.level_rotation();
    let t = s.level_translation();
    // the platform origin is on the optical axis at the chosen distance
    assert!(t.x.abs() < 1e-12 && t.y.abs() < 1e-12 && (t.z - 0.90).abs() < 1e-12);
    // the platform normal is 25 deg off the optical axis, facing the camera
    let n = r * Vector3::z();
    assert!(((-n.z).acos().to_degrees() - 25.0).abs() < 1e-9);
    // +y_p points up the image, +x_p to the right
    let cam = CameraModel::study();
    let o = cam.project_distorted(&t).unwrap();
    let px = cam.project_distorted(&(r * Vector3::new(0.1, 0.0, 0.0) + t)).unwrap();
    let py = cam.project_distorted(&(r * Vector3::new(0.0, 0.1, 0.0) + t)).unwrap();
    assert!(px.x > o.x + 50.0 && py.y < o.y - 50.0);
    // the whole level platform is in view, with floor around it
    let [x0, x1, y0, y1] = s.platform_extent;
    for (x, y) in [(x0, y0), (x0, y1), (x1, y0), (x1, y1)] {
        let p = cam.project_distorted(&(r * Vector3::new(x, y, 0.0) + t)).unwrap();
        assert!(p.x > 5.0 && p.x < 698.0 && p.y > 5.0 && p.y < 390.0, "corner ({x},{y}) at {p:?}");
    }
    assert!(crate::geometry::tilt::tilt_between(&r, &r).tilt_x_deg.abs() < 1e-12);
}

/// Not a pass/fail test: prints the render cost (run with --ignored).
#[test]
#[ignore]
fn render_cost_report() {
    let r = Renderer::new(&CameraModel::study(), &SceneConfig::default());
    let mut img = vec![0u8; 704 * 396];
    let n = 300;
    let t0 = std::time::Instant::now();
    let mut best = f64::MAX;
    for k in 0..n {
        let t = tilt(8.0 * (k as f64 * 0.03).sin(), 5.0 * (k as f64 * 0.02).cos(), 0.0);
        let p = r.frame_params(t, k as f64 / 30.0, k, 2.0, 1);
        let s = std::time::Instant::now();
        r.render(&p, &mut img);
        best = best.min(s.elapsed().as_secs_f64());
    }
    eprintln!("render 704x396: mean {:.2} ms/frame, best {:.2} ms", t0.elapsed().as_secs_f64() * 1e3 / n as f64, best * 1e3);
}

#[test]
fn invalid_scenes_are_refused_by_field() {
    let bad = SceneConfig { texel_m: 0.0, ..SceneConfig::default() };
    let e = Renderer::try_new(&CameraModel::study(), &bad).err().unwrap();
    assert!(e.starts_with("scene.texel_m"), "{e}");
    let bad = SceneConfig { platform_extent: [0.2, -0.2, -0.1, 0.1], ..SceneConfig::default() };
    assert!(bad.validate().unwrap_err().starts_with("scene.platform_extent"));
    let e = SyntheticSource::new(CameraModel::study(), SceneConfig::default(), TiltProfile::static_level(), 0.0, 2.0, 1, None).err().unwrap();
    assert!(e.to_string().contains("fps"), "{e}");
    assert!(SceneConfig::default().validate().is_ok());
}
