//! `tiltcam registers --json` is the register map as the code defines it;
//! the PLC programmer's page (docs/plc.md) and the README's tables must say
//! the same: every field with its offset and type, every status bit, every
//! alarm code with its status bit, every invalid reason.

mod support;

use serde_json::Value;
use std::collections::BTreeSet;

fn map() -> Value {
    let out = support::tiltcam().args(["registers", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn doc(rel: &str) -> String {
    std::fs::read_to_string(support::repo_file(rel)).unwrap()
}

/// The cells of the table rows (`| a | b | ... |`) of the first table after `heading`.
fn table(text: &str, heading: &str) -> Vec<Vec<String>> {
    let after = &text[text.find(heading).unwrap_or_else(|| panic!("no {heading:?}"))..];
    after
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .skip(2) // the header and its rule
        .map(|l| l.trim_matches('|').split('|').map(|c| c.trim().to_string()).collect())
        .collect()
}

/// The leading numbers of "0 valid · 1 keyframe · …" (up to a ';').
fn numbered(list: &str) -> BTreeSet<u64> {
    let list = list.split(';').next().unwrap();
    list.split('·').filter_map(|item| item.split_whitespace().next().and_then(|n| n.parse().ok())).collect()
}

fn first_number(cell: &str) -> u64 {
    cell.split(['–', '-', ',']).next().unwrap().trim().parse().unwrap_or_else(|_| panic!("not a number: {cell:?}"))
}

fn codes(v: &Value, key: &str) -> BTreeSet<u64> {
    v[key].as_array().unwrap().iter().map(|c| c["code"].as_u64().unwrap()).collect()
}

#[test]
fn docs_plc_md_is_the_map_the_code_speaks() {
    let map = map();
    let plc = doc("docs/plc.md");
    let rows = table(&plc, "## Register map v1");
    let documented: Vec<(u64, &str, &str)> =
        rows.iter().map(|r| (first_number(&r[0]), r[1].as_str(), r[2].as_str())).collect();
    let fields: Vec<(u64, &str, &str)> = map["fields"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["offset"].as_u64().unwrap(), f["name"].as_str().unwrap(), f["type"].as_str().unwrap()))
        .collect();
    assert_eq!(documented, fields, "docs/plc.md's map table vs tiltcam registers");

    let bits: BTreeSet<u64> =
        map["status_bits"].as_array().unwrap().iter().map(|b| b["bit"].as_u64().unwrap()).collect();
    let status_row = rows.iter().find(|r| r[1] == "status").unwrap();
    assert_eq!(numbered(&status_row[3]), bits, "docs/plc.md's status bits");

    let alarms = table(&plc, "Alarm codes (offset 2)");
    let documented: Vec<(u64, Vec<u64>)> = alarms
        .iter()
        .map(|r| (first_number(&r[0]), r[2].split(',').filter_map(|b| b.trim().parse().ok()).collect()))
        .collect();
    let coded: Vec<(u64, Vec<u64>)> = map["alarm_codes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| {
            let bits = a["status_bits"].as_array().unwrap().iter().map(|b| b.as_u64().unwrap()).collect();
            (a["code"].as_u64().unwrap(), bits)
        })
        .collect();
    assert_eq!(documented, coded, "docs/plc.md's alarm table (code, status bit) vs tiltcam registers");

    let reasons = &plc[plc.find("Invalid reasons:").unwrap()..];
    let reasons = &reasons["Invalid reasons:".len()..reasons.find("\n\n").unwrap()];
    assert_eq!(numbered(&reasons.replace('\n', " ")), codes(&map, "invalid_reasons"), "docs/plc.md's invalid reasons");
    let command_row = rows.iter().find(|r| r[1] == "command").unwrap();
    assert_eq!(numbered(command_row[3].split(':').nth(1).unwrap()), codes(&map, "commands"));
    let result_row = rows.iter().find(|r| r[1] == "command_result").unwrap();
    assert_eq!(numbered(&result_row[3]), codes(&map, "command_results"));
}

#[test]
fn the_readme_lists_every_alarm_and_status_bit() {
    let map = map();
    let readme = doc("README.md");
    let alarms: BTreeSet<u64> = table(&readme, "## Alarms").iter().map(|r| first_number(&r[0])).collect();
    assert_eq!(alarms, codes(&map, "alarm_codes"), "README's alarm table vs tiltcam registers");
    let rows = table(&readme, "## For the PLC programmer");
    let status = rows.iter().find(|r| r[1].starts_with("status:")).unwrap();
    let bits: BTreeSet<u64> =
        map["status_bits"].as_array().unwrap().iter().map(|b| b["bit"].as_u64().unwrap()).collect();
    assert_eq!(numbered(status[1].trim_start_matches("status: bit")), bits, "README's status bits");
}

#[test]
fn registers_prints_the_tables() {
    let out = support::tiltcam().arg("registers").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    for want in ["register map v1", "tilt_x_real", "status bits", "60 realtime_unavailable", "invalid reasons"] {
        assert!(text.contains(want), "no {want:?} in\n{text}");
    }
}
