//! Stratified k-fold cross-validation of every model on the same folds.
//!
//! Each fold builds its own vocabulary from its training images only (the
//! test images' descriptors never shape the words), turns every image into
//! each feature kind asked for, trains each model on the training rows and
//! predicts the test rows one at a time, timing both. Every image is
//! predicted once, in the fold that holds it out; the scores are over all
//! of them.

use super::baselines::{GaussianNb, OpenCvModel, Samme};
use super::features::ImageFeatures;
use super::folds::{stratified_folds, Scores};
use super::histogram::FeatureKind;
use super::mlp::{Mlp, MlpScratch};
use super::mlp_train::{train_mlp, MlpConfig};
use super::vocabulary::Vocabulary;
use super::{ClassifyError, Progress, Result};
use crate::rt::thread::current_thread_cpu_time_ns;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::time::Instant;

/// The study's network and its six baselines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    Mlp,
    Knn,
    Nb,
    Dt,
    Svm,
    Rf,
    Adaboost,
}

impl ModelKind {
    /// In the study's table order.
    pub const ALL: [ModelKind; 7] = [
        ModelKind::Mlp,
        ModelKind::Knn,
        ModelKind::Nb,
        ModelKind::Dt,
        ModelKind::Svm,
        ModelKind::Rf,
        ModelKind::Adaboost,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Mlp => "mlp",
            ModelKind::Knn => "knn",
            ModelKind::Nb => "nb",
            ModelKind::Dt => "dt",
            ModelKind::Svm => "svm",
            ModelKind::Rf => "rf",
            ModelKind::Adaboost => "adaboost",
        }
    }

    /// The study's name of the model, for tables.
    pub fn title(self) -> &'static str {
        match self {
            ModelKind::Mlp => "MLP",
            ModelKind::Knn => "KNN",
            ModelKind::Nb => "NB",
            ModelKind::Dt => "tree",
            ModelKind::Svm => "SVM",
            ModelKind::Rf => "forest",
            ModelKind::Adaboost => "AdaBoost",
        }
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ModelKind {
    type Err = ClassifyError;
    fn from_str(s: &str) -> Result<Self> {
        ModelKind::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            ClassifyError::Invalid(format!("unknown model '{s}' (use mlp, knn, nb, dt, svm, rf, adaboost)"))
        })
    }
}

/// A trained model of any kind.
pub enum Trained {
    Mlp(Box<Mlp>, MlpScratch),
    OpenCv(OpenCvModel),
    Nb(GaussianNb),
    Adaboost(Samme),
}

impl Trained {
    /// Train `kind` on `labels.len()` rows of `dim` features.
    pub fn train(
        kind: ModelKind,
        rows: &[f32],
        dim: usize,
        labels: &[u32],
        classes: usize,
        mlp: &MlpConfig,
        seed: u64,
    ) -> Result<Self> {
        Ok(match kind {
            ModelKind::Mlp => {
                let (m, _) = train_mlp(rows, dim, labels, classes, &MlpConfig { seed, ..mlp.clone() })?;
                let s = m.scratch();
                Trained::Mlp(Box::new(m), s)
            }
            ModelKind::Knn => Trained::OpenCv(OpenCvModel::knn(rows, dim, labels)?),
            ModelKind::Svm => Trained::OpenCv(OpenCvModel::svm(rows, dim, labels)?),
            ModelKind::Dt => Trained::OpenCv(OpenCvModel::tree(rows, dim, labels)?),
            ModelKind::Rf => Trained::OpenCv(OpenCvModel::forest(rows, dim, labels, seed)?),
            ModelKind::Nb => Trained::Nb(GaussianNb::train(rows, dim, labels, classes)),
            ModelKind::Adaboost => Trained::Adaboost(Samme::train(rows, dim, labels, classes)?),
        })
    }

    pub fn predict(&mut self, x: &[f32]) -> Result<usize> {
        match self {
            Trained::Mlp(m, s) => Ok(m.predict(x, s).0),
            Trained::OpenCv(m) => m.predict(x),
            Trained::Nb(m) => Ok(m.predict(x)),
            Trained::Adaboost(m) => m.predict(x),
        }
    }
}

