//! The server's application instance certificate and its private key, in
//! `pki_dir`: made once, at install (`tiltcam opcua-cert`, which
//! deploy/install.sh and the Debian package run), by async-opcua's own
//! certificate code, and only read by the server at each start. A client
//! that trusted it keeps trusting it: the server never makes another one
//! over it.

use super::config::OpcuaConfig;
use opcua::crypto::{CertificateStore, X509Data, X509};
use opcua::types::{ApplicationDescription, ApplicationType, LocalizedText, UAString};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

/// Why the server's certificate could not be read or made: the file, and what to do.
#[derive(Debug, thiserror::Error)]
pub enum CertificateError {
    #[error("{}: the OPC UA server's certificate is there but not its private key {}: put the key back, or make both again with `tiltcam opcua-cert --force` (clients must then trust the new one)", cert.display(), key.display())]
    NoKey { cert: PathBuf, key: PathBuf },
    #[error("{}: the OPC UA server's private key is there but not its certificate {}: put it back, or make both again with `tiltcam opcua-cert --force`", key.display(), cert.display())]
    NoCertificate { key: PathBuf, cert: PathBuf },
    /// async-opcua's crypto errors carry their reason as text.
    #[error("{}: not a DER certificate ({detail}): replace it, or `tiltcam opcua-cert --force`", cert.display())]
    NotDer { cert: PathBuf, detail: String },
    #[error("{}: not a PEM private key ({detail}): replace it, or `tiltcam opcua-cert --force`", key.display())]
    NotPem { key: PathBuf, detail: String },
    #[error("[opcua] pki_dir = {}: {detail}", pki.display())]
    Pki { pki: PathBuf, detail: String },
    #[error("{}: cannot make the private key's folder", dir.display())]
    KeyFolder {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: cannot make the key its owner's alone (mode 0600)", key.display())]
    KeyMode {
        key: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

type Result<T, E = CertificateError> = std::result::Result<T, E>;

/// Where the store keeps the certificate and the key (async-opcua's own layout).
pub const CERTIFICATE_FILE: &str = "own/cert.der";
pub const PRIVATE_KEY_FILE: &str = "private/private.pem";

/// How long a certificate made here is valid: an appliance runs for years,
/// and a client refuses an expired server certificate.
pub const DEFAULT_VALID_DAYS: u32 = 3650;

/// The name the server and its certificate give the application.
pub const APPLICATION_NAME: &str = "tiltcam";
pub const PRODUCT_URI: &str = "urn:tiltcam";

/// The server's application URI: its namespace's URI and ":server".
pub fn application_uri(cfg: &OpcuaConfig) -> String {
    format!("{}:server", cfg.namespace())
}

pub fn certificate_path(pki_dir: &Path) -> PathBuf {
    pki_dir.join(CERTIFICATE_FILE)
}

pub fn private_key_path(pki_dir: &Path) -> PathBuf {
    pki_dir.join(PRIVATE_KEY_FILE)
}

/// What `make` or `at_start` did, with the certificate's SHA-1 thumbprint (hex).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// A new certificate and key.
    Made { thumbprint: String },
    /// Both were there and readable: kept.
    Kept { thumbprint: String },
}

/// The certificate of `pki_dir` when it and its key are there and readable.
/// Ok(None): neither is there. An error: one is missing or unreadable
/// (never replaced silently: clients may trust it, or it is the plant CA's).
pub fn read(pki_dir: &Path) -> Result<Option<X509>> {
    let (cert, key) = (certificate_path(pki_dir), private_key_path(pki_dir));
    match (cert.exists(), key.exists()) {
        (false, false) => return Ok(None),
        (true, false) => return Err(CertificateError::NoKey { cert, key }),
        (false, true) => return Err(CertificateError::NoCertificate { key, cert }),
        (true, true) => {}
    }
    let certificate = CertificateStore::read_cert(&cert)
        .map_err(|e| CertificateError::NotDer { cert: cert.clone(), detail: e.to_string() })?;
    if let Err(e) = CertificateStore::read_pkey(&key) {
        return Err(CertificateError::NotPem { key, detail: e.to_string() });
    }
    Ok(Some(certificate))
}

/// Make the certificate and key into `cfg.pki_dir` with async-opcua's code
/// (RSA 2048, self-signed, the server's application URI and this host's
/// names and addresses as subject alternative names), valid `days` days.
/// Keeps a readable pair unless `force`. The key is its owner's alone.
pub fn make(cfg: &OpcuaConfig, days: u32, force: bool) -> Result<Outcome> {
    let pki = &cfg.pki_dir;
    if !force {
        if let Some(existing) = read(pki)? {
            return Ok(Outcome::Kept { thumbprint: existing.thumbprint().as_hex_string() });
        }
    }
    let store = CertificateStore::new(pki);
    store.ensure_pki_path().map_err(|e| CertificateError::Pki { pki: pki.clone(), detail: e.to_string() })?;
    // The key's folder is its owner's alone before the key is written into it.
    let key = private_key_path(pki);
    let private = key.parent().unwrap_or(pki);
    std::fs::create_dir_all(private)
        .and_then(|()| std::fs::set_permissions(private, std::fs::Permissions::from_mode(0o700)))
        .map_err(|source| CertificateError::KeyFolder { dir: private.to_path_buf(), source })?;
    let description = ApplicationDescription {
        application_uri: UAString::from(application_uri(cfg)),
        application_name: LocalizedText::new("", APPLICATION_NAME),
        application_type: ApplicationType::Server,
        product_uri: UAString::from(PRODUCT_URI),
        gateway_server_uri: UAString::null(),
        discovery_profile_uri: UAString::null(),
        discovery_urls: None,
    };
    let mut data = X509Data::from(description);
    data.certificate_duration_days = days;
    let (certificate, _) = store
        .create_and_store_application_instance_cert(&data, true)
        .map_err(|e| CertificateError::Pki { pki: pki.clone(), detail: format!("cannot make the certificate: {e}") })?;
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600))
        .map_err(|source| CertificateError::KeyMode { key: key.clone(), source })?;
    Ok(Outcome::Made { thumbprint: certificate.thumbprint().as_hex_string() })
}

