//! The `hard` and `refuse` presets of `tiltcam synth`: one case per image,
//! the cases in turn, every number drawn from the image's own seed.
//!
//! `hard` (all `expect=valid`: tiltcam should measure them, right): every
//! image has uneven, wrong exposure — gain 0.6–1.4, offset ±20 gray levels,
//! extra vignetting up to 40 %, a light gradient up to ±20 % — and sensor
//! noise σ 1–5 gray levels, plus its case:
//!
//! | case | what |
//! |---|---|
//! | `light` | only the exposure and noise above |
//! | `defocus` | the lens out of focus: a disc of radius 0.7–2 px |
//! | `motion_blur` | camera shake: a 1.5–5 px streak, any direction |
//! | `vibration` | the platform vibrating during the 8 ms exposure, 0.05–0.3° at 15–60 Hz; the truth is the exposure's mean tilt |
//! | `occluder` | a robot arm covering 5–40 % of the view, reaching onto the platform, hiding at most half of it |
//! | `glare` | a specular reflection on the platform, its core saturated |
//! | `combined` | an arm covering 5–25 % of the view, a glare and a 1–3 px streak |
//!
//! `refuse` (all `expect=invalid`: a valid measurement of any of them is
//! `valid_but_wrong`):
//!
//! | case | what |
//! |---|---|
//! | `covered_lens` | something on the lens: dark, featureless, light leaking at one edge |
//! | `black` | all-zero pixels |
//! | `saturated` | overexposed 15–40x: nearly every pixel clipped at 255 |
//! | `other_scene` | another cell: another platform and floor (other textures) |
//! | `no_platform` | the platform taken away: only the floor |
//! | `occluded_60` | a robot arm hiding 60–80 % of the platform |

use rand::rngs::SmallRng;
use rand::Rng;

use super::truth::Expect;
use crate::geometry::tilt::Tilt;
use crate::source::synthetic::{Content, Exposure, Glare, HardFrame, Optics, Renderer, RobotArm, Sensor};

pub const HARD_CASES: [&str; 7] = ["light", "defocus", "motion_blur", "vibration", "occluder", "glare", "combined"];
pub const REFUSE_CASES: [&str; 6] = ["covered_lens", "black", "saturated", "other_scene", "no_platform", "occluded_60"];

/// A `hard` arm hides at most this share of the platform, a `refuse`
/// `occluded_60` arm at least REFUSE_HIDDEN: a margin between "measure it"
/// and "refuse it".
pub const MAX_HIDDEN_VALID: f64 = 0.5;
pub const REFUSE_HIDDEN: [f64; 2] = [0.6, 0.8];

/// Which renderer draws the frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneChoice {
    /// The dataset's own cell (the one of reference.yaml).
    Own,
    /// Another cell: other textures on the platform and the floor.
    Other,
}

/// One planned image.
#[derive(Debug, Clone)]
pub struct HardPlan {
    pub case: &'static str,
    pub expect: Expect,
    /// The ground truth (for `expect=invalid` the tilt the scene was rendered at, if any).
    pub tilt: Tilt,
    pub frame: HardFrame,
    pub scene: SceneChoice,
    /// Extra truth.csv columns (name, value).
    pub extra: Vec<(String, String)>,
}

fn round4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

fn random_tilt(rng: &mut SmallRng, max_tilt_deg: f64) -> Tilt {
    let m = max_tilt_deg;
    Tilt {
        tilt_x_deg: if m > 0.0 { round4(rng.gen_range(-m..=m)) } else { 0.0 },
        tilt_y_deg: if m > 0.0 { round4(rng.gen_range(-m..=m)) } else { 0.0 },
        yaw_deg: round4(rng.gen_range(-1.0..1.0)),
    }
}

/// A random pixel of the platform at `tilt`, at least `margin` pixels
/// inside the view; the centre of the view if none is.
fn platform_point(rng: &mut SmallRng, mask: &[bool], w: usize, h: usize, margin: usize) -> [f64; 2] {
    // small test cameras: keep the margin inside the view
    let margin = margin.min(w / 4).min(h / 4);
    for _ in 0..10_000 {
        let (u, v) = (rng.gen_range(margin..w - margin), rng.gen_range(margin..h - margin));
        if mask[v * w + u] {
            return [u as f64, v as f64];
        }
    }
    [w as f64 / 2.0, h as f64 / 2.0]
}

fn col(name: &str, v: f64) -> (String, String) {
    (name.to_string(), format!("{}", round4(v)))
}

