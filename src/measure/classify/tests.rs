use super::classifier::{train_on_all, Classifier, ClassifierModel};
use super::crossval::{cross_validate, CrossValPlan, LabelledSet, ModelKind, Trained};
use super::features::{platform_box, ImageFeatures, SiftConfig, SiftExtractor};
use super::folds::{stratified_folds, Scores};
use super::histogram::{FeatureKind, Standardizer};
use super::mlp_train::{train_mlp, LrSchedule, MlpConfig, Network};
use super::model_file::{self, CameraIdentity, DatasetIdentity, MlpInfo, ModelInfo, FORMAT};
use super::*;
use crate::camera::CameraModel;
use crate::dataset::Reference;
use crate::geometry::tilt::Tilt;
use crate::source::synthetic::{frame_seed, FrameParams, Renderer, SceneConfig};
use candle_core::{DType, Device, Tensor};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

#[test]
fn class_names_are_tilts_and_the_nearest_class_is_found() {
    assert_eq!(class_tilt("0"), Some((0.0, 0.0)));
    assert_eq!(class_tilt("x+3"), Some((3.0, 0.0)));
    assert_eq!(class_tilt("y+10"), Some((0.0, 10.0)));
    assert_eq!(class_tilt("y-2.5"), Some((0.0, -2.5)));
    assert_eq!(class_tilt("x3"), None);
    assert_eq!(class_tilt("tilted"), None);
    let classes: Vec<String> = ["0", "x+1", "x+2", "y+1", "y+2"].iter().map(|s| s.to_string()).collect();
    assert_eq!(nearest_class(&classes, 0.1, -0.2), Some(0));
    assert_eq!(nearest_class(&classes, 1.6, 0.1), Some(2));
    assert_eq!(nearest_class(&classes, 0.2, 1.3), Some(3));
}

#[test]
fn stratified_folds_balance_every_class_and_repeat_with_the_seed() {
    let labels: Vec<u32> = (0..5u32).flat_map(|c| std::iter::repeat_n(c, 7 + c as usize)).collect();
    let f = stratified_folds(&labels, 3, 9);
    assert_eq!(f, stratified_folds(&labels, 3, 9));
    assert_ne!(f, stratified_folds(&labels, 3, 10));
    for c in 0..5u32 {
        let per: Vec<usize> =
            (0..3).map(|k| labels.iter().zip(&f).filter(|(&l, &fk)| l == c && fk == k).count()).collect();
        assert!(per.iter().max().unwrap() - per.iter().min().unwrap() <= 1, "class {c}: {per:?}");
    }
}

#[test]
fn scores_of_a_known_confusion() {
    // class 0: 2 right, 1 taken for 1; class 1: 1 right; class 2 never predicted right
    let truth = [0, 0, 0, 1, 2];
    let pred = [0, 0, 1, 1, 0];
    let s = Scores::new(&truth, &pred, 3);
    assert_eq!(s.confusion, vec![vec![2, 1, 0], vec![0, 1, 0], vec![1, 0, 0]]);
    assert!((s.accuracy - 0.6).abs() < 1e-12);
    // F1: class 0 p=2/3 r=2/3 -> 2/3; class 1 p=1/2 r=1 -> 2/3; class 2 -> 0
    assert!((s.macro_f1 - (2.0 / 3.0 + 2.0 / 3.0) / 3.0).abs() < 1e-12, "{}", s.macro_f1);
}

