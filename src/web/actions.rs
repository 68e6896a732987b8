//! The page's actions (re-reference, force-keyframe) and the write lock in
//! front of them: Run mode by default (read-only, no token needed), Edit
//! mode only with the token from `[web] token_file`, a file only root and
//! the service user can read (mode 0600). Every action needs Edit mode and
//! the token, a re-reference also the confirmation; whatever is refused is
//! refused with the reason and logged, and so is whatever is done.

use super::error::WebError;
use serde::Serialize;
use std::collections::VecDeque;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What the page may ask the appliance to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// The platform as it is now becomes the level reference (as PLC command 1).
    ReReference,
    /// The next frame is a keyframe (as PLC command 3).
    ForceKeyframe,
}

impl Action {
    pub fn name(self) -> &'static str {
        match self {
            Action::ReReference => "re-reference",
            Action::ForceKeyframe => "force-keyframe",
        }
    }
}

/// Carries an action out on the appliance (the layer above wires it to the
/// control socket); the appliance's answer, or why it refused.
pub type ActionRunner = Arc<dyn Fn(Action) -> Result<String, String> + Send + Sync>;

/// Edit mode ends by itself after this long without an action.
pub const EDIT_FOR: Duration = Duration::from_secs(600);

/// The header the page sends the token in.
pub const TOKEN_HEADER: &str = "x-tiltcam-token";

/// Read the token from `path`: refused unless only its owner may read it
/// (mode 0600 or 0400), and unless it holds at least 16 characters.
pub fn read_token(path: &Path) -> Result<String, WebError> {
    let meta = std::fs::metadata(path).map_err(|source| WebError::TokenMissing { path: path.to_path_buf(), source })?;
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(WebError::TokenMode { path: path.to_path_buf(), mode });
    }
    let token =
        std::fs::read_to_string(path).map_err(|source| WebError::TokenRead { path: path.to_path_buf(), source })?;
    let token = token.trim().to_string();
    if token.len() < 16 {
        return Err(WebError::TokenShort { path: path.to_path_buf() });
    }
    Ok(token)
}

/// One line of the action log the page shows.
#[derive(Debug, Clone, Serialize)]
pub struct LogLine {
    /// Seconds since the web server started.
    pub t_s: f64,
    pub what: String,
    pub done: bool,
    pub detail: String,
}

/// The write lock: the token, whether Edit mode is on, and the log.
pub struct Lock {
    token: Option<String>,
    edit_until: Option<Instant>,
    t0: Instant,
    pub log: VecDeque<LogLine>,
}

/// Why an action or Edit mode was refused (the HTTP status the page gets).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// No token file is configured: the page is read-only.
    NoToken,
    /// The token is missing or wrong.
    BadToken,
    /// Not in Edit mode.
    RunMode,
    /// A re-reference asked without the confirmation.
    NotConfirmed,
}

impl Refusal {
    pub fn reason(&self) -> &'static str {
        match self {
            Refusal::NoToken => "the page is read-only: no [web] token_file is configured",
            Refusal::BadToken => "the token is missing or wrong",
            Refusal::RunMode => "actions need Edit mode (enter it with the token)",
            Refusal::NotConfirmed => "a re-reference must be confirmed",
        }
    }
}

