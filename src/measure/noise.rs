//! The sensor's noise, measured at commissioning: from the spread of each
//! pixel over frames of the still platform when there are several, else
//! estimated from the one image.

/// Pixels whose mean is this close to 0 or 255 are clipped: their spread
/// says nothing of the noise.
const CLIP_MARGIN: f64 = 8.0;

/// One frame's noise σ (gray levels) from `frames` of the still platform
/// (same size, same exposure): the per-pixel sample variance, averaged
/// over the pixels that are not clipped. None with fewer than 2 frames or
/// no such pixel.
pub fn temporal_sigma(frames: &[&[u8]]) -> Option<f64> {
    let n = frames.len();
    if n < 2 || frames.iter().any(|f| f.len() != frames[0].len()) {
        return None;
    }
    let (mut sum_var, mut pixels) = (0.0, 0usize);
    for i in 0..frames[0].len() {
        let (mut s, mut s2) = (0.0, 0.0);
        for f in frames {
            let v = f[i] as f64;
            s += v;
            s2 += v * v;
        }
        let mean = s / n as f64;
        if !(CLIP_MARGIN..=255.0 - CLIP_MARGIN).contains(&mean) {
            continue;
        }
        sum_var += (s2 - s * mean) / (n - 1) as f64;
        pixels += 1;
    }
    (pixels > 0).then(|| (sum_var / pixels as f64).max(0.0).sqrt())
}

/// One image's noise σ (gray levels), estimated without a second frame:
/// Immerkær's operator (the difference of two Laplacians, blind to
/// brightness ramps) has 6σ of white noise at every pixel; its median
/// absolute value over the unclipped pixels, scaled as for a Gaussian, is
/// σ. Texture adds to the operator's output, so on a textured image this
/// errs high (a pessimistic bound), never low.
pub fn single_image_sigma(img: &[u8], width: usize, height: usize) -> Option<f64> {
    if width < 3 || height < 3 || img.len() != width * height {
        return None;
    }
    let mut a = Vec::with_capacity((width - 2) * (height - 2));
    for y in 1..height - 1 {
        for x in 1..width - 1 {
            let p = |dx: isize, dy: isize| img[(y as isize + dy) as usize * width + (x as isize + dx) as usize] as f64;
            let c = p(0, 0);
            if !(CLIP_MARGIN..=255.0 - CLIP_MARGIN).contains(&c) {
                continue;
            }
            let corners = p(-1, -1) + p(1, -1) + p(-1, 1) + p(1, 1);
            let edges = p(0, -1) + p(-1, 0) + p(1, 0) + p(0, 1);
            a.push((corners - 2.0 * edges + 4.0 * c).abs());
        }
    }
    if a.is_empty() {
        return None;
    }
    let mid = a.len() / 2;
    let median = *a.select_nth_unstable_by(mid, |x, y| x.total_cmp(y)).1;
    // median |N(0, s²)| = 0.6745 s, and s = 6σ.
    Some(median / 0.6745 / 6.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::SmallRng;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A smooth brightness ramp with Gaussian noise σ, rounded as a sensor does.
    fn noisy(sigma: f64, seed: u64, w: usize, h: usize) -> Vec<u8> {
        let mut rng = SmallRng::seed_from_u64(seed);
        let n = Normal::new(0.0, sigma).unwrap();
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                (60.0 + 0.2 * x + 0.1 * y + n.sample(&mut rng)).round().clamp(0.0, 255.0) as u8
            })
            .collect()
    }

    #[test]
    fn the_spread_over_frames_is_the_noise() {
        let frames: Vec<Vec<u8>> = (0..8).map(|s| noisy(3.0, s, 200, 150)).collect();
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let s = temporal_sigma(&refs).unwrap();
        // σ 3 and the rounding's 1/12 gray level².
        let expect = (9.0f64 + 1.0 / 12.0).sqrt();
        assert!((s / expect - 1.0).abs() < 0.02, "{s} vs {expect}");
        assert_eq!(temporal_sigma(&refs[..1]), None);
    }

    #[test]
    fn one_image_gives_the_noise_of_a_flat_scene() {
        let img = noisy(2.0, 3, 300, 200);
        let s = single_image_sigma(&img, 300, 200).unwrap();
        let expect = (4.0f64 + 1.0 / 12.0).sqrt();
        assert!((s / expect - 1.0).abs() < 0.05, "{s} vs {expect}");
    }
}
