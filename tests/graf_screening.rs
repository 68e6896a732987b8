//! Matching and screening on real photographs: the Oxford "graf" planar
//! scene (../shared/data/graf) under viewpoint change, with its ground-truth
//! homographies. A match is good when |H·p1 − p2| < 3 px. tiltcam's ORB and
//! matcher run as the appliance runs them (img1 = the reference keyframe,
//! with its pixels standing in for the plane points), and the good-match
//! ratio is compared before screening (mutual nearest neighbours, as
//! OpenCV's crossCheck), after the ratio test (+ one-to-one) alone, and after
//! the full screening (ratio, one-to-one, NMS, cap). OpenCV's own recipe of
//! REFERENCE.md is rerun too, to show the data and homographies are read right.

mod support;

use nalgebra::{Matrix3, Vector3};
use opencv::core::{self, DMatch, KeyPoint, Mat, Vector};
use opencv::features2d::{BFMatcher, ORB};
use opencv::prelude::*;
use std::path::{Path, PathBuf};
use tiltcam::camera::CameraModel;
use tiltcam::dataset::read_png_gray;
use tiltcam::measure::matcher::{MatchConfig, Matcher};
use tiltcam::measure::orb::{OrbConfig, OrbExtractor};
use tiltcam::messages::Correspondence;
use tiltcam::messages::{Keypoint, MAX_FEATURES};
use tiltcam::reference::{PlanePose, ReferenceKeyframe};

const GOOD_PX: f64 = 3.0;

fn graf() -> Option<PathBuf> {
    let a = support::repo().join("../shared/data/graf");
    let b = Path::new("/work/shared/data/graf");
    [a, b.to_path_buf()].into_iter().find(|p| p.join("img1.png").exists())
}

fn homography(p: &Path) -> Matrix3<f64> {
    let v: Vec<f64> = std::fs::read_to_string(p).unwrap().split_whitespace().map(|s| s.parse().unwrap()).collect();
    assert_eq!(v.len(), 9, "{}", p.display());
    Matrix3::from_row_slice(&v)
}

fn good(h: &Matrix3<f64>, x1: f64, y1: f64, x2: f64, y2: f64) -> bool {
    let q = h * Vector3::new(x1, y1, 1.0);
    ((q.x / q.z - x2).powi(2) + (q.y / q.z - y2).powi(2)).sqrt() < GOOD_PX
}

struct Feats {
    kps: Vec<Keypoint>,
    desc: Vec<[u8; 32]>,
}

fn extract(ex: &mut OrbExtractor, img: &[u8], w: u32, h: u32) -> Feats {
    let mut kps = vec![Keypoint::default(); MAX_FEATURES];
    let mut desc = vec![[0u8; 32]; MAX_FEATURES];
    let n = ex.extract(img, w, h, &mut kps, &mut desc).unwrap();
    kps.truncate(n);
    desc.truncate(n);
    Feats { kps, desc }
}

fn hamming(a: &[u8; 32], b: &[u8; 32]) -> u32 {
    a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
}

/// Mutual nearest neighbours (OpenCV's BFMatcher crossCheck) over tiltcam's features.
fn cross_checked(r: &Feats, f: &Feats) -> Vec<(usize, usize)> {
    let nearest = |q: &[u8; 32], set: &[[u8; 32]]| {
        set.iter().enumerate().min_by_key(|(_, d)| hamming(q, d)).map(|(j, _)| j).unwrap()
    };
    (0..f.desc.len())
        .filter_map(|i| {
            let j = nearest(&f.desc[i], &r.desc);
            (nearest(&r.desc[j], &f.desc) == i).then_some((j, i))
        })
        .collect()
}

/// The keyframe of img1: its features, with the pixel itself as the "plane point".
fn keyframe_of(r: &Feats, w: u32, h: u32) -> ReferenceKeyframe {
    let cam = CameraModel {
        width: w,
        height: h,
        fx: 1000.0,
        fy: 1000.0,
        cx: w as f64 / 2.0,
        cy: h as f64 / 2.0,
        dist: [0.0; 5],
    };
    ReferenceKeyframe {
        plane: PlanePose::from_rvec_tvec([0.0; 3], [0.0, 0.0, 1.0], [0.0; 3], None),
        intrinsics: cam.intrinsics(),
        width: w,
        height: h,
        pixels: r.kps.iter().map(|k| [k.x, k.y]).collect(),
        points: r.kps.iter().map(|k| [k.x, k.y, 0.0]).collect(),
        descriptors: r.desc.clone(),
        image: Vec::new(),
        sensor_image: Vec::new(),
        texture: None,
    }
}

fn screened(kf: &ReferenceKeyframe, f: &Feats, cfg: &MatchConfig, h: &Matrix3<f64>) -> (usize, usize, usize) {
    let mut m = Matcher::new(cfg, kf, MAX_FEATURES);
    let mut out = vec![Correspondence::default(); 4096];
    let s = m.match_frame(kf, &f.kps, &f.desc, &mut out);
    let g = out[..s.screened].iter().filter(|c| good(h, c.x as f64, c.y as f64, c.u as f64, c.v as f64)).count();
    (s.raw, s.screened, g)
}

