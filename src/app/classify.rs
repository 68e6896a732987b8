//! `tiltcam classify train | eval | sweep-k`: the study's classification
//! method (SIFT → K-means visual words → histograms → MLP) and its six
//! baselines, on a DATASET.md set with a `class` column. The work is in
//! `crate::measure::classify`; this is argument checking, progress bars,
//! tables and files.

use crate::app::config::AppConfig;
use crate::dataset::{Dataset, PngLoader};
use crate::measure::baseline::Method;
use crate::measure::classify::classifier::{train_on_all, ClassifierModel};
use crate::measure::classify::crossval::{cross_validate, CrossValPlan, CrossValReport, LabelledSet, ModelKind};
use crate::measure::classify::feature_cache;
use crate::measure::classify::features::{platform_box, ImageFeatures, SiftConfig, SiftExtractor};
use crate::measure::classify::histogram::FeatureKind;
use crate::measure::classify::mlp_train::{LrSchedule, MlpConfig};
use crate::measure::classify::model_file::{self, MlpInfo, ModelInfo, FORMAT};
use crate::measure::classify::{nearest_class, Progress};
use crate::rt::thread::current_thread_cpu_time_ns;
use crate::telemetry::eval::evaluate;
use crate::telemetry::per_image::PerImage;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, Clone, clap::Args)]
pub struct ClassifyArgs {
    #[command(subcommand)]
    pub command: ClassifyCommand,
}

/// What every classify subcommand reads: the dataset and how its images become features.
#[derive(Debug, Clone, clap::Args)]
pub struct FeatureArgs {
    /// A DATASET.md directory whose truth.csv has a `class` column.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Keep the strongest N SIFT keypoints per image (0: all of them).
    #[arg(long, default_value_t = SiftConfig::default().max_keypoints)]
    pub max_keypoints: usize,
    /// Seed of the folds, the vocabulary and the models.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// λ of the MLP's L2 term on its hidden kernels.
    #[arg(long, default_value_t = MlpConfig::default().l2)]
    pub l2: f64,
    /// The MLP's dropout on its hidden units in training (0: none).
    #[arg(long, default_value_t = MlpConfig::default().dropout)]
    pub dropout: f64,
    /// The MLP's learning rate over the epochs: constant or cosine (down to 0 at --epochs).
    #[arg(long, default_value = "constant")]
    pub lr_schedule: LrSchedule,
    /// The MLP's epochs at most (early stopping may end it sooner).
    #[arg(long, default_value_t = MlpConfig::default().max_epochs)]
    pub epochs: usize,
    /// Epochs without a lower validation loss before the MLP's training stops.
    #[arg(long, default_value_t = MlpConfig::default().patience)]
    pub patience: usize,
    /// Floor on the MLP's input standardisation deviation, as a share of the mean deviation (0: none).
    #[arg(long, default_value_t = MlpConfig::default().std_floor)]
    pub std_floor: f64,
    /// Keep SIFT's output for this dataset in FILE and reuse it when it matches
    /// (the same images and SIFT settings), so later commands skip SIFT.
    #[arg(long, value_name = "FILE")]
    pub sift_cache: Option<PathBuf>,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum ClassifyCommand {
    /// Train the MLP on every image of a dataset and write the model directory
    /// (model.json, vocabulary.yml, weights.safetensors; see docs/classifier.md).
    Train {
        #[command(flatten)]
        common: FeatureArgs,
        /// The model directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Visual words.
        #[arg(long, default_value_t = 70)]
        k: usize,
        /// bovw (the study's histogram), spatial (a histogram per cell of a grid over the
        /// platform's box), pyramid (grids 1x1, 2x2 … up to --grid).
        #[arg(long, default_value = "spatial")]
        features: String,
        /// Cells a side of the grid (spatial, pyramid).
        #[arg(long, default_value_t = 8)]
        grid: usize,
        /// The model to train (the MLP; the baselines are measured by `classify eval`).
        #[arg(long, default_value = "mlp")]
        model: String,
    },
    /// Stratified k-fold cross-validation of the MLP and the baselines on the same folds.
    Eval {
        #[command(flatten)]
        common: FeatureArgs,
        #[arg(long, default_value_t = 3)]
        folds: usize,
        /// Comma-separated: bovw, spatial, pyramid (each spatial or pyramid at every --grid).
        #[arg(long, default_value = "bovw,spatial")]
        features: String,
        /// Comma-separated grid sizes for spatial and pyramid.
        #[arg(long, default_value = "8")]
        grid: String,
        /// Comma-separated: mlp, knn, nb, dt, svm, rf, adaboost.
        #[arg(long, default_value = "mlp,knn,nb,dt,svm,rf,adaboost")]
        models: String,
        #[arg(long, default_value_t = 70)]
        k: usize,
        /// One JSON object on stdout (every score, confusion matrix and time).
        #[arg(long)]
        json: bool,
        /// Write the table in the study's form (markdown) here, beside the geometric method.
        #[arg(long, value_name = "FILE")]
        markdown: Option<PathBuf>,
        /// Leave out the geometric method's class accuracy (tiltcam's measured tilt, nearest class).
        #[arg(long)]
        no_geometric: bool,
    },
    /// The study's search for K: cross-validated accuracy and time per vocabulary size.
    SweepK {
        #[command(flatten)]
        common: FeatureArgs,
        /// Comma-separated vocabulary sizes.
        #[arg(long, default_value = "10,30,50,70,90,120")]
        k: String,
        #[arg(long, default_value_t = 3)]
        folds: usize,
        /// Comma-separated: bovw, spatial, pyramid.
        #[arg(long, default_value = "bovw,spatial")]
        features: String,
        /// Comma-separated grid sizes for spatial and pyramid.
        #[arg(long, default_value = "8")]
        grid: String,
        /// Comma-separated models.
        #[arg(long, default_value = "mlp")]
        models: String,
        #[arg(long)]
        json: bool,
        /// Write the sweep's table (markdown) here.
        #[arg(long, value_name = "FILE")]
        markdown: Option<PathBuf>,
    },
}

/// indicatif bars on a terminal; one line per finished step otherwise.
struct Bars {
    bar: Option<ProgressBar>,
    label: String,
    started: Instant,
    tty: bool,
}

impl Bars {
    fn new() -> Self {
        Bars { bar: None, label: String::new(), started: Instant::now(), tty: std::io::stderr().is_terminal() }
    }
}

impl Progress for Bars {
    fn start(&mut self, label: &str, total: u64) {
        self.finish();
        self.label = label.to_string();
        self.started = Instant::now();
        if self.tty {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template("{msg:40} [{bar:30}] {pos}/{len} {elapsed_precise} (eta {eta})")
                    .expect("a valid template")
                    .progress_chars("=> "),
            );
            b.set_message(label.to_string());
            self.bar = Some(b);
        }
    }
    fn advance(&mut self, n: u64) {
        if let Some(b) = &self.bar {
            b.inc(n);
        }
    }
    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        if !self.label.is_empty() {
            eprintln!("classify: {} ({:.1} s)", self.label, self.started.elapsed().as_secs_f64());
            self.label.clear();
        }
    }
}

