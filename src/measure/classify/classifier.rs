//! A trained classifier (vocabulary + MLP + what it was trained on), how it
//! is trained on a whole dataset, and [`Classifier`]: one frame in, one
//! class out, in buffers allocated when it is made.

use super::crossval::LabelledSet;
use super::features::{ImageFeatures, SiftConfig, SiftExtractor};
use super::histogram::FeatureKind;
use super::mlp::{Mlp, MlpScratch};
use super::mlp_train::{train_mlp, MlpConfig, TrainReport};
use super::model_file::ModelInfo;
use super::vocabulary::Vocabulary;
use super::{Progress, Result};
use crate::camera::CameraModel;

/// Everything a trained classifier is.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassifierModel {
    pub info: ModelInfo,
    pub vocabulary: Vocabulary,
    pub mlp: Mlp,
}

/// The vocabulary and MLP trained on every image of `set` (what `tiltcam
/// classify train` writes; cross-validation trains per fold instead).
pub fn train_on_all(
    set: &LabelledSet,
    kind: FeatureKind,
    k: usize,
    mlp: &MlpConfig,
    progress: &mut dyn Progress,
) -> Result<(Vocabulary, Mlp, TrainReport)> {
    progress.start(&format!("vocabulary (K = {k})"), 1);
    let vocabulary = Vocabulary::train(&set.features, k, mlp.seed)?;
    progress.finish();
    let dim = kind.len(k);
    let mut rows = vec![0f32; set.labels.len() * dim];
    let mut words = Vec::new();
    progress.start("histograms", set.labels.len() as u64);
    for (f, row) in set.features.iter().zip(rows.chunks_exact_mut(dim)) {
        vocabulary.assign(f, &mut words);
        kind.fill(k, set.platform_box, &f.points, &words, row);
        progress.advance(1);
    }
    progress.finish();
    progress.start("MLP", 1);
    let (net, report) = train_mlp(&rows, dim, &set.labels, set.classes.len(), mlp)?;
    progress.finish();
    Ok((vocabulary, net, report))
}

/// One classified frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// Index into the model's classes.
    pub class: usize,
    /// Its softmax probability.
    pub probability: f32,
    pub keypoints: usize,
}

/// Classifies frames of the model's camera. Every buffer (the frame's Mat,
/// keypoints, descriptors, words, feature vector, activations) is made here
/// and reused; what OpenCV's SIFT allocates inside itself is its own.
pub struct Classifier {
    model: ClassifierModel,
    sift: SiftExtractor,
    features: ImageFeatures,
    words: Vec<u16>,
    vector: Vec<f32>,
    scratch: MlpScratch,
}

impl Classifier {
    /// Err when `camera` is not the one the model was trained for.
    pub fn new(model: ClassifierModel, camera: &CameraModel) -> Result<Self> {
        model.info.check_camera(camera)?;
        let sift = SiftExtractor::new(model.info.sift, camera.width, camera.height)?;
        let room = capacity(&model.info.sift);
        let features = ImageFeatures {
            points: Vec::with_capacity(room),
            descriptors: Vec::with_capacity(room * super::features::DESCRIPTOR_LEN),
        };
        let vector = vec![0.0; model.mlp.inputs()];
        let scratch = model.mlp.scratch();
        Ok(Classifier { sift, features, words: Vec::with_capacity(room), vector, scratch, model })
    }

    pub fn model(&self) -> &ClassifierModel {
        &self.model
    }

    pub fn class_name(&self, class: usize) -> &str {
        &self.model.info.classes[class]
    }

    /// Classify one 8-bit gray frame of the camera's size.
    pub fn classify(&mut self, gray: &[u8]) -> Result<Verdict> {
        let keypoints = self.sift.extract_into(gray, &mut self.features)?;
        self.model.vocabulary.assign(&self.features, &mut self.words);
        let info = &self.model.info;
        info.features.fill(info.k, info.platform_box_px, &self.features.points, &self.words, &mut self.vector);
        let (class, probability) = self.model.mlp.predict(&self.vector, &mut self.scratch);
        Ok(Verdict { class, probability, keypoints })
    }
}

/// Keypoints to make room for: the cap and the ties SIFT keeps at it, or a
/// generous count when uncapped (the vectors grow once if a frame has more).
fn capacity(sift: &SiftConfig) -> usize {
    if sift.max_keypoints > 0 {
        sift.max_keypoints + 64
    } else {
        8192
    }
}
