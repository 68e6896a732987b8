//! `[opcua]` of rt-config (`--opcua URL` on `run` and `demo` sets `endpoint`).

use super::error::OpcuaConfigError;
use serde::Deserialize;
use std::net::{IpAddr, SocketAddr, ToSocketAddrs};
use std::path::PathBuf;

/// `[opcua]`: the OPC UA server beside the Modbus link. Off unless `endpoint` is set.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct OpcuaConfig {
    /// e.g. "opc.tcp://127.0.0.1:4840"; "opc.tcp://0.0.0.0:4840" serves the
    /// plant network. Port 0 takes a free port (tests). None: no server.
    pub endpoint: Option<String>,
    /// TiltX and TiltY's EURange: ± this many degrees (the platform's range of motion).
    pub range_deg: f64,
    /// Users allowed to call the methods, one `name:password` a line, in a
    /// file only its owner may read (chmod 600). None: the methods are refused to everyone.
    pub users_file: Option<PathBuf>,
    /// The server's certificate store (own/cert.der, private/private.pem,
    /// trusted/ and rejected/ client certificates); the certificate is made
    /// at install (`tiltcam opcua-cert`).
    pub pki_dir: PathBuf,
    /// The device's serial number (the namespace is `urn:tiltcam:<serial>`).
    /// None: the host's machine id (its first 12 characters), else its name.
    pub serial: Option<String>,
}

impl Default for OpcuaConfig {
    fn default() -> Self {
        OpcuaConfig {
            endpoint: None,
            range_deg: 10.0,
            users_file: None,
            pki_dir: PathBuf::from("/var/lib/tiltcam/pki"),
            serial: None,
        }
    }
}

/// Where the server listens, from `endpoint`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint {
    /// The host as written (what the endpoint URLs the server hands out say).
    pub host: String,
    pub addr: SocketAddr,
}

impl Endpoint {
    /// Parse "opc.tcp://HOST:PORT" (an optional trailing "/").
    pub fn parse(url: &str) -> Result<Endpoint, OpcuaConfigError> {
        let Some(rest) = url.strip_prefix("opc.tcp://") else {
            return Err(OpcuaConfigError::EndpointScheme { url: url.into() });
        };
        let hostport = rest.trim_end_matches('/');
        if hostport.contains('/') {
            return Err(OpcuaConfigError::EndpointPath { url: url.into() });
        }
        let Some((host, port)) = hostport.rsplit_once(':') else {
            return Err(OpcuaConfigError::EndpointNoPort { url: url.into(), hostport: hostport.into() });
        };
        let port: u16 = port.parse().map_err(|source| OpcuaConfigError::EndpointPort {
            url: url.into(),
            port: port.into(),
            source,
        })?;
        let host = host.trim_start_matches('[').trim_end_matches(']').to_string();
        let addr = (host.as_str(), port)
            .to_socket_addrs()
            .map_err(|source| OpcuaConfigError::EndpointResolve { url: url.into(), host: host.clone(), source })?
            .next()
            .ok_or_else(|| OpcuaConfigError::EndpointNoAddress { url: url.into(), host: host.clone() })?;
        Ok(Endpoint { host, addr })
    }

    /// Only this host may connect: anonymous read-only access is offered.
    pub fn is_loopback(&self) -> bool {
        match self.addr.ip() {
            IpAddr::V4(a) => a.is_loopback(),
            IpAddr::V6(a) => a.is_loopback(),
        }
    }
}

impl OpcuaConfig {
    /// The serial number the namespace and SerialNumber carry.
    pub fn serial(&self) -> String {
        if let Some(s) = self.serial.as_ref().filter(|s| !s.trim().is_empty()) {
            return s.trim().to_string();
        }
        let id = std::fs::read_to_string("/etc/machine-id").unwrap_or_default();
        let id = id.trim();
        if id.len() >= 12 {
            return id[..12].to_string();
        }
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
        match host.trim() {
            "" => "unknown".into(),
            h => h.to_string(),
        }
    }

    /// `urn:tiltcam:<serial>`: the namespace of the device's nodes.
    pub fn namespace(&self) -> String {
        format!("urn:tiltcam:{}", self.serial())
    }

    /// Refuse a range that would make the EURange (and the percent deadband) meaningless.
    pub fn check(&self) -> Result<(), OpcuaConfigError> {
        if !(self.range_deg.is_finite() && self.range_deg > 0.0) {
            return Err(OpcuaConfigError::RangeDeg { range_deg: self.range_deg });
        }
        if let Some(e) = &self.endpoint {
            Endpoint::parse(e)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_endpoint_is_host_and_port_and_says_whether_it_is_loopback() {
        let e = Endpoint::parse("opc.tcp://127.0.0.1:4840").unwrap();
        assert_eq!(e.addr, "127.0.0.1:4840".parse().unwrap());
        assert!(e.is_loopback());
        let e = Endpoint::parse("opc.tcp://0.0.0.0:4841/").unwrap();
        assert_eq!(e.addr.port(), 4841);
        assert!(!e.is_loopback());
        for bad in ["tcp://127.0.0.1:4840", "opc.tcp://127.0.0.1", "opc.tcp://127.0.0.1:x", "opc.tcp://h:1/path"] {
            let err = Endpoint::parse(bad).unwrap_err().to_string();
            assert!(err.contains("[opcua] endpoint"), "{bad}: {err}");
        }
    }

    #[test]
    fn the_serial_is_the_configured_one_or_the_hosts() {
        let c = OpcuaConfig { serial: Some(" TC-0042 ".into()), ..Default::default() };
        assert_eq!(c.serial(), "TC-0042");
        assert!(!OpcuaConfig::default().serial().is_empty());
        assert!(OpcuaConfig { range_deg: 0.0, ..Default::default() }.check().is_err());
    }
}
