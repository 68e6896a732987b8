//! Training the study's MLP with candle: dense layers (70-140-280-540-21
//! for the bag of words; the input is the feature vector's length), ReLU,
//! an L2 penalty on the hidden layers' kernels, softmax cross-entropy, Adam,
//! and early stopping on a validation split.
//!
//! Adam is candle's `AdamW` with its weight decay at 0: the study's
//! regulariser is an L2 term in the loss (Keras' `kernel_regularizer`),
//! which Adam then scales per weight; decoupled weight decay would be a
//! different method. Weights start from Glorot-uniform (Keras' default),
//! biases at 0, drawn from `seed`, and the mini-batches are shuffled from
//! the same seed, so one seed gives one network.

use super::folds::stratified_split;
use super::histogram::Standardizer;
use super::mlp::{Dense, Mlp};
use super::{ClassifyError, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::rngs::SmallRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// The training settings; the defaults are the study's network trained as
/// scikit-learn's and Keras' defaults train it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MlpConfig {
    /// Hidden layer widths.
    pub hidden: Vec<usize>,
    /// λ of the L2 term λ·Σ‖W‖² over the hidden layers' kernels.
    pub l2: f64,
    pub learning_rate: f64,
    pub batch_size: usize,
    pub max_epochs: usize,
    /// Stop after this many epochs without a lower validation loss (and
    /// keep the weights of the best epoch).
    pub patience: usize,
    /// Share of the training rows held out (per class) for early stopping.
    pub validation_fraction: f64,
    pub seed: u64,
    /// Probability of zeroing each hidden unit in a training step (inverted
    /// dropout, masks drawn from `seed`); 0 trains without dropout.
    pub dropout: f64,
    /// How the learning rate moves over the epochs.
    pub schedule: LrSchedule,
    /// A floor on the input standardisation's deviation, as a share of the
    /// mean deviation over all features (0: none). A histogram bin that is
    /// non-zero in a handful of images has a tiny deviation, and dividing by
    /// it turns those images' counts into huge inputs the network memorises.
    pub std_floor: f64,
}

/// The learning rate over the epochs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// `learning_rate` throughout (Keras' and scikit-learn's default).
    Constant,
    /// From `learning_rate` down to 0 at `max_epochs` along half a cosine.
    Cosine,
}

impl std::str::FromStr for LrSchedule {
    type Err = ClassifyError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "constant" => Ok(LrSchedule::Constant),
            "cosine" => Ok(LrSchedule::Cosine),
            _ => Err(ClassifyError::Invalid(format!("learning-rate schedule '{s}': use constant or cosine"))),
        }
    }
}

