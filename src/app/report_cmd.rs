//! `tiltcam report DIR` (render a report again) and `tiltcam accept --report
//! DIR …` (the plant's acceptance test: every budget holds, or exit 1 naming
//! each that failed), and the end-of-run report of `run`/`demo --report DIR`.
//!
//! A budget file is TOML (rt-config/budget-example.toml is the commented
//! example):
//!
//! ```toml
//! require_realtime = true        # fail when the run was best-effort
//! [e2e]                          # capture -> registers acknowledged by the PLC, µs
//! p99_us = 6000
//! p9999_us = 15000
//! [stages.orb]                   # service time of one stage, µs
//! p99_us = 5000
//! [frames]
//! max_dropped = 0                # Σ dropped, every reason
//! min_captured = 1000
//! [frames.max_dropped_by_reason]
//! stale = 0
//! [cpu_per_frame.keyframe]       # thread CPU of one frame over all stages, µs
//! p50_us = 5000
//! [cpu_per_frame.tracked]
//! p50_us = 1500
//! ```
//!
//! Latency keys: `p50_us`, `p90_us`, `p99_us`, `p999_us`, `p9999_us`,
//! `max_us` (a limit is inclusive: the figure must be ≤ it). The frame
//! accounting must be exact in every accepted report.

use crate::telemetry::report::{self, fmt_us, LatencyJson, ReportJson};
use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::ExitCode;

/// Limits on one latency distribution, µs (absent: not checked).
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LatencyLimits {
    pub p50_us: Option<u64>,
    pub p90_us: Option<u64>,
    pub p99_us: Option<u64>,
    pub p999_us: Option<u64>,
    pub p9999_us: Option<u64>,
    pub max_us: Option<u64>,
}

impl LatencyLimits {
    fn iter(&self) -> impl Iterator<Item = (&'static str, u64)> {
        [
            ("p50_us", self.p50_us),
            ("p90_us", self.p90_us),
            ("p99_us", self.p99_us),
            ("p999_us", self.p999_us),
            ("p9999_us", self.p9999_us),
            ("max_us", self.max_us),
        ]
        .into_iter()
        .filter_map(|(k, v)| v.map(|v| (k, v)))
    }

    fn set(&mut self, key: &str, v: u64) {
        let slot = match key {
            "p50_us" => &mut self.p50_us,
            "p90_us" => &mut self.p90_us,
            "p99_us" => &mut self.p99_us,
            "p999_us" => &mut self.p999_us,
            "p9999_us" => &mut self.p9999_us,
            _ => &mut self.max_us,
        };
        *slot = Some(v);
    }
}

#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FrameLimits {
    pub max_dropped: Option<u64>,
    #[serde(default)]
    pub max_dropped_by_reason: BTreeMap<String, u64>,
    pub min_captured: Option<u64>,
}

/// A budget file (see the module docs).
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    #[serde(default)]
    pub require_realtime: bool,
    #[serde(default)]
    pub e2e: LatencyLimits,
    #[serde(default)]
    pub stages: BTreeMap<String, LatencyLimits>,
    #[serde(default)]
    pub frames: FrameLimits,
    /// By frame kind (`keyframe`, `tracked`): the CPU one measured frame cost over all stages.
    #[serde(default)]
    pub cpu_per_frame: BTreeMap<String, LatencyLimits>,
}

impl Budget {
    pub fn parse(text: &str, path: &Path) -> Result<Budget> {
        toml::from_str(text).map_err(|e| {
            let at = e.span().map(|s| format!(":{}", text[..s.start.min(text.len())].matches('\n').count() + 1));
            anyhow!("{}{}: {}", path.display(), at.unwrap_or_default(), e.message())
        })
    }

    pub fn load(path: &Path) -> Result<Budget> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the budget file", path.display()))?;
        Self::parse(&text, path)
    }

    fn is_empty(&self) -> bool {
        !self.require_realtime
            && self.e2e.iter().next().is_none()
            && self.stages.values().all(|l| l.iter().next().is_none())
            && self.frames == FrameLimits::default()
            && self.cpu_per_frame.values().all(|l| l.iter().next().is_none())
    }
}

/// Budgets given on the command line, added to (and overriding) the file's.
#[derive(Debug, Clone, Default)]
pub struct CliBudgets {
    pub max_e2e_p99_us: Option<u64>,
    pub max_e2e_p9999_us: Option<u64>,
    /// `STAGE=N`: the stage's service-time p99 in µs.
    pub max_stage_p99_us: Vec<String>,
    pub max_dropped: Option<u64>,
    pub require_realtime: bool,
    /// Median CPU per keyframe / tracked frame over all stages, µs.
    pub max_keyframe_cpu_p50_us: Option<u64>,
    pub max_tracked_cpu_p50_us: Option<u64>,
}

