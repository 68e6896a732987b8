//! The study's six baselines, with scikit-learn's defaults where the study
//! names no setting:
//!
//! - KNN (k = 5, Euclidean), SVM (C-SVC, RBF, C = 1, γ = 1 / (features ·
//!   variance), scikit-learn's `gamma="scale"`), decision tree (grown to
//!   OpenCV's depth limit of 25, no pruning) and random forest (100 trees,
//!   √features tried per split): OpenCV's `ml` module.
//! - Gaussian naive Bayes: diagonal, as scikit-learn's (variances smoothed
//!   by 1e-9 of the largest). OpenCV's NormalBayesClassifier fits a full
//!   covariance per class, singular on histograms this sparse.
//! - AdaBoost: multi-class SAMME (Zhu et al. 2009, scikit-learn's
//!   algorithm) with 50 depth-1 trees, learning rate 1, over OpenCV decision
//!   trees trained with the boosting's sample weights. OpenCV's `ml::Boost`
//!   is two-class only; linfa-ensemble has SAMME but would pin the whole
//!   linfa family (and ndarray) for one baseline, while OpenCV is linked
//!   already.
//!
//! KNN and SVM are fed standardised features (as the MLP); trees and naive
//! Bayes are unaffected by a per-feature affine map and get them as they are.

use super::histogram::Standardizer;
use super::{cv, ClassifyError, Result};
use opencv::core::{self, Mat, Ptr, TermCriteria};
use opencv::ml::{self, DTrees, KNearest, RTrees, TrainData, SVM};
use opencv::prelude::*;

/// A row-major matrix of `rows × cols` f32 as an OpenCV Mat (copied).
fn mat_f32(data: &[f32], rows: usize, cols: usize) -> Result<Mat> {
    let m = Mat::new_rows_cols_with_data(rows as i32, cols as i32, data).map_err(cv("samples Mat"))?;
    m.try_clone().map_err(cv("samples Mat"))
}

fn labels_mat(labels: &[u32]) -> Result<Mat> {
    let v: Vec<i32> = labels.iter().map(|&l| l as i32).collect();
    let m = Mat::new_rows_cols_with_data(v.len() as i32, 1, &v).map_err(cv("responses Mat"))?;
    m.try_clone().map_err(cv("responses Mat"))
}

enum CvModel {
    Knn(Ptr<KNearest>),
    Svm(Ptr<SVM>),
    Tree(Ptr<DTrees>),
    Forest(Ptr<RTrees>),
}

/// A trained OpenCV model and what it needs to predict one row.
pub struct OpenCvModel {
    model: CvModel,
    scaler: Option<Standardizer>,
    row: Vec<f32>,
}

/// An unpruned tree as OpenCV grows it: `max_depth` levels at most.
fn new_tree(max_depth: i32) -> Result<Ptr<DTrees>> {
    let mut t = DTrees::create().map_err(cv("DTrees::create"))?;
    t.set_max_depth(max_depth).map_err(cv("DTrees max depth"))?;
    t.set_min_sample_count(2).map_err(cv("DTrees min sample count"))?;
    t.set_cv_folds(0).map_err(cv("DTrees cv folds"))?;
    t.set_use_surrogates(false).map_err(cv("DTrees surrogates"))?;
    t.set_use1_se_rule(false).map_err(cv("DTrees 1-SE rule"))?;
    t.set_truncate_pruned_tree(false).map_err(cv("DTrees truncate"))?;
    Ok(t)
}

impl OpenCvModel {
    pub fn knn(rows: &[f32], dim: usize, labels: &[u32]) -> Result<Self> {
        let scaler = Standardizer::fit(rows, dim);
        let x = mat_f32(&scaler.apply_all(rows), labels.len(), dim)?;
        let mut m = KNearest::create().map_err(cv("KNearest::create"))?;
        m.set_default_k(5).map_err(cv("KNearest k"))?;
        m.set_is_classifier(true).map_err(cv("KNearest classifier"))?;
        m.train(&x, ml::ROW_SAMPLE, &labels_mat(labels)?).map_err(cv("KNearest train"))?;
        Ok(OpenCvModel { model: CvModel::Knn(m), scaler: Some(scaler), row: vec![0.0; dim] })
    }

