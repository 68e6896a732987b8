//! The MLP's forward pass over its saved weights: dense layers with ReLU
//! between them and logits out, in buffers allocated once
//! ([`MlpScratch`]). This is what classifies at run time; the trainer
//! ([`super::mlp_train`]) is tested to give the same outputs.

use super::histogram::Standardizer;
use super::{ClassifyError, Result};

/// One dense layer: `y = W x + b`, W row-major `outputs × inputs`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// The network: standardisation of the input, then the layers (ReLU after
/// every layer but the last).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub scaler: Standardizer,
    pub layers: Vec<Dense>,
}

/// The activations of one forward pass, sized for one network.
#[derive(Debug, Clone)]
pub struct MlpScratch {
    input: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
}

impl Mlp {
    /// Check that the layers chain (each one's outputs are the next one's
    /// inputs, the weights have their sizes) and the scaler fits the input.
    pub fn new(scaler: Standardizer, layers: Vec<Dense>) -> Result<Self> {
        if layers.is_empty() {
            return Err(ClassifyError::Invalid("an MLP has at least one layer".into()));
        }
        if scaler.dim() != layers[0].inputs {
            return Err(ClassifyError::Invalid(format!(
                "the standardisation has {} features, the first layer {} inputs",
                scaler.dim(),
                layers[0].inputs
            )));
        }
        for (i, l) in layers.iter().enumerate() {
            if l.weight.len() != l.inputs * l.outputs || l.bias.len() != l.outputs {
                return Err(ClassifyError::Invalid(format!(
                    "layer {i}: {} weights and {} biases for {}x{}",
                    l.weight.len(),
                    l.bias.len(),
                    l.outputs,
                    l.inputs
                )));
            }
            if i > 0 && layers[i - 1].outputs != l.inputs {
                return Err(ClassifyError::Invalid(format!(
                    "layer {i} takes {} inputs but layer {} gives {}",
                    l.inputs,
                    i - 1,
                    layers[i - 1].outputs
                )));
            }
        }
        Ok(Mlp { scaler, layers })
    }

    pub fn inputs(&self) -> usize {
        self.layers[0].inputs
    }
    pub fn classes(&self) -> usize {
        self.layers.last().expect("checked in new").outputs
    }
    /// Layer widths, input first: 70-140-280-540-21 for the study's.
    pub fn widths(&self) -> Vec<usize> {
        std::iter::once(self.inputs()).chain(self.layers.iter().map(|l| l.outputs)).collect()
    }

    pub fn scratch(&self) -> MlpScratch {
        let widest = self.layers.iter().map(|l| l.outputs).max().unwrap_or(0);
        MlpScratch { input: vec![0.0; self.inputs()], a: vec![0.0; widest], b: vec![0.0; widest] }
    }

    /// The logits of one (unstandardised) feature vector; allocates nothing.
    pub fn logits<'s>(&self, x: &[f32], s: &'s mut MlpScratch) -> &'s [f32] {
        s.input.copy_from_slice(&x[..self.inputs()]);
        self.scaler.apply(&mut s.input);
        let last = self.layers.len() - 1;
        let MlpScratch { input, a, b } = s;
        // layer i reads the previous layer's buffer and writes `a` (i even) or `b` (i odd)
        for (i, l) in self.layers.iter().enumerate() {
            let (src, dst): (&[f32], &mut [f32]) = match i {
                0 => (input, a),
                _ if i % 2 == 1 => (a, b),
                _ => (b, a),
            };
            for (o, (row, &bias)) in dst[..l.outputs].iter_mut().zip(l.weight.chunks_exact(l.inputs).zip(&l.bias)) {
                let v = bias + dot(row, &src[..l.inputs]);
                *o = if i < last { v.max(0.0) } else { v };
            }
        }
        let out = if last.is_multiple_of(2) { a } else { b };
        &out[..self.classes()]
    }

    /// The most probable class and its softmax probability.
    pub fn predict(&self, x: &[f32], s: &mut MlpScratch) -> (usize, f32) {
        let z = self.logits(x, s);
        let (best, &max) = z.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).expect("at least one class");
        let sum: f32 = z.iter().map(|v| (v - max).exp()).sum();
        (best, 1.0 / sum)
    }
}

/// Dot product in eight independent sums (vectorised by the compiler).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}