impl CliBudgets {
    fn apply(&self, b: &mut Budget) -> Result<()> {
        if let Some(v) = self.max_e2e_p99_us {
            b.e2e.set("p99_us", v);
        }
        if let Some(v) = self.max_e2e_p9999_us {
            b.e2e.set("p9999_us", v);
        }
        for s in &self.max_stage_p99_us {
            let (name, v) = s
                .split_once('=')
                .ok_or_else(|| anyhow!("--max-stage-p99-us {s:?}: write STAGE=MICROSECONDS, e.g. orb=5000"))?;
            let v: u64 = v
                .trim()
                .parse()
                .map_err(|_| anyhow!("--max-stage-p99-us {s:?}: {v:?} is not a whole number of microseconds"))?;
            b.stages.entry(name.trim().to_string()).or_default().set("p99_us", v);
        }
        if let Some(v) = self.max_dropped {
            b.frames.max_dropped = Some(v);
        }
        b.require_realtime |= self.require_realtime;
        for (kind, v) in [("keyframe", self.max_keyframe_cpu_p50_us), ("tracked", self.max_tracked_cpu_p50_us)] {
            if let Some(v) = v {
                b.cpu_per_frame.entry(kind.to_string()).or_default().set("p50_us", v);
            }
        }
        Ok(())
    }
}

/// One checked budget.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub ok: bool,
    /// e.g. `e2e p99_us`, `stages.orb p99_us`, `frames max_dropped`.
    pub budget: String,
    pub detail: String,
}

fn check_latency(out: &mut Vec<Verdict>, what: &str, l: Option<&LatencyJson>, limits: &LatencyLimits) {
    for (key, limit) in limits.iter() {
        let budget = format!("{what} {key} ≤ {limit}");
        match l.filter(|l| l.count > 0) {
            None => out.push(Verdict { ok: false, budget, detail: format!("the report has no {what} samples") }),
            Some(l) => {
                let v = l.get(key).expect("known key");
                out.push(Verdict {
                    ok: v <= limit,
                    budget,
                    detail: format!("measured {v} µs ({}) over {} samples", fmt_us(v), l.count),
                });
            }
        }
    }
}

/// Check every budget against a report.
pub fn check(r: &ReportJson, b: &Budget) -> Vec<Verdict> {
    let mut out = Vec::new();
    let f = &r.frames;
    let exact = f.captured == f.measured + f.dropped.values().sum::<u64>();
    out.push(Verdict {
        ok: exact,
        budget: "frames accounting exact".into(),
        detail: format!(
            "captured {} = measured {} + dropped {}",
            f.captured,
            f.measured,
            f.dropped.values().sum::<u64>()
        ),
    });
    if !r.complete {
        out.push(Verdict {
            ok: false,
            budget: "report complete".into(),
            detail: "a periodic report of a run still going: accept the end-of-run report".into(),
        });
    }
    if b.require_realtime {
        out.push(Verdict {
            ok: !r.best_effort,
            budget: "require_realtime".into(),
            detail: if r.best_effort {
                "the run was best-effort (see rt_grants in report.json)".into()
            } else {
                "real-time granted as configured".into()
            },
        });
    }
    if let Some(m) = b.frames.min_captured {
        out.push(Verdict {
            ok: f.captured >= m,
            budget: format!("frames min_captured ≥ {m}"),
            detail: format!("captured {}", f.captured),
        });
    }
    if let Some(m) = b.frames.max_dropped {
        out.push(Verdict {
            ok: f.dropped_total <= m,
            budget: format!("frames max_dropped ≤ {m}"),
            detail: format!("dropped {} {:?}", f.dropped_total, f.dropped),
        });
    }
    for (why, m) in &b.frames.max_dropped_by_reason {
        let n = f.dropped.get(why).copied().unwrap_or(0);
        out.push(Verdict {
            ok: n <= *m,
            budget: format!("frames dropped {why} ≤ {m}"),
            detail: format!("dropped {why}: {n}"),
        });
    }
    check_latency(&mut out, "e2e", Some(&r.e2e), &b.e2e);
    for (stage, limits) in &b.stages {
        let what = format!("stages.{stage}");
        if !r.stages.contains_key(stage) && limits.iter().next().is_some() {
            let known: Vec<&str> = r.stages.keys().map(|s| s.as_str()).collect();
            out.push(Verdict {
                ok: false,
                budget: what,
                detail: format!("no stage {stage:?} in the report (it has {})", known.join(", ")),
            });
            continue;
        }
        check_latency(&mut out, &what, r.stages.get(stage), limits);
    }
    for (kind, limits) in &b.cpu_per_frame {
        let what = format!("cpu_per_frame.{kind}");
        if !crate::telemetry::report::FRAME_KIND_NAMES.contains(&kind.as_str()) {
            out.push(Verdict {
                ok: false,
                budget: what,
                detail: format!("no frame kind {kind:?} (keyframe, tracked)"),
            });
            continue;
        }
        check_latency(&mut out, &what, r.cpu_per_frame.get(kind), limits);
    }
    out
}

