//! Why the OPC UA settings were refused: the key or the file, the line, and
//! what to write instead.

use std::path::PathBuf;

/// `[opcua] endpoint`, `range_deg` or `users_file` refused.
#[derive(Debug, thiserror::Error)]
pub enum OpcuaConfigError {
    #[error("[opcua] endpoint = {url:?}: it must start with opc.tcp:// (e.g. \"opc.tcp://127.0.0.1:4840\")")]
    EndpointScheme { url: String },
    #[error("[opcua] endpoint = {url:?}: no path after the port (the server's endpoints are at \"/\")")]
    EndpointPath { url: String },
    #[error("[opcua] endpoint = {url:?}: give the port, e.g. opc.tcp://{hostport}:4840")]
    EndpointNoPort { url: String, hostport: String },
    #[error("[opcua] endpoint = {url:?}: the port {port:?} is not a number")]
    EndpointPort {
        url: String,
        port: String,
        #[source]
        source: std::num::ParseIntError,
    },
    #[error("[opcua] endpoint = {url:?}: cannot resolve {host:?}")]
    EndpointResolve {
        url: String,
        host: String,
        #[source]
        source: std::io::Error,
    },
    #[error("[opcua] endpoint = {url:?}: {host:?} has no address")]
    EndpointNoAddress { url: String, host: String },
    #[error("[opcua] range_deg = {range_deg}: it must be a positive number of degrees")]
    RangeDeg { range_deg: f64 },
    #[error("[opcua] users_file = {}: cannot read it", path.display())]
    UsersMissing {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("[opcua] users_file = {}: mode {mode:04o} lets others read it; `chmod 600 {}`", path.display(), path.display())]
    UsersMode { path: PathBuf, mode: u32 },
    #[error("[opcua] users_file = {}", path.display())]
    UsersRead {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("[opcua] users_file = {}, line {line}: write `name:password`", path.display())]
    UsersSyntax { path: PathBuf, line: usize },
    #[error("[opcua] users_file = {}, line {line}: a user needs a name and a password of at least 8 characters", path.display())]
    UsersWeak { path: PathBuf, line: usize },
    #[error("[opcua] users_file = {}, line {line}: user {name:?} is there twice", path.display())]
    UsersTwice { path: PathBuf, line: usize, name: String },
    #[error("[opcua] users_file = {}: no user in it (one `name:password` a line)", path.display())]
    UsersEmpty { path: PathBuf },
}

/// Why the OPC UA server did not start.
#[derive(Debug, thiserror::Error)]
pub enum OpcuaServerError {
    #[error(transparent)]
    Config(#[from] OpcuaConfigError),
    #[error(transparent)]
    Certificate(#[from] super::certificate::CertificateError),
    #[error("[opcua] endpoint is not set")]
    NoEndpoint,
    #[error("[opcua] endpoint = {url:?} is not loopback, where anonymous access is refused: set [opcua] users_file for the secure endpoint")]
    AnonymousRemote { url: String },
    #[error("[opcua] endpoint = {url:?}: cannot listen there (in use, or not this host's address?)")]
    Listen {
        url: String,
        #[source]
        source: std::io::Error,
    },
    #[error("opcua: {what}")]
    Socket {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// async-opcua's builder says what it refused as text.
    #[error("opcua: the server: {detail}")]
    Build { detail: String },
    #[error("opcua: the tiltcam {what} is missing")]
    Missing { what: &'static str },
    #[error("opcua: starting its thread")]
    Thread(#[source] std::io::Error),
    /// What the server's thread reported instead of starting (its whole chain).
    #[error("{detail}")]
    Start { detail: String },
    #[error("opcua: the server did not start within 60 s")]
    StartTimeout,
}