    pub fn svm(rows: &[f32], dim: usize, labels: &[u32]) -> Result<Self> {
        let scaler = Standardizer::fit(rows, dim);
        let xs = scaler.apply_all(rows);
        let n = xs.len() as f64;
        let mean = xs.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = xs.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        let gamma = if var > 0.0 { 1.0 / (dim as f64 * var) } else { 1.0 };
        let mut m = SVM::create().map_err(cv("SVM::create"))?;
        m.set_type(ml::SVM_C_SVC).map_err(cv("SVM type"))?;
        m.set_kernel(ml::SVM_RBF).map_err(cv("SVM kernel"))?;
        m.set_c(1.0).map_err(cv("SVM C"))?;
        m.set_gamma(gamma).map_err(cv("SVM gamma"))?;
        m.set_term_criteria(
            TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 10_000, 1e-3)
                .map_err(cv("TermCriteria"))?,
        )
        .map_err(cv("SVM criteria"))?;
        m.train(&mat_f32(&xs, labels.len(), dim)?, ml::ROW_SAMPLE, &labels_mat(labels)?).map_err(cv("SVM train"))?;
        Ok(OpenCvModel { model: CvModel::Svm(m), scaler: Some(scaler), row: vec![0.0; dim] })
    }

    pub fn tree(rows: &[f32], dim: usize, labels: &[u32]) -> Result<Self> {
        let mut t = new_tree(25)?;
        t.train(&mat_f32(rows, labels.len(), dim)?, ml::ROW_SAMPLE, &labels_mat(labels)?)
            .map_err(cv("DTrees train"))?;
        Ok(OpenCvModel { model: CvModel::Tree(t), scaler: None, row: vec![0.0; dim] })
    }

    pub fn forest(rows: &[f32], dim: usize, labels: &[u32], seed: u64) -> Result<Self> {
        let mut f = RTrees::create().map_err(cv("RTrees::create"))?;
        f.set_max_depth(25).map_err(cv("RTrees max depth"))?;
        f.set_min_sample_count(2).map_err(cv("RTrees min sample count"))?;
        f.set_cv_folds(0).map_err(cv("RTrees cv folds"))?;
        f.set_use_surrogates(false).map_err(cv("RTrees surrogates"))?;
        f.set_active_var_count(0).map_err(cv("RTrees active vars"))?; // 0: √features
        f.set_calculate_var_importance(false).map_err(cv("RTrees importance"))?;
        f.set_term_criteria(TermCriteria::new(core::TermCriteria_COUNT, 100, 0.0).map_err(cv("TermCriteria"))?)
            .map_err(cv("RTrees criteria"))?;
        // RTrees draws its bootstrap samples and split variables from OpenCV's generator
        core::set_rng_seed(seed as i32).map_err(cv("setRNGSeed"))?;
        f.train(&mat_f32(rows, labels.len(), dim)?, ml::ROW_SAMPLE, &labels_mat(labels)?)
            .map_err(cv("RTrees train"))?;
        Ok(OpenCvModel { model: CvModel::Forest(f), scaler: None, row: vec![0.0; dim] })
    }

    pub fn predict(&mut self, x: &[f32]) -> Result<usize> {
        self.row.copy_from_slice(x);
        if let Some(s) = &self.scaler {
            s.apply(&mut self.row);
        }
        let m = Mat::new_rows_cols_with_data(1, self.row.len() as i32, &self.row).map_err(cv("sample Mat"))?;
        let mut out = Mat::default();
        match &self.model {
            CvModel::Knn(k) => k.predict(&m, &mut out, 0),
            CvModel::Svm(s) => s.predict(&m, &mut out, 0),
            CvModel::Tree(t) => t.predict(&m, &mut out, 0),
            CvModel::Forest(f) => f.predict(&m, &mut out, 0),
        }
        .map_err(cv("predict"))?;
        Ok(first_response(&out)?.round().max(0.0) as usize)
    }
}

/// The first row's answer in `predict`'s results. Not `predict`'s return
/// value: SVM returns 0 there whenever a results array is passed.
fn first_response(out: &Mat) -> Result<f32> {
    out.at::<f32>(0).copied().map_err(cv("predict results"))
}

/// Gaussian naive Bayes with one variance per class and feature.
pub struct GaussianNb {
    log_prior: Vec<f64>,
    mean: Vec<f64>,
    var: Vec<f64>,
    dim: usize,
}

impl GaussianNb {
    pub fn train(rows: &[f32], dim: usize, labels: &[u32], classes: usize) -> Self {
        let mut count = vec![0usize; classes];
        let mut mean = vec![0f64; classes * dim];
        let mut var = vec![0f64; classes * dim];
        for (r, &l) in rows.chunks_exact(dim).zip(labels) {
            count[l as usize] += 1;
            for (m, &v) in mean[l as usize * dim..][..dim].iter_mut().zip(r) {
                *m += v as f64;
            }
        }
        for c in 0..classes {
            mean[c * dim..][..dim].iter_mut().for_each(|m| *m /= count[c].max(1) as f64);
        }
        for (r, &l) in rows.chunks_exact(dim).zip(labels) {
            let c = l as usize;
            for j in 0..dim {
                var[c * dim + j] += (r[j] as f64 - mean[c * dim + j]).powi(2);
            }
        }
        for c in 0..classes {
            var[c * dim..][..dim].iter_mut().for_each(|v| *v /= count[c].max(1) as f64);
        }
        // scikit-learn's var_smoothing: 1e-9 of the largest variance of any feature
        let n = labels.len().max(1) as f64;
        let largest = (0..dim)
            .map(|j| {
                let m = rows.chunks_exact(dim).map(|r| r[j] as f64).sum::<f64>() / n;
                rows.chunks_exact(dim).map(|r| (r[j] as f64 - m).powi(2)).sum::<f64>() / n
            })
            .fold(0.0, f64::max);
        let eps = 1e-9 * largest.max(1e-12);
        var.iter_mut().for_each(|v| *v += eps);
        let log_prior = count.iter().map(|&k| if k > 0 { (k as f64 / n).ln() } else { f64::NEG_INFINITY }).collect();
        GaussianNb { log_prior, mean, var, dim }
    }

