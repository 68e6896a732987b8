//! An error and its causes on one line, for logs and answers that leave the
//! process as text.

/// `e` and its sources, joined by ": " (as anyhow's `{:#}` shows a chain).
pub fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut next = e.source();
    while let Some(s) = next {
        out.push_str(": ");
        out.push_str(&s.to_string());
        next = s.source();
    }
    out
}
