//! A trained classifier's directory (`tiltcam classify train --out DIR`):
//!
//! ```text
//! DIR/
//!   model.json           what the model is and what it was trained on (below)
//!   vocabulary.yml       the K visual words: OpenCV FileStorage YAML, one
//!                        K x 128 CV_32F matrix named "vocabulary"
//!   weights.safetensors  the MLP (safetensors, little-endian f32):
//!                        input.mean, input.inv_std   [inputs]  (x' = (x - mean) * inv_std)
//!                        layerN.weight               [outputs, inputs]
//!                        layerN.bias                 [outputs]
//!                        for N = 0, 1, …; ReLU after every layer but the last,
//!                        whose outputs are the logits of `classes`, in order
//! ```
//!
//! model.json holds `format` ([`FORMAT`]), `classes`, `features` (kind and
//! grid), `k`, `sift` (the SIFT parameters, keypoint cap included),
//! `platform_box_px` (x0, y0, x1, y1 of the platform in the reference
//! image, which the grid divides), `mlp` (layer widths, training settings
//! and how the training went), and the identity of what it was trained on:
//! `dataset` (directory, image count, SHA-256 of truth.csv and of the
//! reference image) and `camera` (its model from camera.yaml and the file's
//! SHA-256). A model classifies frames of that camera only
//! ([`ModelInfo::check_camera`]).

use super::classifier::ClassifierModel;
use super::features::{SiftConfig, DESCRIPTOR_LEN};
use super::histogram::{FeatureKind, Standardizer};
use super::mlp::{Dense, Mlp};
use super::mlp_train::{MlpConfig, TrainReport};
use super::vocabulary::Vocabulary;
use super::{cv, ClassifyError, Result};
use crate::camera::CameraModel;
use crate::dataset::{Dataset, CAMERA_FILE, TRUTH_FILE};
use candle_core::{Device, Tensor};
use opencv::core::{FileStorage, FileStorage_Mode, Mat};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::Path;

/// model.json's `format`.
pub const FORMAT: &str = "tiltcam-classifier 1";
pub const INFO_FILE: &str = "model.json";
pub const VOCABULARY_FILE: &str = "vocabulary.yml";
pub const WEIGHTS_FILE: &str = "weights.safetensors";

/// The dataset a model was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetIdentity {
    pub path: String,
    pub images: usize,
    /// SHA-256 of truth.csv (hex); None when the set has none.
    pub truth_sha256: Option<String>,
    pub reference_image_sha256: String,
}

/// The camera a model was trained for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraIdentity {
    pub model: CameraModel,
    pub camera_yaml_sha256: String,
}

/// The MLP's shape and training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpInfo {
    pub widths: Vec<usize>,
    pub config: MlpConfig,
    pub report: TrainReport,
}

/// model.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub format: String,
    pub classes: Vec<String>,
    pub features: FeatureKind,
    pub k: usize,
    pub sift: SiftConfig,
    pub platform_box_px: [f32; 4],
    pub mlp: MlpInfo,
    pub dataset: DatasetIdentity,
    pub camera: CameraIdentity,
    /// The tiltcam that trained it.
    pub trained_by: String,
}

fn sha256_file(path: &Path) -> Result<String> {
    let bytes =
        std::fs::read(path).map_err(|e| ClassifyError::file(path, format!("cannot read it to identify it: {e}")))?;
    Ok(Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect())
}

/// The identity of a dataset and of its camera.
pub fn identify(ds: &Dataset) -> Result<(DatasetIdentity, CameraIdentity)> {
    let truth = ds.dir.join(TRUTH_FILE);
    let dataset = DatasetIdentity {
        path: ds.dir.display().to_string(),
        images: ds.len(),
        truth_sha256: if ds.has_truth { Some(sha256_file(&truth)?) } else { None },
        reference_image_sha256: sha256_file(&ds.reference_image_path())?,
    };
    let camera = CameraIdentity { model: ds.camera, camera_yaml_sha256: sha256_file(&ds.dir.join(CAMERA_FILE))? };
    Ok((dataset, camera))
}

impl ModelInfo {
    /// Err naming the first field where `camera` differs from the camera the
    /// model was trained for (size exactly; intrinsics and distortion to 1e-6).
    pub fn check_camera(&self, camera: &CameraModel) -> Result<()> {
        let t = &self.camera.model;
        if (t.width, t.height) != (camera.width, camera.height) {
            return Err(ClassifyError::Invalid(format!(
                "the model was trained on {}x{} images, this camera gives {}x{}: train one for this camera",
                t.width, t.height, camera.width, camera.height
            )));
        }
        let a = [t.fx, t.fy, t.cx, t.cy, t.dist[0], t.dist[1], t.dist[2], t.dist[3], t.dist[4]];
        let b = [
            camera.fx,
            camera.fy,
            camera.cx,
            camera.cy,
            camera.dist[0],
            camera.dist[1],
            camera.dist[2],
            camera.dist[3],
            camera.dist[4],
        ];
        const NAMES: [&str; 9] = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"];
        for i in 0..9 {
            if (a[i] - b[i]).abs() > 1e-6 * a[i].abs().max(1.0) {
                return Err(ClassifyError::Invalid(format!(
                    "camera {}: the model was trained with {}, this camera has {}: train one for this camera",
                    NAMES[i], a[i], b[i]
                )));
            }
        }
        Ok(())
    }
}

