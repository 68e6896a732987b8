//! Tests of the procedural textures.

use super::*;

#[test]
fn noise_is_deterministic_and_bounded() {
    let mut lo = f32::MAX;
    let mut hi = f32::MIN;
    for i in 0..2000 {
        let (x, y) = (i as f32 * 0.137, i as f32 * 0.071 - 3.0);
        let a = fbm(x, y, 5, 7);
        assert_eq!(a, fbm(x, y, 5, 7));
        lo = lo.min(a);
        hi = hi.max(a);
    }
    assert!(lo > -2.0 && hi < 2.0 && hi - lo > 0.8, "fbm range {lo}..{hi}");
}

#[test]
fn platform_texture_has_contrast_everywhere() {
    let t = platform_texture(0.2, 0.1, 0.001, 3, 1.0);
    assert_eq!((t.width, t.height), (200, 100));
    // every 20x20 mm block has real contrast (features for FAST/LK)
    for by in 0..5 {
        for bx in 0..10 {
            let mut v: Vec<u8> = Vec::new();
            for j in by * 20..by * 20 + 20 {
                for i in bx * 20..bx * 20 + 20 {
                    v.push(t.data[j * t.width + i]);
                }
            }
            let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
            let sd = (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
            assert!(sd > 4.0, "block ({bx},{by}) is flat: sd {sd}");
        }
    }
}