/// At the server's start: the installed certificate, or, when the install
/// step did not make one, one made now (a running appliance is never held
/// up by it: the Modbus link and the measurement come first).
pub fn at_start(cfg: &OpcuaConfig) -> Result<Outcome> {
    match read(&cfg.pki_dir)? {
        Some(c) => Ok(Outcome::Kept { thumbprint: c.thumbprint().as_hex_string() }),
        None => make(cfg, DEFAULT_VALID_DAYS, false),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(name: &str) -> OpcuaConfig {
        let dir = std::env::temp_dir().join(format!("tiltcam-cert-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        OpcuaConfig { pki_dir: dir, serial: Some("TC-TEST".into()), ..Default::default() }
    }

    #[test]
    fn a_certificate_is_made_once_kept_after_and_its_key_is_private() {
        let cfg = config("once");
        let Outcome::Made { thumbprint } = make(&cfg, 30, false).unwrap() else { panic!("not made") };
        let mode = std::fs::metadata(private_key_path(&cfg.pki_dir)).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let cert = read(&cfg.pki_dir).unwrap().unwrap();
        assert!(cert.is_application_uri_valid("urn:tiltcam:TC-TEST:server").is_ok());
        assert_eq!(at_start(&cfg).unwrap(), Outcome::Kept { thumbprint: thumbprint.clone() });
        let Outcome::Made { thumbprint: again } = make(&cfg, 30, true).unwrap() else { panic!("not made") };
        assert_ne!(again, thumbprint, "--force makes a new one");
        std::fs::remove_dir_all(&cfg.pki_dir).ok();
    }

    #[test]
    fn a_certificate_without_its_key_is_an_error_not_replaced() {
        let cfg = config("half");
        make(&cfg, 30, false).unwrap();
        std::fs::remove_file(private_key_path(&cfg.pki_dir)).unwrap();
        let err = at_start(&cfg).unwrap_err().to_string();
        assert!(err.contains("private key") && err.contains("opcua-cert --force"), "{err}");
        assert!(certificate_path(&cfg.pki_dir).exists());
        std::fs::remove_dir_all(&cfg.pki_dir).ok();
    }
}