/// Plan image `index` of a `hard` set (case `HARD_CASES[index % 7]`).
pub fn plan_hard(
    index: usize,
    rng: &mut SmallRng,
    renderer: &Renderer,
    max_tilt_deg: f64,
    noise_seed: u64,
) -> HardPlan {
    let case = HARD_CASES[index % HARD_CASES.len()];
    let (w, h) = (renderer.width() as usize, renderer.height() as usize);
    let tilt = random_tilt(rng, max_tilt_deg);
    let exposure = Exposure {
        gain: round4(rng.gen_range(0.6..=1.4)),
        offset: round4(rng.gen_range(-20.0..=20.0)),
        vignetting: round4(rng.gen_range(0.0..=0.4)),
        gradient: [round4(rng.gen_range(-0.2..=0.2)), round4(rng.gen_range(-0.2..=0.2))],
    };
    let sensor = Sensor { noise_sigma: round4(rng.gen_range(1.0..=5.0)), noise_seed };
    let mut frame = HardFrame {
        content: Content::Platform(vec![tilt]),
        glare: None,
        arm: None,
        exposure,
        optics: Optics::default(),
        sensor,
    };
    let mut extra = vec![
        col("noise_sigma", sensor.noise_sigma),
        col("gain", exposure.gain),
        col("offset", exposure.offset),
        col("vignetting", exposure.vignetting),
        col("gradient_u", exposure.gradient[0]),
        col("gradient_v", exposure.gradient[1]),
    ];
    let mask = || renderer.platform_mask(&tilt);
    let arm = |rng: &mut SmallRng, lo: f64, hi: f64, extra: &mut Vec<(String, String)>| {
        let m = mask();
        let view_target = rng.gen_range(lo..=hi);
        // An arm this size over the middle of the platform could hide most of
        // it, which the refuse set calls a frame to refuse: keep a margin to
        // it (at most MAX_HIDDEN_VALID hidden), trying other paths, else the
        // path that hides least.
        let mut best: Option<(f64, f64, RobotArm)> = None;
        for _ in 0..40 {
            let target = platform_point(rng, &m, w, h, 20);
            let mut a = RobotArm::reaching(rng, w, h, target);
            let view = a.fit(view_target, w, h, None);
            let hidden = a.coverage(w, h, Some(&m), 2);
            if best.as_ref().is_none_or(|b| hidden < b.1) {
                best = Some((view, hidden, a));
            }
            if hidden <= MAX_HIDDEN_VALID {
                break;
            }
        }
        let (view, _, a) = best.expect("at least one attempt");
        extra.push(col("occlusion", view));
        extra.push(col("platform_hidden", a.coverage(w, h, Some(&m), 1)));
        a
    };
    let glare = |rng: &mut SmallRng, extra: &mut Vec<(String, String)>| {
        let m = mask();
        let g = Glare {
            centre: platform_point(rng, &m, w, h, 30),
            sigma_px: rng.gen_range(8.0..=25.0),
            aspect: rng.gen_range(0.35..=1.0),
            angle_deg: rng.gen_range(0.0..180.0),
            peak: rng.gen_range(250.0..=600.0),
        };
        extra.push(col("glare_peak", g.peak));
        extra.push(col("glare_sigma_px", g.sigma_px));
        g
    };
    let streak = |rng: &mut SmallRng, lo: f64, hi: f64, extra: &mut Vec<(String, String)>| {
        let o = Optics {
            motion_px: round4(rng.gen_range(lo..=hi)),
            motion_angle_deg: round4(rng.gen_range(0.0..180.0)),
            ..Optics::default()
        };
        extra.push(col("motion_px", o.motion_px));
        o
    };
    match case {
        "light" => {}
        "defocus" => {
            frame.optics.defocus_px = round4(rng.gen_range(0.7..=2.0));
            extra.push(col("defocus_px", frame.optics.defocus_px));
        }
        "motion_blur" => frame.optics = streak(rng, 1.5, 5.0, &mut extra),
        "vibration" => {
            let (tilts, amp) = vibrating(rng, tilt);
            frame.content = Content::Platform(tilts);
            extra.push(col("vibration_deg", amp));
        }
        "occluder" => frame.arm = Some(arm(rng, 0.05, 0.40, &mut extra)),
        "glare" => frame.glare = Some(glare(rng, &mut extra)),
        "combined" => {
            frame.arm = Some(arm(rng, 0.05, 0.25, &mut extra));
            frame.glare = Some(glare(rng, &mut extra));
            frame.optics = streak(rng, 1.0, 3.0, &mut extra);
        }
        _ => unreachable!("HARD_CASES holds {case}"),
    }
    HardPlan { case, expect: Expect::Valid, tilt, frame, scene: SceneChoice::Own, extra }
}