/// Write `model` into `dir` (created if needed).
pub fn save(dir: &Path, model: &ClassifierModel) -> Result<()> {
    std::fs::create_dir_all(dir)
        .map_err(|e| ClassifyError::file(dir, format!("cannot create the model directory: {e}")))?;
    let info = serde_json::to_string_pretty(&model.info)
        .map_err(|e| ClassifyError::Invalid(format!("model.json: {e}")))?
        + "\n";
    let p = dir.join(INFO_FILE);
    std::fs::write(&p, info).map_err(|e| ClassifyError::file(&p, format!("cannot write: {e}")))?;

    let p = dir.join(VOCABULARY_FILE);
    let v = &model.vocabulary.centres;
    let m = Mat::new_rows_cols_with_data((v.len() / DESCRIPTOR_LEN) as i32, DESCRIPTOR_LEN as i32, v)
        .map_err(cv("vocabulary Mat"))?;
    let mut fs = FileStorage::new(&p, FileStorage_Mode::WRITE as i32, "").map_err(cv("FileStorage (write)"))?;
    fs.write_mat("vocabulary", &m).map_err(cv("FileStorage write vocabulary"))?;
    fs.release().map_err(cv("FileStorage release"))?;

    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    let t = |v: &[f32], shape: &[usize]| Tensor::from_slice(v, shape, &Device::Cpu);
    let mlp = &model.mlp;
    tensors.insert("input.mean".into(), t(&mlp.scaler.mean, &[mlp.inputs()])?);
    tensors.insert("input.inv_std".into(), t(&mlp.scaler.inv_std, &[mlp.inputs()])?);
    for (i, l) in mlp.layers.iter().enumerate() {
        tensors.insert(format!("layer{i}.weight"), t(&l.weight, &[l.outputs, l.inputs])?);
        tensors.insert(format!("layer{i}.bias"), t(&l.bias, &[l.outputs])?);
    }
    let p = dir.join(WEIGHTS_FILE);
    candle_core::safetensors::save(&tensors, &p)
        .map_err(|e| ClassifyError::file(&p, format!("cannot write the weights: {e}")))?;
    Ok(())
}

/// Read a model directory written by [`save`].
pub fn load(dir: &Path) -> Result<ClassifierModel> {
    let p = dir.join(INFO_FILE);
    let text = std::fs::read_to_string(&p).map_err(|e| {
        ClassifyError::file(
            &p,
            format!("cannot read (is {} a model directory from `tiltcam classify train`?): {e}", dir.display()),
        )
    })?;
    let info: ModelInfo =
        serde_json::from_str(&text).map_err(|e| ClassifyError::file(&p, format!("line {}: {e}", e.line())))?;
    if info.format != FORMAT {
        return Err(ClassifyError::file(&p, format!("format is '{}', this tiltcam reads '{FORMAT}'", info.format)));
    }

    let p = dir.join(VOCABULARY_FILE);
    let fs = FileStorage::new(&p, FileStorage_Mode::READ as i32, "")
        .map_err(|e| ClassifyError::file(&p, format!("cannot open: {e}")))?;
    let m = fs
        .get("vocabulary")
        .and_then(|n| n.mat())
        .map_err(|e| ClassifyError::file(&p, format!("no readable 'vocabulary' matrix: {e}")))?;
    if m.cols() as usize != DESCRIPTOR_LEN || m.rows() as usize != info.k || m.typ() != opencv::core::CV_32FC1 {
        return Err(ClassifyError::file(
            &p,
            format!(
                "'vocabulary' is {}x{} (type {}), model.json says k = {} (K x {DESCRIPTOR_LEN} CV_32F)",
                m.rows(),
                m.cols(),
                m.typ(),
                info.k
            ),
        ));
    }
    let vocabulary = Vocabulary::from_centres(m.data_typed::<f32>().map_err(cv("vocabulary data"))?.to_vec())?;

    let p = dir.join(WEIGHTS_FILE);
    let tensors = candle_core::safetensors::load(&p, &Device::Cpu)
        .map_err(|e| ClassifyError::file(&p, format!("cannot read the weights: {e}")))?;
    let get = |name: &str| -> Result<Vec<f32>> {
        let t = tensors.get(name).ok_or_else(|| ClassifyError::file(&p, format!("no tensor '{name}'")))?;
        t.flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| ClassifyError::file(&p, format!("'{name}': {e} (f32 expected)")))
    };
    let widths = &info.mlp.widths;
    let mut layers = Vec::new();
    for (i, w) in widths.windows(2).enumerate() {
        layers.push(Dense {
            inputs: w[0],
            outputs: w[1],
            weight: get(&format!("layer{i}.weight"))?,
            bias: get(&format!("layer{i}.bias"))?,
        });
    }
    let scaler = Standardizer { mean: get("input.mean")?, inv_std: get("input.inv_std")? };
    let mlp = Mlp::new(scaler, layers)
        .map_err(|e| ClassifyError::file(&p, format!("{e} (model.json's mlp.widths: {widths:?})")))?;
    if mlp.inputs() != info.features.len(info.k) || mlp.classes() != info.classes.len() {
        return Err(ClassifyError::file(&p, format!("the MLP takes {} inputs and gives {} classes; {} with k = {} has {} values and model.json names {} classes", mlp.inputs(), mlp.classes(), info.features, info.k, info.features.len(info.k), info.classes.len())));
    }
    Ok(ClassifierModel { info, vocabulary, mlp })
}