/// `tiltcam accept` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct AcceptArgs {
    /// The report directory (from `tiltcam run/demo --report DIR`).
    #[arg(long, value_name = "DIR")]
    pub report: std::path::PathBuf,
    /// Budget file (TOML; see rt-config/budget-example.toml).
    #[arg(long, value_name = "FILE")]
    pub budget: Option<std::path::PathBuf>,
    /// End to end (capture -> PLC ack) p99 limit, µs.
    #[arg(long, value_name = "US")]
    pub max_e2e_p99_us: Option<u64>,
    /// End to end p99.99 limit, µs.
    #[arg(long, value_name = "US")]
    pub max_e2e_p9999_us: Option<u64>,
    /// A stage's service-time p99 limit, µs (repeatable): --max-stage-p99-us orb=5000.
    #[arg(long, value_name = "STAGE=US")]
    pub max_stage_p99_us: Vec<String>,
    /// Most frames dropped, every reason together.
    #[arg(long, value_name = "N")]
    pub max_dropped: Option<u64>,
    /// Fail when the run was best-effort.
    #[arg(long)]
    pub require_realtime: bool,
    /// Median CPU per keyframe over all stages (thread CPU time), µs.
    #[arg(long, value_name = "US")]
    pub max_keyframe_cpu_p50_us: Option<u64>,
    /// Median CPU per tracked frame over all stages, µs.
    #[arg(long, value_name = "US")]
    pub max_tracked_cpu_p50_us: Option<u64>,
}

pub fn accept_command(a: &AcceptArgs) -> Result<ExitCode> {
    let cli = CliBudgets {
        max_e2e_p99_us: a.max_e2e_p99_us,
        max_e2e_p9999_us: a.max_e2e_p9999_us,
        max_stage_p99_us: a.max_stage_p99_us.clone(),
        max_dropped: a.max_dropped,
        require_realtime: a.require_realtime,
        max_keyframe_cpu_p50_us: a.max_keyframe_cpu_p50_us,
        max_tracked_cpu_p50_us: a.max_tracked_cpu_p50_us,
    };
    accept(&a.report, a.budget.as_deref(), &cli)
}

/// `tiltcam report` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// The report directory (report.json and report.hlog are read, report.txt and report.svg written).
    pub dir: std::path::PathBuf,
}

pub fn report_command(a: &ReportArgs) -> Result<ExitCode> {
    rerender(&a.dir)
}

/// `tiltcam accept`: 0 when every budget holds, 1 otherwise.
pub fn accept(dir: &Path, budget_file: Option<&Path>, cli: &CliBudgets) -> Result<ExitCode> {
    let mut b = match budget_file {
        Some(p) => Budget::load(p)?,
        None => Budget::default(),
    };
    cli.apply(&mut b)?;
    if b.is_empty() {
        bail!("no budget given: use --budget FILE (TOML, see rt-config/budget-example.toml) or --max-e2e-p99-us N, --max-stage-p99-us STAGE=N, --max-dropped N");
    }
    let r = report::load_json(dir)?;
    let verdicts = check(&r, &b);
    let failed = verdicts.iter().filter(|v| !v.ok).count();
    println!("tiltcam accept: {} ({}, {:.1} s, {} frames)", dir.display(), r.source, r.seconds, r.frames.captured);
    for v in &verdicts {
        println!("  {}  {:<34} {}", if v.ok { "ok  " } else { "FAIL" }, v.budget, v.detail);
    }
    if failed == 0 {
        println!("ACCEPTED: all {} budgets hold", verdicts.len());
        Ok(ExitCode::SUCCESS)
    } else {
        println!(
            "REJECTED: {failed} of {} budgets failed: {}",
            verdicts.len(),
            verdicts.iter().filter(|v| !v.ok).map(|v| v.budget.as_str()).collect::<Vec<_>>().join("; ")
        );
        Ok(ExitCode::from(1))
    }
}