/// The images of a dataset with their features, extracted once and shared
/// by every fold, kind and model.
pub struct LabelledSet {
    pub features: Vec<ImageFeatures>,
    /// Index into `classes` per image.
    pub labels: Vec<u32>,
    pub classes: Vec<String>,
    /// The platform's box in the image (pixels), for the spatial kinds.
    pub platform_box: [f32; 4],
    /// SIFT's CPU time per image (ms).
    pub sift_ms: Vec<f64>,
}

/// What to cross-validate.
#[derive(Debug, Clone)]
pub struct CrossValPlan {
    pub kinds: Vec<FeatureKind>,
    /// Visual words.
    pub k: usize,
    pub folds: usize,
    pub models: Vec<ModelKind>,
    /// Folds, vocabularies and models are drawn from this.
    pub seed: u64,
    pub mlp: MlpConfig,
}

/// One model on one feature kind, over all folds.
#[derive(Debug, Clone, Serialize)]
pub struct ModelResult {
    pub features: FeatureKind,
    pub model: ModelKind,
    /// Values per feature vector.
    pub dim: usize,
    pub scores: Scores,
    pub fold_accuracy: Vec<f64>,
    /// Wall-clock seconds to train, mean over the folds.
    pub train_s: f64,
    /// CPU time per image of the model's prediction alone (µs).
    pub predict_us: f64,
    /// CPU time per image with the features: SIFT + words + histogram + model (ms).
    pub predict_with_features_ms: f64,
}

/// Everything one cross-validation measured.
#[derive(Debug, Clone, Serialize)]
pub struct CrossValReport {
    pub images: usize,
    pub classes: Vec<String>,
    pub k: usize,
    pub folds: usize,
    pub seed: u64,
    pub keypoints_per_image: f64,
    pub sift_ms_per_image: f64,
    /// Nearest-word search per image (CPU ms).
    pub words_ms_per_image: f64,
    /// K-means per fold, wall-clock seconds (mean).
    pub vocabulary_s: f64,
    pub results: Vec<ModelResult>,
}

struct Running {
    predicted: Vec<u32>,
    fold_accuracy: Vec<f64>,
    train_s: f64,
    predict_ns: u64,
    histogram_ns: u64,
}

