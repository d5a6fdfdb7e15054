//! The README's table of RL-X's algorithm keys cannot go stale: it is rebuilt here from RL-X's defaults
//! (`tests/fixtures/rlx_keys.json`, recorded from RL-X's own `default_config.py` files by
//! `scripts/record_rlx_keys.py`) and each binary's `--mode show-config`, and must equal the README's.
//! `RLX_KEYS_WRITE=1` writes the rebuilt table into README.md instead of failing.

use rlx_tests::{binary, workspace_root};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

const ALGORITHMS: [&str; 11] =
    ["sac", "tqc", "redq", "droq", "aqe", "td3", "crossq", "dqn", "mpo", "ppo", "espo"];
const START: &str = "<!-- rlx-keys:start (tests/tests/rlx_keys.rs writes this table) -->";
const END: &str = "<!-- rlx-keys:end -->";

fn show_config(package: &str) -> BTreeMap<String, Value> {
    let output = Command::new(binary(package, package))
        .args(["--mode", "show-config"])
        .output()
        .expect("running show-config");
    assert!(output.status.success(), "{package}: {}", String::from_utf8_lossy(&output.stderr));
    serde_json::from_slice(&output.stdout).expect("show-config prints JSON")
}

/// Defaults are the same when equal as JSON, or as numbers (RL-X writes 1e6 as a float).
fn same(a: &Value, b: &Value) -> bool {
    a == b || matches!((a.as_f64(), b.as_f64()), (Some(x), Some(y)) if x == y)
}

fn cell(value: Option<&Value>) -> String {
    match value {
        None => "(none)".into(),
        Some(Value::String(s)) => format!("`\"{s}\"`"),
        Some(Value::Null) => "(unset)".into(),
        Some(v) => format!("`{v}`"),
    }
}

fn expected_table() -> String {
    let fixture: Value = serde_json::from_str(
        &std::fs::read_to_string(workspace_root().join("tests/fixtures/rlx_keys.json")).unwrap(),
    )
    .unwrap();
    let configs: Vec<BTreeMap<String, Value>> = ALGORITHMS.iter().map(|a| show_config(a)).collect();
    let rlx_keys: BTreeSet<&str> = ALGORITHMS
        .iter()
        .flat_map(|a| fixture["algorithms"][a].as_object().unwrap().keys().map(String::as_str))
        .collect();
    // The runner and env flags every binary shares (and RL-X keeps outside its algorithm configs).
    let shared: BTreeSet<&str> = configs[0]
        .keys()
        .map(String::as_str)
        .filter(|k| configs.iter().all(|c| c.contains_key(*k)) && !rlx_keys.contains(k))
        .collect();
    let mut table = format!(
        "RL-X {}'s algorithm keys (`rl_x/algorithms/<algorithm>/flax/default_config.py`) beside rlx-rs's flags; \
         **bold**: the defaults differ. Besides these, every binary shares the runner and env flags {}.\n\n\
         | algorithm | RL-X key | rlx-rs flag | RL-X default | rlx-rs default |\n|---|---|---|---|---|\n",
        fixture["rlx_revision"].as_str().unwrap(),
        shared.iter().map(|k| format!("`--{}`", k.replace('_', "-"))).collect::<Vec<_>>().join(", ")
    );
    for (algorithm, config) in ALGORITHMS.iter().zip(&configs) {
        let rlx = fixture["algorithms"][algorithm].as_object().unwrap();
        let keys: BTreeSet<&str> = rlx
            .keys()
            .map(String::as_str)
            .chain(config.keys().map(String::as_str).filter(|k| !shared.contains(k)))
            .collect();
        for key in keys {
            let (theirs, ours) = (rlx.get(key), config.get(key));
            let flag = match ours {
                Some(_) => format!("`--{}`", key.replace('_', "-")),
                None => "(none)".into(),
            };
            let differs = !matches!((theirs, ours), (Some(a), Some(b)) if same(a, b));
            let (a, b) = (cell(theirs), cell(ours));
            let (a, b) = if differs { (format!("**{a}**"), format!("**{b}**")) } else { (a, b) };
            table += &format!("| {algorithm} | `{key}` | {flag} | {a} | {b} |\n");
        }
    }
    table
}

#[test]
fn the_readmes_rlx_key_table_matches_rlx_and_show_config() {
    let path = workspace_root().join("README.md");
    let readme = std::fs::read_to_string(&path).unwrap();
    let (Some(start), Some(end)) = (readme.find(START), readme.find(END)) else {
        panic!("README.md has no {START} ... {END} section");
    };
    let current = &readme[start + START.len()..end];
    let expected = format!("\n{}", expected_table());
    if current != expected {
        if std::env::var_os("RLX_KEYS_WRITE").is_some() {
            let updated = format!("{}{START}{expected}{}", &readme[..start], &readme[end..]);
            std::fs::write(&path, updated).unwrap();
            return;
        }
        panic!("README.md's RL-X key table is stale; rerun with RLX_KEYS_WRITE=1. Expected:\n{expected}");
    }
}