#[test]
fn histograms_count_frequencies_per_cell_of_the_box() {
    let k = 3;
    let bbox = [100.0, 50.0, 300.0, 250.0]; // 200 x 200, cells of 100 at 2x2
    let points = [[110.0, 60.0], [290.0, 60.0], [290.0, 240.0], [10.0, 10.0]];
    let words = [0u16, 1, 2, 2];
    let mut v = vec![0.0; FeatureKind::Bovw.len(k)];
    FeatureKind::Bovw.fill(k, bbox, &points, &words, &mut v);
    assert_eq!(v, vec![0.25, 0.25, 0.5]);
    let s = FeatureKind::Spatial { grid: 2 };
    let mut v = vec![0.0; s.len(k)];
    s.fill(k, bbox, &points, &words, &mut v);
    // three keypoints in the box (the fourth is outside), each a third
    let third = 1.0 / 3.0;
    let mut want = vec![0.0; 12];
    want[0] = third; // cell (0,0), word 0
    want[3 + 1] = third; // cell (1,0), word 1
    want[9 + 2] = third; // cell (1,1), word 2
    assert_eq!(v, want);
    let p = FeatureKind::Pyramid { grid: 2 };
    assert_eq!(p.len(k), 3 + 12);
    let mut v = vec![0.0; p.len(k)];
    p.fill(k, bbox, &points, &words, &mut v);
    assert_eq!(&v[..3], &[third, third, third]);
    assert_eq!(&v[3..], &want[..]);
}

#[test]
fn the_gradient_of_the_training_loss_matches_finite_differences() {
    let mut rng = SmallRng::seed_from_u64(3);
    let net = Network::init(&[4, 6, 5, 3], DType::F64, &mut rng).unwrap();
    // nonzero biases, so their gradients are tested off the origin too
    for b in &net.biases {
        let n = b.as_tensor().dims1().unwrap();
        b.set(
            &Tensor::from_vec((0..n).map(|_| rng.gen_range(-0.3..0.3)).collect::<Vec<f64>>(), n, &Device::Cpu).unwrap(),
        )
        .unwrap();
    }
    let x = Tensor::from_vec((0..8 * 4).map(|_| rng.gen_range(-1.0..1.0)).collect::<Vec<f64>>(), (8, 4), &Device::Cpu)
        .unwrap();
    let y = Tensor::from_vec(vec![0u32, 1, 2, 0, 1, 2, 2, 1], 8, &Device::Cpu).unwrap();
    let l2 = 0.05;
    let loss = net.loss(&x, &y, l2).unwrap();
    let grads = loss.backward().unwrap();
    let h = 1e-6;
    let mut worst: f64 = 0.0;
    for var in net.vars() {
        let g = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let shape = var.as_tensor().shape().clone();
        let base = var.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for (j, &analytic) in g.iter().enumerate() {
            let at = |d: f64| {
                let mut v = base.clone();
                v[j] += d;
                var.set(&Tensor::from_vec(v, shape.clone(), &Device::Cpu).unwrap()).unwrap();
                net.loss(&x, &y, l2).unwrap().to_scalar::<f64>().unwrap()
            };
            let numeric = (at(h) - at(-h)) / (2.0 * h);
            worst = worst.max((numeric - analytic).abs() / (1e-8 + numeric.abs().max(analytic.abs())).max(1e-3));
        }
        var.set(&Tensor::from_vec(base, shape, &Device::Cpu).unwrap()).unwrap();
    }
    assert!(worst < 1e-5, "largest relative gradient error {worst:e}");
}

/// Three well-separated blobs in `dim` dimensions, `per` rows each.
fn blobs(dim: usize, per: usize, seed: u64) -> (Vec<f32>, Vec<u32>) {
    let mut rng = SmallRng::seed_from_u64(seed);
    let (mut rows, mut labels) = (Vec::new(), Vec::new());
    for c in 0..3u32 {
        for _ in 0..per {
            for j in 0..dim {
                let centre = if j % 3 == c as usize { 3.0 } else { 0.0 };
                rows.push(centre + rng.gen_range(-1.0f32..1.0));
            }
            labels.push(c);
        }
    }
    (rows, labels)
}

fn small_mlp(seed: u64) -> MlpConfig {
    MlpConfig { hidden: vec![16, 12], max_epochs: 60, batch_size: 16, seed, ..MlpConfig::default() }
}

