//! `/metrics` scraped by a real Prometheus: Debian's `prometheus` server
//! runs on a loopback port, scrapes a running `tiltcam demo --web` every
//! second, and answers PromQL through its HTTP API; `promtool check
//! metrics` lints the exposition. Both come from tests/peers/setup-peers.sh
//! (tests/run.sh runs it); this test never skips.

mod support;

use serde_json::Value;
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use support::web::{get, urlencode, WebDemo};

const SETUP_HINT: &str = "run `bash tests/peers/setup-peers.sh` (it installs Debian's prometheus package)";

fn tool(name: &str) -> std::path::PathBuf {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("{name} not found on PATH: {SETUP_HINT}"))
}

/// The Prometheus server, stopped when dropped.
struct Prometheus {
    child: Child,
    addr: SocketAddr,
}

impl Drop for Prometheus {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Prometheus {
    /// Scrape `target` every second, as job "tiltcam", cell "test".
    fn start(dir: &std::path::Path, target: SocketAddr) -> Prometheus {
        let config = dir.join("prometheus.yml");
        std::fs::write(
            &config,
            format!(
                "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n  evaluation_interval: 1s\n\
                 scrape_configs:\n  - job_name: tiltcam\n    static_configs:\n      - targets: ['{target}']\n        labels:\n          cell: test\n"
            ),
        )
        .unwrap();
        let addr: SocketAddr = format!("127.0.0.1:{}", support::web::free_port()).parse().unwrap();
        let child = Command::new(tool("prometheus"))
            .arg(format!("--config.file={}", config.display()))
            .arg(format!("--storage.tsdb.path={}", dir.join("data").display()))
            .arg(format!("--web.listen-address={addr}"))
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("prometheus.log")).unwrap())
            .spawn()
            .expect("prometheus starts");
        let p = Prometheus { child, addr };
        wait_for("Prometheus to be ready", || {
            std::net::TcpStream::connect(p.addr).is_ok() && get(p.addr, "/-/ready", &[]).status == 200
        });
        p
    }

    /// An instant PromQL query: the result vector.
    fn query(&self, promql: &str) -> Vec<Value> {
        let r = get(self.addr, &format!("/api/v1/query?query={}", urlencode(promql)), &[]);
        let v: Value = serde_json::from_slice(&r.body).unwrap_or_else(|e| panic!("{promql}: {e}: {}", r.text()));
        assert_eq!(v["status"], "success", "{promql}: {v}");
        v["data"]["result"].as_array().cloned().unwrap_or_default()
    }

    /// The single value of `promql`, once it has one.
    fn value(&self, promql: &str) -> f64 {
        let mut got = None;
        wait_for(&format!("a value of {promql}"), || {
            got = self.query(promql).first().and_then(|s| s["value"][1].as_str()).and_then(|v| v.parse().ok());
            got.is_some()
        });
        got.unwrap()
    }
}

