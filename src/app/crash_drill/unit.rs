//! The shipped systemd unit (deploy/tiltcam.service), mirrored without
//! systemd: its ExecStart with every absolute path moved under a staging
//! root, the directories and variables systemd makes (RuntimeDirectory=,
//! StateDirectory=, ConfigurationDirectory=, NOTIFY_SOCKET), and the process
//! settings a parent can apply itself (UMask=, CPUAffinity=, LimitRTPRIO=,
//! LimitMEMLOCK=, NoNewPrivileges=, a clean environment, working directory /).
//! What needs systemd or a namespace (the user, capabilities, the sandbox)
//! is listed by name in [`UnitMirror::not_mirrored`].

use anyhow::{anyhow, bail, Context, Result};
use std::collections::BTreeMap;
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The unit as shipped, built into the binary.
pub const SHIPPED_UNIT: &str = include_str!("../../../deploy/tiltcam.service");

/// Settings of the unit that the drill applies itself.
const MIRRORED: &[&str] = &[
    "ExecStart",
    "RuntimeDirectory",
    "RuntimeDirectoryMode",
    "RuntimeDirectoryPreserve",
    "StateDirectory",
    "StateDirectoryMode",
    "ConfigurationDirectory",
    "UMask",
    "CPUAffinity",
    "LimitRTPRIO",
    "LimitMEMLOCK",
    "NoNewPrivileges",
    "Type",
    "NotifyAccess",
    "KillSignal",
];

/// Settings that only describe the unit to systemd.
const DESCRIPTIVE: &[&str] = &["Description", "Documentation", "After", "Wants", "WantedBy"];

pub struct UnitMirror {
    /// The staging root every absolute path of the unit moves under.
    pub root: PathBuf,
    /// ExecStart's arguments after the program (paths moved under `root`).
    pub args: Vec<String>,
    pub runtime_dir: PathBuf,
    pub runtime_mode: u32,
    pub state_dir: PathBuf,
    pub state_mode: u32,
    pub config_dir: PathBuf,
    umask: u32,
    cpus: Vec<usize>,
    rtprio: Option<u64>,
    memlock_infinite: bool,
    no_new_privs: bool,
    /// Keys of the unit the drill cannot apply (they need systemd, a user or a namespace).
    pub not_mirrored: Vec<String>,
}

fn settings(text: &str) -> Result<BTreeMap<String, String>> {
    let mut m = BTreeMap::new();
    for l in text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with('[')) {
        let (k, v) = l.split_once('=').ok_or_else(|| anyhow!("tiltcam.service: not KEY=VALUE: {l}"))?;
        m.insert(k.trim().to_string(), v.trim().to_string());
    }
    Ok(m)
}

fn octal(key: &str, v: Option<&String>, default: u32) -> Result<u32> {
    v.map(|s| u32::from_str_radix(s, 8).map_err(|_| anyhow!("tiltcam.service: {key}={s}: not an octal mode")))
        .transpose()
        .map(|m| m.unwrap_or(default))
}

impl UnitMirror {
    /// The unit `text` with its paths under `root`.
    pub fn new(text: &str, root: &Path) -> Result<Self> {
        let s = settings(text)?;
        let exec = s.get("ExecStart").ok_or_else(|| anyhow!("tiltcam.service: no ExecStart="))?;
        let mut words = exec.split_whitespace();
        let program = words.next().unwrap_or_default();
        if !program.ends_with("/tiltcam") {
            bail!("tiltcam.service: ExecStart={exec}: expected /…/tiltcam as the program");
        }
        let args = words.map(|w| if w.starts_with('/') { under(root, w).display().to_string() } else { w.into() });
        let dir = |key: &str, base: &str| s.get(key).map(|name| root.join(base).join(name));
        let cpus = s
            .get("CPUAffinity")
            .map(|v| v.split_whitespace().map(|c| c.parse::<usize>()).collect::<Result<Vec<_>, _>>())
            .transpose()
            .map_err(|e| anyhow!("tiltcam.service: CPUAffinity: {e}"))?
            .unwrap_or_default();
        let rtprio = s
            .get("LimitRTPRIO")
            .map(|v| v.parse::<u64>().map_err(|e| anyhow!("tiltcam.service: LimitRTPRIO={v}: {e}")))
            .transpose()?;
        let not_mirrored = s
            .keys()
            .filter(|k| !MIRRORED.contains(&k.as_str()) && !DESCRIPTIVE.contains(&k.as_str()))
            .cloned()
            .collect();
        Ok(UnitMirror {
            root: root.to_path_buf(),
            args: args.collect(),
            runtime_dir: dir("RuntimeDirectory", "run")
                .ok_or_else(|| anyhow!("tiltcam.service: no RuntimeDirectory="))?,
            runtime_mode: octal("RuntimeDirectoryMode", s.get("RuntimeDirectoryMode"), 0o755)?,
            state_dir: dir("StateDirectory", "var/lib")
                .ok_or_else(|| anyhow!("tiltcam.service: no StateDirectory="))?,
            state_mode: octal("StateDirectoryMode", s.get("StateDirectoryMode"), 0o755)?,
            config_dir: dir("ConfigurationDirectory", "etc").unwrap_or_else(|| root.join("etc/tiltcam")),
            umask: octal("UMask", s.get("UMask"), 0o022)?,
            cpus,
            rtprio,
            memlock_infinite: s.get("LimitMEMLOCK").is_some_and(|v| v == "infinity"),
            no_new_privs: s.get("NoNewPrivileges").is_some_and(|v| v == "yes"),
            not_mirrored,
        })
    }