/// `tiltcam report DIR`.
pub fn rerender(dir: &Path) -> Result<ExitCode> {
    let text = report::rerender(dir)?;
    print!("{text}");
    eprintln!("rendered {} and {} in {}", report::TEXT_FILE, report::PLOT_FILE, dir.display());
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::report::FramesJson;

    fn report() -> ReportJson {
        let mut r = ReportJson { complete: true, ..Default::default() };
        r.frames = FramesJson {
            captured: 100,
            measured: 97,
            dropped: [("stale".to_string(), 3)].into(),
            dropped_total: 3,
            accounting_exact: true,
        };
        r.e2e = LatencyJson {
            count: 97,
            p50_us: 9000,
            p90_us: 10000,
            p99_us: 12000,
            p999_us: 14000,
            p9999_us: 14000,
            max_us: 14000,
        };
        r.stages.insert(
            "orb".into(),
            LatencyJson {
                count: 100,
                p50_us: 4000,
                p90_us: 4500,
                p99_us: 5200,
                p999_us: 6000,
                p9999_us: 6000,
                max_us: 6000,
            },
        );
        r
    }

    #[test]
    fn budget_file_parses_and_names_a_bad_line() {
        let text = std::fs::read_to_string(crate::repo_dir().join("rt-config/budget-example.toml")).unwrap();
        let b = Budget::parse(&text, Path::new("budget-example.toml")).unwrap();
        assert!(
            b.require_realtime && b.e2e.p99_us.is_some() && !b.stages.is_empty() && b.frames.max_dropped.is_some(),
            "{b:?}"
        );
        let e = Budget::parse("[e2e]\np99_us = 10\np98_us = 3\n", Path::new("b.toml")).unwrap_err().to_string();
        assert!(e.contains("b.toml:3") && e.contains("p98_us"), "{e}");
    }

    #[test]
    fn verdicts_name_each_failed_budget() {
        let mut b = Budget::default();
        CliBudgets {
            max_e2e_p99_us: Some(11_000),
            max_stage_p99_us: vec!["orb=6000".into(), "pose=100".into()],
            max_dropped: Some(0),
            ..Default::default()
        }
        .apply(&mut b)
        .unwrap();
        b.frames.max_dropped_by_reason.insert("stale".into(), 5);
        let v = check(&report(), &b);
        let failed: Vec<&str> = v.iter().filter(|v| !v.ok).map(|v| v.budget.as_str()).collect();
        assert_eq!(failed, ["frames max_dropped ≤ 0", "e2e p99_us ≤ 11000", "stages.pose"], "{v:#?}");
        assert!(v.iter().any(|v| v.ok && v.budget == "stages.orb p99_us ≤ 6000"));
        assert!(v.iter().any(|v| v.ok && v.budget == "frames dropped stale ≤ 5"));
        assert!(v.iter().any(|v| v.ok && v.budget == "frames accounting exact"));
    }

    #[test]
    fn best_effort_incomplete_or_unbalanced_reports_fail() {
        let mut r = report();
        r.best_effort = true;
        r.complete = false;
        r.frames.captured = 101;
        let b = Budget { require_realtime: true, ..Default::default() };
        let failed: Vec<String> = check(&r, &b).into_iter().filter(|v| !v.ok).map(|v| v.budget).collect();
        assert_eq!(failed, ["frames accounting exact", "report complete", "require_realtime"]);
        // no e2e samples is a failure, not a pass
        let mut r = report();
        r.e2e = LatencyJson::default();
        let b = Budget { e2e: LatencyLimits { p99_us: Some(1), ..Default::default() }, ..Default::default() };
        let v = check(&r, &b);
        assert!(v.iter().any(|v| !v.ok && v.detail.contains("no e2e samples")), "{v:?}");
    }

    #[test]
    fn bad_cli_budgets_are_errors() {
        let mut b = Budget::default();
        let e = CliBudgets { max_stage_p99_us: vec!["orb".into()], ..Default::default() }
            .apply(&mut b)
            .unwrap_err()
            .to_string();
        assert!(e.contains("STAGE=MICROSECONDS"), "{e}");
        let e = CliBudgets { max_stage_p99_us: vec!["orb=5ms".into()], ..Default::default() }
            .apply(&mut b)
            .unwrap_err()
            .to_string();
        assert!(e.contains("5ms"), "{e}");
    }
}
