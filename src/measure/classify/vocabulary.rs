//! The visual vocabulary: K-means (OpenCV's `kmeans`, k-means++ seeding) over
//! SIFT descriptors of the training images, and each descriptor's nearest
//! word.

use super::features::{ImageFeatures, DESCRIPTOR_LEN};
use super::{cv, ClassifyError, Result};
use opencv::core::{self, Mat, TermCriteria};
use opencv::prelude::*;
use rand::rngs::SmallRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;

/// K-means runs on at most this many descriptors, drawn evenly from the
/// training images: enough for 120 words, and it keeps K-means to seconds.
pub const VOCABULARY_SAMPLES: usize = 20_000;
/// K-means iterations at most (it stops earlier when the centres settle).
pub const KMEANS_ITERATIONS: i32 = 50;

/// K words, each a 128-float centre.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    /// `k * DESCRIPTOR_LEN` floats, word by word.
    pub centres: Vec<f32>,
    /// Squared norm of each centre (for the nearest-word search).
    norms: Vec<f32>,
}

impl Vocabulary {
    pub fn from_centres(centres: Vec<f32>) -> Result<Self> {
        if centres.is_empty() || !centres.len().is_multiple_of(DESCRIPTOR_LEN) {
            return Err(ClassifyError::Invalid(format!(
                "a vocabulary is K x {DESCRIPTOR_LEN} floats, got {}",
                centres.len()
            )));
        }
        let norms = centres.chunks_exact(DESCRIPTOR_LEN).map(|c| c.iter().map(|v| v * v).sum()).collect();
        Ok(Vocabulary { centres, norms })
    }

    pub fn k(&self) -> usize {
        self.norms.len()
    }

    /// K-means with `k` words over descriptors of `images` (at most
    /// [`VOCABULARY_SAMPLES`], drawn with `seed`). OpenCV's own random
    /// generator is seeded from `seed` too, so the same call gives the same
    /// words.
    pub fn train<'a>(images: impl IntoIterator<Item = &'a ImageFeatures>, k: usize, seed: u64) -> Result<Self> {
        let images: Vec<&ImageFeatures> = images.into_iter().collect();
        let mut all: Vec<(u32, u32)> =
            images.iter().enumerate().flat_map(|(i, f)| (0..f.len() as u32).map(move |j| (i as u32, j))).collect();
        if all.len() < k {
            return Err(ClassifyError::Invalid(format!(
                "{} descriptors in the training images: too few for {k} visual words",
                all.len()
            )));
        }
        let mut rng = SmallRng::seed_from_u64(seed);
        if all.len() > VOCABULARY_SAMPLES {
            all.shuffle(&mut rng);
            all.truncate(VOCABULARY_SAMPLES);
            all.sort_unstable();
        }
        let mut data = Mat::new_rows_cols_with_default(
            all.len() as i32,
            DESCRIPTOR_LEN as i32,
            core::CV_32FC1,
            core::Scalar::all(0.0),
        )
        .map_err(cv("K-means data"))?;
        {
            let d: &mut [f32] = data.data_typed_mut().map_err(cv("K-means data"))?;
            for (row, &(i, j)) in d.chunks_exact_mut(DESCRIPTOR_LEN).zip(&all) {
                for (o, &v) in row.iter_mut().zip(images[i as usize].descriptor(j as usize)) {
                    *o = v as f32;
                }
            }
        }
        core::set_rng_seed(seed as i32).map_err(cv("setRNGSeed"))?;
        let mut labels = Mat::default();
        let mut centres = Mat::default();
        let criteria = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, KMEANS_ITERATIONS, 1e-3)
            .map_err(cv("TermCriteria"))?;
        core::kmeans(&data, k as i32, &mut labels, criteria, 1, core::KMEANS_PP_CENTERS, &mut centres)
            .map_err(cv("kmeans"))?;
        let c: &[f32] = centres.data_typed().map_err(cv("K-means centres"))?;
        Vocabulary::from_centres(c.to_vec())
    }

    /// The word nearest to a descriptor (Euclidean).
    pub fn word_of(&self, descriptor: &[u8]) -> usize {
        let mut d = [0f32; DESCRIPTOR_LEN];
        for (o, &v) in d.iter_mut().zip(descriptor) {
            *o = v as f32;
        }
        let mut best = (f32::INFINITY, 0usize);
        for (w, (c, &norm)) in self.centres.chunks_exact(DESCRIPTOR_LEN).zip(&self.norms).enumerate() {
            // |d - c|² = |d|² - 2 d·c + |c|², and |d|² is the same for every word
            let dist = norm - 2.0 * dot(&d, c);
            if dist < best.0 {
                best = (dist, w);
            }
        }
        best.1
    }

    /// The word of every descriptor of `features`, into `words` (cleared first).
    pub fn assign(&self, features: &ImageFeatures, words: &mut Vec<u16>) {
        words.clear();
        words.extend((0..features.len()).map(|i| self.word_of(features.descriptor(i)) as u16));
    }
}

/// A dot product of 128 floats in eight independent sums (the compiler
/// vectorises these; one running sum would not be).
#[inline]
fn dot(a: &[f32; DESCRIPTOR_LEN], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum()
}
