//! deploy/: the install script (dry run and staged into a directory), the
//! systemd unit (checked by `systemd-analyze verify`), the udev rule, and the
//! Debian package metadata (cargo-deb is not needed: its assets are checked).

mod support;

use std::collections::BTreeMap;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo(p: &str) -> PathBuf {
    support::repo_file(p)
}

fn tmpdir(name: &str) -> PathBuf {
    support::fresh_dir(&format!("test-deploy-{name}"))
}

fn install(args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new("bash")
        .arg(repo("deploy/install.sh"))
        .args(["--binary", env!("CARGO_BIN_EXE_tiltcam")])
        .args(args)
        .output()
        .unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// What the system has of tiltcam's installed pieces.
fn system_state() -> Vec<(String, bool)> {
    let user = Command::new("getent").args(["passwd", "tiltcam"]).output().map(|o| o.status.success()).unwrap_or(false);
    let mut v: Vec<(String, bool)> = [
        "/usr/bin/tiltcam",
        "/etc/tiltcam",
        "/var/lib/tiltcam",
        "/etc/systemd/system/tiltcam.service",
        "/etc/udev/rules.d/99-tiltcam-camera.rules",
        "/usr/share/doc/tiltcam",
    ]
    .iter()
    .map(|p| (p.to_string(), Path::new(p).exists()))
    .collect();
    v.push(("user tiltcam".into(), user));
    v
}

#[test]
fn install_dry_run_prints_every_step_and_changes_nothing() {
    let before = system_state();
    let (code, out, err) = install(&["--dry-run"]);
    assert_eq!(code, Some(0), "{out}{err}");
    let cmds: Vec<&str> = out.lines().filter(|l| l.starts_with("+ ")).collect();
    let has = |needle: &[&str]| cmds.iter().any(|c| needle.iter().all(|n| c.contains(n)));
    let user_step = has(&["useradd", "--system", "tiltcam"]) || out.contains("user tiltcam exists");
    assert!(user_step, "no user step:\n{out}");
    for step in [
        &["install", env!("CARGO_BIN_EXE_tiltcam"), "/usr/bin/tiltcam"][..],
        &["install", "plant-cell.toml", "/etc/tiltcam/cell.toml"],
        &["install", "-d", "/var/lib/tiltcam"],
        &["runuser", "-u", "tiltcam", "/usr/bin/tiltcam", "opcua-cert", "--config", "/etc/tiltcam/cell.toml"],
        &["install", "deploy/tiltcam.service", "/etc/systemd/system/tiltcam.service"],
        &["install", "deploy/99-tiltcam-camera.rules", "/etc/udev/rules.d/99-tiltcam-camera.rules"],
        &["udevadm", "control", "--reload-rules"],
        &["systemctl", "daemon-reload"],
    ] {
        assert!(has(step), "no step with {step:?}:\n{out}");
    }
    assert!(
        !cmds.iter().any(|c| c.contains("systemctl enable") || c.contains("systemctl start")),
        "it must not enable or start the service:\n{out}"
    );
    assert!(out.contains("dry run: nothing changed"), "{out}");
    assert_eq!(system_state(), before, "the dry run changed the system");
    // a wrong option is an error
    let (code, _, err) = install(&["--bogus"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--bogus"), "{err}");
}

#[test]
fn install_into_a_staging_root_lays_out_the_files_and_keeps_an_existing_config() {
    let root = tmpdir("root");
    let (code, out, err) = install(&["--root", root.to_str().unwrap()]);
    assert_eq!(code, Some(0), "{out}{err}");
    let mode = |p: &str| {
        std::fs::metadata(root.join(p)).unwrap_or_else(|e| panic!("{p}: {e}\n{out}")).permissions().mode() & 0o7777
    };
    assert_eq!(mode("usr/bin/tiltcam"), 0o755);
    assert_eq!(mode("etc/tiltcam"), 0o750);
    assert_eq!(mode("etc/tiltcam/cell.toml"), 0o640);
    assert_eq!(mode("var/lib/tiltcam"), 0o750);
    assert_eq!(mode("etc/systemd/system/tiltcam.service"), 0o644);
    assert_eq!(mode("etc/udev/rules.d/99-tiltcam-camera.rules"), 0o644);
    // The OPC UA server's certificate, made at install by the installed binary; its key private.
    assert!(out.contains("tiltcam opcua-cert: made"), "{out}");
    let certificate = std::fs::read(root.join("var/lib/tiltcam/pki/own/cert.der")).unwrap();
    assert_eq!(mode("var/lib/tiltcam/pki/private/private.pem"), 0o600);
    for doc in ["RT-TUNING.md", "README.md", "budget-example.toml"] {
        assert!(root.join("usr/share/doc/tiltcam").join(doc).is_file(), "{doc}");
    }
    assert_eq!(
        std::fs::read(root.join("usr/bin/tiltcam")).unwrap(),
        std::fs::read(env!("CARGO_BIN_EXE_tiltcam")).unwrap()
    );
    let plant = std::fs::read_to_string(repo("rt-config/plant-cell.toml")).unwrap();
    assert_eq!(std::fs::read_to_string(root.join("etc/tiltcam/cell.toml")).unwrap(), plant);
    // the installed binary runs
    let v = Command::new(root.join("usr/bin/tiltcam")).arg("--version").output().unwrap();
    assert!(String::from_utf8_lossy(&v.stdout).starts_with("tiltcam "), "{v:?}");
    // a second install with another config keeps the cell's own
    let (code, out, err) =
        install(&["--root", root.to_str().unwrap(), "--config", repo("rt-config/demo.toml").to_str().unwrap()]);
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("keeping the existing"), "{out}");
    assert_eq!(std::fs::read_to_string(root.join("etc/tiltcam/cell.toml")).unwrap(), plant);
    assert!(out.contains("tiltcam opcua-cert: keeping the existing"), "{out}");
    assert_eq!(
        std::fs::read(root.join("var/lib/tiltcam/pki/own/cert.der")).unwrap(),
        certificate,
        "the certificate is kept"
    );
    std::fs::remove_dir_all(&root).ok();
}

fn unit_settings() -> BTreeMap<String, Vec<String>> {
    let text = std::fs::read_to_string(repo("deploy/tiltcam.service")).unwrap();
    let mut m: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for l in text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with('[')) {
        let (k, v) = l.split_once('=').unwrap_or_else(|| panic!("not KEY=VALUE: {l}"));
        m.entry(k.to_string()).or_default().push(v.to_string());
    }
    m
}

#[test]
fn the_unit_has_the_appliance_settings_and_systemd_accepts_it() {
    let u = unit_settings();
    let one =
        |k: &str| u.get(k).and_then(|v| v.last()).unwrap_or_else(|| panic!("{k}= missing in tiltcam.service")).as_str();
    assert_eq!(one("Type"), "notify");
    assert_eq!(
        one("ExecStart"),
        "/usr/bin/tiltcam run --config /etc/tiltcam/cell.toml --report /var/lib/tiltcam/report"
    );
    assert_eq!(one("User"), "tiltcam");
    assert_eq!(one("LimitMEMLOCK"), "infinity");
    assert_eq!(one("NoNewPrivileges"), "yes");
    assert_eq!(one("ProtectSystem"), "strict");
    assert_eq!(one("StateDirectory"), "tiltcam", "/var/lib/tiltcam must stay writable under ProtectSystem=strict");
    // iceoryx2's registry lives in $RUNTIME_DIRECTORY/iceoryx2: it must outlive a restart.
    assert_eq!(one("RuntimeDirectory"), "tiltcam");
    assert_eq!(one("RuntimeDirectoryPreserve"), "restart");
    assert!(one("LimitRTPRIO").parse::<u32>().unwrap() >= 80, "the shipped configs use priority 80");
    assert!(!one("WatchdogSec").is_empty() && !one("CPUAffinity").is_empty());
    let caps: Vec<&str> = one("AmbientCapabilities").split_whitespace().collect();
    assert_eq!(caps, ["CAP_SYS_NICE", "CAP_IPC_LOCK"]);
    // systemd's own parser: no unknown keys, no bad values (ExecStart pointed
    // at the built binary, since /usr/bin/tiltcam is not installed here)
    let dir = tmpdir("unit");
    let unit = dir.join("tiltcam.service");
    let text = std::fs::read_to_string(repo("deploy/tiltcam.service"))
        .unwrap()
        .replace("ExecStart=/usr/bin/tiltcam", &format!("ExecStart={}", env!("CARGO_BIN_EXE_tiltcam")));
    std::fs::write(&unit, text).unwrap();
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&unit)
        .output()
        .expect("systemd-analyze (package systemd) is needed for this test");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && err.trim().is_empty(), "systemd-analyze verify:\n{err}");
    // the check does catch a typo
    std::fs::write(&unit, std::fs::read_to_string(&unit).unwrap().replace("LimitRTPRIO=", "LimitRTPRO=")).unwrap();
    let out = Command::new("systemd-analyze").arg("verify").arg(&unit).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("LimitRTPRO"), "systemd-analyze did not flag an unknown key");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_udev_rule_sets_the_group_mode_and_the_stable_name() {
    let text = std::fs::read_to_string(repo("deploy/99-tiltcam-camera.rules")).unwrap();
    let rules: Vec<&str> = text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).collect();
    assert_eq!(rules.len(), 1, "{rules:?}");
    // every field is KEY op "value", with == for matches and = / += for assignments
    let mut fields = BTreeMap::new();
    for f in rules[0].split(", ") {
        let (k, op, v) = ["==", "+=", "="]
            .iter()
            .find_map(|op| f.split_once(op).map(|(k, v)| (k, *op, v)))
            .unwrap_or_else(|| panic!("bad field {f:?}"));
        assert!(v.starts_with('"') && v.ends_with('"') && v.len() >= 2, "value not quoted: {f:?}");
        fields.insert(k.to_string(), (op, v.trim_matches('"').to_string()));
    }
    assert_eq!(fields["SUBSYSTEM"], ("==", "video4linux".to_string()));
    assert_eq!(fields["GROUP"], ("=", "video".to_string()));
    assert_eq!(fields["MODE"], ("=", "0660".to_string()));
    assert_eq!(fields["SYMLINK"], ("+=", "tiltcam-camera".to_string()));
    // the unit gives the service user that group
    assert_eq!(unit_settings()["SupplementaryGroups"], ["video"]);
}

