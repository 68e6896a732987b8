//! docs/config.md against the typed config (`AppConfig`), so neither goes
//! stale: every key the structs accept is documented, every documented key
//! exists, and every documented default is the struct's. The shipped
//! rt-config files parse strictly and set only what differs from the
//! defaults (a key equal to its default belongs in the defaults, not in a
//! shipped file).
//!
//! The keys are read from the structs' own `Deserialize` impls (the field
//! lists serde hands to `deserialize_struct`), so a new field is a new key
//! here without anyone listing it.

use serde::de::{self, DeserializeSeed, IntoDeserializer, MapAccess, Visitor};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;
use tiltcam::app::config::AppConfig;

/// Why an exploring walk stopped.
#[derive(Debug)]
enum Stop {
    /// The value at the walked path is not a table.
    Leaf,
    Other(String),
}

impl fmt::Display for Stop {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Stop::Leaf => write!(f, "not a table"),
            Stop::Other(m) => write!(f, "{m}"),
        }
    }
}
impl std::error::Error for Stop {}
impl de::Error for Stop {
    fn custom<T: fmt::Display>(m: T) -> Self {
        Stop::Other(m.to_string())
    }
}

/// A deserializer that walks `path` down from the top of `AppConfig` and,
/// at its end, records the table's field names (or stops with `Leaf`).
struct Walk<'a> {
    path: &'a [String],
    found: &'a mut Option<Vec<String>>,
}

impl<'de> de::Deserializer<'de> for Walk<'_> {
    type Error = Stop;

    fn deserialize_any<V: Visitor<'de>>(self, _v: V) -> Result<V::Value, Stop> {
        Err(Stop::Leaf)
    }

    fn deserialize_option<V: Visitor<'de>>(self, v: V) -> Result<V::Value, Stop> {
        v.visit_some(self)
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, Stop> {
        match self.path.split_first() {
            None => {
                *self.found = Some(fields.iter().map(|f| f.to_string()).collect());
                v.visit_map(OneKey { key: None, rest: &[], found: self.found })
            }
            Some((key, rest)) => {
                if !fields.contains(&key.as_str()) {
                    return Err(Stop::Other(format!("no field {key}")));
                }
                v.visit_map(OneKey { key: Some(key.clone()), rest, found: self.found })
            }
        }
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string
        bytes byte_buf unit unit_struct newtype_struct seq tuple
        tuple_struct map enum identifier ignored_any
    }
}

/// The map a walked table is shown: only the next key of the path.
struct OneKey<'a> {
    key: Option<String>,
    rest: &'a [String],
    found: &'a mut Option<Vec<String>>,
}

impl<'de> MapAccess<'de> for OneKey<'_> {
    type Error = Stop;

    fn next_key_seed<K: DeserializeSeed<'de>>(&mut self, seed: K) -> Result<Option<K::Value>, Stop> {
        match &self.key {
            Some(k) => seed.deserialize(k.clone().into_deserializer()).map(Some),
            None => Ok(None),
        }
    }

    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, Stop> {
        self.key = None;
        seed.deserialize(Walk { path: self.rest, found: self.found })
    }
}

/// The fields of the table at `path`, or None when the value there is not a table.
fn fields_at(path: &[String]) -> Option<Vec<String>> {
    let mut found = None;
    // A table with required fields (`[plc.client] addr`) ends in an error
    // once its fields are recorded: what counts is what was recorded.
    let _ = AppConfig::deserialize(Walk { path, found: &mut found });
    found
}

/// Every settable leaf key of rt-config, dotted (`tracking.window_px`).
fn all_keys() -> Vec<String> {
    let mut keys = Vec::new();
    let mut todo = vec![Vec::<String>::new()];
    while let Some(path) = todo.pop() {
        match fields_at(&path) {
            Some(fields) => {
                for f in fields {
                    let mut p = path.clone();
                    p.push(f);
                    todo.push(p);
                }
            }
            None => keys.push(path.join(".")),
        }
    }
    keys.sort();
    keys
}