#[test]
fn training_is_reproducible_with_a_seed_and_the_forward_pass_equals_the_trainer() {
    let (rows, labels) = blobs(6, 20, 1);
    let (a, ra) = train_mlp(&rows, 6, &labels, 3, &small_mlp(5)).unwrap();
    let (b, rb) = train_mlp(&rows, 6, &labels, 3, &small_mlp(5)).unwrap();
    assert_eq!(a, b, "the same seed gave different weights");
    assert_eq!(ra, rb);
    assert!(ra.best_validation_loss.is_some() && ra.validation_rows > 0, "{ra:?}");
    // too few rows to hold any out: every epoch trains, and model.json can still say so
    let few = MlpConfig { max_epochs: 3, ..small_mlp(5) };
    let (_, r) = train_mlp(&rows[..3 * 6 * 4], 6, &[0, 0, 1, 1, 2, 2, 0, 1, 2, 0, 1, 2], 3, &few).unwrap();
    assert_eq!((r.validation_rows, r.best_validation_loss, r.epochs), (0, None, 3), "{r:?}");
    let back: super::mlp_train::TrainReport = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
    assert_eq!(back, r);
    let (c, _) = train_mlp(&rows, 6, &labels, 3, &small_mlp(6)).unwrap();
    assert_ne!(a, c, "another seed gave the same weights");

    // the allocation-free forward pass against candle's, on the same weights
    let mut rng = SmallRng::seed_from_u64(2);
    let net = Network::init(&[6, 16, 12, 3], DType::F32, &mut rng).unwrap();
    let scaler = Standardizer::fit(&rows, 6);
    let mlp = net.to_mlp(scaler.clone()).unwrap();
    let x = Tensor::from_vec(scaler.apply_all(&rows), (labels.len(), 6), &Device::Cpu).unwrap();
    let want = net.forward(&x).unwrap().to_vec2::<f32>().unwrap();
    let mut s = mlp.scratch();
    for (row, w) in rows.chunks_exact(6).zip(&want) {
        let got = mlp.logits(row, &mut s);
        for (g, e) in got.iter().zip(w) {
            assert!((g - e).abs() <= 1e-5 * e.abs().max(1.0), "forward {got:?} vs candle {w:?}");
        }
    }
}

#[test]
fn every_model_learns_separable_blobs() {
    let (rows, labels) = blobs(9, 30, 2);
    let (test, test_labels) = blobs(9, 10, 3);
    for kind in ModelKind::ALL {
        let mut m = Trained::train(kind, &rows, 9, &labels, 3, &small_mlp(1), 1).unwrap();
        let right = test.chunks_exact(9).zip(&test_labels).filter(|(r, &l)| m.predict(r).unwrap() as u32 == l).count();
        assert!(right as f64 / test_labels.len() as f64 >= 0.9, "{kind}: {right} of {} right", test_labels.len());
    }
}

/// A small camera (a quarter of the study's) and a few rendered images per
/// class of three classes far apart.
fn rendered_set(per: usize) -> (CameraModel, Reference, Vec<Vec<u8>>, Vec<u32>, Vec<String>) {
    let c = CameraModel::study();
    let s = 0.5;
    let camera = CameraModel {
        width: 352,
        height: 198,
        fx: c.fx * s,
        fy: c.fy * s,
        cx: (c.cx + 0.5) * s - 0.5,
        cy: (c.cy + 0.5) * s - 0.5,
        dist: c.dist,
    };
    let scene = SceneConfig::default();
    let r = Renderer::new(&camera, &scene);
    let classes: Vec<String> = ["0", "x+8", "y+8"].iter().map(|s| s.to_string()).collect();
    let (mut images, mut labels) = (Vec::new(), Vec::new());
    let mut rng = SmallRng::seed_from_u64(4);
    for (ci, name) in classes.iter().enumerate() {
        let (tx, ty) = class_tilt(name).unwrap();
        for i in 0..per {
            let tilt = Tilt { tilt_x_deg: tx, tilt_y_deg: ty, yaw_deg: rng.gen_range(-0.5..0.5) };
            let p = FrameParams {
                tilt,
                gain: rng.gen_range(0.9..1.1),
                offset: rng.gen_range(-5.0..5.0),
                noise_sigma: 2.0,
                noise_seed: frame_seed(9, (ci * per + i) as u64),
            };
            let mut img = vec![0u8; (camera.width * camera.height) as usize];
            r.render(&p, &mut img);
            images.push(img);
            labels.push(ci as u32);
        }
    }
    let reference = Reference {
        image: "images/reference.png".into(),
        plane_rvec: scene.plane_rvec,
        plane_tvec: scene.plane_tvec,
        pivot: scene.pivot,
        platform_extent: Some(scene.platform_extent),
    };
    (camera, reference, images, labels, classes)
}

