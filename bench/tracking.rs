//! Tracking between keyframes, measured offline on one rendered sequence
//! (the demo profile at 30 fps: steps, ramps, a cone, vibration, drifting
//! light, sensor noise), every configuration on the same frames, one thread:
//!
//!     cargo bench --bench tracking                 # modes and LK window / pyramid sweep, 20 s of frames
//!     cargo bench --bench tracking -- --frames 900
//!     cargo bench --bench tracking -- --fps 60      # the same motion sampled at 60 fps
//!     cargo bench --bench tracking -- --only default   # configurations whose name contains this
//!     cargo bench --bench tracking -- --drift 18000   # the 10-minute no-drift run (streams frames)
//!
//! Prints, per configuration: RMS / max error over valid frames (all, keyframes,
//! tracked), invalid frames, keyframes, tracked frames LK had to retry with the
//! whole pyramid, and thread CPU per frame by kind (undistort + ORB + match +
//! pose for keyframes; LK + pose for tracked frames; rendering excluded):
//! mean and median for tracked frames.

use std::sync::Arc;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measurement::FRAME_KIND_TRACKED;
use tiltcam::rt::thread::current_thread_cpu_time_ns;
use tiltcam::source::synthetic::profile::TiltProfile;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;
use tiltcam::stages::chain::{synthetic_reference, Chain, VisionConfig};
use tiltcam::stages::track::{TrackMode, TrackingConfig};
use tiltcam::telemetry::ErrorStats;

struct Row {
    name: String,
    all: ErrorStats,
    key: ErrorStats,
    trk: ErrorStats,
    invalid: u64,
    retried: u64,
    frames: [u64; 2],
    cpu_ns: [u64; 2],
    /// CPU of each tracked frame, ns (for the median).
    trk_cpu: Vec<u64>,
    /// Error over the first and the last tenth of the run (drift).
    first: ErrorStats,
    last: ErrorStats,
}

impl Row {
    fn new(name: String) -> Self {
        Row { name, all: ErrorStats::default(), key: ErrorStats::default(), trk: ErrorStats::default(), invalid: 0, retried: 0, frames: [0; 2], cpu_ns: [0; 2], trk_cpu: Vec::new(), first: ErrorStats::default(), last: ErrorStats::default() }
    }
    fn cpu_ms(&self, k: usize) -> f64 {
        self.cpu_ns[k] as f64 / 1e6 / self.frames[k].max(1) as f64
    }
    fn median_trk_cpu_ms(&self) -> f64 {
        let mut v = self.trk_cpu.clone();
        v.sort_unstable();
        v.get(v.len() / 2).map_or(0.0, |&ns| ns as f64 / 1e6)
    }
    fn mean_cpu_ms(&self) -> f64 {
        (self.cpu_ns[0] + self.cpu_ns[1]) as f64 / 1e6 / (self.frames[0] + self.frames[1]).max(1) as f64
    }
    fn print_header() {
        // The last eleven columns keep their order: bench/python/compare_table.py reads them from the end.
        println!("{:<38} {:>7} {:>7} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>6} {:>7} {:>7} {:>7}", "config", "retried", "trk_p50", "rms_x", "rms_y", "max_x", "max_y", "trk_rmsx", "trk_rmsy", "invalid", "keys", "cpu_key", "cpu_trk", "cpu_all");
    }
    fn print(&self) {
        let (r, m, t) = (self.all.rms(), self.all.max_abs(), self.trk.rms());
        println!(
            "{:<38} {:>7} {:>7.2} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>7} {:>6} {:>7.2} {:>7.2} {:>7.2}",
            self.name, self.retried, self.median_trk_cpu_ms(), r.tilt_x, r.tilt_y, m.tilt_x, m.tilt_y, t.tilt_x, t.tilt_y, self.invalid, self.frames[0], self.cpu_ms(0), self.cpu_ms(1), self.mean_cpu_ms()
        );
    }
}

fn run(chain: &mut Chain, name: String, n: usize, mut frame: impl FnMut(usize) -> (Vec<u8>, Tilt)) -> Row {
    let mut row = Row::new(name);
    for i in 0..n {
        let (img, truth) = frame(i);
        let c0 = current_thread_cpu_time_ns();
        let r = chain.measure_next(&img, i as u64 + 1, false).expect("measure");
        let dt = current_thread_cpu_time_ns() - c0;
        let k = (r.kind == FRAME_KIND_TRACKED) as usize;
        row.frames[k] += 1;
        row.cpu_ns[k] += dt;
        if k == 1 {
            row.trk_cpu.push(dt);
            row.retried += r.track.retried as u64;
        }
        if !r.outcome.valid {
            row.invalid += 1;
            continue;
        }
        let (ex, ey) = (r.outcome.tilt_x_deg - truth.tilt_x_deg, r.outcome.tilt_y_deg - truth.tilt_y_deg);
        row.all.add(ex, ey);
        if k == 1 { &mut row.trk } else { &mut row.key }.add(ex, ey);
        if i < n / 10 {
            row.first.add(ex, ey);
        } else if i >= n - n / 10 {
            row.last.add(ex, ey);
        }
    }
    row
}

