//! The binding to tests/support/malloc_counter.c, the LD_PRELOAD counter of
//! the C and C++ heap (OpenCV's allocations), for the allocation tests.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Size buckets of the counter's histogram.
pub const BUCKETS: usize = 40;

/// `struct tiltcam_malloc_counts` of malloc_counter.c.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CCounts {
    pub allocs: u64,
    pub reallocs: u64,
    pub frees: u64,
    pub bytes: u64,
    pub largest: u64,
    pub by_size: [u64; BUCKETS],
}

impl CCounts {
    pub const ZERO: CCounts = CCounts { allocs: 0, reallocs: 0, frees: 0, bytes: 0, largest: 0, by_size: [0; BUCKETS] };
}

pub type CountsFn = unsafe extern "C" fn(*mut CCounts);

/// A symbol of the process, or null when absent.
pub fn sym(name: &std::ffi::CStr) -> *mut libc::c_void {
    // SAFETY: dlsym with a NUL-terminated name; a null result means absent.
    unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) }
}

/// The preloaded counter, or None when this process runs without it.
pub fn counter() -> Option<CountsFn> {
    let p = sym(c"tiltcam_malloc_counts");
    // SAFETY: the symbol is malloc_counter.c's function of this signature.
    (!p.is_null()).then(|| unsafe { std::mem::transmute::<*mut libc::c_void, CountsFn>(p) })
}

/// The counts so far, read with `read`.
pub fn counts(read: CountsFn) -> CCounts {
    let mut c = CCounts::ZERO;
    // SAFETY: writes one struct we own.
    unsafe { read(&mut c) };
    c
}

/// Compile the counter into the test's scratch directory `dir` (once per process).
pub fn library(dir: &Path) -> PathBuf {
    static LIB: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    LIB.get_or_init(|| {
        let src = super::repo_file("tests/support/malloc_counter.c");
        let out = dir.join("libtiltcam_malloc_counter.so");
        let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
        let o = Command::new(&cc)
            .args(["-shared", "-fPIC", "-O2", "-Wall", "-o"])
            .arg(&out)
            .arg(&src)
            .output()
            .unwrap_or_else(|e| panic!("running {cc}: {e} (the test needs a C compiler)"));
        assert!(o.status.success(), "compiling {}: {}", src.display(), String::from_utf8_lossy(&o.stderr));
        out
    })
    .clone()
}
