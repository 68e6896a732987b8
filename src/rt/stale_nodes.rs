//! Freeing what crashed runs left in iceoryx2's root and in /dev/shm.
//!
//! iceoryx2 cleans a dead node under the config stored in the node's own
//! record (its details file). A node without that record (a run killed
//! while the node was being made or removed) is cleaned under iceoryx2's
//! *global* config instead, whose root is /tmp/iceoryx2/ unless set: under
//! systemd our root is in the runtime directory, so such a node was looked
//! for in the wrong place, reported as already freed, and left for good
//! (its monitor, its port tags and the data segment of its publisher).
//! So the global config is made ours before any node is made, and each dead
//! node is freed here one by one, its failure logged with the reason.
//!
//! A run killed while iceoryx2 was writing one of a node's tag files leaves
//! that file unfinished: iceoryx2 marks a finished one read-only, lists
//! only finished ones, and so never removes an unfinished one; the node's
//! folder then cannot be removed and its cleanup fails at every start. The
//! node is dead (its monitor says so), so nothing will finish the file: it is
//! marked finished here, and iceoryx2's own cleanup then frees whatever the
//! tag names, the tag and the node.
//!
//! A run killed while iceoryx2 was creating a service leaves that service's
//! static config unfinished: [`super::cut_services`] removes those first.
//! One killed before its node's monitor token existed leaves a node folder
//! iceoryx2 never lists: [`super::cut_nodes`] removes those.

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// Make `config` iceoryx2's global config (iceoryx2 reads it only from a
/// file: written beside the root as `iceoryx2.toml`). Must run before
/// anything asks iceoryx2 for its global config, which then stays fixed;
/// returns false (and logs why) when the global config is not ours.
pub fn install_as_global(config: &Config, root: &str) -> bool {
    let file = format!("{}.toml", root.trim_end_matches('/'));
    let installed = toml::to_string(config)
        .map_err(|e| e.to_string())
        .and_then(|text| {
            crate::rt::files::write_atomic(std::path::Path::new(&file), text.as_bytes()).map_err(|e| e.to_string())
        })
        .and_then(|()| FilePath::new(file.as_bytes()).map_err(|e| format!("{e:?}")))
        .and_then(|p| Config::setup_global_config_from_file(&p).map(|_| ()).map_err(|e| format!("{e:?}")));
    let ours = Config::global_config().global.root_path() == config.global.root_path();
    match installed {
        Err(e) => tracing::warn!(
            "{file}: cannot make it iceoryx2's global config ({e}): a run killed while starting may leave shared memory that later starts cannot free"
        ),
        Ok(()) if !ours => tracing::warn!(
            "{file}: iceoryx2's global config was fixed before it could be installed (root {}): a run killed while starting may leave shared memory that later starts cannot free",
            Config::global_config().global.root_path()
        ),
        Ok(()) => {}
    }
    ours
}

/// Free every dead node under `config`'s root; logs the ones that could not be.
pub fn free_dead_nodes(config: &Config) {
    super::cut_services::remove_cut_services(config);
    super::cut_nodes::remove_cut_nodes(config);
    let (mut freed, mut failed) = (0usize, Vec::new());
    let node_dir = std::path::PathBuf::from(config.global.node_dir().to_string());
    let listed = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(node) = state {
            let (id, has_record) = (format!("{:?}", node.id()), node.details().is_some());
            finish_cut_files(&node_dir.join(node_folder(&node.id().to_string())));
            match node.try_remove_stale_resources() {
                Ok(()) => freed += 1,
                Err(e) => failed.push(format!(
                    "{id} ({}): {e:?}",
                    if has_record { "with its record" } else { "without its record" }
                )),
            }
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::warn!(
            "iceoryx2: cannot list the nodes in {} ({e:?}); dead runs' shared memory is not freed",
            config.global.root_path()
        );
    }
    if !failed.is_empty() {
        tracing::warn!(
            freed,
            failed = failed.len(),
            "iceoryx2: some dead runs' shared memory could not be freed (see /dev/shm and {}): {}",
            config.global.root_path(),
            failed.join("; ")
        );
    } else if freed > 0 {
        tracing::info!(freed, "iceoryx2: dead runs' nodes freed");
    }
}

/// A node's folder in the root is its id in decimal; iceoryx2 shows the id in hex.
pub(super) fn node_folder(hex_id: &str) -> String {
    u128::from_str_radix(hex_id, 16).map_or_else(|_| hex_id.to_string(), |v| v.to_string())
}

/// Mode of a file iceoryx2 is still writing (owner read-write); a finished one is owner read-only.
pub(super) const UNFINISHED_MODE: u32 = 0o600;
const FINISHED_MODE: u32 = 0o400;

/// Mark the unfinished files in a dead node's folder finished (see the module's doc).
fn finish_cut_files(dir: &std::path::Path) {
    use std::os::unix::fs::PermissionsExt;
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let Ok(meta) = entry.metadata() else { continue };
        if meta.is_file() && meta.permissions().mode() & 0o777 == UNFINISHED_MODE {
            let path = entry.path();
            match std::fs::set_permissions(&path, std::fs::Permissions::from_mode(FINISHED_MODE)) {
                Ok(()) => tracing::info!(
                    "iceoryx2: {} was left unfinished by a killed run; marked finished to free it",
                    path.display()
                ),
                Err(e) => {
                    tracing::warn!("iceoryx2: {}: cannot mark it finished ({e}); its dead node stays", path.display())
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn a_node_folder_is_its_id_in_decimal() {
        assert_eq!(node_folder("ff"), "255");
        assert_eq!(node_folder("not hex"), "not hex");
    }

    #[test]
    fn only_unfinished_files_are_marked_finished() {
        let dir = std::env::temp_dir().join(format!("tiltcam-stale-nodes-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (cut, done, other) = (dir.join("a.port_tag"), dir.join("b.port_tag"), dir.join("c"));
        for (f, mode) in [(&cut, 0o600), (&done, 0o400), (&other, 0o644)] {
            std::fs::write(f, b"").unwrap();
            std::fs::set_permissions(f, std::fs::Permissions::from_mode(mode)).unwrap();
        }
        finish_cut_files(&dir);
        let mode = |f: &std::path::Path| std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
        assert_eq!((mode(&cut), mode(&done), mode(&other)), (0o400, 0o400, 0o644));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