fn labelled(
    camera: &CameraModel,
    reference: &Reference,
    images: &[Vec<u8>],
    labels: Vec<u32>,
    classes: Vec<String>,
) -> LabelledSet {
    let mut sift =
        SiftExtractor::new(SiftConfig { max_keypoints: 300, ..SiftConfig::default() }, camera.width, camera.height)
            .unwrap();
    let features: Vec<ImageFeatures> = images
        .iter()
        .map(|img| {
            let mut f = ImageFeatures::default();
            sift.extract_into(img, &mut f).unwrap();
            f
        })
        .collect();
    let sift_ms = vec![0.0; images.len()];
    LabelledSet { features, labels, classes, platform_box: platform_box(camera, reference), sift_ms }
}

#[test]
fn a_small_rendered_set_classifies_above_chance_and_the_model_round_trips() {
    crate::rt::opencv::single_threaded().unwrap();
    let (camera, reference, images, labels, classes) = rendered_set(6);
    let b = platform_box(&camera, &reference);
    assert!(
        b[0] >= 0.0 && b[2] <= camera.width as f32 && b[2] - b[0] > 50.0 && b[3] - b[1] > 50.0,
        "platform box {b:?}"
    );
    let set = labelled(&camera, &reference, &images, labels.clone(), classes.clone());
    assert!(
        set.features.iter().all(|f| f.len() > 50 && f.len() <= 300 + 64),
        "keypoints {:?}",
        set.features.iter().map(|f| f.len()).collect::<Vec<_>>()
    );

    let plan = CrossValPlan {
        kinds: vec![FeatureKind::Spatial { grid: 4 }],
        k: 20,
        folds: 3,
        models: vec![ModelKind::Mlp, ModelKind::Rf],
        seed: 1,
        mlp: small_mlp(1),
    };
    let report = cross_validate(&set, &plan, &mut NoProgress).unwrap();
    assert_eq!(report.results.len(), 2);
    for r in &report.results {
        assert_eq!(r.scores.confusion.iter().flatten().sum::<u32>() as usize, images.len());
        assert!(
            r.scores.accuracy > 0.6,
            "{} on a separable rendered set: {:.2} (chance 0.33)",
            r.model,
            r.scores.accuracy
        );
    }

    // train on all of it, write, read back, and classify frames with the Classifier
    let kind = FeatureKind::Spatial { grid: 4 };
    let (vocabulary, mlp, report) = train_on_all(&set, kind, 20, &small_mlp(1), &mut NoProgress).unwrap();
    let info = ModelInfo {
        format: FORMAT.into(),
        classes: classes.clone(),
        features: kind,
        k: 20,
        sift: SiftConfig { max_keypoints: 300, ..SiftConfig::default() },
        platform_box_px: set.platform_box,
        mlp: MlpInfo { widths: mlp.widths(), config: small_mlp(1), report },
        dataset: DatasetIdentity {
            path: "rendered in a test".into(),
            images: images.len(),
            truth_sha256: None,
            reference_image_sha256: "0".repeat(64),
        },
        camera: CameraIdentity { model: camera, camera_yaml_sha256: "0".repeat(64) },
        trained_by: "the tests".into(),
    };
    let model = ClassifierModel { info, vocabulary, mlp };
    let dir = std::env::temp_dir().join(format!("tiltcam-classify-model-{}", std::process::id()));
    model_file::save(&dir, &model).unwrap();
    let back = model_file::load(&dir).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(back, model, "the model directory does not read back as written");

    let mut classifier = Classifier::new(back, &camera).unwrap();
    let mut words = Vec::new();
    let mut v = vec![0.0; kind.len(20)];
    let mut s = model.mlp.scratch();
    let mut right = 0;
    for (img, (f, &l)) in images.iter().zip(set.features.iter().zip(&labels)) {
        let verdict = classifier.classify(img).unwrap();
        model.vocabulary.assign(f, &mut words);
        kind.fill(20, model.info.platform_box_px, &f.points, &words, &mut v);
        assert_eq!(verdict.class, model.mlp.predict(&v, &mut s).0, "the Classifier and the pieces disagree");
        right += (verdict.class == l as usize) as usize;
    }
    assert!(right as f64 / images.len() as f64 > 0.6, "{right} of {} training images right", images.len());

    let other = CameraModel { fx: camera.fx * 1.01, ..camera };
    let err = Classifier::new(model.clone(), &other).err().expect("another camera must be refused").to_string();
    assert!(err.contains("fx"), "{err}");
}