/// Constant-time comparison: a wrong token takes as long whatever it shares with the right one.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Lock {
    pub fn new(token: Option<String>) -> Self {
        Lock { token, edit_until: None, t0: Instant::now(), log: VecDeque::new() }
    }

    pub fn has_token(&self) -> bool {
        self.token.is_some()
    }

    pub fn mode(&self) -> &'static str {
        match self.edit_until {
            Some(t) if Instant::now() < t => "edit",
            _ => "run",
        }
    }

    fn check_token(&self, given: Option<&str>) -> Result<(), Refusal> {
        let Some(token) = &self.token else { return Err(Refusal::NoToken) };
        match given {
            Some(g) if same(g.trim(), token) => Ok(()),
            _ => Err(Refusal::BadToken),
        }
    }

    /// Note `what` in the log (and the journal).
    pub fn note(&mut self, what: &str, done: bool, detail: &str) {
        match done {
            true => tracing::info!("web: {what}: {detail}"),
            false => tracing::warn!("web: refused {what}: {detail}"),
        }
        eprintln!("tiltcam: web: {} {what}: {detail}", if done { "done" } else { "refused" });
        if self.log.len() == 20 {
            self.log.pop_front();
        }
        let t_s = self.t0.elapsed().as_secs_f64();
        self.log.push_back(LogLine { t_s, what: what.to_string(), done, detail: detail.to_string() });
    }

    /// Enter Edit mode with `token`.
    pub fn enter_edit(&mut self, token: Option<&str>) -> Result<(), Refusal> {
        let r = self.check_token(token);
        match &r {
            Ok(()) => {
                self.edit_until = Some(Instant::now() + EDIT_FOR);
                self.note("edit mode", true, "entered");
            }
            Err(e) => self.note("edit mode", false, e.reason()),
        }
        r
    }

    /// Back to Run mode (no token needed to give up writing).
    pub fn leave_edit(&mut self) {
        if self.edit_until.take().is_some() {
            self.note("edit mode", true, "left: back to Run mode");
        }
    }

    /// May `action` be carried out? (Edit mode, the token, the confirmation.)
    /// A refusal is logged here; what is allowed is logged by `done`.
    pub fn allow(&mut self, action: Action, token: Option<&str>, confirmed: bool) -> Result<(), Refusal> {
        let r = self.check_token(token).and_then(|()| match self.mode() {
            "edit" => Ok(()),
            _ => Err(Refusal::RunMode),
        });
        let r = r.and_then(|()| match action == Action::ReReference && !confirmed {
            true => Err(Refusal::NotConfirmed),
            false => Ok(()),
        });
        match &r {
            Ok(()) => self.edit_until = Some(Instant::now() + EDIT_FOR),
            Err(e) => self.note(action.name(), false, e.reason()),
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: &str = "0123456789abcdef0123";

    #[test]
    fn actions_need_edit_mode_the_token_and_for_a_re_reference_the_confirmation() {
        let mut l = Lock::new(Some(T.into()));
        assert_eq!(l.allow(Action::ForceKeyframe, Some(T), false), Err(Refusal::RunMode));
        assert_eq!(l.enter_edit(Some("wrong")), Err(Refusal::BadToken));
        assert_eq!(l.mode(), "run");
        assert_eq!(l.enter_edit(Some(T)), Ok(()));
        assert_eq!(l.mode(), "edit");
        assert_eq!(
            l.allow(Action::ForceKeyframe, None, false),
            Err(Refusal::BadToken),
            "every action carries the token"
        );
        assert_eq!(l.allow(Action::ReReference, Some(T), false), Err(Refusal::NotConfirmed));
        assert_eq!(l.allow(Action::ReReference, Some(T), true), Ok(()));
        l.leave_edit();
        assert_eq!(l.allow(Action::ForceKeyframe, Some(T), false), Err(Refusal::RunMode));
        assert!(l.log.iter().filter(|x| !x.done).count() >= 4, "refusals are logged: {:?}", l.log);
        assert_eq!(Lock::new(None).enter_edit(Some(T)), Err(Refusal::NoToken));
    }

    #[test]
    fn a_token_file_others_may_read_is_refused() {
        let dir = std::env::temp_dir().join(format!("tiltcam-token-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("token");
        std::fs::write(&f, format!("{T}\n")).unwrap();
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = read_token(&f).unwrap_err().to_string();
        assert!(e.contains("chmod 600"), "{e}");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(read_token(&f).unwrap(), T);
        std::fs::write(&f, "short").unwrap();
        assert!(read_token(&f).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
