//! Who may call the methods: the users file (`[opcua] users_file`, one
//! `name:password` a line, mode 0600) and the server's authenticator, which
//! lets anonymous sessions browse, read and subscribe but never execute.

use super::error::OpcuaConfigError;
use async_trait::async_trait;
use opcua::server::authenticator::{AuthManager, DefaultAuthenticator, Password, UserToken};
use opcua::server::{ServerEndpoint, ServerUserToken};
use opcua::types::{Error, NodeId, UserTokenPolicy};
use std::collections::BTreeMap;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

/// One user of the users file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct User {
    pub name: String,
    pub password: String,
}

impl User {
    /// The id the server's endpoints name this user by.
    pub fn token_id(&self) -> String {
        format!("user:{}", self.name)
    }
}

/// Read `[opcua] users_file`: refused unless only its owner may read it
/// (mode 0600 or 0400); `#` starts a comment; every user needs a password
/// of at least 8 characters.
pub fn read_users(path: &Path) -> Result<Vec<User>, OpcuaConfigError> {
    let path_buf = || path.to_path_buf();
    let meta = std::fs::metadata(path).map_err(|source| OpcuaConfigError::UsersMissing { path: path_buf(), source })?;
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(OpcuaConfigError::UsersMode { path: path_buf(), mode });
    }
    let text =
        std::fs::read_to_string(path).map_err(|source| OpcuaConfigError::UsersRead { path: path_buf(), source })?;
    let mut users: Vec<User> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let Some((name, password)) = line.split_once(':') else {
            return Err(OpcuaConfigError::UsersSyntax { path: path_buf(), line: i + 1 });
        };
        let (name, password) = (name.trim(), password.trim());
        if name.is_empty() || password.chars().count() < 8 {
            return Err(OpcuaConfigError::UsersWeak { path: path_buf(), line: i + 1 });
        }
        if users.iter().any(|u| u.name == name) {
            return Err(OpcuaConfigError::UsersTwice { path: path_buf(), line: i + 1, name: name.into() });
        }
        users.push(User { name: name.into(), password: password.into() });
    }
    if users.is_empty() {
        return Err(OpcuaConfigError::UsersEmpty { path: path_buf() });
    }
    Ok(users)
}

/// The server's authenticator: the users file's users on the endpoints that
/// name them, anonymous where the endpoint allows it, and the methods for
/// users only.
pub struct Operators {
    inner: DefaultAuthenticator,
}

impl Operators {
    pub fn new(users: &[User]) -> Operators {
        let tokens: BTreeMap<String, ServerUserToken> = users
            .iter()
            .map(|u| (u.token_id(), ServerUserToken::user_pass(u.name.clone(), u.password.clone())))
            .collect();
        Operators { inner: DefaultAuthenticator::new(tokens) }
    }
}

#[async_trait]
impl AuthManager for Operators {
    async fn authenticate_anonymous_token(&self, endpoint: &ServerEndpoint) -> Result<(), Error> {
        self.inner.authenticate_anonymous_token(endpoint).await
    }

    async fn authenticate_username_identity_token(
        &self,
        endpoint: &ServerEndpoint,
        username: &str,
        password: &Password,
    ) -> Result<UserToken, Error> {
        self.inner.authenticate_username_identity_token(endpoint, username, password).await
    }

    /// Anonymous sessions read; only a user (on the secure endpoint) acts.
    fn is_user_executable(&self, token: &UserToken, _method_id: &NodeId) -> bool {
        !token.is_anonymous()
    }

    fn user_token_policies(&self, endpoint: &ServerEndpoint) -> Vec<UserTokenPolicy> {
        self.inner.user_token_policies(endpoint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(text: &str, mode: u32) -> tempfile_path::TempFile {
        tempfile_path::TempFile::new(text, mode)
    }

    /// A file in the test's own temporary folder, removed at the end.
    mod tempfile_path {
        use std::os::unix::fs::PermissionsExt;
        pub struct TempFile(pub std::path::PathBuf);
        impl TempFile {
            pub fn new(text: &str, mode: u32) -> TempFile {
                static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
                let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let p = std::env::temp_dir().join(format!("tiltcam-opcua-users-{}-{n}", std::process::id()));
                std::fs::write(&p, text).unwrap();
                std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
                TempFile(p)
            }
        }
        impl Drop for TempFile {
            fn drop(&mut self) {
                let _ = std::fs::remove_file(&self.0);
            }
        }
    }

    #[test]
    fn the_users_file_is_read_only_when_private_and_well_formed() {
        let f = file("# operators\nop:correct horse\n\nshift2 : battery staple\n", 0o600);
        let users = read_users(&f.0).unwrap();
        assert_eq!(users.len(), 2);
        assert_eq!(users[1], User { name: "shift2".into(), password: "battery staple".into() });
        let open = file("op:correct horse\n", 0o644);
        assert!(read_users(&open.0).unwrap_err().to_string().contains("chmod 600"));
        let short = file("op:short\n", 0o600);
        assert!(read_users(&short.0).unwrap_err().to_string().contains("line 1"));
        let empty = file("# nobody\n", 0o400);
        assert!(read_users(&empty.0).unwrap_err().to_string().contains("no user"));
    }

    #[test]
    fn anonymous_sessions_may_not_execute() {
        let ops = Operators::new(&[User { name: "op".into(), password: "correct horse".into() }]);
        let method = NodeId::new(2, "Tiltcam.ForceKeyframe");
        assert!(!ops.is_user_executable(&UserToken(opcua::server::ANONYMOUS_USER_TOKEN_ID.into()), &method));
        assert!(ops.is_user_executable(&UserToken("user:op".into()), &method));
    }
}