/// Open the dataset, check its classes, and run SIFT over every image.
fn extract(a: &FeatureArgs, progress: &mut dyn Progress) -> Result<(Dataset, LabelledSet)> {
    crate::rt::opencv::single_threaded()?;
    let ds = Dataset::open(&a.dataset)?;
    if ds.is_empty() {
        bail!("{}: the dataset has no images", a.dataset.display());
    }
    let mut classes: Vec<String> = Vec::new();
    let mut labels = Vec::with_capacity(ds.len());
    for e in &ds {
        let Some(class) = e.truth.as_ref().and_then(|t| t.class.clone()).filter(|c| !c.is_empty()) else {
            let line = e.truth.as_ref().map(|t| t.line).unwrap_or(0);
            bail!(
                "{}/truth.csv line {line}: {} has no `class` (the classifier learns from that column)",
                ds.dir.display(),
                e.file
            );
        };
        let i = classes.iter().position(|c| *c == class).unwrap_or_else(|| {
            classes.push(class);
            classes.len() - 1
        });
        labels.push(i as u32);
    }
    let sift = SiftConfig { max_keypoints: a.max_keypoints, ..SiftConfig::default() };
    let platform_box = platform_box(&ds.camera, &ds.reference);
    let key = match &a.sift_cache {
        Some(_) => Some(feature_cache::CacheKey { dataset: model_file::identify(&ds)?.0, sift }),
        None => None,
    };
    if let (Some(path), Some(key)) = (&a.sift_cache, &key) {
        if let Some((features, sift_ms)) = feature_cache::read(path, key)? {
            eprintln!("classify: SIFT of {} images read from {}", features.len(), path.display());
            return Ok((ds, LabelledSet { features, labels, classes, platform_box, sift_ms }));
        }
    }
    let mut extractor = SiftExtractor::new(sift, ds.camera.width, ds.camera.height)?;
    let mut img = vec![0u8; ds.frame_len()];
    let mut loader = PngLoader::new();
    let (mut features, mut sift_ms) = (Vec::with_capacity(ds.len()), Vec::with_capacity(ds.len()));
    progress.start(&format!("SIFT over {} images", ds.len()), ds.len() as u64);
    for e in &ds {
        loader.load_gray(&e.path, &mut img)?;
        let mut f = ImageFeatures::default();
        let c0 = current_thread_cpu_time_ns();
        extractor.extract_into(&img, &mut f).with_context(|| format!("{}", e.path.display()))?;
        sift_ms.push((current_thread_cpu_time_ns() - c0) as f64 / 1e6);
        f.points.shrink_to_fit();
        f.descriptors.shrink_to_fit();
        features.push(f);
        progress.advance(1);
    }
    progress.finish();
    if let (Some(path), Some(key)) = (&a.sift_cache, &key) {
        feature_cache::write(path, key, &features, &sift_ms)?;
        eprintln!("classify: SIFT of {} images kept in {}", features.len(), path.display());
    }
    Ok((ds, LabelledSet { features, labels, classes, platform_box, sift_ms }))
}

