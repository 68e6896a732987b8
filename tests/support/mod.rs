//! What several test files share.

use std::path::PathBuf;

/// The checkout the tests run from. Read when the test runs (cargo sets
/// `CARGO_MANIFEST_DIR` for every test process), not baked in when it was
/// compiled: a warm target directory shared between clones at different
/// paths would otherwise point the tests at another checkout.
pub fn repo() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

/// A file of the checkout, by its path from the top.
#[allow(dead_code)] // not every test file needs it
pub fn repo_file(rel: &str) -> PathBuf {
    repo().join(rel)
}
