//! Node folders whose creation a kill cut.
//!
//! iceoryx2 makes a node in this order: the node's folder with its details
//! file (owner read-write while written, read-only once finished), then the
//! node's monitor token beside the folders (`<prefix><id><monitor suffix>`).
//! It lists, and so frees, only nodes that have a token: a run killed before
//! the token exists leaves the folder for good. Such a node has made nothing
//! else yet, so removing the folder frees it whole. A folder is removed only
//! when it holds the details file alone, no token exists, and the process
//! the details name is gone: a live creator's pid is alive.

use iceoryx2::prelude::*;
use std::path::Path;

/// Remove the node folders under `config`'s root whose creation was cut;
/// logs each one. Run before this process makes its own nodes.
pub fn remove_cut_nodes(config: &Config) {
    let g = &config.global;
    let node_dir = std::path::PathBuf::from(g.node_dir().to_string());
    let Ok(folders) = std::fs::read_dir(&node_dir) else { return };
    let details_name = format!("{}node{}", g.prefix, g.node.static_config_suffix);
    for folder in folders.flatten().filter(|f| f.path().is_dir()) {
        let id = folder.file_name().to_string_lossy().into_owned();
        let token = node_dir.join(format!("{}{id}{}", g.prefix, g.node.monitor_suffix));
        if token.exists() || !holds_only(&folder.path(), &details_name) {
            continue;
        }
        let details = folder.path().join(&details_name);
        let Some(pid) = process_in(&details) else { continue };
        if process_alive(pid) {
            continue;
        }
        match std::fs::remove_dir_all(folder.path()) {
            // A warning: only a crash leaves one, and the journal shows warnings by default.
            Ok(()) => tracing::warn!(
                "iceoryx2: {} removed: a node folder without a monitor token, which iceoryx2 never frees; its creation was cut when pid {pid} died",
                folder.path().display()
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => tracing::warn!(
                "iceoryx2: {}: cannot remove it ({e}); a node whose creation was cut when pid {pid} died stays until removed by hand",
                folder.path().display()
            ),
        }
    }
}

/// Does `folder` hold exactly one entry, named `name`?
fn holds_only(folder: &Path, name: &str) -> bool {
    let Ok(entries) = std::fs::read_dir(folder) else { return false };
    let names: Vec<String> = entries.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    names.len() == 1 && names[0] == name
}

/// The `process = PID` a node's details file holds.
fn process_in(details: &Path) -> Option<i32> {
    let text = std::fs::read_to_string(details).ok()?;
    text.lines().find_map(|l| l.strip_prefix("process = ")).and_then(|v| v.trim().parse().ok())
}

/// Is process `pid` alive (it may be one we cannot signal)?
fn process_alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    pid > 0
        && (unsafe { libc::kill(pid, 0) } == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_with_details_alone_of_a_dead_process_goes_and_others_stay() {
        let root = std::env::temp_dir().join(format!("tiltcam-cut-nodes-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let mut config = Config::default();
        config.global.set_root_path(&iceoryx2::prelude::Path::new(root.display().to_string().as_bytes()).unwrap());
        let node_dir = std::path::PathBuf::from(config.global.node_dir().to_string());
        let g = &config.global;
        let details_name = format!("{}node{}", g.prefix, g.node.static_config_suffix);
        // A dead process: a child that has exited and been reaped.
        let dead = std::process::Command::new("true").spawn().unwrap();
        let dead_pid = dead.id() as i32;
        let _ = { dead }.wait();
        let make = |id: &str, pid: i32, extra: bool| {
            let f = node_dir.join(id);
            std::fs::create_dir_all(&f).unwrap();
            std::fs::write(f.join(&details_name), format!("executable = \"tiltcam\"\nprocess = {pid}\n")).unwrap();
            if extra {
                std::fs::write(f.join("iox2_x.service_tag"), "").unwrap();
            }
        };
        make("1", dead_pid, false);
        make("2", std::process::id() as i32, false);
        make("3", dead_pid, true);
        make("4", dead_pid, false);
        std::fs::write(node_dir.join(format!("{}4{}", g.prefix, g.node.monitor_suffix)), "").unwrap();
        remove_cut_nodes(&config);
        assert!(!node_dir.join("1").exists(), "details alone, its process gone: removed");
        assert!(node_dir.join("2").exists(), "its process is alive: kept");
        assert!(node_dir.join("3").exists(), "it made more than its details: iceoryx2's to free");
        assert!(node_dir.join("4").exists(), "it has a monitor token: iceoryx2's to free");
        let _ = std::fs::remove_dir_all(&root);
    }
}