/// Cross-validate every model of `plan` on every feature kind of `plan`.
pub fn cross_validate(set: &LabelledSet, plan: &CrossValPlan, progress: &mut dyn Progress) -> Result<CrossValReport> {
    let n = set.labels.len();
    let classes = set.classes.len();
    if plan.folds < 2 {
        return Err(ClassifyError::Invalid(format!("--folds {}: cross-validation needs at least 2", plan.folds)));
    }
    let smallest = (0..classes as u32).map(|c| set.labels.iter().filter(|&&l| l == c).count()).min().unwrap_or(0);
    if smallest < plan.folds {
        return Err(ClassifyError::Invalid(format!("a class has {smallest} images: too few for {} folds", plan.folds)));
    }
    let fold_of = stratified_folds(&set.labels, plan.folds, plan.seed);
    let combos: Vec<(FeatureKind, ModelKind)> =
        plan.kinds.iter().flat_map(|&f| plan.models.iter().map(move |&m| (f, m))).collect();
    let mut runs: Vec<Running> = combos
        .iter()
        .map(|_| Running {
            predicted: vec![0; n],
            fold_accuracy: Vec::new(),
            train_s: 0.0,
            predict_ns: 0,
            histogram_ns: 0,
        })
        .collect();
    let (mut vocabulary_s, mut words_ns) = (0.0, 0u64);
    let mut words: Vec<Vec<u16>> = vec![Vec::new(); n];
    for fold in 0..plan.folds {
        let train: Vec<usize> = (0..n).filter(|&i| fold_of[i] != fold).collect();
        let test: Vec<usize> = (0..n).filter(|&i| fold_of[i] == fold).collect();
        progress.start(&format!("fold {}/{}: vocabulary (K = {})", fold + 1, plan.folds, plan.k), 1);
        let t0 = Instant::now();
        let vocab = Vocabulary::train(train.iter().map(|&i| &set.features[i]), plan.k, plan.seed ^ (fold as u64 + 1))?;
        vocabulary_s += t0.elapsed().as_secs_f64();
        progress.finish();
        progress.start(&format!("fold {}/{}: visual words", fold + 1, plan.folds), n as u64);
        for (i, w) in words.iter_mut().enumerate() {
            let c0 = current_thread_cpu_time_ns();
            vocab.assign(&set.features[i], w);
            words_ns += current_thread_cpu_time_ns() - c0;
            progress.advance(1);
        }
        progress.finish();
        progress.start(&format!("fold {}/{}: models", fold + 1, plan.folds), combos.len() as u64);
        let mut c = 0;
        for &kind in &plan.kinds {
            let dim = kind.len(plan.k);
            let mut rows = vec![0f32; n * dim];
            for (i, row) in rows.chunks_exact_mut(dim).enumerate() {
                let c0 = current_thread_cpu_time_ns();
                kind.fill(plan.k, set.platform_box, &set.features[i].points, &words[i], row);
                let dt = current_thread_cpu_time_ns() - c0;
                for r in runs[c..c + plan.models.len()].iter_mut() {
                    r.histogram_ns += dt;
                }
            }
            let mut train_rows = Vec::with_capacity(train.len() * dim);
            for &i in &train {
                train_rows.extend_from_slice(&rows[i * dim..(i + 1) * dim]);
            }
            let train_labels: Vec<u32> = train.iter().map(|&i| set.labels[i]).collect();
            for &model in &plan.models {
                let t0 = Instant::now();
                let mut m = Trained::train(
                    model,
                    &train_rows,
                    dim,
                    &train_labels,
                    classes,
                    &plan.mlp,
                    plan.seed.wrapping_add(fold as u64),
                )?;
                let r = &mut runs[c];
                r.train_s += t0.elapsed().as_secs_f64();
                let mut right = 0;
                for &i in &test {
                    let c0 = current_thread_cpu_time_ns();
                    let p = m.predict(&rows[i * dim..(i + 1) * dim])? as u32;
                    r.predict_ns += current_thread_cpu_time_ns() - c0;
                    r.predicted[i] = p;
                    right += (p == set.labels[i]) as usize;
                }
                r.fold_accuracy.push(right as f64 / test.len().max(1) as f64);
                c += 1;
                progress.advance(1);
            }
        }
        progress.finish();
    }
    let sift_ms = set.sift_ms.iter().sum::<f64>() / n.max(1) as f64;
    // every image's words were found once per fold; a prediction needs them once
    let words_ms = words_ns as f64 / 1e6 / (n * plan.folds).max(1) as f64;
    let results = combos
        .iter()
        .zip(runs)
        .map(|(&(features, model), r)| {
            let predict_us = r.predict_ns as f64 / 1e3 / n.max(1) as f64;
            let histogram_ms = r.histogram_ns as f64 / 1e6 / (n * plan.folds).max(1) as f64;
            ModelResult {
                features,
                model,
                dim: features.len(plan.k),
                scores: Scores::new(&set.labels, &r.predicted, classes),
                fold_accuracy: r.fold_accuracy,
                train_s: r.train_s / plan.folds as f64,
                predict_us,
                predict_with_features_ms: sift_ms + words_ms + histogram_ms + predict_us / 1e3,
            }
        })
        .collect();
    Ok(CrossValReport {
        images: n,
        classes: set.classes.clone(),
        k: plan.k,
        folds: plan.folds,
        seed: plan.seed,
        keypoints_per_image: set.features.iter().map(|f| f.len()).sum::<usize>() as f64 / n.max(1) as f64,
        sift_ms_per_image: sift_ms,
        words_ms_per_image: words_ms,
        vocabulary_s: vocabulary_s / plan.folds as f64,
        results,
    })
}
