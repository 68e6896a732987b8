//! What several test files share.

use std::path::PathBuf;

#[allow(dead_code)]
pub mod malloc_counter;
#[allow(dead_code)]
pub mod pyplc;
#[allow(dead_code)]
pub mod rendered;

/// The checkout the tests run from. Read when the test runs (cargo sets
/// `CARGO_MANIFEST_DIR` for every test process), not baked in when it was
/// compiled: a warm target directory shared between clones at different
/// paths would otherwise point the tests at another checkout.
pub fn repo() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

/// A folder of the shared data (shared/data/NAME beside the checkout, or /work/shared/data/NAME).
#[allow(dead_code)] // not every test file needs it
pub fn shared_data(name: &str) -> Option<PathBuf> {
    let beside = repo().join("../shared/data").join(name);
    let work = std::path::Path::new("/work/shared/data").join(name);
    [beside, work].into_iter().find(|p| p.is_dir())
}

/// A file of the checkout, by its path from the top.
#[allow(dead_code)] // not every test file needs it
pub fn repo_file(rel: &str) -> PathBuf {
    repo().join(rel)
}

/// The tiltcam binary cargo built for these tests.
#[allow(dead_code)]
pub fn tiltcam() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_tiltcam"))
}

/// A fresh, empty directory for one test, `tiltcam-{name}-{pid}` in the
/// temp directory (whatever an earlier run left there is removed first).
#[allow(dead_code)]
pub fn fresh_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tiltcam-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Numbers as the command line takes them (`1.5,-2,0.25`), exactly: Rust's
/// shortest form of an f64 parses back to the same value.
#[allow(dead_code)]
pub fn csv(v: &[f64]) -> String {
    v.iter().map(|x| format!("{x}")).collect::<Vec<_>>().join(",")
}

/// `tiltcam reference` teaching a known plane pose (no board) from the
/// level frames `images` (averaged when several): the command, to run or
/// to add to.
#[allow(dead_code)]
pub fn reference_with_pose(
    camera: &std::path::Path,
    images: &[PathBuf],
    rvec: &[f64; 3],
    tvec: &[f64; 3],
    extent: &[f64; 4],
    out: &std::path::Path,
) -> std::process::Command {
    let mut c = tiltcam();
    c.args(["reference", "--camera"]).arg(camera);
    for i in images {
        c.arg("--image").arg(i);
    }
    c.arg(format!("--plane-rvec={}", csv(rvec)))
        .arg(format!("--plane-tvec={}", csv(tvec)))
        .arg(format!("--extent={}", csv(extent)))
        .arg("--out")
        .arg(out);
    c
}

/// A running `tiltcam demo --web`, and plain HTTP to it.
#[allow(dead_code)]
pub mod web;
