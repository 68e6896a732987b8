//! The shape of the source tree, checked: libraries below, thread loops
//! above, arrows one way. Each folder of `src/` may use only the folders
//! below it in `LAYERS`; no source file is longer than `MAX_LINES` (its test
//! module apart). The layering is read from every `crate::<folder>` path in
//! the code (use lines and inline paths), comments and strings left out.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Top to bottom; a folder may use any folder after it, never one before.
/// (Kept in step with the README's layout section.)
const LAYERS: &[&str] = &[
    "app",
    "pipeline",
    "faults",
    "stages",
    "supervisor",
    "web",
    "opcua",
    "plc",
    "telemetry",
    "measure",
    "dataset",
    "source",
    "reference",
    "geometry",
    "camera",
    "rt",
    "messages",
];

/// Longest a source file may be, not counting its `#[cfg(test)] mod tests`.
const MAX_LINES: usize = 600;

fn src_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The code of a file without comments, string literals or char literals.
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i..].starts_with(b"/*") {
            let end = text[i + 2..].find("*/").map_or(b.len(), |e| i + 2 + e + 2);
            i = end;
        } else if b[i] == b'r' && (b[i..].starts_with(b"r\"") || b[i..].starts_with(b"r#")) {
            // Raw strings: r"..", r#".."#.
            let hashes = b[i + 1..].iter().take_while(|&&c| c == b'#').count();
            if b.get(i + 1 + hashes) != Some(&b'"') {
                out.push('r');
                i += 1;
                continue;
            }
            let close = format!("\"{}", "#".repeat(hashes));
            let start = i + 2 + hashes;
            i = text[start..].find(&close).map_or(b.len(), |e| start + e + close.len());
        } else if b[i] == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
        } else if b[i] == b'\'' && i + 2 < b.len() && (b[i + 2] == b'\'' || b[i + 1] == b'\\') {
            // A char literal ('x', '\n'); lifetimes ('a) are left alone.
            i += if b[i + 1] == b'\\' { 4 } else { 3 };
        } else {
            let c = text[i..].chars().next().unwrap();
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// The folders `crate::<name>` paths in `code` reach.
fn crate_paths(code: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    let mut rest = code;
    while let Some(at) = rest.find("crate::") {
        let after = &rest[at + 7..];
        let name: String = after.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        if !name.is_empty() {
            found.insert(name);
        }
        rest = after;
    }
    found
}

/// The part of a file that is not its test module.
fn without_tests(text: &str) -> &str {
    match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => text,
    }
}

/// The top folder of a file under src/ ("" for lib.rs and main.rs).
fn folder_of(path: &Path) -> String {
    let rel = path.strip_prefix(src_dir()).unwrap();
    let mut parts = rel.components();
    let first = parts.next().unwrap().as_os_str().to_string_lossy().to_string();
    if parts.next().is_none() {
        first.trim_end_matches(".rs").to_string().replace("lib", "").replace("main", "")
    } else {
        first
    }
}

#[test]
fn folders_use_only_the_folders_below_them() {
    let mut files = Vec::new();
    rust_files(&src_dir(), &mut files);
    let rank: BTreeMap<&str, usize> = LAYERS.iter().enumerate().map(|(i, n)| (*n, i)).collect();
    let mut wrong = Vec::new();
    let mut unknown = BTreeSet::new();
    for f in &files {
        let folder = folder_of(f);
        if folder.is_empty() {
            continue; // lib.rs, main.rs: the crate root sees everything
        }
        let Some(&from) = rank.get(folder.as_str()) else {
            unknown.insert(folder);
            continue;
        };
        let text = std::fs::read_to_string(f).unwrap();
        for used in crate_paths(&code_only(without_tests(&text))) {
            if used == folder {
                continue;
            }
            match rank.get(used.as_str()) {
                Some(&to) if to > from => {}
                Some(_) => wrong.push(format!(
                    "{} uses crate::{used}: {folder} may only use the folders below it",
                    f.strip_prefix(src_dir()).unwrap().display()
                )),
                None => {} // an item of the crate root (e.g. a helper in lib.rs)
            }
        }
    }
    assert!(unknown.is_empty(), "folders of src/ missing from LAYERS in tests/layout.rs: {unknown:?}");
    assert!(wrong.is_empty(), "arrows against the layering:\n  {}", wrong.join("\n  "));
}

#[test]
fn no_source_file_is_longer_than_600_lines() {
    let mut files = Vec::new();
    rust_files(&src_dir(), &mut files);
    let mut long: Vec<String> = files
        .iter()
        .filter(|f| {
            let name = f.file_name().unwrap().to_string_lossy();
            name != "tests.rs" && !name.ends_with("_tests.rs")
        })
        .filter_map(|f| {
            let text = std::fs::read_to_string(f).unwrap();
            let n = without_tests(&text).lines().count();
            (n > MAX_LINES).then(|| format!("{} ({n} lines)", f.strip_prefix(src_dir()).unwrap().display()))
        })
        .collect();
    long.sort();
    assert!(
        long.is_empty(),
        "files over {MAX_LINES} lines (tests apart): split them by concern:\n  {}",
        long.join("\n  ")
    );
}

#[test]
fn the_checker_reads_code_not_comments_or_strings() {
    let code =
        "use crate::a::B; // crate::c\nlet s = \"crate::d\"; let r = r#\"crate::e\"#; let c = '\"'; crate::f::g();";
    let got: Vec<String> = crate_paths(&code_only(code)).into_iter().collect();
    assert_eq!(got, ["a", "f"]);
}