/// OpenCV's own recipe of REFERENCE.md: ORB_create(1000), BFMatcher(HAMMING, crossCheck).
fn opencv_recipe(pa: &Path, pb: &Path, h: &Matrix3<f64>) -> (usize, usize) {
    let mut orb = ORB::create_def().unwrap();
    orb.set_max_features(1000).unwrap();
    let ma = opencv::imgcodecs::imread(pa.as_os_str(), opencv::imgcodecs::IMREAD_GRAYSCALE).unwrap();
    let mb = opencv::imgcodecs::imread(pb.as_os_str(), opencv::imgcodecs::IMREAD_GRAYSCALE).unwrap();
    let (mut ka, mut kb) = (Vector::<KeyPoint>::new(), Vector::<KeyPoint>::new());
    let (mut da, mut db) = (Mat::default(), Mat::default());
    orb.detect_and_compute(&ma, &core::no_array(), &mut ka, &mut da, false).unwrap();
    orb.detect_and_compute(&mb, &core::no_array(), &mut kb, &mut db, false).unwrap();
    let bf = BFMatcher::create(core::NORM_HAMMING, true).unwrap();
    let mut ms = Vector::<DMatch>::new();
    bf.train_match(&da, &db, &mut ms, &core::no_array()).unwrap();
    let g = ms
        .iter()
        .filter(|m| {
            let (p, q) = (ka.get(m.query_idx as usize).unwrap().pt(), kb.get(m.train_idx as usize).unwrap().pt());
            good(h, p.x as f64, p.y as f64, q.x as f64, q.y as f64)
        })
        .count();
    (ms.len(), g)
}

#[test]
fn screening_raises_the_good_match_ratio_on_the_real_graf_scene() {
    let Some(dir) = graf() else {
        eprintln!("skipped: shared/data/graf not present");
        return;
    };
    let (w, hgt, img1) = read_png_gray(&dir.join("img1.png")).unwrap();
    let cv1 = tiltcam::camera::chessboard::read_gray(&dir.join("img1.png")).unwrap();
    eprintln!(
        "png loader vs imread+cvtColor: {} of {} pixels differ",
        cv1.pixels.iter().zip(&img1).filter(|(a, b)| a != b).count(),
        img1.len()
    );
    let orb_cfg = OrbConfig::default();
    let r = extract(&mut OrbExtractor::for_reference(&orb_cfg).unwrap(), &img1, w, hgt);
    let kf = keyframe_of(&r, w, hgt);
    let ratio_only = MatchConfig { max_distance: 256, nms_cell_px: 1.0, max_pairs: 100_000, ..MatchConfig::default() };
    eprintln!("pair  | OpenCV recipe xcheck good/n ratio | tiltcam ORB ({} ref / frame feats): xcheck good/n ratio | ratio+1:1 good/n ratio | full screening good/n ratio", r.kps.len());
    let mut ratios = Vec::new();
    for k in [2, 3] {
        let (_, _, imgk) = read_png_gray(&dir.join(format!("img{k}.png"))).unwrap();
        let h = homography(&dir.join(format!("H1to{k}p")));
        let f = extract(&mut OrbExtractor::new(&orb_cfg).unwrap(), &imgk, w, hgt);
        let (cv_n, cv_g) = opencv_recipe(&dir.join("img1.png"), &dir.join(format!("img{k}.png")), &h);
        let xc = cross_checked(&r, &f);
        let xc_g = xc
            .iter()
            .filter(|(j, i)| good(&h, r.kps[*j].x as f64, r.kps[*j].y as f64, f.kps[*i].x as f64, f.kps[*i].y as f64))
            .count();
        let (_, ro_n, ro_g) = screened(&kf, &f, &ratio_only, &h);
        let (_, sc_n, sc_g) = screened(&kf, &f, &MatchConfig::default(), &h);
        let q = |g: usize, n: usize| g as f64 / n.max(1) as f64;
        eprintln!(
            "1->{k}  | {cv_g}/{cv_n} {:.3} | {} feats: {xc_g}/{} {:.3} | {ro_g}/{ro_n} {:.3} | {sc_g}/{sc_n} {:.3}",
            q(cv_g, cv_n),
            f.kps.len(),
            xc.len(),
            q(xc_g, xc.len()),
            q(ro_g, ro_n),
            q(sc_g, sc_n)
        );
        ratios.push((k, cv_n, cv_g, q(xc_g, xc.len()), q(ro_g, ro_n), q(sc_g, sc_n), sc_g));
    }
    // Our copy of the data and homographies reproduces REFERENCE.md's OpenCV numbers exactly
    // (its recipe reads the images with IMREAD_GRAYSCALE).
    assert_eq!((ratios[0].1, ratios[0].2), (514, 456), "OpenCV recipe 1->2");
    assert_eq!((ratios[1].1, ratios[1].2), (352, 184), "OpenCV recipe 1->3");
    for &(k, _, _, xc, ro, sc, sc_g) in &ratios {
        // before screening (cross-checked nearest neighbours) vs after the full screening
        assert!(sc > xc + 0.2, "1->{k}: screening must raise the ratio: cross-check {xc:.3}, screened {sc:.3}");
        // the ratio test (with one-to-one) is what raises it; NMS then trades a little
        // precision for spread (measured: 0.896 -> 0.879 on 1->2, 0.588 -> 0.571 on 1->3)
        assert!(ro > xc + 0.2 && sc > ro - 0.05, "1->{k}: ratio-only {ro:.3}, screened {sc:.3}");
        assert!(sc_g >= 30, "1->{k}: only {sc_g} good screened pairs");
    }
    assert!(ratios[0].5 > 0.85, "1->2 screened ratio {:.3}", ratios[0].5);
}