#[test]
fn dropout_a_schedule_and_a_deviation_floor_train_reproducibly() {
    let (rows, labels) = blobs(6, 20, 1);
    let tuned = MlpConfig { dropout: 0.3, schedule: LrSchedule::Cosine, std_floor: 1.0, ..small_mlp(5) };
    let (a, _) = train_mlp(&rows, 6, &labels, 3, &tuned).unwrap();
    let (b, _) = train_mlp(&rows, 6, &labels, 3, &tuned).unwrap();
    assert_eq!(a, b, "dropout's masks are not drawn from the seed");
    let (plain, _) = train_mlp(&rows, 6, &labels, 3, &small_mlp(5)).unwrap();
    assert_ne!(a, plain, "the settings changed nothing");
    let (test, test_labels) = blobs(6, 10, 3);
    let mut s = a.scratch();
    let right = test.chunks_exact(6).zip(&test_labels).filter(|(r, &l)| a.predict(r, &mut s).0 as u32 == l).count();
    assert!(right >= 27, "{right} of 30 right with dropout");
    let bad = MlpConfig { dropout: 1.0, ..small_mlp(5) };
    assert!(train_mlp(&rows, 6, &labels, 3, &bad).is_err(), "a dropout of 1 trains nothing");

    // cosine: the full rate first, half of it halfway, near 0 at the end
    let rate = |e| LrSchedule::Cosine.rate(1e-3, e, 100);
    assert_eq!(rate(1), 1e-3);
    assert!((rate(51) - 5e-4).abs() < 1e-12, "{}", rate(51));
    assert!(rate(100) < 1e-6 && rate(100) > 0.0);
    assert_eq!(LrSchedule::Constant.rate(1e-3, 77, 100), 1e-3);
    assert_eq!("cosine".parse::<LrSchedule>().unwrap(), LrSchedule::Cosine);
    assert!("linear".parse::<LrSchedule>().is_err());
}

#[test]
fn the_deviation_floor_bounds_a_rare_feature_s_scale() {
    // feature 0 varies everywhere (deviation 0.5); feature 1 is non-zero in one row of 100
    let mut rows = Vec::new();
    for i in 0..100 {
        rows.extend_from_slice(&[(i % 2) as f32, if i == 0 { 0.01 } else { 0.0 }]);
    }
    let plain = Standardizer::fit(&rows, 2);
    assert!((plain.inv_std[0] - 2.0).abs() < 1e-4);
    assert!(plain.inv_std[1] > 1000.0, "{:?}", plain.inv_std);
    let floored = Standardizer::fit_with_floor(&rows, 2, 1.0);
    let mean_std = (0.5 + plain.inv_std[1].recip() as f64) / 2.0;
    assert!((floored.inv_std[1] as f64 - 1.0 / mean_std).abs() < 1e-3, "{:?}", floored.inv_std);
    assert!((floored.inv_std[0] - 2.0).abs() < 1e-4, "a feature above the floor keeps its scale");
    assert_eq!(Standardizer::fit_with_floor(&rows, 2, 0.0), plain);
}
