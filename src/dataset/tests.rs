use super::*;
use crate::source::synthetic::{frame_seed, FrameParams, Renderer, SceneConfig};
use std::path::PathBuf;

/// A fresh scratch directory under the system temp dir, removed on drop.
struct TempDir(PathBuf);
impl TempDir {
    fn new(tag: &str) -> Self {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let p = std::env::temp_dir().join(format!(
            "tiltcam-ds-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn small_opts(seed: u64) -> SynthOptions {
    let c = CameraModel::study();
    let s = 0.25;
    let camera = CameraModel {
        width: 176,
        height: 99,
        fx: c.fx * s,
        fy: c.fy * s,
        cx: (c.cx + 0.5) * s - 0.5,
        cy: (c.cy + 0.5) * s - 0.5,
        dist: c.dist,
    };
    SynthOptions {
        count: Some(1),
        seed,
        camera,
        scene: SceneConfig { texel_m: 0.002, texture_blur_m: 0.0025, ..SceneConfig::default() },
        progress: false,
        ..SynthOptions::default()
    }
}

#[test]
fn classes21_dataset_writes_opens_and_matches_the_renderer() {
    let d = TempDir::new("c21");
    let opts = small_opts(11);
    let sum = write_synthetic_dataset(&d.0, SynthKind::Classes21, &opts).unwrap();
    assert_eq!((sum.images, sum.classes), (21, 21));
    assert!(sum.to_string().contains("21 classes"));
    let ds = Dataset::open(&d.0).unwrap();
    assert!(ds.has_truth);
    assert_eq!(ds.len(), 21);
    assert_eq!(ds.camera, opts.camera);
    assert_eq!(ds.reference.plane_rvec, opts.scene.plane_rvec);
    assert_eq!(ds.reference.platform_extent, Some(opts.scene.platform_extent));
    let classes: Vec<&str> = ds.iter().map(|e| e.truth.as_ref().unwrap().class.as_deref().unwrap()).collect();
    assert_eq!(classes[0], "0");
    assert_eq!(classes[3], "x+3");
    assert_eq!(classes[20], "y+10");
    let r3 = ds.entries[3].truth.as_ref().unwrap();
    assert_eq!((r3.tilt.tilt_x_deg, r3.tilt.tilt_y_deg), (3.0, 0.0));
    assert!(r3.tilt.yaw_deg.abs() <= 0.5);
    // each image is exactly the renderer's output for its row
    let renderer = Renderer::new(&opts.camera, &opts.scene);
    let mut loader = PngLoader::new();
    let mut img = vec![0u8; ds.frame_len()];
    let mut want = vec![0u8; ds.frame_len()];
    for (i, e) in ds.iter().enumerate().step_by(7) {
        let t = e.truth.as_ref().unwrap();
        let num = |k: &str| t.extra(k).unwrap().parse::<f64>().unwrap();
        let p = FrameParams {
            tilt: t.tilt,
            gain: num("gain"),
            offset: num("offset"),
            noise_sigma: num("noise_sigma"),
            noise_seed: frame_seed(11, i as u64),
        };
        renderer.render(&p, &mut want);
        assert_eq!(loader.load_gray(&e.path, &mut img).unwrap(), (176, 99));
        assert!(img == want, "{} differs from its rendering", e.file);
    }
    // the reference image is the level platform, the mean of opts.reference_frames exposures
    let (w, h, refimg) = read_png_gray(&ds.reference_image_path()).unwrap();
    assert_eq!((w, h), (176, 99));
    renderer.render_reference(2.0, 11, opts.reference_frames, &mut want);
    assert!(refimg == want);
    // ... whose noise is σ/√N: against the noise-free level platform
    let mut clean = vec![0u8; want.len()];
    renderer.render(&FrameParams::clean(Default::default()), &mut clean);
    let mut one = vec![0u8; want.len()];
    renderer.render_reference(2.0, 11, 1, &mut one);
    let rms = |a: &[u8]| {
        (a.iter().zip(&clean).map(|(&x, &c)| (x as f64 - c as f64).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
    };
    let (n1, nn) = (rms(&one), rms(&refimg));
    assert!(
        opts.reference_frames >= 4 && nn < 0.5 * n1,
        "one frame σ {n1:.2}, the mean of {} σ {nn:.2}",
        opts.reference_frames
    );
    // a second run into the same directory is refused unless asked for
    let e = write_synthetic_dataset(&d.0, SynthKind::Classes21, &opts).unwrap_err().to_string();
    assert!(e.contains("already holds a dataset"), "{e}");
    let again = SynthOptions { overwrite: true, ..opts };
    assert_eq!(
        write_synthetic_dataset(&d.0, SynthKind::Continuous, &SynthOptions { count: Some(3), ..again }).unwrap().images,
        3
    );
    assert_eq!(Dataset::open(&d.0).unwrap().len(), 3);
    assert_eq!(std::fs::read_dir(d.0.join("images")).unwrap().count(), 4, "old images were not cleared");
}

#[test]
fn continuous_dataset_spreads_tilts_over_the_range() {
    let d = TempDir::new("cont");
    let opts = SynthOptions { count: Some(12), ..small_opts(5) };
    write_synthetic_dataset(&d.0, SynthKind::Continuous, &opts).unwrap();
    let ds = Dataset::open(&d.0).unwrap();
    assert_eq!(ds.len(), 12);
    let tilts: Vec<_> = ds.iter().map(|e| e.truth.as_ref().unwrap().tilt).collect();
    assert!(tilts.iter().all(|t| t.tilt_x_deg.abs() <= 10.0 && t.tilt_y_deg.abs() <= 10.0 && t.yaw_deg.abs() <= 1.0));
    assert!(tilts.iter().any(|t| t.tilt_x_deg > 3.0) && tilts.iter().any(|t| t.tilt_x_deg < -3.0));
    assert!(tilts.iter().all(|t| (t.tilt_x_deg * 1e4).round() / 1e4 == t.tilt_x_deg), "tilts are written exactly");
    assert!(ds.iter().all(|e| e.truth.as_ref().unwrap().class.is_none()));
}

/// A small valid dataset written by hand, to break in the tests below.
fn tiny_dataset(dir: &Path) -> CameraModel {
    let cam = CameraModel { width: 8, height: 6, fx: 10.0, fy: 10.0, cx: 4.0, cy: 3.0, dist: [0.0; 5] };
    std::fs::create_dir_all(dir.join("images")).unwrap();
    crate::camera::files::write_camera_yaml(&dir.join("camera.yaml"), &cam).unwrap();
    let r = Reference {
        image: "images/reference.png".into(),
        plane_rvec: [3.1, 0.0, 0.0],
        plane_tvec: [0.0, 0.0, 0.8],
        pivot: [0.0; 3],
        platform_extent: None,
    };
    write_reference_yaml(&dir.join("reference.yaml"), &r).unwrap();
    let px = [100u8; 48];
    for n in ["reference", "000000", "000001"] {
        write_png_gray(&dir.join(format!("images/{n}.png")), 8, 6, &px).unwrap();
    }
    std::fs::write(
        dir.join("truth.csv"),
        "file,tilt_x_deg,tilt_y_deg,yaw_deg\nimages/000000.png,1,2,0\nimages/000001.png,-1,0.5,0\n",
    )
    .unwrap();
    cam
}

#[test]
fn dataset_open_validates_and_names_what_is_wrong() {
    let d = TempDir::new("bad");
    let dir = &d.0;
    tiny_dataset(dir);
    let ds = Dataset::open(dir).unwrap();
    assert_eq!(ds.len(), 2);
    let f = |name: &str| dir.join(name).display().to_string();
    let err = |dir: &Path| Dataset::open(dir).unwrap_err().to_string();

    // a bad row
    std::fs::write(
        dir.join("truth.csv"),
        "file,tilt_x_deg,tilt_y_deg,yaw_deg\nimages/000000.png,1,2,0\nimages/000001.png,abc,0.5,0\n",
    )
    .unwrap();
    assert_eq!(err(dir), format!("{}:3: tilt_x_deg: 'abc' is not a number", f("truth.csv")));
    // a row naming a missing image
    std::fs::write(
        dir.join("truth.csv"),
        "file,tilt_x_deg,tilt_y_deg,yaw_deg\nimages/000000.png,1,2,0\nimages/000009.png,1,0.5,0\n",
    )
    .unwrap();
    assert_eq!(err(dir), format!("{}:3: file: images/000009.png: file not found", f("truth.csv")));
    // an image of the wrong size
    write_png_gray(&dir.join("images/000009.png"), 4, 3, &[0u8; 12]).unwrap();
    assert_eq!(
        err(dir),
        format!("{}:3: file: images/000009.png: image is 4x3 but camera.yaml says 8x6", f("truth.csv"))
    );
    // a file that is not a PNG
    std::fs::write(dir.join("images/000009.png"), b"not a png").unwrap();
    assert!(
        err(dir).starts_with(&format!("{}:3: file: images/000009.png: not a readable PNG", f("truth.csv"))),
        "{}",
        err(dir)
    );
    std::fs::remove_file(dir.join("images/000009.png")).unwrap();

    // without truth.csv the images are listed (reference excluded)
    std::fs::remove_file(dir.join("truth.csv")).unwrap();
    let ds = Dataset::open(dir).unwrap();
    assert!(!ds.has_truth);
    assert_eq!(ds.iter().map(|e| e.file.as_str()).collect::<Vec<_>>(), ["images/000000.png", "images/000001.png"]);

    // reference image missing
    std::fs::remove_file(dir.join("images/reference.png")).unwrap();
    assert_eq!(err(dir), format!("{}:3: image: images/reference.png: file not found", f("reference.yaml")));
    // camera.yaml missing
    std::fs::remove_file(dir.join("camera.yaml")).unwrap();
    assert_eq!(err(dir), format!("{}: file not found", f("camera.yaml")));
    // not a directory at all
    let e = Dataset::open(&dir.join("nope")).unwrap_err().to_string();
    assert!(e.ends_with("nope: dataset directory: not found"), "{e}");
}

#[test]
fn png_loader_turns_any_png_into_gray() {
    let d = TempDir::new("png");
    let write = |name: &str, ct: png::ColorType, depth: png::BitDepth, data: &[u8]| {
        let p = d.0.join(name);
        let f = std::fs::File::create(&p).unwrap();
        let mut e = png::Encoder::new(std::io::BufWriter::new(f), 2, 1);
        e.set_color(ct);
        e.set_depth(depth);
        e.write_header().unwrap().write_image_data(data).unwrap();
        p
    };
    let mut l = PngLoader::new();
    let mut out = [0u8; 2];
    // RGB: pure red and pure white -> OpenCV's weights
    let p = write("rgb.png", png::ColorType::Rgb, png::BitDepth::Eight, &[255, 0, 0, 255, 255, 255]);
    assert_eq!(l.load_gray(&p, &mut out).unwrap(), (2, 1));
    assert_eq!(out, [76, 255]);
    // RGBA
    let p = write("rgba.png", png::ColorType::Rgba, png::BitDepth::Eight, &[0, 255, 0, 10, 0, 0, 255, 255]);
    l.load_gray(&p, &mut out).unwrap();
    assert_eq!(out, [150, 29]);
    // 16-bit gray keeps the high byte; gray+alpha drops alpha
    let p = write("g16.png", png::ColorType::Grayscale, png::BitDepth::Sixteen, &[0x12, 0x34, 0xfe, 0xdc]);
    l.load_gray(&p, &mut out).unwrap();
    assert_eq!(out, [0x12, 0xfe]);
    let p = write("ga.png", png::ColorType::GrayscaleAlpha, png::BitDepth::Eight, &[7, 0, 9, 255]);
    l.load_gray(&p, &mut out).unwrap();
    assert_eq!(out, [7, 9]);
    // round trip of our own writer, and a too-small buffer is an error
    write_png_gray(&d.0.join("g.png"), 2, 1, &[3, 250]).unwrap();
    assert_eq!(read_png_gray(&d.0.join("g.png")).unwrap(), (2, 1, vec![3, 250]));
    let e = l.load_gray(&d.0.join("g.png"), &mut [0u8; 1]).unwrap_err().to_string();
    assert!(e.ends_with("g.png: image is 2x1 (2 bytes) but the buffer holds 1"), "{e}");
}

#[test]
fn synth_kind_parses() {
    assert_eq!("classes21".parse::<SynthKind>(), Ok(SynthKind::Classes21));
    assert_eq!("Continuous".parse::<SynthKind>(), Ok(SynthKind::Continuous));
    assert_eq!("hard".parse::<SynthKind>(), Ok(SynthKind::Hard));
    assert_eq!("REFUSE".parse::<SynthKind>(), Ok(SynthKind::Refuse));
    assert!("other".parse::<SynthKind>().unwrap_err().contains("continuous, classes21, hard or refuse"));
    for k in SynthKind::ALL {
        assert_eq!(k.to_string().parse::<SynthKind>(), Ok(k));
    }
    let c = synth::classes21();
    assert_eq!(c.len(), 21);
    assert_eq!(c[10].0, "x+10");
    assert_eq!(c[11].1.tilt_y_deg, 1.0);
}

#[test]
fn hard_and_refuse_sets_are_the_same_for_a_seed_and_cycle_their_cases() {
    use super::hard::{HARD_CASES, REFUSE_CASES};
    for (kind, cases, expect) in
        [(SynthKind::Hard, &HARD_CASES[..], Expect::Valid), (SynthKind::Refuse, &REFUSE_CASES[..], Expect::Invalid)]
    {
        let (a, b, c) = (TempDir::new("hard-a"), TempDir::new("hard-b"), TempDir::new("hard-c"));
        let opts = small_opts(4);
        let sum = write_synthetic_dataset(&a.0, kind, &opts).unwrap();
        assert_eq!((sum.images, sum.cases), (cases.len(), cases.len()));
        write_synthetic_dataset(&b.0, kind, &opts).unwrap();
        write_synthetic_dataset(&c.0, kind, &SynthOptions { seed: 5, ..small_opts(5) }).unwrap();
        let ds = Dataset::open(&a.0).unwrap();
        let mut differs = 0;
        for (i, e) in ds.iter().enumerate() {
            let t = e.truth.as_ref().unwrap();
            assert_eq!((t.extra("case"), t.expect), (Some(cases[i]), expect));
            let bytes = std::fs::read(&e.path).unwrap();
            assert!(bytes == std::fs::read(b.0.join(&e.file)).unwrap(), "{kind} {}: not deterministic", e.file);
            differs += (bytes != std::fs::read(c.0.join(&e.file)).unwrap()) as usize;
        }
        // black and fully saturated frames are the same whatever the seed; the rest changes
        assert!(differs >= cases.len() - 2, "{kind}: only {differs} images change with the seed");
    }
}
