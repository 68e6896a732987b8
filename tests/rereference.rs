//! Re-reference while running, through the real binary: `tiltcam run` on the
//! synthetic cell with its platform held tilted, `tiltcam ctl` over the
//! control socket. The platform as it is becomes the level (tilt ≈ 0 from
//! then on, valid throughout), the new reference is saved over `[reference]
//! file` (the previous one kept), and reloading the saved file gives the
//! same level again.

mod support;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};
use tiltcam::app::commission::KEYFRAME_FILE;
use tiltcam::dataset::{write_synthetic_dataset, Dataset, SynthKind, SynthOptions};
use tiltcam::reference::file::read_keyframe;

use support::tiltcam;

fn temp(name: &str) -> PathBuf {
    support::fresh_dir(&format!("reref-{name}"))
}

fn ctl(sock: &Path, args: &[&str]) -> Output {
    tiltcam().arg("ctl").arg("--socket").arg(sock).args(args).output().unwrap()
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// `tiltcam ctl status` → (epoch, Some((tilt_x, tilt_y)) when the newest measurement is valid).
fn status(sock: &Path) -> Option<(u32, Option<(f64, f64)>)> {
    let o = ctl(sock, &["status"]);
    if !o.status.success() {
        return None;
    }
    let s = String::from_utf8_lossy(&o.stdout).to_string();
    let epoch = s.strip_prefix("reference epoch ")?.split(';').next()?.trim().parse().ok()?;
    let tilt = s.contains("valid").then(|| {
        let num =
            |after: &str| -> f64 { s.split(after).nth(1).unwrap().split('°').next().unwrap().trim().parse().unwrap() };
        (num("tilt x "), num(" y "))
    });
    Some((epoch, tilt.filter(|_| !s.contains("invalid"))))
}

/// Several valid measurements in a row, each within `tol` of `want`.
fn settles_at(sock: &Path, epoch: u32, want: (f64, f64), tol: f64) {
    let until = Instant::now() + Duration::from_secs(10);
    let mut good = 0;
    let mut last = None;
    while Instant::now() < until && good < 5 {
        last = status(sock);
        match last {
            Some((e, Some((x, y)))) if e == epoch && (x - want.0).abs() < tol && (y - want.1).abs() < tol => good += 1,
            _ => good = 0,
        }
        std::thread::sleep(Duration::from_millis(60));
    }
    assert!(good >= 5, "never settled at {want:?} ± {tol}° in epoch {epoch}; last status {last:?}");
}

/// The appliance process; killed if the test fails before it ends it.
struct Appliance(Option<Child>);

impl Appliance {
    /// Ctrl-C (the appliance stops cleanly and writes its summary), then its output.
    fn interrupt(&mut self) -> Output {
        let child = self.0.take().unwrap();
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
        child.wait_with_output().unwrap()
    }
}

impl Drop for Appliance {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn ctl_re_reference_teaches_the_level_saves_it_and_reloads_it() {
    let dir = temp("cell");
    // The commissioned reference of the synthetic cell, made the way a technician would.
    let ds_dir = dir.join("ds");
    write_synthetic_dataset(
        &ds_dir,
        SynthKind::Continuous,
        &SynthOptions { count: Some(1), seed: 5, progress: false, ..SynthOptions::default() },
    )
    .unwrap();
    let ds = Dataset::open(&ds_dir).unwrap();
    let r = &ds.reference;
    let ref_dir = dir.join("reference");
    let o = support::reference_with_pose(
        &ds_dir.join("camera.yaml"),
        &[ds.reference_image_path()],
        &r.plane_rvec,
        &r.plane_tvec,
        &r.platform_extent.unwrap(),
        &ref_dir,
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let tkf = ref_dir.join(KEYFRAME_FILE);
    let original = std::fs::read(&tkf).unwrap();

    // The cell: the platform held at 2.0° / -1.5°, measured against that reference.
    let demo = std::fs::read_to_string(support::repo_file("rt-config/demo.toml")).unwrap();
    assert!(!demo.contains("[source]"), "demo.toml sets [source] now: update this test");
    let cfg_text =
        format!("[source]\nprofile = \"constant:2.0,-1.5\"\n\n[reference]\nfile = \"{}\"\n\n{demo}", tkf.display());
    let cfg = dir.join("cell.toml");
    std::fs::write(&cfg, cfg_text).unwrap();
    let sock = dir.join("control.sock");
    let json = dir.join("summary.json");
    let child = tiltcam()
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--seconds", "60", "--control"])
        .arg(&sock)
        .arg("--json")
        .arg(&json)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut app = Appliance(Some(child));

    // Before: the tilt against the commissioned level.
    let until = Instant::now() + Duration::from_secs(20);
    while status(&sock).is_none() && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(100));
    }
    settles_at(&sock, 1, (2.0, -1.5), 0.1);

    // "The platform is level now."
    let o = ctl(&sock, &["re-reference"]);
    let said = text(&o);
    assert!(o.status.success(), "{said}");
    assert!(said.contains("reference epoch 2") && said.contains("now 0") && said.contains("saved to"), "{said}");
    settles_at(&sock, 2, (0.0, 0.0), 0.06);
    let saved = read_keyframe(&tkf).unwrap();
    assert!(saved.note.contains("re-referenced live"), "{}", saved.note);
    assert_eq!(
        std::fs::read(format!("{}.prev", tkf.display())).unwrap(),
        original,
        "the previous reference is kept beside"
    );
    // Its level is the tilted platform: 2° about x from the commissioned one (within the measurement).
    let old = read_keyframe(&PathBuf::from(format!("{}.prev", tkf.display()))).unwrap();
    let angle = (old.keyframe.plane.r_ref.transpose() * saved.keyframe.plane.r_ref).angle().to_degrees();
    let want = (2.0f64.powi(2) + 1.5f64.powi(2)).sqrt();
    assert!((angle - want).abs() < 0.1, "the new level is {angle:.3}° from the old one, expected about {want:.3}°");

    // Reload the saved file: the same level.
    let o = ctl(&sock, &["re-reference", "--reload"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("reference epoch 3"), "{}", text(&o));
    settles_at(&sock, 3, (0.0, 0.0), 0.06);

    // Alarms acknowledged from the command line, as PLC command 2 does (none is latched here).
    let o = ctl(&sock, &["ack-alarms"]);
    assert!(o.status.success() && text(&o).contains("alarms acknowledged (latched: "), "{}", text(&o));

    // Nonsense is refused plainly; a socket nobody listens on says so (exit 2).
    let o = ctl(&dir.join("nobody.sock"), &["status"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("is the appliance running"), "{}", text(&o));

    let out = app.interrupt();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let f = &s["frames"];
    let dropped: u64 = f["dropped"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(f["captured"].as_u64().unwrap(), f["measured"].as_u64().unwrap() + dropped, "{f}");
    assert_eq!(s["valid_but_wrong"].as_u64(), Some(0));
    let recs = s["rereferences"].as_array().unwrap();
    assert_eq!(recs.len(), 2, "{recs:?}");
    assert!(recs.iter().all(|r| r["ok"] == true), "{recs:?}");
    assert!(s["valid_after_rereference"].as_u64().unwrap() > 30, "{}", s["valid_after_rereference"]);
    // No alarm was raised by any of it.
    assert!(s["supervisor"]["faults"].as_array().unwrap().is_empty(), "{}", s["supervisor"]);
    std::fs::remove_dir_all(&dir).ok();
}
