//! The README is the product's manual: every `tiltcam` command it shows must
//! exist with the options it uses, every script and file it names must be in
//! the repository, and it stays short enough to be read.

mod support;

use std::collections::BTreeSet;
use std::path::Path;

fn readme() -> String {
    std::fs::read_to_string(support::repo().join("README.md")).unwrap()
}

/// The text inside backticks and fenced blocks: where the README shows commands.
fn code_spans(text: &str) -> Vec<String> {
    let mut spans = Vec::new();
    let mut prose = String::new();
    let mut in_fence = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            in_fence = !in_fence;
        } else if in_fence {
            spans.push(line.to_string());
        } else {
            prose.push_str(line);
            prose.push(' ');
        }
    }
    // Inline code may wrap over a line end.
    spans.extend(prose.split('`').skip(1).step_by(2).map(|s| s.to_string()));
    spans
}

/// (subcommand, options) of every `tiltcam …` (or `cargo run --release -- …`)
/// invocation in `span`. The subcommand is one word, two for `ctl` and
/// `classify` (whose options belong to their subcommands).
fn invocations(span: &str) -> Vec<(Vec<String>, Vec<String>)> {
    let mut out = Vec::new();
    for part in span.split("&&") {
        let words: Vec<&str> = part.split_whitespace().collect();
        let start = match words.iter().position(|w| *w == "tiltcam") {
            Some(i) => i,
            None if part.contains("cargo run") => match words.iter().position(|w| *w == "--") {
                Some(i) => i,
                None => continue,
            },
            None => continue,
        };
        let rest = &words[start + 1..];
        let is_word = |w: &&&str| !w.starts_with('-') && w.chars().all(|c| c.is_ascii_lowercase() || c == '-');
        let mut sub: Vec<String> = rest.iter().take_while(is_word).map(|w| w.to_string()).collect();
        let two_words = sub.first().is_some_and(|s| s == "ctl" || s == "classify");
        sub.truncate(if two_words { 2 } else { 1 });
        // "`tiltcam COMMAND --help`" and prose mentions like "tiltcam is ..." are not invocations
        if sub.is_empty() || !rest.first().is_some_and(|w| w.chars().all(|c| c.is_ascii_lowercase() || c == '-')) {
            continue;
        }
        let opts = rest
            .iter()
            .filter(|w| w.starts_with("--") && w.len() > 2)
            .map(|w| w.trim_end_matches([',', ')', '.']).split('=').next().unwrap().to_string())
            .collect();
        out.push((sub, opts));
    }
    out
}

fn help_of(sub: &[String]) -> String {
    let o = support::tiltcam().args(sub).arg("--help").output().unwrap();
    assert!(
        o.status.success(),
        "README: `tiltcam {}` does not exist: {}",
        sub.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn every_tiltcam_command_in_the_readme_exists_with_its_options() {
    let mut checked = BTreeSet::new();
    for span in code_spans(&readme()) {
        for (sub, opts) in invocations(&span) {
            let help = help_of(&sub);
            for o in opts {
                assert!(
                    help.contains(&format!("{o} "))
                        || help.contains(&format!("{o}\n"))
                        || help.contains(&format!("{o}=")),
                    "README: `tiltcam {}` has no option {o}:\n{help}",
                    sub.join(" ")
                );
                checked.insert(format!("{} {o}", sub.join(" ")));
            }
            checked.insert(sub.join(" "));
        }
    }
    eprintln!("checked {} commands and options: {checked:?}", checked.len());
    for must in ["demo", "calibrate", "reference", "check-system", "run", "accept", "ctl re-reference"] {
        assert!(checked.contains(must), "the README shows no `tiltcam {must}`");
    }
}

#[test]
fn every_file_and_script_the_readme_names_exists() {
    let text = readme();
    let repo = support::repo();
    let mut named = Vec::new();
    // Markdown links to files in the repository.
    for piece in text.split("](").skip(1) {
        let target = piece.split(')').next().unwrap();
        if !target.starts_with("http") && !target.starts_with('#') {
            named.push(target.split('#').next().unwrap().to_string());
        }
    }
    // Scripts run with bash.
    for span in code_spans(&text) {
        let words: Vec<&str> = span.split_whitespace().collect();
        for w in words.windows(2) {
            if w[0] == "bash" && w[1].ends_with(".sh") {
                named.push(w[1].to_string());
            }
        }
    }
    assert!(named.len() > 5, "too few files found: {named:?}");
    for n in named {
        assert!(!n.starts_with(".."), "README links outside the repository: {n}");
        assert!(repo.join(Path::new(&n)).exists(), "README names {n}, which is not in the repository");
    }
}

#[test]
fn the_readme_is_a_manual_not_a_lab_notebook() {
    let text = readme();
    let lines = text.lines().count();
    assert!(lines < 300, "README.md has {lines} lines: move detail to docs/");
    for section in [
        "## Set-up",
        "## How it works",
        "## Commissioning",
        "## For the PLC programmer",
        "## Alarms",
        "## Measured figures",
    ] {
        assert!(text.contains(section), "README.md lacks its section {section}");
    }
    for stale in ["this build", " UTC", "session"] {
        assert!(!text.contains(stale), "README.md says \"{stale}\": dated notes go to docs/measurements/");
    }
    assert_eq!(text.matches("<!-- figures:begin -->").count(), 1, "the figures table's markers (bench/figures.sh)");
}
