//! A run killed while iceoryx2 creates one of its services, for real: the
//! kernel (fanotify, as root) holds each open of a file in the iceoryx2
//! root's services folder until this test answers, and at the third service
//! config being created it kills the run with SIGKILL instead. iceoryx2
//! had created that file (owner read-write, empty) and not finished it:
//! exactly what a start kill of the crash drill leaves. The next start must
//! remove it, say so once per file, and leave nothing after its clean stop.

mod support;

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

#[test]
fn the_start_after_a_kill_during_service_creation_removes_the_unfinished_service_config() {
    let runtime = support::fresh_dir("cut-service");
    let services = runtime.join("iceoryx2/services");
    std::fs::create_dir_all(&services).unwrap();
    for dir in [runtime.join("iceoryx2"), services.clone()] {
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o750)).unwrap();
    }
    let demo = |seconds: &str| {
        let mut c = support::tiltcam();
        c.args(["demo", "--every", "0", "--seconds", seconds, "--control"])
            .arg(runtime.join("control.sock"))
            .env("RUNTIME_DIRECTORY", &runtime);
        c
    };

    let watch = OpenWatch::on(&services);
    let mut run = demo("60").stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let killed_at = watch.kill_at_the_nth_creation(&mut run, 3);
    let cut: Vec<PathBuf> = static_configs(&services).into_iter().filter(|f| mode(f) == 0o600).collect();
    eprintln!("killed while creating {}; unfinished service configs left: {cut:?}", killed_at.display());
    assert!(!cut.is_empty(), "the kill left no unfinished service config: the test would prove nothing");

    let next = demo("2").output().unwrap();
    let log = String::from_utf8_lossy(&next.stderr);
    assert!(next.status.success(), "{log}");
    for file in &cut {
        let name = file.file_name().unwrap().to_string_lossy();
        let said = log.lines().filter(|l| l.contains(&*name) && l.contains("removed")).count();
        assert_eq!(said, 1, "{name}: its removal is logged once\n{log}");
    }
    let left: Vec<PathBuf> = static_configs(&services);
    let nodes = std::fs::read_dir(runtime.join("iceoryx2/nodes")).map(|d| d.count()).unwrap_or(0);
    assert!(left.is_empty() && nodes == 0, "after the next run's clean stop: services {left:?}, {nodes} nodes\n{log}");
    let _ = std::fs::remove_dir_all(&runtime);
}

fn static_configs(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|d| d.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "service")).collect())
        .unwrap_or_default()
}

fn mode(file: &Path) -> u32 {
    std::fs::metadata(file).map(|m| m.permissions().mode() & 0o777).unwrap_or(0)
}

/// A fanotify group that must allow every open of a file in one folder.
struct OpenWatch {
    fd: i32,
}

impl OpenWatch {
    fn on(dir: &Path) -> Self {
        let fd = unsafe { libc::fanotify_init(libc::FAN_CLASS_CONTENT | libc::FAN_CLOEXEC | libc::FAN_NONBLOCK, 0) };
        assert!(
            fd >= 0,
            "fanotify_init: {} (this test runs as root, as the crash drill does)",
            std::io::Error::last_os_error()
        );
        let path = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()).unwrap();
        let marked = unsafe {
            libc::fanotify_mark(
                fd,
                libc::FAN_MARK_ADD,
                libc::FAN_OPEN_PERM | libc::FAN_EVENT_ON_CHILD,
                libc::AT_FDCWD,
                path.as_ptr(),
            )
        };
        assert_eq!(marked, 0, "fanotify_mark {}: {}", dir.display(), std::io::Error::last_os_error());
        OpenWatch { fd }
    }

    /// Allow the opens until the `nth` file seen empty and owner read-write
    /// (a service config iceoryx2 is creating: its first open is its
    /// creator's); then SIGKILL the run while that open is held, and allow
    /// what is still held until the run is gone. Returns that file.
    fn kill_at_the_nth_creation(self, run: &mut Child, nth: usize) -> PathBuf {
        let (mut created, mut killed) = (Vec::<PathBuf>::new(), None);
        let t0 = Instant::now();
        while run.try_wait().unwrap().is_none() {
            assert!(t0.elapsed() < Duration::from_secs(60), "the run made {} services in 60 s", created.len());
            for (event_fd, file) in self.held_opens() {
                let meta = std::fs::metadata(&file).ok();
                let creating = meta.is_some_and(|m| m.permissions().mode() & 0o777 == 0o600 && m.size() == 0);
                if killed.is_none() && creating && !created.contains(&file) {
                    created.push(file.clone());
                    if created.len() == nth {
                        unsafe { libc::kill(run.id() as i32, libc::SIGKILL) };
                        killed = Some(file);
                    }
                }
                self.answer(event_fd, if killed.is_some() { libc::FAN_DENY } else { libc::FAN_ALLOW });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        killed.unwrap_or_else(|| panic!("the run ended by itself after creating {created:?}"))
    }

    /// The opens waiting for an answer: the event's fd and the file's path.
    fn held_opens(&self) -> Vec<(i32, PathBuf)> {
        let mut buf = [0u8; 4096];
        let n = unsafe { libc::read(self.fd, buf.as_mut_ptr().cast(), buf.len()) };
        let mut opens = Vec::new();
        let mut at = 0usize;
        while n > 0 && at + std::mem::size_of::<libc::fanotify_event_metadata>() <= n as usize {
            let event: libc::fanotify_event_metadata = unsafe { std::ptr::read_unaligned(buf[at..].as_ptr().cast()) };
            if event.fd >= 0 {
                let file = std::fs::read_link(format!("/proc/self/fd/{}", event.fd)).unwrap_or_default();
                opens.push((event.fd, file));
            }
            at += event.event_len as usize;
        }
        opens
    }

    fn answer(&self, event_fd: i32, response: u32) {
        let r = libc::fanotify_response { fd: event_fd, response };
        let size = std::mem::size_of::<libc::fanotify_response>();
        let written = unsafe { libc::write(self.fd, (&r as *const libc::fanotify_response).cast(), size) };
        assert_eq!(written, size as isize, "fanotify answer: {}", std::io::Error::last_os_error());
        unsafe { libc::close(event_fd) };
    }
}

impl Drop for OpenWatch {
    fn drop(&mut self) {
        unsafe { libc::close(self.fd) };
    }
}
