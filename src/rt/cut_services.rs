//! Service static configs whose creation a kill cut.
//!
//! iceoryx2 makes a service in this order: a tag for it in the creating
//! node's folder, then the service's static config file (owner read-write
//! while it is written, read-only once finished), and only then the
//! service's shared memory. A run killed in between leaves the static config
//! unfinished. iceoryx2 lists, and so frees, only finished ones: it frees the
//! dead node and its tag but never the file, and a later run with the same
//! pid (the same service names, as in a container) would find that service
//! "being created" for ever.
//!
//! Nothing else of such a service exists, so removing the file frees it
//! whole. A file is removed only when no node that iceoryx2 does not know
//! to be dead holds a tag for its service: a node creating a service holds
//! its tag from before the file exists until the file is finished, so no
//! live process is writing it.

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use std::collections::{HashMap, HashSet};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

use super::stale_nodes::{node_folder, UNFINISHED_MODE};

/// Remove the unfinished service static configs under `config`'s root that
/// no node still alive (or of unknown state) holds a tag for; logs each one.
/// Run before this process makes its own services.
pub fn remove_cut_services(config: &Config) {
    let layout = Layout::of(config);
    let cut = layout.unfinished_static_configs();
    if cut.is_empty() {
        return;
    }
    let Some(tags) = layout.service_tags() else { return };
    for (hash, file) in cut {
        if tags.not_dead.contains(&hash) {
            tracing::debug!("iceoryx2: {} is unfinished, but a node not known dead uses it: kept", file.display());
            continue;
        }
        // Finished since it was listed: then it is a live service's.
        if !is_unfinished(&file) {
            continue;
        }
        let why = match tags.dead.get(&hash) {
            Some(nodes) => format!("its creation was cut when {} died", nodes.join(", ")),
            None => "its creation was cut and no node uses it any more".to_string(),
        };
        let service = service_name_in(&file).map_or_else(String::new, |name| format!(" (service {name})"));
        match std::fs::remove_file(&file) {
            // A warning: only a crash leaves one, and the journal shows warnings by default.
            Ok(()) => tracing::warn!(
                "iceoryx2: {}{service} removed: an unfinished service config that iceoryx2 never frees; {why}",
                file.display()
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => tracing::warn!(
                "iceoryx2: {}{service}: cannot remove it ({e}); {why}; it stays in the root until removed by hand",
                file.display()
            ),
        }
    }
}

/// Where iceoryx2 keeps the static configs and the nodes' tags under a config.
struct Layout {
    service_dir: PathBuf,
    node_dir: PathBuf,
    prefix: String,
    static_config_suffix: String,
    service_tag_suffix: String,
    config: Config,
}

/// The service hashes that nodes hold tags for: by dead nodes (named, for
/// the log) and by every other node folder.
struct ServiceTags {
    dead: HashMap<String, Vec<String>>,
    not_dead: HashSet<String>,
}

impl Layout {
    fn of(config: &Config) -> Self {
        let g = &config.global;
        Layout {
            service_dir: PathBuf::from(g.service_dir().to_string()),
            node_dir: PathBuf::from(g.node_dir().to_string()),
            prefix: g.prefix.to_string(),
            static_config_suffix: g.service.static_config_storage_suffix.to_string(),
            service_tag_suffix: g.node.service_tag_suffix.to_string(),
            config: config.clone(),
        }
    }

    /// The static configs still owner read-write, with their service hash.
    fn unfinished_static_configs(&self) -> Vec<(String, PathBuf)> {
        let Ok(entries) = std::fs::read_dir(&self.service_dir) else { return Vec::new() };
        entries
            .flatten()
            .filter_map(|entry| {
                let name = entry.file_name().into_string().ok()?;
                let hash = self.strip(&name, &self.static_config_suffix)?;
                let path = entry.path();
                is_unfinished(&path).then_some((hash, path))
            })
            .collect()
    }

    /// Every node folder's service tags, split by whether iceoryx2's node
    /// monitor says the node is dead. None (logged) when that cannot be
    /// known for every folder: then nothing may be removed.
    fn service_tags(&self) -> Option<ServiceTags> {
        let mut dead_nodes = HashMap::new();
        let listed = Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(node) = state {
                let id = node.id();
                let pid = id.pid::<ipc::Service>().map_or_else(|_| "unknown".to_string(), |p| p.to_string());
                dead_nodes.insert(node_folder(&id.to_string()), format!("node {id} (pid {pid})"));
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            tracing::warn!(
                "iceoryx2: cannot list the nodes in {} ({e:?}); unfinished service configs there are kept",
                self.node_dir.display()
            );
            return None;
        }
        let mut tags = ServiceTags { dead: HashMap::new(), not_dead: HashSet::new() };
        let folders = match std::fs::read_dir(&self.node_dir) {
            Ok(folders) => folders,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Some(tags),
            Err(e) => {
                tracing::warn!("iceoryx2: {}: {e}; unfinished service configs are kept", self.node_dir.display());
                return None;
            }
        };
        for folder in folders.flatten() {
            let name = folder.file_name().to_string_lossy().into_owned();
            let hashes = match self.tags_in(&folder.path()) {
                Ok(hashes) => hashes,
                Err(e) => {
                    tracing::warn!("iceoryx2: {}: {e}; unfinished service configs are kept", folder.path().display());
                    return None;
                }
            };
            match dead_nodes.get(&name) {
                Some(node) => hashes.into_iter().for_each(|h| tags.dead.entry(h).or_default().push(node.clone())),
                None => tags.not_dead.extend(hashes),
            }
        }
        Some(tags)
    }

    /// The service hashes a node folder holds tags for.
    fn tags_in(&self, folder: &Path) -> std::io::Result<Vec<String>> {
        if !folder.is_dir() {
            return Ok(Vec::new());
        }
        Ok(std::fs::read_dir(folder)?
            .flatten()
            .filter_map(|entry| self.strip(&entry.file_name().into_string().ok()?, &self.service_tag_suffix))
            .collect())
    }

    /// The hash in `<prefix><hash><suffix>`.
    fn strip(&self, name: &str, suffix: &str) -> Option<String> {
        let hash = name.strip_prefix(&self.prefix)?.strip_suffix(suffix)?;
        (!hash.is_empty()).then(|| hash.to_string())
    }
}

fn is_unfinished(file: &Path) -> bool {
    std::fs::symlink_metadata(file).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o777 == UNFINISHED_MODE)
}

/// The service's name when the cut file got as far as holding it.
fn service_name_in(file: &Path) -> Option<String> {
    let text = std::fs::read_to_string(file).ok()?;
    let value = text.lines().find_map(|l| l.strip_prefix("service_name = "))?;
    Some(value.trim().trim_matches('"').to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_name_gives_its_hash_only_with_the_prefix_and_suffix() {
        let layout = Layout::of(&Config::default());
        assert_eq!(layout.strip("iox2_185cfc.service", ".service").as_deref(), Some("185cfc"));
        assert_eq!(layout.strip("iox2_185cfc.service_tag", ".service_tag").as_deref(), Some("185cfc"));
        assert_eq!(layout.strip("other_185cfc.service", ".service"), None);
        assert_eq!(layout.strip("iox2_.service", ".service"), None);
    }
}