fn main() {
    opencv::core::set_num_threads(1).unwrap();
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse::<usize>().ok());
    let only: Option<String> = args.iter().position(|a| a == "--only").and_then(|i| args.get(i + 1)).cloned();
    let cam = CameraModel::study();
    let scene = SceneConfig::default();
    let renderer = Arc::new(Renderer::new(&cam, &scene));
    let npx = (cam.width * cam.height) as usize;
    let base = VisionConfig::default();
    let reference = Arc::new(synthetic_reference(&renderer, &base.orb).unwrap());
    let profile = TiltProfile::demo();
    let fps = arg("--fps").unwrap_or(30) as f64;
    let (noise, seed) = (2.0, 1u64);
    let render = |i: usize, out: &mut Vec<u8>| -> Tilt {
        let t = i as f64 / fps;
        let tilt = profile.at(t);
        renderer.render(&renderer.frame_params(tilt, t, i as u64, noise, seed), out);
        tilt
    };
    let vision = |f: &dyn Fn(&mut TrackingConfig)| {
        let mut v = base.clone();
        f(&mut v.tracking);
        v
    };

    if let Some(n) = arg("--drift") {
        println!("no-drift run: {n} frames ({:.1} min at {fps} fps) of the demo profile, rendered on the fly", n as f64 / fps / 60.0);
        Row::print_header();
        let configs: Vec<(String, VisionConfig)> = vec![
            ("reference, keyframe every 30".into(), base.clone()),
            ("reference, no periodic keyframe".into(), vision(&|t| t.max_interval_frames = u32::MAX)),
            ("frame-to-frame, no periodic keyframe".into(), vision(&|t| {
                t.mode = TrackMode::Frame;
                t.sensor_frames = false;
                t.max_interval_frames = u32::MAX;
            })),
        ];
        for (name, v) in configs {
            let mut chain = Chain::new(&cam, reference.clone(), &v).unwrap();
            let mut buf = vec![0u8; npx];
            let row = run(&mut chain, name, n, |i| {
                let t = render(i, &mut buf);
                (buf.clone(), t)
            });
            row.print();
            let (f, l) = (row.first.rms(), row.last.rms());
            println!("    first tenth rms x {:.4} y {:.4} ({} valid)   last tenth rms x {:.4} y {:.4} ({} valid)", f.tilt_x, f.tilt_y, row.first.count(), l.tilt_x, l.tilt_y, row.last.count());
        }
        return;
    }

    let n = arg("--frames").unwrap_or(600);
    println!("rendering {n} frames of the demo profile ({:.0} s at {fps} fps)...", n as f64 / fps);
    let frames: Vec<(Vec<u8>, Tilt)> = (0..n)
        .map(|i| {
            let mut b = vec![0u8; npx];
            let t = render(i, &mut b);
            (b, t)
        })
        .collect();
    let mut configs: Vec<(String, VisionConfig)> = vec![
        ("orb+match every frame".into(), vision(&|t| t.enabled = false)),
        ("ref sensor w8 L2, first L0 (default)".into(), base.clone()),
        ("ref sensor w8 L2, whole pyramid always".into(), vision(&|t| t.first_levels = t.pyramid_levels)),
        ("ref sensor w8 L2, first L1".into(), vision(&|t| t.first_levels = 1)),
        ("ref rectified w8 L2".into(), vision(&|t| t.sensor_frames = false)),
        ("ref rectified w9 L2".into(), vision(&|t| {
            t.sensor_frames = false;
            t.window_px = 9;
        })),
        ("ref rectified prewarp w8 L2".into(), vision(&|t| {
            t.sensor_frames = false;
            t.prewarp = true;
        })),
        ("frame-to-frame rectified w8 L2".into(), vision(&|t| {
            t.sensor_frames = false;
            t.mode = TrackMode::Frame;
        })),
    ];
    // Window and pyramid (the first attempt at full resolution, the pyramid for retries).
    for (w, l) in [(7, 2), (9, 2), (10, 2), (11, 2), (12, 2), (15, 2), (16, 2), (8, 1), (8, 3)] {
        configs.push((format!("ref sensor w{w} L{l}, first L0"), vision(&|t| {
            t.window_px = w;
            t.pyramid_levels = l;
        })));
    }
    configs.push(("ref sensor w9 L2, whole pyramid always".into(), vision(&|t| {
        t.window_px = 9;
        t.first_levels = t.pyramid_levels;
    })));
    for share in [0.3, 0.7] {
        configs.push((format!("ref sensor w8 L2, retry below {share}"), vision(&|t| t.retry_share = share)));
    }
    for m in [60usize, 200] {
        configs.push((format!("ref sensor w8 L2 {m} tracks"), vision(&|t| t.max_tracks = m)));
    }
    if let Some(o) = &only {
        configs.retain(|(name, _)| name.contains(o.as_str()));
    }
    Row::print_header();
    for (name, v) in configs {
        let mut chain = Chain::new(&cam, reference.clone(), &v).unwrap();
        run(&mut chain, name, n, |i| frames[i].clone()).print();
    }
}