    pub fn predict(&self, x: &[f32]) -> usize {
        let mut best = (f64::NEG_INFINITY, 0);
        for (c, &lp) in self.log_prior.iter().enumerate() {
            if lp == f64::NEG_INFINITY {
                continue;
            }
            let (m, v) = (&self.mean[c * self.dim..][..self.dim], &self.var[c * self.dim..][..self.dim]);
            let ll: f64 = x
                .iter()
                .zip(m)
                .zip(v)
                .map(|((&xi, &mi), &vi)| {
                    -0.5 * ((2.0 * std::f64::consts::PI * vi).ln() + (xi as f64 - mi).powi(2) / vi)
                })
                .sum();
            if lp + ll > best.0 {
                best = (lp + ll, c);
            }
        }
        best.1
    }
}

/// SAMME's settings (scikit-learn's AdaBoostClassifier defaults).
pub const ADABOOST_ROUNDS: usize = 50;
pub const ADABOOST_DEPTH: i32 = 1;

/// Multi-class AdaBoost (SAMME) over OpenCV decision trees.
pub struct Samme {
    trees: Vec<(Ptr<DTrees>, f64)>,
    classes: usize,
    row_votes: Vec<f64>,
}

impl Samme {
    pub fn train(rows: &[f32], dim: usize, labels: &[u32], classes: usize) -> Result<Self> {
        let n = labels.len();
        let x = mat_f32(rows, n, dim)?;
        let y = labels_mat(labels)?;
        let mut w = vec![1.0 / n as f64; n];
        let mut wf = vec![0f32; n];
        let mut trees = Vec::new();
        let k = classes as f64;
        let mut out = Mat::default();
        for _ in 0..ADABOOST_ROUNDS {
            wf.iter_mut().zip(&w).for_each(|(f, &v)| *f = v as f32);
            let wm = Mat::new_rows_cols_with_data(n as i32, 1, &wf).map_err(cv("sample weights"))?;
            let data =
                TrainData::create(&x, ml::ROW_SAMPLE, &y, &core::no_array(), &core::no_array(), &wm, &core::no_array())
                    .map_err(cv("TrainData::create"))?;
            let mut t = new_tree(ADABOOST_DEPTH)?;
            t.train_with_data(&data, 0).map_err(cv("SAMME tree train"))?;
            t.predict(&x, &mut out, 0).map_err(cv("SAMME tree predict"))?;
            let pred: &[f32] = out.data_typed().map_err(cv("SAMME predictions"))?;
            let miss: Vec<bool> = pred.iter().zip(labels).map(|(&p, &l)| p.round() as u32 != l).collect();
            let total: f64 = w.iter().sum();
            let err = miss.iter().zip(&w).filter(|(m, _)| **m).map(|(_, &v)| v).sum::<f64>() / total;
            if err <= 0.0 {
                // a perfect tree: it decides alone
                trees.push((t, 1.0));
                break;
            }
            if err >= 1.0 - 1.0 / k {
                // no better than chance: boosting cannot go on
                if trees.is_empty() {
                    trees.push((t, 1.0));
                }
                break;
            }
            let alpha = ((1.0 - err) / err).ln() + (k - 1.0).ln();
            for (wi, &m) in w.iter_mut().zip(&miss) {
                if m {
                    *wi *= alpha.exp();
                }
            }
            let s: f64 = w.iter().sum();
            w.iter_mut().for_each(|v| *v /= s);
            trees.push((t, alpha));
        }
        if trees.is_empty() {
            return Err(ClassifyError::Invalid("AdaBoost trained no tree".into()));
        }
        Ok(Samme { trees, classes, row_votes: vec![0.0; classes] })
    }

    pub fn rounds(&self) -> usize {
        self.trees.len()
    }

    pub fn predict(&mut self, x: &[f32]) -> Result<usize> {
        let m = Mat::new_rows_cols_with_data(1, x.len() as i32, x).map_err(cv("sample Mat"))?;
        let mut out = Mat::default();
        self.row_votes.fill(0.0);
        for (t, alpha) in &self.trees {
            t.predict(&m, &mut out, 0).map_err(cv("SAMME predict"))?;
            let c = first_response(&out)?.round() as usize;
            if c < self.classes {
                self.row_votes[c] += alpha;
            }
        }
        Ok(self.row_votes.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| i).unwrap_or(0))
    }
}
