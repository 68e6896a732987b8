//! Tracking between keyframes, measured offline on one rendered sequence
//! (the demo profile at 30 fps: steps, ramps, a cone, vibration, drifting
//! light, sensor noise), every configuration on the same frames, one thread:
//!
//!     cargo bench --bench tracking                 # modes and LK window / pyramid sweep, 20 s of frames
//!     cargo bench --bench tracking -- --frames 900
//!     cargo bench --bench tracking -- --fps 60      # the same motion sampled at 60 fps
//!     cargo bench --bench tracking -- --repeat 3     # every configuration 3 times, round robin (CPU: take the minimum)
//!     cargo bench --bench tracking -- --dump /tmp/trk  # also each row's per-frame errors, /tmp/trk/rowNN.csv
//!     cargo bench --bench tracking -- --pace-ms 30  # sleep between frames, as the appliance idles between them (cold caches: CPU ~2x)
//!     cargo bench --bench tracking -- --noise 0     # sensor noise (gray levels, 1 sigma; the demo's 2 by default)
//!     cargo bench --bench tracking -- --only default   # configurations whose name contains this
//!     cargo bench --bench tracking -- --drift 18000   # the 10-minute no-drift run (streams frames)
//!     cargo bench --bench tracking -- --config rt-config/demo.toml   # the sweeps from that file's vision settings
//!     cargo bench --bench tracking -- --config rt-config/demo.toml --row "tracking.max_tracks=250 tracking.window_px=15" --row ...
//!                                                   # only these rows (rt-config keys set on top of the file), beside
//!                                                   # ORB on every frame and the file as it is
//!
//! Prints, per configuration: RMS / max error over valid frames (all, keyframes,
//! tracked), invalid frames, keyframes, tracked frames LK had to retry with the
//! whole pyramid, and thread CPU per frame by kind (undistort + ORB + match +
//! pose for keyframes; LK + pose for tracked frames; rendering excluded):
//! mean and median for tracked frames.

use std::sync::Arc;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::measure::track::{TrackMode, TrackingConfig};
use tiltcam::messages::FRAME_KIND_TRACKED;
use tiltcam::rt::thread::current_thread_cpu_time_ns;
use tiltcam::source::synthetic::profile::TiltProfile;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;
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
    /// Per frame: kind (0 keyframe, 1 tracked, -1 invalid), true tilt x, y, error x, y (`--dump`).
    series: Vec<(i8, f64, f64, f64, f64)>,
}

impl Row {
    fn new(name: String) -> Self {
        Row {
            name,
            all: ErrorStats::default(),
            key: ErrorStats::default(),
            trk: ErrorStats::default(),
            invalid: 0,
            retried: 0,
            frames: [0; 2],
            cpu_ns: [0; 2],
            trk_cpu: Vec::new(),
            first: ErrorStats::default(),
            last: ErrorStats::default(),
            series: Vec::new(),
        }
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
        println!(
            "{:<38} {:>7} {:>7} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>6} {:>7} {:>7} {:>7}",
            "config",
            "retried",
            "trk_p50",
            "rms_x",
            "rms_y",
            "max_x",
            "max_y",
            "trk_rmsx",
            "trk_rmsy",
            "invalid",
            "keys",
            "cpu_key",
            "cpu_trk",
            "cpu_all"
        );
    }
    fn print(&self) {
        let (r, m, t) = (self.all.rms(), self.all.max_abs(), self.trk.rms());
        println!(
            "{:<38} {:>7} {:>7.2} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>7} {:>6} {:>7.2} {:>7.2} {:>7.2}",
            self.name,
            self.retried,
            self.median_trk_cpu_ms(),
            r.tilt_x,
            r.tilt_y,
            m.tilt_x,
            m.tilt_y,
            t.tilt_x,
            t.tilt_y,
            self.invalid,
            self.frames[0],
            self.cpu_ms(0),
            self.cpu_ms(1),
            self.mean_cpu_ms()
        );
    }
}

