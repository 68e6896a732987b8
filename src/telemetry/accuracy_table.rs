//! `tiltcam eval-table`: every set rendered with `tiltcam synth`, measured
//! with every method (`eval.rs`), and the accuracy document
//! (docs/accuracy.md) made from what that run measured.

use super::eval::{evaluate, EvalReport, WrongImage, GOOD_MATCH_PX, WRONG_DEG};
use super::eval_error::EvalError;
use super::Axes;
use crate::dataset::{write_synthetic_dataset, SynthKind, SynthOptions};
use crate::measure::baseline::Method;
use crate::measure::chain::VisionConfig;
use serde::Serialize;
use std::time::Instant;

/// One column of the accuracy table: a method, with or without screening.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodRun {
    pub method: Method,
    pub screening: bool,
}

impl MethodRun {
    /// `pnp`, `pnp-unscreened`, `homography`, `epipolar` (as `--methods` takes them).
    pub fn name(&self) -> String {
        let m = match self.method {
            Method::Pnp => "pnp",
            Method::Homography => "homography",
            Method::Epipolar => "epipolar",
        };
        if self.screening {
            m.to_string()
        } else {
            format!("{m}-unscreened")
        }
    }
}

impl std::str::FromStr for MethodRun {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (m, screening) = match s.strip_suffix("-unscreened") {
            Some(m) => (m, false),
            None => (s, true),
        };
        Ok(MethodRun { method: m.parse()?, screening })
    }
}

/// One set of the accuracy table: a kind of `tiltcam synth` at a nominal
/// sensor noise (`continuous-s3`: continuous at σ 3; the hard and refuse
/// kinds draw their own noise).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableSet {
    pub kind: SynthKind,
    pub noise: f64,
}

impl TableSet {
    /// `kind`, or `kind-sN` at another noise than synth's default.
    pub fn name(&self) -> String {
        if self.noise == SynthOptions::default().noise_sigma {
            self.kind.to_string()
        } else {
            format!("{}-s{}", self.kind, self.noise)
        }
    }
}

impl std::str::FromStr for TableSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, noise) = match s.split_once("-s") {
            Some((k, n)) => (
                k,
                Some(n.parse::<f64>().map_err(|_| {
                    format!("'{s}': write KIND-sN with N the noise σ in gray levels, e.g. continuous-s3")
                })?),
            ),
            None => (s, None),
        };
        let kind: SynthKind = kind.parse()?;
        match (kind, noise) {
            (SynthKind::Hard | SynthKind::Refuse, Some(_)) => {
                Err(format!("'{s}': {kind} draws its own noise; -sN applies to continuous and classes21"))
            }
            (_, Some(n)) if !(n.is_finite() && n >= 0.0) => Err(format!("'{s}': the noise σ must be ≥ 0")),
            (_, n) => Ok(TableSet { kind, noise: n.unwrap_or(SynthOptions::default().noise_sigma) }),
        }
    }
}

/// What `tiltcam eval-table` measures.
#[derive(Debug, Clone)]
pub struct TableOptions {
    /// Sets to render, in table order.
    pub sets: Vec<TableSet>,
    /// Images per set (classes21, hard and refuse: rounded to whole classes / cases, at least one each).
    pub count: usize,
    pub seed: u64,
    pub methods: Vec<MethodRun>,
    pub vision: VisionConfig,
    /// Render the sets here and keep them; else a temporary directory, removed after.
    pub keep: Option<std::path::PathBuf>,
    /// The command line, quoted in the document so anyone can rerun it.
    pub command: String,
    pub progress: bool,
}

/// Everything `tiltcam eval-table` measured.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyTable {
    pub command: String,
    pub seed: u64,
    /// (set, per-group count, images, seconds to render).
    pub sets: Vec<(String, usize, usize, f64)>,
    /// (set, method name, report).
    pub runs: Vec<(String, String, EvalReport)>,
    pub seconds: f64,
    /// /proc/loadavg's 1-minute figure when the run started (Linux): other
    /// work on the machine stretches `time_ms`.
    pub load_average: Option<f64>,
}

fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// Render every set of `opts` and measure it with every method.
pub fn accuracy_table(opts: &TableOptions) -> Result<AccuracyTable, EvalError> {
    let t0 = Instant::now();
    if opts.sets.is_empty() || opts.methods.is_empty() {
        return Err(EvalError::Table { problem: "need at least one set (--sets) and one method (--methods)" });
    }
    if opts.count == 0 {
        return Err(EvalError::Table { problem: "--count must be at least 1" });
    }
    let temp = opts.keep.is_none();
    let root = match &opts.keep {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("tiltcam-eval-table-{}", std::process::id())),
    };
    if temp {
        let _ = std::fs::remove_dir_all(&root);
    }
    let result = (|| {
        let mut table = AccuracyTable {
            command: opts.command.clone(),
            seed: opts.seed,
            sets: Vec::new(),
            runs: Vec::new(),
            seconds: 0.0,
            load_average: load_average(),
        };
        for set in &opts.sets {
            let (kind, name) = (set.kind, set.name());
            let dir = root.join(&name);
            let per_group = (opts.count as f64 / kind.groups() as f64).round().max(1.0) as usize;
            let so = SynthOptions {
                count: Some(per_group),
                seed: opts.seed,
                noise_sigma: set.noise,
                overwrite: true,
                progress: false,
                ..SynthOptions::default()
            };
            let summary = write_synthetic_dataset(&dir, kind, &so).map_err(|source| EvalError::Render {
                kind: kind.to_string(),
                dir: dir.clone(),
                source: Box::new(source),
            })?;
            if opts.progress {
                eprintln!("eval-table: {summary}");
            }
            table.sets.push((name.clone(), per_group, summary.images, summary.seconds));
            for m in &opts.methods {
                let t = Instant::now();
                let report = evaluate(&dir, &opts.vision, m.method, m.screening)?;
                if opts.progress {
                    eprintln!(
                        "eval-table: {name} × {}: {} valid, {} invalid, {} valid_but_wrong ({:.1} s)",
                        m.name(),
                        report.valid,
                        report.invalid,
                        report.valid_but_wrong,
                        t.elapsed().as_secs_f64()
                    );
                }
                table.runs.push((name.clone(), m.name(), report));
            }
        }
        table.seconds = t0.elapsed().as_secs_f64();
        Ok(table)
    })();
    if temp {
        let _ = std::fs::remove_dir_all(&root);
    }
    result
}

fn set_description(set: &str) -> String {
    if let Ok(TableSet { kind, noise }) = set.parse::<TableSet>() {
        if set != kind.to_string() {
            let (lo, hi) = (0.75 * noise, 1.25 * noise);
            return format!("as `{kind}`, at noise σ {lo}–{hi} gray levels (nominal {noise}; the reference the mean of 16 such frames)");
        }
    }
    match set {
        "continuous" => "tilts uniform in ±10° on both axes, yaw ±1°, gain 0.85–1.15, offset ±8, noise σ 1.5–2.5 gray levels (nominal 2); the reference image the mean of 16 frames at that noise, as commissioning takes it",
        "classes21" => "the study's 21 classes (0°, x+1..x+10, y+1..y+10), yaw ±0.5°, light and noise as continuous",
        "hard" => "tilts as continuous; gain 0.6–1.4, offset ±20, extra vignetting ≤ 40 %, light gradient ±20 %, noise σ 1–5, and per case: light only, defocus (disc r 0.7–2 px), motion blur (1.5–5 px), vibration (0.05–0.3° during the exposure), a robot arm over 5–40 % of the view hiding at most half the platform, glare (saturated core), all combined (arm ≤ 25 %, glare, 1–3 px blur); all expect=valid",
        "refuse" => "all expect=invalid: covered lens, black frame, saturated (15–40x overexposed), another scene (other textures), no platform (floor only), a robot arm hiding 60–80 % of the platform",
        _ => "",
    }
    .to_string()
}

fn fmt_axes(a: &Axes, digits: usize) -> String {
    format!("{:.d$} / {:.d$}", a.tilt_x, a.tilt_y, d = digits)
}

impl AccuracyTable {
    fn report(&self, set: &str, method: &str) -> Option<&EvalReport> {
        self.runs.iter().find(|(s, m, _)| s == set && m == method).map(|(_, _, r)| r)
    }