fn list(s: &str) -> Vec<&str> {
    s.split(',').map(str::trim).filter(|x| !x.is_empty()).collect()
}

fn feature_kinds(features: &str, grids: &str) -> Result<Vec<FeatureKind>> {
    let grids = list(grids)
        .iter()
        .map(|g| g.parse::<usize>().with_context(|| format!("--grid '{g}': a whole number")))
        .collect::<Result<Vec<_>>>()?;
    let mut kinds = Vec::new();
    for f in list(features) {
        if f == "bovw" {
            kinds.push(FeatureKind::Bovw);
        } else {
            for &g in &grids {
                kinds.push(FeatureKind::new(f, g)?);
            }
        }
    }
    if kinds.is_empty() {
        bail!("--features: name at least one of bovw, spatial, pyramid");
    }
    Ok(kinds)
}

fn models(s: &str) -> Result<Vec<ModelKind>> {
    let m = list(s).iter().map(|m| m.parse::<ModelKind>()).collect::<Result<Vec<_>, _>>()?;
    if m.is_empty() {
        bail!("--models: name at least one model");
    }
    Ok(m)
}

fn mlp_config(a: &FeatureArgs) -> Result<MlpConfig> {
    if !(a.l2.is_finite() && a.l2 >= 0.0) {
        bail!("--l2 {}: λ is ≥ 0", a.l2);
    }
    if !(0.0..1.0).contains(&a.dropout) {
        bail!("--dropout {}: a probability in [0, 1)", a.dropout);
    }
    if !(a.std_floor.is_finite() && a.std_floor >= 0.0) {
        bail!("--std-floor {}: a share ≥ 0 of the mean deviation", a.std_floor);
    }
    if a.epochs == 0 || a.patience == 0 {
        bail!("--epochs and --patience are at least 1");
    }
    Ok(MlpConfig {
        l2: a.l2,
        seed: a.seed,
        dropout: a.dropout,
        schedule: a.lr_schedule,
        max_epochs: a.epochs,
        patience: a.patience,
        std_floor: a.std_floor,
        ..MlpConfig::default()
    })
}

/// The command as given, for the documents.
fn command_line() -> String {
    std::iter::once("tiltcam".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" ")
}