/// `AppConfig` from a TOML text, as a comparable string (every struct derives Debug).
fn parsed(text: &str) -> Result<String, String> {
    toml::from_str::<AppConfig>(text).map(|c| format!("{c:?}")).map_err(|e| e.to_string())
}

/// The leaf keys of a TOML table, dotted, with their values as TOML text.
fn leaves(prefix: &str, t: &toml::Table, out: &mut BTreeMap<String, String>) {
    for (k, v) in t {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            toml::Value::Table(inner) => leaves(&key, inner, out),
            other => {
                out.insert(key, other.to_string());
            }
        }
    }
}

/// One row of docs/config.md's tables: `| key | type | default | … |`.
struct DocRow {
    key: String,
    default: String,
}

fn doc_text() -> String {
    let path = repo_dir().join("docs/config.md");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn doc_rows() -> Vec<DocRow> {
    rows_of(&doc_text())
}

fn rows_of(text: &str) -> Vec<DocRow> {
    text.lines()
        .filter_map(|l| {
            let cells: Vec<&str> = l.trim().strip_prefix('|')?.split('|').map(str::trim).collect();
            let key = cells.first()?.strip_prefix('`')?.strip_suffix('`')?;
            // a key is dotted words (`threads.*.core`); other tables' first cells are not
            if !key.contains('.') || !key.chars().all(|c| c.is_ascii_lowercase() || "._*".contains(c)) {
                return None;
            }
            // the header's and the separator's first cells are no `key`
            let default = cells.get(2)?.trim_matches('`');
            Some(DocRow { key: key.to_string(), default: default.to_string() })
        })
        .collect()
}

/// A documented key matches an actual one, `*` standing for one segment (`threads.*.core`).
fn matches(pattern: &str, key: &str) -> bool {
    let (p, k): (Vec<_>, Vec<_>) = (pattern.split('.').collect(), key.split('.').collect());
    p.len() == k.len() && p.iter().zip(&k).all(|(p, k)| *p == "*" || p == k)
}

#[test]
fn every_key_is_documented_once_and_every_documented_key_exists() {
    let keys = all_keys();
    let rows = doc_rows();
    assert!(keys.len() > 40, "the walk found too few keys: {keys:?}");
    let mut undocumented = Vec::new();
    for k in &keys {
        let n = rows.iter().filter(|r| matches(&r.key, k)).count();
        if n != 1 {
            undocumented.push(format!("{k} (documented {n} times)"));
        }
    }
    assert!(undocumented.is_empty(), "docs/config.md must document each of these once: {undocumented:#?}");
    let unknown: Vec<_> = rows.iter().filter(|r| !keys.iter().any(|k| matches(&r.key, k))).map(|r| &r.key).collect();
    assert!(unknown.is_empty(), "docs/config.md documents keys rt-config does not have: {unknown:?}");
}

/// `table` with `value` at `dotted`, the tables on the way made as needed.
fn with(table: &toml::Table, dotted: &str, value: toml::Value) -> toml::Table {
    let mut t = table.clone();
    let mut at = &mut t;
    let mut parts: Vec<&str> = dotted.split('.').collect();
    let last = parts.pop().unwrap();
    for p in parts {
        at = at.entry(p).or_insert_with(|| toml::Value::Table(toml::Table::new())).as_table_mut().unwrap();
    }
    at.insert(last.to_string(), value);
    t
}

/// What a key's default is compared against: the empty file, or for the
/// tables that are only there when given, the table with its required keys.
fn base_for(key: &str) -> toml::Table {
    if key.starts_with("plc.client.") {
        toml::from_str("[plc.client]\naddr = \"127.0.0.1:502\"\n").unwrap()
    } else if key.starts_with("plc.server.") {
        toml::from_str("[plc.server]\n").unwrap()
    } else {
        toml::Table::new()
    }
}

/// The keys a plant sets (docs/config.md's first part) stay few; the rest
/// are the lab's.
#[test]
fn the_plant_keys_are_under_50() {
    let text = doc_text();
    let (plant, lab) = text.split_once("\n## Lab keys").expect("docs/config.md: no \"## Lab keys\" part");
    let plant = rows_of(plant.split_once("\n## Plant keys").expect("docs/config.md: no \"## Plant keys\" part").1);
    assert!(plant.len() < 50, "{} plant keys", plant.len());
    assert!(!rows_of(lab).is_empty());
}

#[test]
fn every_documented_default_is_the_structs() {
    let mut wrong = Vec::new();
    for r in doc_rows() {
        // no default (a path, an address): nothing to compare
        if r.default == "—" {
            continue;
        }
        let base = base_for(&r.key);
        let value: Result<toml::Table, _> = toml::from_str(&format!("v = {}", r.default));
        let Some(value) = value.ok().and_then(|mut t| t.remove("v")) else {
            wrong.push(format!("{}: the default {} is no TOML value", r.key, r.default));
            continue;
        };
        // `threads.*.core`: every thread alike
        let keys: Vec<String> = if r.key.contains('*') {
            all_keys().into_iter().filter(|k| matches(&r.key, k)).collect()
        } else {
            vec![r.key.clone()]
        };
        for k in keys {
            let want = parsed(&toml::to_string(&base).unwrap()).unwrap();
            match parsed(&toml::to_string(&with(&base, &k, value.clone())).unwrap()) {
                Ok(c) if c == want => {}
                Ok(_) => wrong.push(format!("{k} = {}: not the default", r.default)),
                Err(e) => wrong.push(format!("{k} = {}: {e}", r.default)),
            }
        }
    }
    assert!(wrong.is_empty(), "docs/config.md's defaults column: {wrong:#?}");
}

/// rt-config/*.toml (budget-example.toml is `tiltcam accept`'s, not an rt-config).
fn shipped_configs() -> Vec<std::path::PathBuf> {
    let dir = repo_dir().join("rt-config");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml") && !p.ends_with("budget-example.toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 3, "{files:?}");
    files
}

