//! The OPC UA server against a client nobody here wrote: asyncua (PyPI,
//! tests/peers/opcua_client.py) against a running `tiltcam demo --opcua`
//! with a camera stall injected, its certificate made beforehand by the
//! install step `tiltcam opcua-cert`. It finds that certificate in the
//! server's endpoints, browses to the variables in the
//! device's own namespace, reads TiltX with its EURange and
//! EngineeringUnits, gets every measurement the server published (its
//! Heartbeat count) over a subscription with sampling interval 0 (in order,
//! the demo's own values) and fewer with a percent
//! deadband, is refused ForceKeyframe anonymously and has it done as the
//! user on the Basic256Sha256 Sign&Encrypt endpoint (a keyframe next), and
//! sees the stall as StatusCode Bad, DeviceHealth FAILURE and an alarm
//! event raised and cleared, and a
//! re-reference as DeviceHealth CHECK_FUNCTION while it runs. Peers from
//! tests/peers/setup-peers.sh (tests/run.sh runs it); this test never skips.

mod support;

use serde_json::Value;
use std::collections::HashMap;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;
use support::web::WebDemo;

const SETUP_HINT: &str = "run `bash tests/peers/setup-peers.sh` (asyncua in .venv-peers)";

fn peer_python() -> PathBuf {
    let p = match std::env::var_os("TILTCAM_PEER_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => support::repo().join(".venv-peers/bin/python"),
    };
    assert!(p.exists(), "peer Python {} not found: {SETUP_HINT}", p.display());
    let ok = Command::new(&p).args(["-c", "import asyncua"]).status().is_ok_and(|s| s.success());
    assert!(ok, "asyncua is not importable by {}: {SETUP_HINT}", p.display());
    p
}

/// The demo's live rows: seq → (measured x as printed, true x).
fn rows(lines: &[String]) -> HashMap<u64, (f64, f64)> {
    lines
        .iter()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            Some((f.first()?.parse().ok()?, (f.get(3)?.parse().ok()?, f.get(1)?.parse().ok()?)))
        })
        .collect()
}

