//! Why the web page could not start or draw a frame: the `[web]` key or
//! the file at fault, and what to do. OpenCV's and the OS's errors stay
//! typed underneath.

use std::path::PathBuf;

/// Starting the web server, reading its token, or rendering the live image.
#[derive(Debug, thiserror::Error)]
pub enum WebError {
    #[error("[web] listen is not set")]
    NoListen,
    #[error("[web] listen = \"{listen}\": cannot listen there (in use, or not this host's address?)")]
    Listen {
        listen: std::net::SocketAddr,
        #[source]
        source: std::io::Error,
    },
    /// `what`: the socket call that failed, or starting the thread.
    #[error("web: {what}")]
    Socket {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("[web] token_file = {}: cannot read it", path.display())]
    TokenMissing {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("[web] token_file = {}: mode {mode:04o} lets others read it; `chmod 600 {}` (owner: root or the service user)", path.display(), path.display())]
    TokenMode { path: PathBuf, mode: u32 },
    #[error("[web] token_file = {}", path.display())]
    TokenRead {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("[web] token_file = {}: the token must be at least 16 characters", path.display())]
    TokenShort { path: PathBuf },
    /// Drawing or encoding the live image (`what`: the step, when named).
    #[error("web: {what}")]
    Render {
        what: &'static str,
        #[source]
        source: opencv::Error,
    },
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}