impl LrSchedule {
    /// The rate for `epoch` (1-based) of `max_epochs`.
    pub fn rate(self, base: f64, epoch: usize, max_epochs: usize) -> f64 {
        match self {
            LrSchedule::Constant => base,
            LrSchedule::Cosine => {
                let progress = (epoch - 1) as f64 / max_epochs.max(1) as f64;
                base * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

impl Default for MlpConfig {
    fn default() -> Self {
        MlpConfig {
            hidden: vec![140, 280, 540],
            l2: 1e-4,
            learning_rate: 1e-3,
            batch_size: 200,
            max_epochs: 200,
            patience: 10,
            validation_fraction: 0.1,
            seed: 1,
            dropout: 0.0,
            schedule: LrSchedule::Constant,
            std_floor: 0.0,
        }
    }
}

/// How a training run went.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub epochs: usize,
    pub best_epoch: usize,
    /// Cross-entropy on the validation rows at the best epoch; None when
    /// there were too few rows to hold any out (then every epoch is trained).
    pub best_validation_loss: Option<f64>,
    pub final_training_loss: f64,
    pub training_rows: usize,
    pub validation_rows: usize,
}

/// The network's weights and biases as candle variables (weight `out × in`).
pub struct Network {
    pub weights: Vec<Var>,
    pub biases: Vec<Var>,
}

impl Network {
    /// Glorot-uniform weights, zero biases; `widths` input first.
    pub fn init(widths: &[usize], dtype: DType, rng: &mut SmallRng) -> Result<Self> {
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for w in widths.windows(2) {
            let (fan_in, fan_out) = (w[0], w[1]);
            let limit = (6.0 / (fan_in + fan_out) as f64).sqrt();
            let v: Vec<f64> = (0..fan_in * fan_out).map(|_| rng.gen_range(-limit..limit)).collect();
            let t = Tensor::from_vec(v, (fan_out, fan_in), &Device::Cpu)?.to_dtype(dtype)?;
            weights.push(Var::from_tensor(&t)?);
            biases.push(Var::from_tensor(&Tensor::zeros(fan_out, dtype, &Device::Cpu)?)?);
        }
        Ok(Network { weights, biases })
    }

    pub fn vars(&self) -> Vec<Var> {
        self.weights.iter().chain(&self.biases).cloned().collect()
    }

    /// Logits of the rows of `x` (`n × inputs`).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_dropping(x, None)
    }

    /// Logits, with each hidden unit zeroed with probability p and the rest
    /// scaled by 1/(1 − p) when `dropout` is (rng, p); as [`Self::forward`]
    /// without it.
    fn forward_dropping(&self, x: &Tensor, mut dropout: Option<(&mut SmallRng, f64)>) -> Result<Tensor> {
        let last = self.weights.len() - 1;
        let mut h = x.clone();
        for (i, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            h = h.matmul(&w.as_tensor().t()?)?.broadcast_add(b.as_tensor())?;
            if i < last {
                h = h.relu()?;
                if let Some((rng, p)) = dropout.as_mut() {
                    let keep = (1.0 / (1.0 - *p)) as f32;
                    let mask: Vec<f32> =
                        (0..h.elem_count()).map(|_| if rng.gen_bool(*p) { 0.0 } else { keep }).collect();
                    let mask = Tensor::from_vec(mask, h.shape(), &Device::Cpu)?.to_dtype(h.dtype())?;
                    h = (h * mask)?;
                }
            }
        }
        Ok(h)
    }

    /// The training loss: mean softmax cross-entropy of the logits against
    /// `labels` (u32), plus `l2`·Σ‖W‖² over every kernel but the output's.
    pub fn loss(&self, x: &Tensor, labels: &Tensor, l2: f64) -> Result<Tensor> {
        self.loss_dropping(x, labels, l2, None)
    }

    fn loss_dropping(
        &self,
        x: &Tensor,
        labels: &Tensor,
        l2: f64,
        dropout: Option<(&mut SmallRng, f64)>,
    ) -> Result<Tensor> {
        let ce = candle_nn::loss::cross_entropy(&self.forward_dropping(x, dropout)?, labels)?;
        if l2 == 0.0 || self.weights.len() < 2 {
            return Ok(ce);
        }
        let mut penalty = self.weights[0].as_tensor().sqr()?.sum_all()?;
        for w in &self.weights[1..self.weights.len() - 1] {
            penalty = (penalty + w.as_tensor().sqr()?.sum_all()?)?;
        }
        Ok((ce + (penalty * l2)?)?)
    }

    /// The weights as plain floats, for [`Mlp`].
    pub fn to_mlp(&self, scaler: Standardizer) -> Result<Mlp> {
        let mut layers = Vec::new();
        for (w, b) in self.weights.iter().zip(&self.biases) {
            let (outputs, inputs) = w.as_tensor().dims2()?;
            let weight = w.as_tensor().to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let bias = b.as_tensor().to_dtype(DType::F32)?.to_vec1::<f32>()?;
            layers.push(Dense { inputs, outputs, weight, bias });
        }
        Mlp::new(scaler, layers)
    }

    fn snapshot(&self) -> Vec<Tensor> {
        self.weights
            .iter()
            .chain(&self.biases)
            .map(|v| v.as_tensor().copy())
            .collect::<std::result::Result<_, _>>()
            .expect("a copy of a CPU tensor")
    }

    fn restore(&self, saved: &[Tensor]) -> Result<()> {
        for (v, t) in self.weights.iter().chain(&self.biases).zip(saved) {
            v.set(t)?;
        }
        Ok(())
    }
}

/// Train on `rows` (`labels.len()` rows of `dim` features, unstandardised)
/// for `classes` classes. The standardisation is fitted on these rows and
/// becomes part of the returned network.
pub fn train_mlp(
    rows: &[f32],
    dim: usize,
    labels: &[u32],
    classes: usize,
    cfg: &MlpConfig,
) -> Result<(Mlp, TrainReport)> {
    let n = labels.len();
    if n == 0 || rows.len() != n * dim {
        return Err(ClassifyError::Invalid(format!("{} feature values for {n} rows of {dim}", rows.len())));
    }
    if let Some(&bad) = labels.iter().find(|&&l| l as usize >= classes) {
        return Err(ClassifyError::Invalid(format!("label {bad} of {classes} classes")));
    }
    if !(0.0..1.0).contains(&cfg.dropout) {
        return Err(ClassifyError::Invalid(format!("dropout {}: a probability in [0, 1)", cfg.dropout)));
    }
    let scaler = Standardizer::fit_with_floor(rows, dim, cfg.std_floor);
    let x_all = scaler.apply_all(rows);
    let mut rng = SmallRng::seed_from_u64(cfg.seed);
    let (train_idx, val_idx) = stratified_split(labels, cfg.validation_fraction, &mut rng);

    let gather = |idx: &[usize]| -> Result<(Tensor, Tensor)> {
        let mut x = Vec::with_capacity(idx.len() * dim);
        for &i in idx {
            x.extend_from_slice(&x_all[i * dim..(i + 1) * dim]);
        }
        let y: Vec<u32> = idx.iter().map(|&i| labels[i]).collect();
        Ok((Tensor::from_vec(x, (idx.len(), dim), &Device::Cpu)?, Tensor::from_vec(y, idx.len(), &Device::Cpu)?))
    };
    let (x_train, y_train) = gather(&train_idx)?;
    let val = if val_idx.is_empty() { None } else { Some(gather(&val_idx)?) };

    let widths: Vec<usize> =
        std::iter::once(dim).chain(cfg.hidden.iter().copied()).chain(std::iter::once(classes)).collect();
    let net = Network::init(&widths, DType::F32, &mut rng)?;
    let params = ParamsAdamW { lr: cfg.learning_rate, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 };
    let mut opt = AdamW::new(net.vars(), params)?;

    let batch = cfg.batch_size.clamp(1, train_idx.len());
    let mut order: Vec<u32> = (0..train_idx.len() as u32).collect();
    let mut report =
        TrainReport { training_rows: train_idx.len(), validation_rows: val_idx.len(), ..TrainReport::default() };
    let mut best: Option<(f64, Vec<Tensor>)> = None;
    let mut since_best = 0;
    for epoch in 1..=cfg.max_epochs.max(1) {
        opt.set_learning_rate(cfg.schedule.rate(cfg.learning_rate, epoch, cfg.max_epochs));
        order.shuffle(&mut rng);
        let (mut sum, mut seen) = (0.0, 0usize);
        for chunk in order.chunks(batch) {
            let idx = Tensor::from_slice(chunk, chunk.len(), &Device::Cpu)?;
            let dropout = (cfg.dropout > 0.0).then_some((&mut rng, cfg.dropout));
            let loss =
                net.loss_dropping(&x_train.index_select(&idx, 0)?, &y_train.index_select(&idx, 0)?, cfg.l2, dropout)?;
            opt.backward_step(&loss)?;
            sum += loss.to_scalar::<f32>()? as f64 * chunk.len() as f64;
            seen += chunk.len();
        }
        report.epochs = epoch;
        report.final_training_loss = sum / seen as f64;
        if !report.final_training_loss.is_finite() {
            return Err(ClassifyError::Invalid(format!(
                "the training loss diverged (epoch {epoch}): lower the learning rate"
            )));
        }
        let Some((xv, yv)) = &val else {
            report.best_epoch = epoch;
            continue;
        };
        let v = candle_nn::loss::cross_entropy(&net.forward(xv)?, yv)?.to_scalar::<f32>()? as f64;
        if best.as_ref().is_none_or(|(b, _)| v < *b - 1e-4) {
            best = Some((v, net.snapshot()));
            report.best_epoch = epoch;
            report.best_validation_loss = Some(v);
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= cfg.patience {
                break;
            }
        }
    }
    if let Some((_, saved)) = &best {
        net.restore(saved)?;
    }
    Ok((net.to_mlp(scaler)?, report))
}