/// `table` without the leaf at `dotted`.
fn without(table: &toml::Table, dotted: &str) -> toml::Table {
    let mut t = table.clone();
    let mut at = &mut t;
    let mut parts: Vec<&str> = dotted.split('.').collect();
    let last = parts.pop().unwrap();
    for p in parts {
        at = at.get_mut(p).and_then(toml::Value::as_table_mut).unwrap();
    }
    at.remove(last);
    t
}

/// The keys of a shipped file whose removal changes nothing: each is its default.
fn redundant_keys(text: &str) -> Vec<String> {
    let table: toml::Table = toml::from_str(text).unwrap();
    let whole = parsed(text).unwrap();
    let mut set = BTreeMap::new();
    leaves("", &table, &mut set);
    set.into_iter()
        .filter(|(k, _)| parsed(&toml::to_string(&without(&table, k)).unwrap()).as_ref() == Ok(&whole))
        .map(|(k, v)| format!("{k} = {v}"))
        .collect()
}

#[test]
fn the_shipped_configs_parse_strictly_and_set_only_what_differs_from_the_defaults() {
    let mut report = Vec::new();
    for f in shipped_configs() {
        AppConfig::load(&f).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        let text = std::fs::read_to_string(&f).unwrap();
        for k in redundant_keys(&text) {
            report.push(format!("{}: {k} is the default", f.display()));
        }
    }
    assert!(report.is_empty(), "drop these keys from the shipped configs (the defaults are what ships): {report:#?}");
}

#[test]
fn an_unknown_key_in_any_section_is_refused() {
    for k in all_keys() {
        let table = k.rsplit_once('.').map(|(t, _)| t).unwrap_or("");
        if table.is_empty() {
            continue;
        }
        let e = parsed(&format!("[{table}]\nno_such_key_at_all = 1\n")).unwrap_err();
        assert!(e.contains("no_such_key_at_all"), "[{table}]: {e}");
    }
}

fn repo_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}