pub fn classify_command(a: &ClassifyArgs) -> Result<ExitCode> {
    // candle on one thread unless asked otherwise, as OpenCV is here, so every
    // model's train time is one core's; set before any thread exists.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    match &a.command {
        ClassifyCommand::Train { common, out, k, features, grid, model } => {
            train(common, out, *k, &FeatureKind::new(features, *grid)?, model)
        }
        ClassifyCommand::Eval { common, folds, features, grid, models: m, k, json, markdown, no_geometric } => {
            let plan = CrossValPlan {
                kinds: feature_kinds(features, grid)?,
                k: *k,
                folds: *folds,
                models: models(m)?,
                seed: common.seed,
                mlp: mlp_config(common)?,
            };
            eval(common, &plan, *json, markdown.as_deref(), !no_geometric)
        }
        ClassifyCommand::SweepK { common, k, folds, features, grid, models: m, json, markdown } => {
            let ks = list(k)
                .iter()
                .map(|v| v.parse::<usize>().with_context(|| format!("--k '{v}': a whole number")))
                .collect::<Result<Vec<_>>>()?;
            if ks.is_empty() || ks.contains(&0) {
                bail!("--k: one or more vocabulary sizes ≥ 1");
            }
            let plan = CrossValPlan {
                kinds: feature_kinds(features, grid)?,
                k: 0,
                folds: *folds,
                models: models(m)?,
                seed: common.seed,
                mlp: mlp_config(common)?,
            };
            sweep_k(common, &ks, &plan, *json, markdown.as_deref())
        }
    }
}

fn train(common: &FeatureArgs, out: &Path, k: usize, kind: &FeatureKind, model: &str) -> Result<ExitCode> {
    if model != "mlp" {
        bail!(
            "--model {model}: `classify train` writes the MLP (the baselines are measured by `classify eval --models`)"
        );
    }
    if k == 0 {
        bail!("--k 0: the vocabulary needs at least one word");
    }
    let mlp = mlp_config(common)?;
    let mut bars = Bars::new();
    let t0 = Instant::now();
    let (ds, set) = extract(common, &mut bars)?;
    let (vocabulary, net, report) = train_on_all(&set, *kind, k, &mlp, &mut bars)?;
    let (dataset, camera) = model_file::identify(&ds)?;
    let info = ModelInfo {
        format: FORMAT.to_string(),
        classes: set.classes.clone(),
        features: *kind,
        k,
        sift: SiftConfig { max_keypoints: common.max_keypoints, ..SiftConfig::default() },
        platform_box_px: set.platform_box,
        mlp: MlpInfo { widths: net.widths(), config: mlp, report: report.clone() },
        dataset,
        camera,
        trained_by: format!("tiltcam {}", env!("CARGO_PKG_VERSION")),
    };
    let widths = net.widths();
    model_file::save(out, &ClassifierModel { info, vocabulary, mlp: net })?;
    println!(
        "classify train: {} images, {} classes, {kind}, K = {k}, MLP {} — {} epochs (best {}, validation loss {}); wrote {} in {:.0} s",
        set.labels.len(),
        set.classes.len(),
        widths.iter().map(|w| w.to_string()).collect::<Vec<_>>().join("-"),
        report.epochs,
        report.best_epoch,
        report.best_validation_loss.map_or("none: too few images to hold any out".into(), |v| format!("{v:.4}")),
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// The geometric method on the same images: tiltcam's measured tilt, and the class nearest to it.
#[derive(Debug, Clone, Serialize)]
pub struct GeometricClasses {
    pub images: usize,
    /// Measured valid, and the class nearest to the measurement is the image's own.
    pub right: usize,
    /// Measured valid.
    pub valid: usize,
    /// `right / images`: an image measured invalid counts as wrong.
    pub accuracy: f64,
    /// CPU ms per image (one thread, decode excluded), median, as `tiltcam eval` reports it.
    pub time_ms_median: f64,
}

/// Run `tiltcam eval`'s own measurement (`eval::evaluate`, tiltcam's PnP
/// chain with demo.toml's settings) over the dataset, and score the class
/// nearest to each valid measured tilt.
fn geometric(ds: &Dataset, set: &LabelledSet, progress: &mut dyn Progress) -> Result<GeometricClasses> {
    progress.start("geometric method (tiltcam eval's chain)", 1);
    let vision = AppConfig::parse(crate::app::DEMO_CONFIG, Path::new("rt-config/demo.toml (built in)"))?.vision();
    let report = evaluate(&ds.dir, &vision, Method::Pnp, true)?;
    progress.finish();
    if report.per_image.len() != set.labels.len() {
        bail!(
            "{}: tiltcam eval measured {} images, the classifier read {}",
            ds.dir.display(),
            report.per_image.len(),
            set.labels.len()
        );
    }
    Ok(score_geometric(&report.per_image, &set.classes, &set.labels, report.time_ms.median))
}

/// The class accuracy of per-image measurements (dataset order, as `tiltcam
/// eval --per-image` writes them) against each image's class.
pub fn score_geometric(rows: &[PerImage], classes: &[String], labels: &[u32], time_ms_median: f64) -> GeometricClasses {
    let (mut right, mut valid) = (0, 0);
    for (row, &label) in rows.iter().zip(labels) {
        let Some([x, y]) = row.measured_deg.filter(|_| row.valid) else {
            continue;
        };
        valid += 1;
        right += (nearest_class(classes, x, y) == Some(label as usize)) as usize;
    }
    GeometricClasses {
        images: rows.len(),
        right,
        valid,
        accuracy: right as f64 / rows.len().max(1) as f64,
        time_ms_median,
    }
}

#[derive(Serialize)]
struct EvalOutput<'a> {
    dataset: String,
    command: String,
    max_keypoints: usize,
    report: &'a CrossValReport,
    geometric: Option<GeometricClasses>,
}

fn eval(
    common: &FeatureArgs,
    plan: &CrossValPlan,
    json: bool,
    markdown: Option<&Path>,
    with_geometric: bool,
) -> Result<ExitCode> {
    let mut bars = Bars::new();
    let (ds, set) = extract(common, &mut bars)?;
    let report = cross_validate(&set, plan, &mut bars)?;
    let geo = if with_geometric { Some(geometric(&ds, &set, &mut bars)?) } else { None };
    let out = EvalOutput {
        dataset: ds.dir.display().to_string(),
        command: command_line(),
        max_keypoints: common.max_keypoints,
        report: &report,
        geometric: geo,
    };
    let md = super::classify_table::eval_markdown(
        &out.dataset,
        &out.command,
        common.max_keypoints,
        &report,
        out.geometric.as_ref(),
    );
    print_and_write(&out, &md, json, markdown)
}

fn sweep_k(
    common: &FeatureArgs,
    ks: &[usize],
    plan: &CrossValPlan,
    json: bool,
    markdown: Option<&Path>,
) -> Result<ExitCode> {
    let mut bars = Bars::new();
    let (ds, set) = extract(common, &mut bars)?;
    let mut reports = Vec::new();
    for &k in ks {
        reports.push(cross_validate(&set, &CrossValPlan { k, ..plan.clone() }, &mut bars)?);
    }
    let md = super::classify_table::sweep_markdown(
        &ds.dir.display().to_string(),
        &command_line(),
        common.max_keypoints,
        &reports,
    );
    print_and_write(&reports, &md, json, markdown)
}

/// The report on stdout (JSON, or the markdown table) and the table into `markdown` if given.
fn print_and_write(report: &impl serde::Serialize, md: &str, json: bool, markdown: Option<&Path>) -> Result<ExitCode> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{md}");
    }
    if let Some(p) = markdown {
        write_file(p, md)?;
    }
    Ok(ExitCode::SUCCESS)
}