fn run(
    chain: &mut Chain,
    name: String,
    n: usize,
    pace: Option<std::time::Duration>,
    mut frame: impl FnMut(usize) -> (Vec<u8>, Tilt),
) -> Row {
    let mut row = Row::new(name);
    for i in 0..n {
        let (img, truth) = frame(i);
        if let Some(d) = pace {
            std::thread::sleep(d);
        }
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
            row.series.push((-1, truth.tilt_x_deg, truth.tilt_y_deg, f64::NAN, f64::NAN));
            continue;
        }
        let (ex, ey) = (r.outcome.tilt_x_deg - truth.tilt_x_deg, r.outcome.tilt_y_deg - truth.tilt_y_deg);
        row.series.push((k as i8, truth.tilt_x_deg, truth.tilt_y_deg, ex, ey));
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

/// The rt-config file at `path` with `settings` ("section.key=value ...", values in TOML) set on top.
fn with_settings(path: &str, settings: &str) -> tiltcam::app::config::AppConfig {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("--config {path}: {e}"));
    let mut table: toml::Table = toml::from_str(&text).unwrap_or_else(|e| panic!("--config {path}: {e}"));
    for kv in settings.split_whitespace() {
        let (key, value) = kv.split_once('=').unwrap_or_else(|| panic!("--row {kv:?}: give section.key=value"));
        let (section, field) = key.split_once('.').unwrap_or_else(|| panic!("--row {kv:?}: give section.key=value"));
        let value: toml::Table =
            toml::from_str(&format!("v = {value}")).unwrap_or_else(|e| panic!("--row {kv:?}: {e}"));
        let sec = table.entry(section).or_insert_with(|| toml::Value::Table(Default::default()));
        sec.as_table_mut()
            .unwrap_or_else(|| panic!("--row {kv:?}: {section} is not a table"))
            .insert(field.into(), value["v"].clone());
    }
    tiltcam::app::config::AppConfig::parse(&toml::to_string(&table).unwrap(), std::path::Path::new(path))
        .unwrap_or_else(|e| panic!("{e:#}"))
}