    /// An absolute path of the unit, as it is under the root.
    pub fn path(&self, p: &str) -> PathBuf {
        under(&self.root, p)
    }

    /// The value of ExecStart's `--NAME` option (under the root).
    pub fn option(&self, name: &str) -> Option<PathBuf> {
        let i = self.args.iter().position(|a| a == name)?;
        self.args.get(i + 1).map(PathBuf::from)
    }

    /// The directories systemd makes before a start (kept over restarts).
    pub fn make_directories(&self) -> Result<()> {
        for (d, mode) in
            [(&self.runtime_dir, self.runtime_mode), (&self.state_dir, self.state_mode), (&self.config_dir, 0o755)]
        {
            std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
            std::fs::set_permissions(d, std::fs::Permissions::from_mode(mode))
                .with_context(|| format!("{}: cannot set its mode", d.display()))?;
        }
        Ok(())
    }

    /// `tiltcam` (this binary) as the unit starts it: its arguments, the
    /// variables systemd sets, the process settings; output to `journal`.
    pub fn command(&self, exe: &Path, notify_socket: &Path, journal: &Path) -> Result<Command> {
        let mut c = Command::new(exe);
        c.args(&self.args).env_clear().current_dir("/");
        c.env("PATH", "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin")
            .env("RUNTIME_DIRECTORY", &self.runtime_dir)
            .env("STATE_DIRECTORY", &self.state_dir)
            .env("CONFIGURATION_DIRECTORY", &self.config_dir)
            .env("NOTIFY_SOCKET", notify_socket);
        if let Ok(v) = std::env::var("TILTCAM_LOG") {
            c.env("TILTCAM_LOG", v);
        }
        let log = || std::fs::OpenOptions::new().create(true).append(true).open(journal);
        let out = log().with_context(|| format!("{}: cannot open the drill's journal", journal.display()))?;
        c.stdout(out.try_clone()?).stderr(out).stdin(std::process::Stdio::null());
        let (umask, rtprio, memlock, nnp) = (self.umask, self.rtprio, self.memlock_infinite, self.no_new_privs);
        let online = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let cpus: Vec<usize> = self.cpus.iter().copied().filter(|&c| c < online.max(2)).collect();
        // SAFETY: between fork and exec only async-signal-safe calls
        // (umask, setrlimit, sched_setaffinity, prctl) on values computed before.
        unsafe {
            c.pre_exec(move || {
                libc::umask(umask as libc::mode_t);
                if let Some(p) = rtprio {
                    let l = libc::rlimit { rlim_cur: p, rlim_max: p };
                    libc::setrlimit(libc::RLIMIT_RTPRIO, &l);
                }
                if memlock {
                    let l = libc::rlimit { rlim_cur: libc::RLIM_INFINITY, rlim_max: libc::RLIM_INFINITY };
                    libc::setrlimit(libc::RLIMIT_MEMLOCK, &l);
                }
                if !cpus.is_empty() {
                    let mut set: libc::cpu_set_t = std::mem::zeroed();
                    for &cpu in &cpus {
                        libc::CPU_SET(cpu, &mut set);
                    }
                    libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
                }
                if nnp {
                    libc::prctl(libc::PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0);
                }
                Ok(())
            });
        }
        Ok(c)
    }
}

fn under(root: &Path, p: &str) -> PathBuf {
    root.join(p.trim_start_matches('/'))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_unit_is_mirrored_under_the_root() {
        let u = UnitMirror::new(SHIPPED_UNIT, Path::new("/stage")).unwrap();
        assert_eq!(
            u.args,
            ["run", "--config", "/stage/etc/tiltcam/cell.toml", "--report", "/stage/var/lib/tiltcam/report"]
        );
        assert_eq!(u.runtime_dir, Path::new("/stage/run/tiltcam"));
        assert_eq!(u.state_dir, Path::new("/stage/var/lib/tiltcam"));
        assert_eq!((u.runtime_mode, u.state_mode, u.umask), (0o750, 0o750, 0o027));
        assert_eq!(u.cpus, [0, 1]);
        assert!(u.memlock_infinite && u.no_new_privs && u.rtprio == Some(99));
        assert!(u.not_mirrored.iter().any(|k| k == "User") && u.not_mirrored.iter().any(|k| k == "PrivateTmp"));
        assert!(!u.not_mirrored.iter().any(|k| k == "UMask" || k == "Description"));
        assert_eq!(u.option("--report").unwrap(), Path::new("/stage/var/lib/tiltcam/report"));
    }
}