    /// The document: how it was made, the table, the cases, the failures,
    /// and what the numbers say about the epipolar baseline.
    pub fn markdown(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let _ = writeln!(s, "# Accuracy: tiltcam against the study's baselines\n");
        let load = self.load_average.map(|l| format!(", load average {l:.1} at the start")).unwrap_or_default();
        let _ = writeln!(
            s,
            "Made by one command (tiltcam {}, {} s on a machine with {cpus} logical CPUs{load}):\n",
            env!("CARGO_PKG_VERSION"),
            self.seconds.round()
        );
        let _ = writeln!(s, "```sh\n{}\n```\n", self.command);
        let _ = writeln!(
            s,
            "It renders each set below with `tiltcam synth` (seed {}) into a temporary directory and measures it with \
             `tiltcam eval --method M [--no-screening]`, the frames one by one as independent keyframes (ORB, \
             matching against the reference, pose; no tracking, no temporal filter). Every number here comes from \
             that run; nothing is edited by hand.\n",
            self.seed
        );
        let _ = writeln!(s, "| set | images | what |\n|---|---|---|");
        for (set, _, n, _) in &self.sets {
            let _ = writeln!(s, "| `{set}` | {n} | {} |", set_description(set));
        }
        let _ = writeln!(
            s,
            "\nErrors (RMS, max) are over `expect=valid` images reported valid. `valid_but_wrong` counts images \
             reported valid with an error above {WRONG_DEG}° on either axis plus `expect=invalid` images reported valid \
             (DATASET.md). `good` is the share of the used matches within {GOOD_MATCH_PX} px of the ground-truth \
             pose. `M-unscreened` is method M with `--no-screening` (brute-force matches, no ratio test, no NMS). \
             `time` is the CPU time per image of the one thread that measures it (OpenCV on that thread \
             only), decode excluded, and is the whole chain for every method: the baselines run on the same \
             screened matches as `pnp`, after it. Wall time, stretched by other load, is in `--json` (`wall_ms`).\n"
        );
        let _ = writeln!(s, "## Method × set\n");
        let _ = writeln!(s, "| set | method | valid | invalid | valid_but_wrong | RMS x / y (°) | max x / y (°) | good | CPU time median / p99 (ms) |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
        for (set, method, r) in &self.runs {
            let (rms, max) = if r.error_images > 0 {
                (fmt_axes(&r.rms_deg, 4), fmt_axes(&r.max_abs_deg, 3))
            } else {
                ("—".into(), "—".into())
            };
            let good = if r.images > r.expect_invalid { format!("{:.3}", r.good_match_ratio) } else { "—".into() };
            let _ = writeln!(
                s,
                "| `{set}` | `{method}` | {} / {} | {} | **{}** | {rms} | {max} | {good} | {:.1} / {:.1} |",
                r.valid, r.images, r.invalid, r.valid_but_wrong, r.time_ms.median, r.time_ms.p99
            );
        }
        s.push_str(&self.datasheet_section());
        for set in ["hard", "refuse"] {
            let Some(r) = self.report(set, "pnp") else { continue };
            if r.cases.is_empty() {
                continue;
            }
            let _ = writeln!(s, "\n## `{set}` by case (`pnp`)\n");
            let _ = writeln!(s, "| case | images | valid | invalid (reasons) | valid_but_wrong | RMS x / y (°) | max x / y (°) |\n|---|---|---|---|---|---|---|");
            for (name, c) in &r.cases {
                let reasons: Vec<String> = c.invalid_reasons.iter().map(|(k, v)| format!("{k} {v}")).collect();
                let (rms, max) = if c.errors.count() > 0 {
                    (fmt_axes(&c.rms_deg, 4), fmt_axes(&c.max_abs_deg, 3))
                } else {
                    ("—".into(), "—".into())
                };
                let reasons = if reasons.is_empty() { String::new() } else { format!(" ({})", reasons.join(", ")) };
                let _ = writeln!(
                    s,
                    "| `{name}` | {} | {} | {}{reasons} | **{}** | {rms} | {max} |",
                    c.images, c.valid, c.invalid, c.valid_but_wrong
                );
            }
        }
        let wrong: Vec<(&String, &WrongImage)> = self
            .runs
            .iter()
            .filter(|(_, m, _)| m == "pnp")
            .flat_map(|(set, _, r)| r.valid_but_wrong_images.iter().map(move |w| (set, w)))
            .collect();
        let _ = writeln!(s, "\n## Valid but wrong (`pnp`)\n");
        if wrong.is_empty() {
            let _ = writeln!(s, "None: tiltcam reported no wrong angle as valid on these sets.");
        } else {
            let _ = writeln!(s, "| set | image | case | expect | measured x / y (°) | error x / y (°) | inliers | reproj. RMS (px) | σ x / y (°) | spread |\n|---|---|---|---|---|---|---|---|---|---|");
            for (set, w) in wrong {
                let err = w
                    .error_deg
                    .map(|e| format!("{:+.3} / {:+.3}", e.tilt_x, e.tilt_y))
                    .unwrap_or_else(|| "must be refused".into());
                let _ = writeln!(
                    s,
                    "| `{set}` | `{}` | {} | {} | {:.3} / {:.3} | {err} | {} | {:.2} | {:.4} / {:.4} | {:.2} |",
                    w.file,
                    w.case.as_deref().unwrap_or(""),
                    w.expect,
                    w.tilt_x_deg,
                    w.tilt_y_deg,
                    w.inliers,
                    w.rms_px,
                    w.sigma_deg.tilt_x,
                    w.sigma_deg.tilt_y,
                    w.spread
                );
            }
        }
        s.push_str(&self.epipolar_paragraph());
        s
    }

    /// The datasheet figures of every set `pnp` measured (telemetry::datasheet).
    fn datasheet_section(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::from("\n## Datasheet (`pnp`)\n\n");
        s.push_str(
            "Per axis, over the `expect=valid` images reported valid, the error fitted as bias + scale_error · own tilt + \
             cross_axis · other tilt: `bias` is the error at level, `scale` and `cross` the slopes (° per °), `lin.` the \
             largest residual after the fit, `rep.` the standard deviation within a class (classes sets only), `2σ` the \
             share of those images whose error is within twice the σ reported with it; — where the set cannot tell.\n\n",
        );
        let _ = writeln!(
            s,
            "| set | axis | bias (°) | scale | cross | lin. (°) | rep. (°) | 2σ |\n|---|---|---|---|---|---|---|---|"
        );
        let opt = |v: Option<f64>, d: usize| v.map_or("—".to_string(), |v| format!("{v:+.d$}"));
        for (set, method, r) in &self.runs {
            if method != "pnp" || r.datasheet.images == 0 {
                continue;
            }
            let coverage = r.sigma_coverage_2.as_ref();
            for (axis, a, c) in [
                ("x", &r.datasheet.tilt_x, coverage.map(|c| c.tilt_x)),
                ("y", &r.datasheet.tilt_y, coverage.map(|c| c.tilt_y)),
            ] {
                let rep = a.repeatability_deg.map_or("—".to_string(), |v| format!("{v:.4}"));
                let c = c.map_or("—".to_string(), |c| format!("{:.0} %", 100.0 * c));
                let _ = writeln!(
                    s,
                    "| `{set}` | {axis} | {:+.4} | {} | {} | {:.4} | {rep} | {c} |",
                    a.bias_deg,
                    opt(a.scale_error, 5),
                    opt(a.cross_axis, 5),
                    a.linearity_deg
                );
            }
        }
        s
    }

    /// Why the essential-matrix baseline fails on this scene, with the
    /// numbers this run measured.
    fn epipolar_paragraph(&self) -> String {
        let mut s = String::from("\n## Why the epipolar baseline fails here\n\n");
        s.push_str(
            "The essential matrix `E = [t]ₓR` relates two views through the camera's motion between them. Here one \
             fixed camera watches a platform that turns about a pivot on itself; seen from the platform, that is the \
             camera orbiting the pivot: it turns by the tilt θ and its centre moves by about 0.9 m × θ (≈ 1.6 cm per \
             degree) — a short baseline next to the 0.9 m depth, and for small tilts almost none. With a short \
             baseline and a 47° field of view, a small rotation and a small sideways translation move the image \
             points nearly the same way; only the perspective part of the flow separates them, and pixel noise swamps \
             it, so the rotation that recoverPose returns trades tilt for translation. And every point lies on one \
             plane: the linear (8-point) estimate is degenerate there, and the five-point solution is ambiguous up to \
             the plane homography's twofold decomposition, which the cheirality test cannot always resolve. The \
             method also throws away what is known — the points' 3D positions on the platform and the metric scale \
             — which is exactly what the homography and, with least squares on all points, PnP use.",
        );
        let rms = |r: &EvalReport| (r.rms_deg.tilt_x.powi(2) + r.rms_deg.tilt_y.powi(2)).sqrt() / 2f64.sqrt();
        for set in ["continuous", "classes21"] {
            if let (Some(p), Some(e)) = (self.report(set, "pnp"), self.report(set, "epipolar")) {
                if e.valid > 0 && rms(e) > 0.0 {
                    s.push_str(&format!(
                        " On `{set}` this run measured the epipolar method at RMS {} ° (max {} °; {} of {} images valid_but_wrong) against PnP's {} ° — {:.1} % lower error with PnP (the study reported 90 %).",
                        fmt_axes(&e.rms_deg, 3),
                        fmt_axes(&e.max_abs_deg, 1),
                        e.valid_but_wrong,
                        e.images,
                        fmt_axes(&p.rms_deg, 4),
                        100.0 * (1.0 - rms(p) / rms(e))
                    ));
                }
                break;
            }
        }
        s.push('\n');
        s
    }
}