#[test]
fn the_debian_package_metadata_names_files_that_exist() {
    let manifest: toml::Value = toml::from_str(&std::fs::read_to_string(repo("Cargo.toml")).unwrap()).unwrap();
    let deb = &manifest["package"]["metadata"]["deb"];
    let assets = deb["assets"].as_array().unwrap();
    let mut dests = Vec::new();
    for a in assets {
        let a = a.as_array().unwrap();
        let (src, dest, mode) = (a[0].as_str().unwrap(), a[1].as_str().unwrap(), a[2].as_str().unwrap());
        if src != "target/release/tiltcam" {
            assert!(repo(src).is_file(), "asset {src} missing");
        }
        assert!(u32::from_str_radix(mode, 8).is_ok(), "{mode}");
        dests.push(dest.to_string());
    }
    for d in [
        "usr/bin/",
        "lib/systemd/system/tiltcam.service",
        "lib/udev/rules.d/99-tiltcam-camera.rules",
        "etc/tiltcam/cell.toml",
    ] {
        assert!(dests.iter().any(|x| x == d), "no asset installed at {d}");
    }
    let scripts = repo(deb["maintainer-scripts"].as_str().unwrap());
    let postinst = scripts.join("postinst");
    assert!(std::fs::metadata(&postinst).unwrap().permissions().mode() & 0o111 != 0, "postinst must be executable");
    let sh = Command::new("sh").arg("-n").arg(&postinst).output().unwrap();
    assert!(sh.status.success(), "{}", String::from_utf8_lossy(&sh.stderr));
    let text = std::fs::read_to_string(&postinst).unwrap();
    assert!(text.contains("adduser --system") && text.contains("#DEBHELPER#"), "{text}");
}