#[test]
fn a_plant_client_browses_reads_subscribes_and_calls() {
    let python = peer_python();
    let dir = support::fresh_dir("opcua");
    let users = dir.join("opcua-users");
    std::fs::write(&users, "# who may call the methods\noperator:opcua-test-password\n").unwrap();
    std::fs::set_permissions(&users, std::fs::Permissions::from_mode(0o600)).unwrap();
    let (pki, json) = (dir.join("pki"), dir.join("demo.json"));
    // The install step: the certificate the server must present (and not make again).
    let made = Command::new(env!("CARGO_BIN_EXE_tiltcam")).args(["opcua-cert", "--pki"]).arg(&pki).output().unwrap();
    assert!(made.status.success(), "tiltcam opcua-cert: {}", String::from_utf8_lossy(&made.stderr));
    assert!(String::from_utf8_lossy(&made.stdout).contains("tiltcam opcua-cert: made"), "{made:?}");
    let installed = std::fs::read(pki.join("own/cert.der")).expect("opcua-cert made own/cert.der");
    let demo = WebDemo::start(
        "opcua",
        1,
        &[
            "--seconds",
            "300",
            "--json",
            json.to_str().unwrap(),
            "--opcua",
            "opc.tcp://127.0.0.1:0",
            "--opcua-users",
            users.to_str().unwrap(),
            "--opcua-pki",
            pki.to_str().unwrap(),
            "--inject-faults",
            "camera_stall",
            "--fault-every",
            "30",
            "--fault-duration",
            "3",
            "--fault-count",
            "2",
        ],
    );
    let (mut url, mut made_certificate) = (None, false);
    while url.is_none() {
        let line = demo.stderr.recv_timeout(Duration::from_secs(60)).expect("the demo names its OPC UA endpoint");
        made_certificate |= line.contains("no server certificate was installed");
        url = line.split("OPC UA server on ").nth(1).map(str::to_string);
    }
    let url = url.unwrap();
    // The first stall comes 5 s after the start, the second 30 s later: the
    // client reads and subscribes between them, and waits for the second.
    std::thread::sleep(Duration::from_secs(10));
    assert!(!made_certificate, "the server made a certificate over the installed one");
    let out = Command::new(&python)
        .arg(support::repo_file("tests/peers/opcua_client.py"))
        .args([&url, "operator", "opcua-test-password"])
        .arg(&pki)
        .arg(&dir)
        .output()
        .expect("the asyncua script runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "asyncua client failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let r: Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    let rows = rows(&demo.stdout.lock().unwrap());
    drop(demo);

    // The certificate the server presents is the installed one, still on disk unchanged.
    let hex: String = installed.iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(r["endpoint_certificates"], serde_json::json!([hex]), "the endpoints' certificate");
    assert_eq!(std::fs::read(pki.join("own/cert.der")).unwrap(), installed);

    // Browsing: the device's own namespace, every browse name in it.
    assert!(r["namespace"].as_str().unwrap().starts_with("urn:tiltcam:"), "{}", r["namespace"]);
    let ns = r["namespace_index"].as_u64().unwrap();
    assert!(ns > 0);
    assert_eq!(r["browse_names_ns"], serde_json::json!([ns]), "browse names in urn:tiltcam:…, not namespace 0");
    let children: Vec<&str> = r["children"].as_array().unwrap().iter().filter_map(Value::as_str).collect();
    for name in tiltcam::opcua::model::MEASUREMENT_VARIABLES.iter().chain(&tiltcam::opcua::model::METHODS).chain(&[
        "AlarmCode",
        "ActiveAlarms",
        "DeviceHealth",
        "Manufacturer",
        "Model",
        "SerialNumber",
    ]) {
        assert!(children.contains(name), "{name} missing from {children:?}");
    }
    // TiltX: an AnalogItemType in degrees over ±10°.
    let tx = &r["tilt_x"];
    assert_eq!(tx["type_definition"], 2368, "AnalogItemType");
    assert_eq!(tx["eu_range"], serde_json::json!([-10.0, 10.0]));
    assert_eq!(tx["unit_id"], tiltcam::opcua::model::unece_unit_id("DD"));
    assert_eq!(tx["unit_namespace"], tiltcam::opcua::model::UNECE_NAMESPACE);
    assert_eq!(tx["unit_display"], "°");
    assert_eq!(r["alarm_names"]["10"], "camera_stalled", "the register map's alarm names");
    assert_eq!(r["identity"]["SoftwareRevision"], env!("CARGO_PKG_VERSION"));

    // Every measurement the server published, in order, with the demo's own
    // values. The server's Heartbeat counts its updates (+1 each): a run of
    // consecutive Heartbeats is every update it made in that span, and each
    // update's capture time (SourceTimestamp) must come as a FrameSeq too.
    // Frames the server never took from its slot (a late poll on a loaded
    // host) are not its to send: those gaps are bounded by its own count.
    let pairs = |key: &str| -> Vec<(u64, f64)> {
        r["every"][key].as_array().unwrap().iter().map(|p| (p[0].as_u64().unwrap(), p[1].as_f64().unwrap())).collect()
    };
    let (seqs, beats) = (pairs("seq"), pairs("heartbeat"));
    assert!(seqs.len() >= 10 && beats.len() >= 10, "2 s subscribed: {} frames, {} heartbeats", seqs.len(), beats.len());
    for w in beats.windows(2) {
        assert_eq!(
            w[1].0,
            (w[0].0 + 1) % 65536,
            "heartbeat {} then {}: every update the server published",
            w[0].0,
            w[1].0
        );
    }
    for w in seqs.windows(2) {
        assert!(w[1].0 > w[0].0, "frame {} then {}: in order", w[0].0, w[1].0);
    }
    for &(s, _) in &seqs {
        assert!(rows.contains_key(&s), "frame {s} is not one the demo published");
    }
    let (first, last) = (seqs[0].0, seqs[seqs.len() - 1].0);
    let frame_gaps = (first..=last).filter(|s| rows.contains_key(s)).count() as u64 - seqs.len() as u64;
    // Compare where both subscriptions were live (their first values are read one item after the other).
    let span = |v: &[(u64, f64)]| (v[0].1, v[v.len() - 1].1);
    let (from, to) = (span(&seqs).0.max(span(&beats).0), span(&seqs).1.min(span(&beats).1));
    let captures = |v: &[(u64, f64)]| {
        let mut t: Vec<u64> = v.iter().map(|p| p.1).filter(|t| (from..=to).contains(t)).map(f64::to_bits).collect();
        t.dedup();
        t
    };
    let (published, notified) = (captures(&beats), captures(&seqs));
    assert!(published.len() >= 10, "only {} updates in the common span", published.len());
    assert_eq!(notified, published, "a FrameSeq notification for each measurement the server published, in order");
    eprintln!("opcua: {} updates, {} frames notified at sampling interval 0", beats.len(), seqs.len());
    let seq_at: HashMap<u64, u64> = seqs.iter().map(|&(s, t)| (t.to_bits(), s)).collect();
    let mut compared = 0;
    for p in r["every"]["tilt_x"].as_array().unwrap() {
        let (v, status, src) = (p[0].as_f64().unwrap(), p[1].as_str().unwrap(), p[2].as_f64().unwrap());
        let Some((meas, truth)) = seq_at.get(&src.to_bits()).and_then(|s| rows.get(s)) else { continue };
        if status == "Good" {
            assert!((v - meas).abs() < 0.0006, "TiltX {v} against the demo's row {meas}");
            assert!((v - truth).abs() < 0.05, "TiltX {v} against the truth {truth}");
            compared += 1;
        }
    }
    assert!(compared >= 10, "only {compared} TiltX values matched a frame");
    // A 1 % deadband on ±10°: fewer notifications, each good one 0.2° or more from the last.
    let band: Vec<(f64, String)> = r["deadband"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p[0].as_f64().unwrap(), p[1].as_str().unwrap().to_string()))
        .collect();
    assert!(!band.is_empty() && band.len() < r["every"]["tilt_x"].as_array().unwrap().len(), "{band:?}");
    for w in band.windows(2) {
        if w[0].1 == "Good" && w[1].1 == "Good" {
            assert!((w[1].0 - w[0].0).abs() > 0.2 - 1e-9, "deadband: {} then {}", w[0].0, w[1].0);
        }
    }

    // The methods: refused anonymously, done for the user on the secure endpoint.
    assert_eq!(r["anonymous_call"], "BadUserAccessDenied");
    assert!(r["secure_policy"].as_str().unwrap().ends_with("#Basic256Sha256"), "{}", r["secure_policy"]);
    assert!(r["user_call"].as_str().unwrap().contains("keyframe"), "{}", r["user_call"]);
    let after = &r["keyframe_after"];
    assert!(
        after.as_object().unwrap().values().any(|k| k == true),
        "one of the three frames after ForceKeyframe's answer is a keyframe: {after}"
    );
    assert!(r["ack_alarms"].as_str().unwrap().contains("acknowledged"), "{}", r["ack_alarms"]);

    // The camera stall: Bad and FAILURE, then good again.
    let statuses = r["fault_statuses"].to_string();
    assert!(statuses.contains("BadDeviceFailure") && statuses.contains("\"Good\""), "{statuses}");
    assert!(
        r["fault_health"].as_array().unwrap().contains(&Value::from(1)),
        "DeviceHealth FAILURE: {}",
        r["fault_health"]
    );
    eprintln!("opcua: the stall shown {} ms after the last good frame's capture", r["fault_shown_after_ms"]);
    // ... and as events on the device: camera_stalled raised (Severity 800), then cleared.
    let events = r["events"].as_array().unwrap();
    let at = |text: &str| events.iter().position(|e| e[1].as_str().unwrap().starts_with(text));
    let raised =
        at("camera_stalled (10) raised").unwrap_or_else(|| panic!("no camera_stalled raised event: {events:?}"));
    let cleared =
        at("camera_stalled (10) cleared").unwrap_or_else(|| panic!("no camera_stalled cleared event: {events:?}"));
    assert!(raised < cleared, "{events:?}");
    assert_eq!(events[raised][0], 800, "Severity: {events:?}");
    for e in [&events[raised], &events[cleared]] {
        assert_eq!(e[2], r["device_node"], "the source is the Tiltcam object: {e}");
        assert_eq!(e[3], "i=2130", "SystemEventType: {e}");
    }

    // ReReference as the user: CHECK_FUNCTION while it runs, then the health
    // it had before (NORMAL, or MAINTENANCE_REQUIRED on a host without real time).
    assert!(r["rereference_call"].as_str().unwrap().contains("reference epoch 2"), "{}", r["rereference_call"]);
    let health: Vec<i64> = r["rereference_health"].as_array().unwrap().iter().filter_map(Value::as_i64).collect();
    assert!(health.contains(&2), "no CHECK_FUNCTION during the re-reference: {health:?}");
    assert!(health[0] != 2 && health.last() == Some(&health[0]), "back to {} after it: {health:?}", health[0]);

    // The run's report: the server's own publish latency, beside the writer's.
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let o = &report["opcua"];
    assert!(o["published"].as_u64().unwrap() > 100, "{o}");
    assert!(
        frame_gaps <= o["superseded"].as_u64().unwrap(),
        "{frame_gaps} frames missing from FrameSeq, beyond the server's own skips: {o}"
    );
    assert!(o["publish_us"]["count"].as_u64().unwrap() > 100, "{o}");
    eprintln!("opcua: publish latency {}", o["publish_us"]);
}
