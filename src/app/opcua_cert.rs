//! `tiltcam opcua-cert`: the install step that makes the OPC UA server's
//! certificate and private key in `[opcua] pki_dir` (deploy/install.sh and
//! the Debian package run it). The server reads them at each start and
//! never makes new ones over them (docs/opcua.md).

use crate::opcua::certificate::{self, Outcome};
use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Clone, clap::Args)]
pub struct OpcuaCertArgs {
    /// The cell's rt-config: its `[opcua] pki_dir` and `serial` (default: /var/lib/tiltcam/pki and the host's machine id).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Make it in this store instead of `[opcua] pki_dir` (a staging root, the demo's `--opcua-pki`).
    #[arg(long, value_name = "DIR")]
    pub pki: Option<PathBuf>,
    /// How long the certificate is valid.
    #[arg(long, default_value_t = certificate::DEFAULT_VALID_DAYS)]
    pub days: u32,
    /// Replace an existing certificate and key (every client must then trust the new one).
    #[arg(long)]
    pub force: bool,
}

pub fn opcua_cert_command(a: &OpcuaCertArgs) -> Result<ExitCode> {
    let mut cfg = match &a.config {
        Some(path) => {
            let app = super::config::AppConfig::load(path)?;
            crate::opcua::OpcuaConfig { pki_dir: app.resolve(&app.opcua.pki_dir), ..app.opcua }
        }
        None => crate::opcua::OpcuaConfig::default(),
    };
    if let Some(pki) = &a.pki {
        cfg.pki_dir = pki.clone();
    }
    let path = certificate::certificate_path(&cfg.pki_dir);
    match certificate::make(&cfg, a.days, a.force)? {
        Outcome::Made { thumbprint } => println!(
            "tiltcam opcua-cert: made {} for {} (SHA-1 thumbprint {thumbprint}, valid {} days)",
            path.display(),
            certificate::application_uri(&cfg),
            a.days
        ),
        Outcome::Kept { thumbprint } => println!(
            "tiltcam opcua-cert: keeping the existing {} (SHA-1 thumbprint {thumbprint}; --force makes a new one)",
            path.display()
        ),
    }
    Ok(ExitCode::SUCCESS)
}