/// iceoryx2's segments in /dev/shm (what a killed run leaves behind).
fn shm_segments() -> usize {
    std::fs::read_dir("/dev/shm")
        .map(|d| d.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().starts_with("iox2_")).count())
        .unwrap_or(0)
}

/// As the unit runs it: iceoryx2's registry under $RUNTIME_DIRECTORY, which a
/// restart keeps. A run killed with SIGKILL leaves its shared memory in
/// /dev/shm; the next start, finding the dead run in the registry, frees it.
#[test]
fn a_start_after_kill_9_frees_what_the_killed_run_left_in_shared_memory() {
    let runtime = tmpdir("runtime");
    let demo = |seconds: &str| {
        let mut c = support::tiltcam();
        c.args(["demo", "--every", "0", "--seconds", seconds, "--control"])
            .arg(runtime.join("control.sock"))
            .env("RUNTIME_DIRECTORY", &runtime)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        c
    };
    let before = shm_segments();
    let mut run = demo("60").spawn().unwrap();
    // Kill it once its stages run (start-up takes seconds on a loaded machine).
    let nodes = runtime.join("iceoryx2/nodes");
    let t0 = std::time::Instant::now();
    while std::fs::read_dir(&nodes).map(|d| d.count()).unwrap_or(0) < 6 && t0.elapsed().as_secs() < 40 {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    assert!(nodes.is_dir(), "the registry is not under $RUNTIME_DIRECTORY/iceoryx2");
    std::thread::sleep(std::time::Duration::from_secs(1));
    run.kill().unwrap();
    run.wait().unwrap();
    let left = shm_segments();
    eprintln!("/dev/shm: {before} iceoryx2 segments before, {left} after kill -9");
    assert!(left > before, "the killed run left nothing to clean: the test would prove nothing");
    assert!(demo("2").status().unwrap().success());
    let after = shm_segments();
    eprintln!("after the next start: {after}");
    assert!(after <= before, "{} segments of the killed run stay in /dev/shm", after - before);
    std::fs::remove_dir_all(&runtime).ok();
}
