//! Stratified splits and the scores of a classifier.

use rand::rngs::SmallRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::Serialize;

/// The rows of each label, in row order.
fn by_label(labels: &[u32]) -> Vec<Vec<usize>> {
    let classes = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    let mut per = vec![Vec::new(); classes];
    for (i, &l) in labels.iter().enumerate() {
        per[l as usize].push(i);
    }
    per
}

/// Stratified k-fold: each class's rows, shuffled with `seed`, are dealt to
/// the folds in turn (the first fold of a class continuing where the
/// previous class stopped, so fold sizes differ by one at most). Returns
/// each row's fold. The same labels and seed give the same folds, whatever
/// model is trained on them.
pub fn stratified_folds(labels: &[u32], folds: usize, seed: u64) -> Vec<usize> {
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut fold_of = vec![0; labels.len()];
    let mut next = 0;
    for mut rows in by_label(labels) {
        rows.shuffle(&mut rng);
        for r in rows {
            fold_of[r] = next % folds.max(1);
            next += 1;
        }
    }
    fold_of
}

/// Hold out `fraction` of each class's rows (rounded; at least one row of
/// each class stays in training). Returns (training, held out), each in
/// row order.
pub fn stratified_split(labels: &[u32], fraction: f64, rng: &mut SmallRng) -> (Vec<usize>, Vec<usize>) {
    let (mut train, mut held) = (Vec::new(), Vec::new());
    for mut rows in by_label(labels) {
        rows.shuffle(rng);
        let k = ((rows.len() as f64 * fraction).round() as usize).min(rows.len().saturating_sub(1));
        held.extend_from_slice(&rows[..k]);
        train.extend_from_slice(&rows[k..]);
    }
    train.sort_unstable();
    held.sort_unstable();
    (train, held)
}

/// The scores of predictions against the truth.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Scores {
    pub accuracy: f64,
    /// Mean over the classes of F1 = 2·precision·recall / (precision + recall),
    /// 0 for a class never predicted right.
    pub macro_f1: f64,
    /// `confusion[truth][predicted]`, counts.
    pub confusion: Vec<Vec<u32>>,
}

impl Scores {
    pub fn new(truth: &[u32], predicted: &[u32], classes: usize) -> Self {
        let mut confusion = vec![vec![0u32; classes]; classes];
        for (&t, &p) in truth.iter().zip(predicted) {
            confusion[t as usize][p as usize] += 1;
        }
        let right: u32 = (0..classes).map(|c| confusion[c][c]).sum();
        let mut f1_sum = 0.0;
        let mut present = 0;
        for c in 0..classes {
            let actual: u32 = confusion[c].iter().sum();
            let said: u32 = confusion.iter().map(|row| row[c]).sum();
            if actual == 0 && said == 0 {
                continue;
            }
            present += 1;
            let tp = confusion[c][c] as f64;
            if tp > 0.0 {
                let (precision, recall) = (tp / said as f64, tp / actual as f64);
                f1_sum += 2.0 * precision * recall / (precision + recall);
            }
        }
        Scores {
            accuracy: right as f64 / truth.len().max(1) as f64,
            macro_f1: if present > 0 { f1_sum / present as f64 } else { 0.0 },
            confusion,
        }
    }
}