/// The platform vibrating about `mean` during an 8 ms exposure: 8
/// sub-exposure tilts, shifted so that their mean is exactly `mean` (the
/// truth an inclinometer averaging over the exposure would give).
/// Returns the tilts and the larger amplitude (degrees).
fn vibrating(rng: &mut SmallRng, mean: Tilt) -> (Vec<Tilt>, f64) {
    const SUB: usize = 8;
    const EXPOSURE_S: f64 = 0.008;
    let f = rng.gen_range(15.0..=60.0);
    let (ax, ay) = (rng.gen_range(0.05..=0.3), rng.gen_range(0.05..=0.3));
    let (px, py): (f64, f64) = (rng.gen_range(0.0..std::f64::consts::TAU), rng.gen_range(0.0..std::f64::consts::TAU));
    let mut tilts: Vec<Tilt> = (0..SUB)
        .map(|k| {
            let t = EXPOSURE_S * (k as f64 + 0.5) / SUB as f64;
            let ph = std::f64::consts::TAU * f * t;
            Tilt {
                tilt_x_deg: mean.tilt_x_deg + ax * (ph + px).sin(),
                tilt_y_deg: mean.tilt_y_deg + ay * (ph + py).sin(),
                yaw_deg: mean.yaw_deg,
            }
        })
        .collect();
    let (mx, my) = (
        tilts.iter().map(|t| t.tilt_x_deg).sum::<f64>() / SUB as f64,
        tilts.iter().map(|t| t.tilt_y_deg).sum::<f64>() / SUB as f64,
    );
    for t in &mut tilts {
        t.tilt_x_deg += mean.tilt_x_deg - mx;
        t.tilt_y_deg += mean.tilt_y_deg - my;
    }
    (tilts, ax.max(ay))
}

/// Plan image `index` of a `refuse` set (case `REFUSE_CASES[index % 6]`).
pub fn plan_refuse(
    index: usize,
    rng: &mut SmallRng,
    renderer: &Renderer,
    max_tilt_deg: f64,
    noise_seed: u64,
) -> HardPlan {
    let case = REFUSE_CASES[index % REFUSE_CASES.len()];
    let (w, h) = (renderer.width() as usize, renderer.height() as usize);
    let tilt = random_tilt(rng, max_tilt_deg);
    // ordinary light and noise: these frames are refused for what they
    // show, not for how they are exposed (but saturated and covered)
    let exposure = Exposure {
        gain: round4(rng.gen_range(0.85..=1.15)),
        offset: round4(rng.gen_range(-8.0..=8.0)),
        ..Exposure::default()
    };
    let sensor = Sensor { noise_sigma: round4(rng.gen_range(1.0..=3.0)), noise_seed };
    let mut frame = HardFrame {
        content: Content::Platform(vec![tilt]),
        glare: None,
        arm: None,
        exposure,
        optics: Optics::default(),
        sensor,
    };
    let mut scene = SceneChoice::Own;
    let mut extra = Vec::new();
    match case {
        "covered_lens" => {
            // auto-exposure opens up on the dark frame: gain goes up
            frame.exposure = Exposure { gain: round4(rng.gen_range(1.0..=3.0)), ..Exposure::default() };
            frame.content = Content::CoveredLens {
                level: round4(rng.gen_range(2.0..=10.0)),
                leak: round4(rng.gen_range(0.0..=15.0)),
                seed: rng.gen(),
            };
            frame.optics.defocus_px = 2.0;
        }
        "black" => frame.content = Content::Black,
        "saturated" => frame.exposure.gain = round4(rng.gen_range(15.0..=40.0)),
        "other_scene" => scene = SceneChoice::Other,
        "no_platform" => frame.content = Content::FloorOnly,
        "occluded_60" => {
            let m = renderer.platform_mask(&tilt);
            let target = platform_point(rng, &m, w, h, 60);
            let mut a = RobotArm::reaching(rng, w, h, target);
            let hidden = a.fit(rng.gen_range(REFUSE_HIDDEN[0]..=REFUSE_HIDDEN[1]), w, h, Some(&m));
            extra.push(col("platform_hidden", hidden));
            extra.push(col("occlusion", a.coverage(w, h, None, 1)));
            frame.arm = Some(a);
        }
        _ => unreachable!("REFUSE_CASES holds {case}"),
    }
    // a black frame has no exposure and no noise
    if !matches!(frame.content, Content::Black) {
        extra.insert(0, col("gain", frame.exposure.gain));
        extra.insert(0, col("noise_sigma", frame.sensor.noise_sigma));
    }
    HardPlan { case, expect: Expect::Invalid, tilt, frame, scene, extra }
}