fn write_file(p: &Path, text: &str) -> Result<()> {
    if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("--markdown: cannot create {}", dir.display()))?;
    }
    std::fs::write(p, text).with_context(|| format!("--markdown: cannot write {}", p.display()))?;
    eprintln!("classify: wrote {}", p.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(measured: Option<[f64; 2]>, valid: bool) -> PerImage {
        PerImage {
            file: "f.png".into(),
            truth_deg: None,
            class: None,
            measured_deg: measured,
            sigma_deg: None,
            valid,
            reason: "none",
            inliers: 0,
        }
    }

    #[test]
    fn the_geometric_method_scores_the_class_nearest_to_each_valid_measurement() {
        let classes: Vec<String> = ["0", "x+1", "y+1"].iter().map(|s| s.to_string()).collect();
        let rows = [
            row(Some([0.1, 0.0]), true),  // 0, right
            row(Some([0.4, 0.7]), true),  // nearest y+1, truth x+1: wrong
            row(Some([0.0, 1.2]), false), // y+1 but refused: wrong
            row(None, false),             // no pose: wrong
            row(Some([0.0, 0.9]), true),  // y+1, right
        ];
        let g = score_geometric(&rows, &classes, &[0, 1, 2, 2, 2], 1.5);
        assert_eq!((g.images, g.valid, g.right), (5, 3, 2));
        assert!((g.accuracy - 0.4).abs() < 1e-12);
    }
}
