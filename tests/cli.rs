//! The `tiltcam` binary as a user runs it.

mod support;

use support::tiltcam;

#[test]
fn demo_writes_the_summary_json_with_the_documented_keys() {
    let dir = std::env::temp_dir().join(format!("tiltcam-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("summary.json");
    let out = tiltcam().args(["demo", "--seconds", "3", "--every", "30", "--json"]).arg(&json).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "demo failed: {}\n{}", stdout, String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("true_x") && stdout.contains("e2e_ms"), "no live rows header:\n{stdout}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in ["captured", "measured", "dropped"] {
        assert!(v["frames"][key].is_number() || v["frames"][key].is_object(), "frames.{key} missing: {v}");
    }
    for axis in ["tilt_x", "tilt_y"] {
        assert!(v["rms_deg"][axis].as_f64().unwrap() < 0.1, "{v}");
        assert!(v["max_abs_deg"][axis].is_number());
    }
    for p in ["p50", "p99", "p999", "max"] {
        assert!(v["e2e_us"][p].as_u64().unwrap() > 0, "e2e_us.{p}: {v}");
    }
    assert!(v["fps"].as_f64().unwrap() > 20.0, "{v}");
    assert!(v["best_effort"].is_boolean());
    let captured = v["frames"]["captured"].as_u64().unwrap();
    let measured = v["frames"]["measured"].as_u64().unwrap();
    let dropped: u64 = v["frames"]["dropped"].as_object().unwrap().values().map(|x| x.as_u64().unwrap()).sum();
    assert_eq!(captured, measured + dropped);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_malformed_config_names_the_file_and_line_and_exits_non_zero() {
    let dir = std::env::temp_dir().join(format!("tiltcam-cli-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("cell.toml");
    std::fs::write(&cfg, "[source]\nkind = \"synthetic\"\nfsp = 30\n").unwrap();
    let out = tiltcam().args(["run", "--config"]).arg(&cfg).args(["--seconds", "1"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("cell.toml:3") && err.contains("fsp"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_malformed_register_map_is_refused_naming_the_file_and_field_and_nothing_starts() {
    let dir = std::env::temp_dir().join(format!("tiltcam-cli-map-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let head = "[source]\nkind = \"synthetic\"\n[plc]\nmode = \"client\"\n[plc.client]\naddr = \"127.0.0.1:1502\"\n[plc.client.map]\n";
    for (body, field) in [
        ("word_order = \"dcba\"\n", "word_order"),
        ("base = 65530\n", "base"),
        ("version = 2\n", "version"),
        ("bsae = 0\n", "bsae"),
    ] {
        let cfg = dir.join("cell.toml");
        std::fs::write(&cfg, format!("{head}{body}")).unwrap();
        let t0 = std::time::Instant::now();
        let out = tiltcam().args(["run", "--config"]).arg(&cfg).args(["--seconds", "5"]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{body}: {err}");
        assert!(
            err.contains("cell.toml") && err.contains(field),
            "{body}: the error must name the file and {field}: {err}"
        );
        assert!(!String::from_utf8_lossy(&out.stdout).contains("summary"), "{body}: nothing may start");
        assert!(t0.elapsed() < std::time::Duration::from_secs(5), "{body}: refused only after {:?}", t0.elapsed());
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn under_systemd_the_demo_says_ready_and_feeds_the_watchdog_while_healthy() {
    use std::os::unix::net::UnixDatagram;
    let dir = std::env::temp_dir().join(format!("tiltcam-notify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sock_path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&sock_path);
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(std::time::Duration::from_millis(200))).unwrap();
    // Read while the demo runs, as systemd does: until it has exited (however
    // long a loaded host takes to start it) and the socket is drained.
    let exited = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let demo_exited = exited.clone();
    let reader = std::thread::spawn(move || {
        let mut msgs = Vec::new();
        let mut buf = [0u8; 256];
        loop {
            match sock.recv(&mut buf) {
                Ok(n) => {
                    msgs.push(String::from_utf8_lossy(&buf[..n]).to_string());
                    if msgs.last().map(String::as_str) == Some("STOPPING=1") {
                        break;
                    }
                }
                Err(_) if demo_exited.load(std::sync::atomic::Ordering::Acquire) => break,
                Err(_) => {}
            }
        }
        msgs
    });
    let out = tiltcam()
        .args(["demo", "--seconds", "3", "--every", "0"])
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "400000")
        .output()
        .unwrap();
    exited.store(true, std::sync::atomic::Ordering::Release);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let msgs = reader.join().unwrap();
    assert_eq!(msgs.first().map(String::as_str), Some("READY=1"), "{msgs:?}");
    let pings = msgs.iter().filter(|m| *m == "WATCHDOG=1").count();
    // 3 s at one ping per 200 ms (half of WatchdogSec), less start-up.
    assert!(pings >= 8, "only {pings} watchdog pings: {msgs:?}");
    assert_eq!(msgs.last().map(String::as_str), Some("STOPPING=1"), "{msgs:?}");
    std::fs::remove_dir_all(&dir).ok();
}