/// Wait (generously: a loaded CI machine) until `ok`; fail naming `what`.
fn wait_for(what: &str, mut ok: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(t0.elapsed() < Duration::from_secs(90), "gave up waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// `tiltcam_frames_captured_total` as the demo itself serves it now.
fn captured_now(demo: &WebDemo) -> f64 {
    let text = demo.get("/metrics").text();
    text.lines()
        .find_map(|l| l.strip_prefix("tiltcam_frames_captured_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no tiltcam_frames_captured_total in\n{text}"))
}

fn promtool_check(dir: &std::path::Path, name: &str, text: &str) {
    let file = dir.join(name);
    std::fs::write(&file, text).unwrap();
    let out = Command::new(tool("promtool"))
        .args(["check", "metrics"])
        .stdin(std::fs::File::open(&file).unwrap())
        .output()
        .expect("promtool runs");
    assert!(
        out.status.success(),
        "promtool check metrics on {}: {}{}",
        file.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn prometheus_scrapes_the_running_demo() {
    let dir = support::fresh_dir("prometheus");
    // With the OPC UA server on, whose publish latency is served beside the Modbus one.
    let pki = dir.join("pki");
    let demo = WebDemo::start(
        "prometheus",
        0,
        &["--seconds", "300", "--opcua", "opc.tcp://127.0.0.1:0", "--opcua-pki", pki.to_str().unwrap()],
    );

    // The exposition, in both formats, passes Prometheus' own linter.
    let text = demo.get("/metrics");
    assert_eq!(text.status, 200);
    assert!(text.header("content-type").unwrap().starts_with("text/plain; version=0.0.4"), "{text:?}");
    promtool_check(&dir, "metrics.txt", &text.text());
    let om = get(demo.addr, "/metrics", &[("Accept", "application/openmetrics-text; version=1.0.0")]);
    assert!(om.header("content-type").unwrap().starts_with("application/openmetrics-text"));
    assert!(om.text().ends_with("# EOF\n"));

    let prom = Prometheus::start(&dir, demo.addr);
    assert_eq!(prom.value("up{job=\"tiltcam\"}"), 1.0, "Prometheus reaches the demo");
    let targets: Value = serde_json::from_slice(&get(prom.addr, "/api/v1/targets", &[]).body).unwrap();
    let target = &targets["data"]["activeTargets"][0];
    assert_eq!(target["health"], "up", "{target}");
    assert_eq!(target["lastError"], "", "Prometheus parsed the OpenMetrics scrape: {target}");

    // The frame count PromQL returns is the demo's: at least what the demo
    // served before the query waited a scrape, at most what it serves after.
    let before = captured_now(&demo);
    let mut seen = 0.0;
    wait_for("a scrape after the demo's own count", || {
        seen = prom.value("tiltcam_frames_captured_total{job=\"tiltcam\",cell=\"test\"}");
        seen >= before
    });
    let after = captured_now(&demo);
    assert!(before > 0.0 && before <= seen && seen <= after, "demo {before} ≤ Prometheus {seen} ≤ demo {after}");

    // What a fleet dashboard asks.
    let rate = prom.value("sum(rate(tiltcam_frames_captured_total[5s]))");
    assert!(rate > 0.0, "frames per second {rate}");
    let e2e_p99 =
        prom.value("histogram_quantile(0.99, sum by (le) (rate(tiltcam_end_to_end_latency_seconds_bucket[10s])))");
    assert!(e2e_p99.is_finite() && e2e_p99 > 0.0, "e2e p99 {e2e_p99} s");
    let opcua_p99 =
        prom.value("histogram_quantile(0.99, sum by (le) (rate(tiltcam_opcua_publish_latency_seconds_bucket[10s])))");
    assert!(opcua_p99.is_finite() && opcua_p99 > 0.0, "OPC UA publish p99 {opcua_p99} s");
    assert!(prom.value("tiltcam_opcua_publish_latency_seconds_count") > 0.0, "every measurement published");
    assert_eq!(prom.value("count(tiltcam_stage_service_seconds_count)"), 6.0, "one histogram per stage");
    assert!(prom.value("sum(tiltcam_frame_cpu_seconds_count)") > 0.0);
    assert!(prom.value("sum(tiltcam_frames_total)") > 0.0, "frames by kind");
    assert_eq!(prom.value("tiltcam_plc_link_up"), 1.0, "the demo's PLC simulator is connected");
    assert_eq!(prom.value("tiltcam_reference_epoch"), 1.0);
    let alarms = tiltcam::messages::AlarmCode::ALL.len() - 1;
    assert_eq!(prom.value("count(tiltcam_alarm_active)"), alarms as f64, "one series per alarm");
    assert!(prom.value("sum(tiltcam_alarm_active)") <= 1.0, "at most the one alarm the PLC is shown");
    let build = prom.query("tiltcam_build_info");
    assert_eq!(build[0]["metric"]["version"], env!("CARGO_PKG_VERSION"), "{build:?}");

    // The fleet dashboard's every query is valid PromQL over metrics the demo serves.
    let dashboard: Value = serde_json::from_str(
        &std::fs::read_to_string(support::repo_file("deploy/grafana/tiltcam-fleet.json")).unwrap(),
    )
    .unwrap();
    let exposition = text.text();
    let mut queries = 0;
    for panel in dashboard["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().unwrap() {
            let expr = target["expr"].as_str().unwrap().replace("$cell", ".*");
            let series = prom.query(&expr);
            let title = &panel["title"];
            // Only the drops and refusals (shown when above 0) may be empty in a clean demo.
            assert!(!series.is_empty() || expr.ends_with("> 0"), "{title}: {expr} returns nothing");
            for name in
                expr.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).filter(|w| w.starts_with("tiltcam_"))
            {
                assert!(exposition.contains(name), "{title}: {name} is not served");
            }
            queries += 1;
        }
    }
    assert!(queries >= 10, "{queries} dashboard queries");
}

/// The shipped scrape config and its alert rules pass promtool.
#[test]
fn the_shipped_prometheus_config_is_valid() {
    for (what, file) in [("config", "deploy/prometheus/tiltcam.yml"), ("rules", "deploy/prometheus/tiltcam-alerts.yml")]
    {
        let out = Command::new(tool("promtool")).args(["check", what]).arg(support::repo_file(file)).output().unwrap();
        assert!(out.status.success(), "promtool check {what} {file}: {}", String::from_utf8_lossy(&out.stderr));
    }
}
