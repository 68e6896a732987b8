use super::*;
use crate::geometry::tilt::Tilt;

/// The study camera at a quarter of the resolution: fast in debug builds.
fn small_camera() -> CameraModel {
    let c = CameraModel::study();
    let s = 0.25;
    CameraModel {
        width: 176,
        height: 99,
        fx: c.fx * s,
        fy: c.fy * s,
        cx: (c.cx + 0.5) * s - 0.5,
        cy: (c.cy + 0.5) * s - 0.5,
        dist: c.dist,
    }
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
            assert!(
                centre < 80 && ring > centre + 40,
                "bolt ({bx},{by}) at tilt {t:?}: centre {centre}, ring {ring}, pixel ({u},{v})"
            );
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
    let d: Vec<f64> =
        a.iter().zip(&b).filter(|(x, _)| **x > 10 && **x < 245).map(|(x, y)| *y as f64 - *x as f64).collect();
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
    for t in [
        tilt(10.0, 0.0, 0.0),
        tilt(-10.0, 0.0, 0.0),
        tilt(0.0, 10.0, 0.0),
        tilt(0.0, -10.0, 0.0),
        tilt(10.0, 10.0, 0.0),
    ] {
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
                assert_eq!(
                    (m.truth.tilt_x_deg, m.truth.tilt_y_deg, m.truth.yaw_deg),
                    (want.tilt_x_deg, want.tilt_y_deg, want.yaw_deg)
                );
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
    eprintln!(
        "render 704x396: mean {:.2} ms/frame, best {:.2} ms",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64,
        best * 1e3
    );
}

#[test]
fn invalid_scenes_are_refused_by_field() {
    let bad = SceneConfig { texel_m: 0.0, ..SceneConfig::default() };
    let e = Renderer::try_new(&CameraModel::study(), &bad).err().unwrap();
    assert!(e.starts_with("scene.texel_m"), "{e}");
    let bad = SceneConfig { platform_extent: [0.2, -0.2, -0.1, 0.1], ..SceneConfig::default() };
    assert!(bad.validate().unwrap_err().starts_with("scene.platform_extent"));
    let e = SyntheticSource::new(
        CameraModel::study(),
        SceneConfig::default(),
        TiltProfile::static_level(),
        0.0,
        2.0,
        1,
        None,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("fps"), "{e}");
    assert!(SceneConfig::default().validate().is_ok());
}

// ---------------------------------------------------------- hard cases ---

use rand::rngs::SmallRng;
use rand::SeedableRng;

fn mean_sd(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let m = v.clone().sum::<f64>() / n;
    (m, (v.map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
}

#[test]
fn hard_renderer_without_effects_is_the_live_renderer() {
    // Same scene, nominal light, no noise: the radiance path (lens
    // vignetting, rounding) must give the live camera's bytes.
    let cam = small_camera();
    let r = Renderer::new(&cam, &coarse_scene());
    let t = tilt(4.0, -3.0, 0.5);
    let n = 176 * 99;
    let (mut live, mut hard) = (vec![0u8; n], vec![0u8; n]);
    r.render(&FrameParams::clean(t), &mut live);
    render_hard(&r, &HardFrame::plain(t), &mut Workspace::new(176, 99), &mut hard);
    let worst = live.iter().zip(&hard).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
    assert!(worst <= 1, "hard renderer differs from the live one by {worst} gray levels");
}

#[test]
fn black_frame_is_black_and_saturated_frame_clips() {
    let cam = small_camera();
    let r = Renderer::new(&cam, &coarse_scene());
    let mut ws = Workspace::new(176, 99);
    let mut img = vec![7u8; 176 * 99];
    let black = HardFrame {
        content: Content::Black,
        sensor: Sensor { noise_sigma: 4.0, noise_seed: 1 },
        ..HardFrame::plain(Tilt::default())
    };
    render_hard(&r, &black, &mut ws, &mut img);
    assert!(img.iter().all(|&p| p == 0), "a black frame has a non-zero pixel");
    let over = HardFrame {
        exposure: Exposure { gain: 15.0, ..Exposure::default() },
        sensor: Sensor { noise_sigma: 2.0, noise_seed: 1 },
        ..HardFrame::plain(Tilt::default())
    };
    render_hard(&r, &over, &mut ws, &mut img);
    let clipped = img.iter().filter(|&&p| p == 255).count() as f64 / img.len() as f64;
    assert!(clipped > 0.9, "15x overexposed: only {clipped:.3} of the pixels clip");
}

#[test]
fn gain_and_offset_are_applied_to_the_radiance() {
    let cam = small_camera();
    let r = Renderer::new(&cam, &coarse_scene());
    let mut ws = Workspace::new(176, 99);
    let n = 176 * 99;
    let (mut a, mut b) = (vec![0u8; n], vec![0u8; n]);
    let t = tilt(1.0, 2.0, 0.0);
    render_hard(&r, &HardFrame::plain(t), &mut ws, &mut a);
    let f = HardFrame { exposure: Exposure { gain: 0.6, offset: 12.0, ..Exposure::default() }, ..HardFrame::plain(t) };
    render_hard(&r, &f, &mut ws, &mut b);
    // b = 0.6 a + 12 up to the rounding of both images (a is rounded once, b once)
    let worst = a
        .iter()
        .zip(&b)
        .filter(|(x, _)| **x < 250)
        .map(|(x, y)| (0.6 * *x as f64 + 12.0 - *y as f64).abs())
        .fold(0.0, f64::max);
    assert!(worst <= 0.5 * 0.6 + 0.5 + 1e-9, "gain 0.6 offset 12: worst deviation {worst} gray levels");
    // extra vignetting darkens the corners, not the principal point
    let v = HardFrame { exposure: Exposure { vignetting: 0.4, ..Exposure::default() }, ..HardFrame::plain(t) };
    render_hard(&r, &v, &mut ws, &mut b);
    let (cu, cv) = (cam.cx.round() as usize, cam.cy.round() as usize);
    let centre = cv * 176 + cu;
    assert!((a[centre] as i32 - b[centre] as i32).abs() <= 1);
    let corner_ratio = (b[0] as f64 + b[175] as f64 + b[98 * 176] as f64 + b[n - 1] as f64)
        / (a[0] as f64 + a[175] as f64 + a[98 * 176] as f64 + a[n - 1] as f64);
    assert!(
        (0.55..0.7).contains(&corner_ratio),
        "corners kept {corner_ratio} of their light with 40 % extra vignetting"
    );
}

#[test]
fn robot_arm_covers_the_requested_share_and_only_that() {
    let cam = CameraModel::study();
    let r = Renderer::new(&cam, &SceneConfig { texel_m: 0.002, texture_blur_m: 0.0025, ..SceneConfig::default() });
    let (w, h) = (704usize, 396usize);
    let t = tilt(2.0, -1.0, 0.0);
    let mask = r.platform_mask(&t);
    let mut ws = Workspace::new(704, 396);
    let (mut clear, mut img) = (vec![0u8; w * h], vec![0u8; w * h]);
    render_hard(&r, &HardFrame::plain(t), &mut ws, &mut clear);
    for (k, target) in [0.05, 0.25, 0.40].into_iter().enumerate() {
        let mut rng = SmallRng::seed_from_u64(40 + k as u64);
        let mut arm = RobotArm::reaching(&mut rng, w, h, [352.0, 200.0]);
        let got = arm.fit(target, w, h, None);
        assert!((got - target).abs() < 0.01, "arm sized for {target} of the view covers {got}");
        render_hard(&r, &HardFrame { arm: Some(arm), ..HardFrame::plain(t) }, &mut ws, &mut img);
        // pixels that changed: the arm's, give or take its anti-aliased rim
        let changed = clear.iter().zip(&img).filter(|(a, b)| a != b).count() as f64 / (w * h) as f64;
        assert!((changed - got).abs() < 0.03, "arm covers {got} but {changed} of the pixels changed");
        // textured, not a flat shape: its pixels take many gray levels
        let mut levels = [false; 256];
        clear.iter().zip(&img).filter(|(a, b)| a != b).for_each(|(_, b)| levels[*b as usize] = true);
        assert!(levels.iter().filter(|&&l| l).count() > 60, "the arm is nearly flat");
    }
    // sized on the platform instead: hides the requested share of it
    let mut arm = RobotArm::reaching(&mut SmallRng::seed_from_u64(9), w, h, [352.0, 200.0]);
    let hidden = arm.fit(0.6, w, h, Some(&mask));
    assert!(
        (hidden - 0.6).abs() < 0.01 && (arm.coverage(w, h, Some(&mask), 1) - hidden).abs() < 1e-9,
        "hidden {hidden}"
    );
}

#[test]
fn blur_comes_before_the_noise_and_glare_saturates_through_it() {
    let cam = small_camera();
    let r = Renderer::new(&cam, &coarse_scene());
    let mut ws = Workspace::new(176, 99);
    let n = 176 * 99;
    let t = Tilt::default();
    let (mut sharp, mut soft, mut noisy) = (vec![0u8; n], vec![0u8; n], vec![0u8; n]);
    let blurred =
        HardFrame { optics: Optics { defocus_px: 2.0, motion_px: 3.0, motion_angle_deg: 30.0 }, ..HardFrame::plain(t) };
    render_hard(&r, &HardFrame::plain(t), &mut ws, &mut sharp);
    render_hard(&r, &blurred, &mut ws, &mut soft);
    let grad =
        |img: &[u8]| mean_sd((1..n).filter(|i| i % 176 != 0).map(|i| (img[i] as f64 - img[i - 1] as f64).abs())).0;
    assert!(grad(&soft) < 0.6 * grad(&sharp), "blur did not soften: {} vs {}", grad(&soft), grad(&sharp));
    // the noise added after the blur keeps its full sigma
    render_hard(
        &r,
        &HardFrame { sensor: Sensor { noise_sigma: 3.0, noise_seed: 5 }, ..blurred.clone() },
        &mut ws,
        &mut noisy,
    );
    let (m, sd) =
        mean_sd(soft.iter().zip(&noisy).filter(|(a, _)| **a > 12 && **a < 243).map(|(a, b)| *b as f64 - *a as f64));
    assert!(m.abs() < 0.1 && (sd - (9.0f64 + 2.0 / 12.0).sqrt()).abs() < 0.15, "noise after blur: mean {m}, sd {sd}");
    // a glare well above full scale stays saturated in its core through the blur
    let glare = Glare { centre: [88.0, 50.0], sigma_px: 4.0, aspect: 0.6, angle_deg: 20.0, peak: 500.0 };
    render_hard(
        &r,
        &HardFrame { glare: Some(glare), sensor: Sensor { noise_sigma: 3.0, noise_seed: 5 }, ..blurred },
        &mut ws,
        &mut noisy,
    );
    assert!((-1i32..=1).all(|d| noisy[50 * 176 + (88 + d) as usize] == 255), "glare core is not saturated");
    assert!(noisy[50 * 176 + 88 + 40] < 250, "glare reaches 40 px out");
}

#[test]
fn vibration_averages_the_exposure_and_a_covered_lens_shows_nothing() {
    let cam = small_camera();
    let r = Renderer::new(&cam, &coarse_scene());
    let mut ws = Workspace::new(176, 99);
    let n = 176 * 99;
    let t = tilt(3.0, 1.0, 0.0);
    let (mut still, mut same, mut shaken) = (vec![0u8; n], vec![0u8; n], vec![0u8; n]);
    render_hard(&r, &HardFrame::plain(t), &mut ws, &mut still);
    // the same tilt over the whole exposure is a still platform
    render_hard(&r, &HardFrame { content: Content::Platform(vec![t; 4]), ..HardFrame::plain(t) }, &mut ws, &mut same);
    assert!(still.iter().zip(&same).all(|(a, b)| (*a as i32 - *b as i32).abs() <= 1));
    // vibrating +-1 deg about it blurs the platform but leaves the floor
    let sub = vec![tilt(4.0, 1.0, 0.0), tilt(2.0, 1.0, 0.0), tilt(3.0, 2.0, 0.0), tilt(3.0, 0.0, 0.0)];
    render_hard(
        &r,
        &HardFrame { content: Content::Platform(sub.clone()), ..HardFrame::plain(t) },
        &mut ws,
        &mut shaken,
    );
    // the floor: 6 px (past the slab's sides) from where the platform is at any sub-tilt
    let masks: Vec<Vec<bool>> = sub.iter().map(|s| r.platform_mask(s)).collect();
    let near = |i: usize| {
        let (u, v) = ((i % 176) as i64, (i / 176) as i64);
        (-6i64..=6).any(|dv| {
            (-6i64..=6).any(|du| {
                let (uu, vv) = (u + du, v + dv);
                (0..176).contains(&uu) && (0..99).contains(&vv) && masks.iter().any(|m| m[(vv * 176 + uu) as usize])
            })
        })
    };
    let inside = r.platform_mask(&t);
    let on_platform = mean_sd((0..n).filter(|&i| inside[i]).map(|i| (still[i] as f64 - shaken[i] as f64).abs())).0;
    let floor_changed = (0..n).filter(|&i| !near(i)).filter(|&i| still[i] != shaken[i]).count();
    assert!(
        on_platform > 0.3 && floor_changed == 0,
        "vibration changed the platform by {on_platform} gray levels on average and {floor_changed} floor pixels"
    );
    // a covered lens: dark, no edges, just noise
    let cover = HardFrame {
        content: Content::CoveredLens { level: 8.0, leak: 10.0, seed: 3 },
        sensor: Sensor { noise_sigma: 2.0, noise_seed: 2 },
        ..HardFrame::plain(t)
    };
    render_hard(&r, &cover, &mut ws, &mut shaken);
    let (m, _) = mean_sd(shaken.iter().map(|&p| p as f64));
    let (_, sd_step) = mean_sd((1..n).filter(|i| i % 176 != 0).map(|i| shaken[i] as f64 - shaken[i - 1] as f64));
    assert!(m < 25.0 && sd_step < 2.0 * 2.0 * 1.2, "covered lens: mean {m}, neighbour-difference sd {sd_step}");
}