fn main() {
    tiltcam::rt::opencv::single_threaded().unwrap();
    let args: Vec<String> = std::env::args().collect();
    // The value after option `name`, if given.
    let value = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let arg = |name: &str| value(name).and_then(|v| v.parse::<usize>().ok());
    let only = value("--only");
    let pace =
        value("--pace-ms").map(|v| std::time::Duration::from_secs_f64(v.parse::<f64>().expect("--pace-ms MS") / 1e3));
    let cam = CameraModel::study();
    let scene = SceneConfig::default();
    let renderer = Arc::new(Renderer::new(&cam, &scene));
    let npx = (cam.width * cam.height) as usize;
    // The configuration every row varies: an rt-config's vision sections, or the built-in defaults.
    let config_path = value("--config");
    let base = match &config_path {
        Some(path) => with_settings(path, "").vision(),
        None => VisionConfig::default(),
    };
    let rows: Vec<String> = args.windows(2).filter(|w| w[0] == "--row").map(|w| w[1].clone()).collect();
    let reference = Arc::new(synthetic_reference(&renderer, &base.orb).unwrap());
    let profile = TiltProfile::demo();
    let fps = arg("--fps").unwrap_or(30) as f64;
    let noise = value("--noise").map_or(2.0, |v| v.parse::<f64>().expect("--noise SIGMA"));
    let seed = 1u64;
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
        println!(
            "no-drift run: {n} frames ({:.1} min at {fps} fps) of the demo profile, rendered on the fly",
            n as f64 / fps / 60.0
        );
        Row::print_header();
        let mut configs: Vec<(String, VisionConfig)> = vec![
            (format!("reference, keyframe every {}", base.tracking.max_interval_frames), base.clone()),
            ("reference, no periodic keyframe".into(), vision(&|t| t.max_interval_frames = u32::MAX)),
            (
                "frame-to-frame, no periodic keyframe".into(),
                vision(&|t| {
                    t.mode = TrackMode::Frame;
                    t.sensor_frames = false;
                    t.max_interval_frames = u32::MAX;
                }),
            ),
        ];
        if let Some(o) = &only {
            configs.retain(|(name, _)| name.contains(o.as_str()));
        }
        for (name, v) in configs {
            let mut chain = Chain::new(&cam, reference.clone(), &v).unwrap();
            let mut buf = vec![0u8; npx];
            let row = run(&mut chain, name, n, pace, |i| {
                let t = render(i, &mut buf);
                (buf.clone(), t)
            });
            row.print();
            let (f, l) = (row.first.rms(), row.last.rms());
            println!(
                "    first tenth rms x {:.4} y {:.4} ({} valid)   last tenth rms x {:.4} y {:.4} ({} valid)",
                f.tilt_x,
                f.tilt_y,
                row.first.count(),
                l.tilt_x,
                l.tilt_y,
                row.last.count()
            );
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
        (
            "ref rectified w9 L2".into(),
            vision(&|t| {
                t.sensor_frames = false;
                t.window_px = 9;
            }),
        ),
        (
            "ref rectified prewarp w8 L2".into(),
            vision(&|t| {
                t.sensor_frames = false;
                t.prewarp = true;
            }),
        ),
        (
            "frame-to-frame rectified w8 L2".into(),
            vision(&|t| {
                t.sensor_frames = false;
                t.mode = TrackMode::Frame;
            }),
        ),
    ];
    // Window and pyramid (the first attempt at full resolution, the pyramid for retries).
    for (w, l) in [(7, 2), (9, 2), (10, 2), (11, 2), (12, 2), (15, 2), (16, 2), (8, 1), (8, 3)] {
        configs.push((
            format!("ref sensor w{w} L{l}, first L0"),
            vision(&|t| {
                t.window_px = w;
                t.pyramid_levels = l;
            }),
        ));
    }
    configs.push((
        "ref sensor w9 L2, whole pyramid always".into(),
        vision(&|t| {
            t.window_px = 9;
            t.first_levels = t.pyramid_levels;
        }),
    ));
    for share in [0.3, 0.7] {
        configs.push((format!("ref sensor w8 L2, retry below {share}"), vision(&|t| t.retry_share = share)));
    }
    for m in [60usize, 200] {
        configs.push((format!("ref sensor w8 L2 {m} tracks"), vision(&|t| t.max_tracks = m)));
    }
    if !rows.is_empty() {
        let path = config_path.as_deref().expect("--row needs --config FILE");
        configs.truncate(2);
        configs.extend(rows.iter().map(|r| (r.clone(), with_settings(path, r).vision())));
    }
    if let Some(o) = &only {
        configs.retain(|(name, _)| name.contains(o.as_str()));
    }
    Row::print_header();
    let dump = value("--dump");
    // --repeat N: the whole list N times over, round robin, so that a slow
    // minute of a shared machine hits every configuration alike (compare
    // the CPU columns by their minimum over the rounds).
    let repeat = arg("--repeat").unwrap_or(1).max(1);
    let configs: Vec<(String, VisionConfig)> = (0..repeat).flat_map(|_| configs.iter().cloned()).collect();
    for (index, (name, v)) in configs.into_iter().enumerate() {
        let mut chain = Chain::new(&cam, reference.clone(), &v).unwrap();
        let row = run(&mut chain, name, n, pace, |i| frames[i].clone());
        row.print();
        if let Some(dir) = &dump {
            // One CSV per row, for plotting the errors against the motion.
            let file = std::path::Path::new(dir).join(format!("row{index:02}.csv"));
            let mut text = format!("# {}\nframe,kind,true_x,true_y,err_x,err_y\n", row.name);
            for (i, (k, tx, ty, ex, ey)) in row.series.iter().enumerate() {
                text += &format!("{i},{k},{tx:.5},{ty:.5},{ex:.6},{ey:.6}\n");
            }
            std::fs::create_dir_all(dir)
                .and_then(|_| std::fs::write(&file, text))
                .unwrap_or_else(|e| panic!("--dump {}: {e}", file.display()));
        }
    }
}
