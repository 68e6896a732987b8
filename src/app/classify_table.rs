//! The markdown of `tiltcam classify eval --markdown` and `sweep-k
//! --markdown`: the study's table (feature kind × model → accuracy), the
//! same for macro-F1, the times, and the geometric method beside it.

use super::classify::GeometricClasses;
use crate::measure::classify::crossval::{CrossValReport, ModelKind, ModelResult};
use crate::measure::classify::histogram::FeatureKind;
use std::fmt::Write;

fn kind_title(k: FeatureKind) -> String {
    match k {
        FeatureKind::Bovw => "pure bag of words".into(),
        FeatureKind::Spatial { grid } => format!("per-cell histograms, {grid}×{grid} grid"),
        FeatureKind::Pyramid { grid } => format!("spatial pyramid, 1×1 … {grid}×{grid}"),
    }
}

fn pct(v: f64) -> String {
    format!("{:.1} %", v * 100.0)
}

fn kinds_and_models(r: &CrossValReport) -> (Vec<FeatureKind>, Vec<ModelKind>) {
    let mut kinds: Vec<FeatureKind> = Vec::new();
    let mut models: Vec<ModelKind> = Vec::new();
    for x in &r.results {
        if !kinds.contains(&x.features) {
            kinds.push(x.features);
        }
        if !models.contains(&x.model) {
            models.push(x.model);
        }
    }
    (kinds, models)
}

fn find(r: &CrossValReport, k: FeatureKind, m: ModelKind) -> Option<&ModelResult> {
    r.results.iter().find(|x| x.features == k && x.model == m)
}

fn grid_table(out: &mut String, r: &CrossValReport, cell: impl Fn(&ModelResult) -> String) {
    let (kinds, models) = kinds_and_models(r);
    let _ = writeln!(out, "| features | {} |", models.iter().map(|m| m.title()).collect::<Vec<_>>().join(" | "));
    let _ = writeln!(out, "|---|{}", "---|".repeat(models.len()));
    for k in kinds {
        let cells: Vec<String> =
            models.iter().map(|&m| find(r, k, m).map(&cell).unwrap_or_else(|| "—".into())).collect();
        let _ = writeln!(out, "| {} | {} |", kind_title(k), cells.join(" | "));
    }
}

fn dataset_name(dataset: &str) -> &str {
    std::path::Path::new(dataset).file_name().and_then(|n| n.to_str()).unwrap_or(dataset)
}

fn cap_text(max_keypoints: usize) -> String {
    if max_keypoints > 0 {
        format!("SIFT capped at {max_keypoints} keypoints")
    } else {
        "SIFT uncapped".into()
    }
}

/// `classify eval --markdown`.
pub fn eval_markdown(
    dataset: &str,
    command: &str,
    max_keypoints: usize,
    r: &CrossValReport,
    geo: Option<&GeometricClasses>,
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "### {} — {} images, {} classes, K = {}, {} folds, {}\n",
        dataset_name(dataset),
        r.images,
        r.classes.len(),
        r.k,
        r.folds,
        cap_text(max_keypoints)
    );
    let _ = writeln!(s, "`{command}`\n");
    let _ = writeln!(
        s,
        "Accuracy (every image predicted once, by the fold that held it out; chance {}):\n",
        pct(1.0 / r.classes.len().max(1) as f64)
    );
    grid_table(&mut s, r, |x| pct(x.scores.accuracy));
    if let Some(g) = geo {
        let _ = writeln!(
            s,
            "\nThe geometric method on the same images (tiltcam's measured tilt, the class nearest to it): **{}** ({} of {} right, {} measured valid; {:.2} ms CPU per image, median).",
            pct(g.accuracy),
            g.right,
            g.images,
            g.valid,
            g.time_ms_median
        );
    }
    let _ = writeln!(s, "\nMacro-F1:\n");
    grid_table(&mut s, r, |x| format!("{:.3}", x.scores.macro_f1));
    let _ = writeln!(s, "\nTrain time per fold (s, wall) / predict per image, model only (µs CPU) / predict per image with its features (ms CPU):\n");
    grid_table(&mut s, r, |x| format!("{:.2} / {:.0} / {:.1}", x.train_s, x.predict_us, x.predict_with_features_ms));
    let _ = writeln!(
        s,
        "\nPer image: {:.0} SIFT keypoints, SIFT {:.1} ms CPU, visual words {:.2} ms CPU; K-means {:.2} s per fold. One thread for OpenCV and for candle (RAYON_NUM_THREADS, default 1).",
        r.keypoints_per_image, r.sift_ms_per_image, r.words_ms_per_image, r.vocabulary_s
    );
    if let Some(best) = r.results.iter().max_by(|a, b| a.scores.accuracy.total_cmp(&b.scores.accuracy)) {
        let _ = writeln!(
            s,
            "\nConfusion matrix of the best ({} on {}, {}); rows the true class, columns the predicted one:\n",
            best.model.title(),
            kind_title(best.features),
            pct(best.scores.accuracy)
        );
        let _ = writeln!(s, "| true \\ predicted | {} |", r.classes.join(" | "));
        let _ = writeln!(s, "|---|{}", "---|".repeat(r.classes.len()));
        for (c, row) in r.classes.iter().zip(&best.scores.confusion) {
            let cells: Vec<String> =
                row.iter().map(|&v| if v == 0 { "·".to_string() } else { v.to_string() }).collect();
            let _ = writeln!(s, "| {c} | {} |", cells.join(" | "));
        }
    }
    s.push('\n');
    s
}

/// `classify sweep-k --markdown`.
pub fn sweep_markdown(dataset: &str, command: &str, max_keypoints: usize, reports: &[CrossValReport]) -> String {
    let mut s = String::new();
    let Some(first) = reports.first() else {
        return s;
    };
    let (kinds, models) = kinds_and_models(first);
    let _ = writeln!(
        s,
        "### K sweep — {}, {} images, {} folds, {}\n",
        dataset_name(dataset),
        first.images,
        first.folds,
        cap_text(max_keypoints)
    );
    let _ = writeln!(s, "`{command}`\n");
    let cols: Vec<(FeatureKind, ModelKind)> = kinds.iter().flat_map(|&k| models.iter().map(move |&m| (k, m))).collect();
    let head: Vec<String> = cols.iter().map(|(k, m)| format!("{} {}", m.title(), kind_title(*k))).collect();
    let _ = writeln!(
        s,
        "Accuracy, and train time per fold (s) / predict per image with features (ms); K-means time per fold:\n"
    );
    let _ = writeln!(s, "| K | {} | K-means (s) |", head.join(" | "));
    let _ = writeln!(s, "|---|{}---|", "---|".repeat(cols.len()));
    for r in reports {
        let cells: Vec<String> = cols
            .iter()
            .map(|&(k, m)| {
                find(r, k, m)
                    .map(|x| {
                        format!(
                            "{} ({:.1} s / {:.1} ms)",
                            pct(x.scores.accuracy),
                            x.train_s,
                            x.predict_with_features_ms
                        )
                    })
                    .unwrap_or_else(|| "—".into())
            })
            .collect();
        let _ = writeln!(s, "| {} | {} | {:.2} |", r.k, cells.join(" | "), r.vocabulary_s);
    }
    s.push('\n');
    s
}
