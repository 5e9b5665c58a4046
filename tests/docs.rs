//! docs/configuration.md cannot drift from the graph's serde structs
//! (`src/runtime/graph.rs`) and MAC-Flow's config (`[algo_config]`): every key a graph
//! serializes has a row in the doc's table for its TOML table, every row names a key that
//! exists, a key is documented as `required` exactly when a graph without it fails to
//! parse, and every other documented default is the value serde fills in.
use macflow::algo::macflow::MacFlowConfig;
use macflow::runtime::graph::Graph;
use serde_json::{Map, Value};
use std::collections::{BTreeMap, BTreeSet};

/// A graph with only the keys that have no default.
const MINIMAL: &str = r#"
name = "docs"
env = "halfcheetah-6x1"
algo = "macflow"
out = "runs/docs"

[phases]
offline_steps = 0
online_steps = 1
"#;

/// The minimal graph across two hosts (`[[hosts]]`, the array's first table standing for
/// every element, so it has only the keys without default; the second names the
/// endpoints, which parsing does not check).
fn with_hosts() -> String {
    format!(
        "{MINIMAL}\n[[hosts]]\nname = \"a\"\nprocesses = [\"learner\"]\n\n\
         [[hosts]]\nname = \"b\"\nprocesses = [\"env\", \"actors\"]\nlisten = [\"tcp/127.0.0.1:7447\"]\n"
    )
}

/// The minimal graph with a dataset to collect, again with only the keys without default.
fn with_dataset() -> String {
    format!(
        "{MINIMAL}\n[dataset]\npath = \"data/docs.safetensors\"\n\n\
         [dataset.collect]\npolicy = \"random\"\nepisodes = 1\n"
    )
}

const DOC: &str = "docs/configuration.md";

/// One `| `key` | default | meaning |` row of the doc.
struct Row {
    key: String,
    default: String,
}

/// The doc's key tables by TOML table name (`""` for the top level): a `## ` heading
/// names the table in brackets (`## `[phases]``, `## `[[hosts]]`` for an array of
/// tables; none for the top level), and its rows are the lines that start with "| `".
fn doc_tables() -> BTreeMap<String, Vec<Row>> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(DOC);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut tables: BTreeMap<String, Vec<Row>> = BTreeMap::new();
    let mut section: Option<String> = None;
    for line in text.lines() {
        if let Some(heading) = line.strip_prefix("## ") {
            let name = match (heading.find('['), heading.find(']')) {
                (Some(a), Some(b)) if a < b => heading[a + 1..b].trim_start_matches('[').to_string(),
                _ => String::new(),
            };
            section = Some(name);
        } else if line.starts_with("| `") {
            let cells: Vec<&str> = line.split('|').map(str::trim).collect();
            assert!(cells.len() >= 5, "{DOC}: a key row needs key | default | meaning: {line}");
            let table =
                section.clone().unwrap_or_else(|| panic!("{DOC}: a key row before any heading: {line}"));
            let row = Row { key: cells[1].trim_matches('`').to_string(), default: cells[2].to_string() };
            tables.entry(table).or_default().push(row);
        }
    }
    tables
}

/// Every object in `value`, by its dotted TOML table name (an array of tables by its
/// first element).
fn collect_tables(name: &str, value: &Map<String, Value>, out: &mut BTreeMap<String, Map<String, Value>>) {
    for (key, v) in value {
        let child = if name.is_empty() { key.clone() } else { format!("{name}.{key}") };
        match v {
            Value::Object(inner) => collect_tables(&child, inner, out),
            Value::Array(items) if items.first().is_some_and(Value::is_object) => {
                collect_tables(&child, items[0].as_object().unwrap(), out)
            }
            _ => {}
        }
    }
    out.entry(name.to_string()).or_default().extend(value.clone());
}

fn to_object(value: impl serde::Serialize) -> Map<String, Value> {
    match serde_json::to_value(value).unwrap() {
        Value::Object(map) => map,
        other => panic!("expected an object, got {other}"),
    }
}

/// The serialized tables of both graphs, `[algo_config]` being MAC-Flow's whole config.
fn graph_tables() -> BTreeMap<String, Map<String, Value>> {
    let minimal: Graph = toml::from_str(MINIMAL).unwrap();
    let dataset: Graph = toml::from_str(&with_dataset()).unwrap();
    let hosts: Graph = toml::from_str(&with_hosts()).unwrap();
    let mut tables = BTreeMap::new();
    // The dataset and hosts graphs' tables first, so that the minimal graph's values (its
    // defaults, `dataset` absent) are the ones kept for the tables they share.
    collect_tables("", &to_object(&hosts), &mut tables);
    collect_tables("", &to_object(&dataset), &mut tables);
    collect_tables("", &to_object(&minimal), &mut tables);
    tables.retain(|name, _| name != "algo_config" && !name.starts_with("algo_config."));
    collect_tables("algo_config", &to_object(MacFlowConfig::default()), &mut tables);
    tables
}

/// (table, key) pairs of the two input graphs without which a graph does not parse.
fn required_keys() -> BTreeSet<(String, String)> {
    fn walk(name: &str, table: &toml::Table, root: &toml::Table, out: &mut BTreeSet<(String, String)>) {
        for (key, v) in table {
            let mut without = root.clone();
            let mut t = &mut without;
            for part in name.split('.').filter(|p| !p.is_empty()) {
                t = t.get_mut(part).and_then(toml::Value::as_table_mut).unwrap();
            }
            t.remove(key);
            if without.try_into::<Graph>().is_err() {
                out.insert((name.to_string(), key.clone()));
            }
            if let toml::Value::Table(inner) = v {
                let child = if name.is_empty() { key.clone() } else { format!("{name}.{key}") };
                walk(&child, inner, root, out);
            }
        }
    }
    let mut out = BTreeSet::new();
    for text in [MINIMAL.to_string(), with_dataset()] {
        let root: toml::Table = toml::from_str(&text).unwrap();
        walk("", &root, &root, &mut out);
    }
    // `[[hosts]]`: each key of its first table, taken out of that table alone.
    let root: toml::Table = toml::from_str(&with_hosts()).unwrap();
    let first = root["hosts"].as_array().unwrap()[0].as_table().unwrap();
    for key in first.keys() {
        let mut without = root.clone();
        without["hosts"].as_array_mut().unwrap()[0].as_table_mut().unwrap().remove(key);
        if without.try_into::<Graph>().is_err() {
            out.insert(("hosts".to_string(), key.clone()));
        }
    }
    out
}

/// Equal as documented: numbers to f32 precision (some fields are f32), the rest exactly.
fn same(doc: &Value, actual: &Value) -> bool {
    match (doc, actual) {
        (Value::Number(a), Value::Number(b)) => {
            let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            (a - b).abs() <= 1e-6 * a.abs().max(b.abs())
        }
        (Value::Array(a), Value::Array(b)) => a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same(x, y)),
        _ => doc == actual,
    }
}

fn label(table: &str) -> String {
    if table.is_empty() { "top level".to_string() } else { format!("[{table}]") }
}

#[test]
fn configuration_doc_lists_every_graph_key_and_nothing_else() {
    let doc = doc_tables();
    let graph = graph_tables();
    let doc_names: BTreeSet<&String> = doc.keys().collect();
    let graph_names: BTreeSet<&String> = graph.keys().collect();
    assert_eq!(doc_names, graph_names, "{DOC}: the key tables must be the graph's TOML tables");
    for (table, rows) in &doc {
        let label = label(table);
        let documented: Vec<&str> = rows.iter().map(|r| r.key.as_str()).collect();
        let unique: BTreeSet<&str> = documented.iter().copied().collect();
        assert_eq!(unique.len(), documented.len(), "{DOC}: {label} lists a key twice: {documented:?}");
        let actual: BTreeSet<&str> = graph[table].keys().map(String::as_str).collect();
        let missing: Vec<&&str> = actual.difference(&unique).collect();
        let extra: Vec<&&str> = unique.difference(&actual).collect();
        assert!(missing.is_empty(), "{DOC}: {label} lacks a row for {missing:?}");
        assert!(extra.is_empty(), "{DOC}: {label} documents {extra:?}, which the graph does not have");
    }
}

#[test]
fn configuration_doc_defaults_are_the_serde_defaults() {
    let doc = doc_tables();
    let graph = graph_tables();
    let required = required_keys();
    for (table, rows) in &doc {
        let label = label(table);
        let Some(values) = graph.get(table) else { continue };
        for row in rows {
            let key = &row.key;
            let is_required = required.contains(&(table.clone(), key.clone()));
            if row.default == "required" || is_required {
                assert!(is_required, "{DOC}: {label} `{key}` is documented as required but has a default");
                assert_eq!(row.default, "required", "{DOC}: {label} `{key}` is required (no default)");
                continue;
            }
            let Some(value) = values.get(key) else { continue };
            let table_array = value.as_array().is_some_and(|a| a.first().is_some_and(Value::is_object));
            if value.is_object() || value.is_null() || table_array {
                continue; // a table (or an array of tables) of its own, or absent by default
            }
            let cell = row.default.trim_matches('`');
            let documented: Value = serde_json::from_str(cell).unwrap_or_else(|e| {
                panic!("{DOC}: {label} `{key}`: default {cell} is not a JSON value ({e})")
            });
            assert!(
                same(&documented, value),
                "{DOC}: {label} `{key}`: documented default {cell}, serde's {value}"
            );
        }
    }
}

/// docs/sweeps.md's five key tables (the sweep file, `[budget]`, `[budget.online]`,
/// `[[algos]]`, `[report]`) name exactly
/// the keys the sweep file's serde structs have, and `required` exactly the keys without
/// a default.
#[test]
fn sweeps_doc_matches_the_sweep_file() {
    const SWEEPS: &str = "docs/sweeps.md";
    let text = std::fs::read_to_string(SWEEPS).unwrap();
    // The tables in order of appearance: rows `| `key` | default | meaning |`.
    let mut tables: Vec<Vec<(String, String)>> = Vec::new();
    let mut in_table = false;
    for line in text.lines() {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let is_row = line.starts_with('|') && cells.len() >= 4;
        if is_row && cells[1] == "key" {
            tables.push(Vec::new());
            in_table = true;
        } else if is_row && in_table && cells[1].starts_with('`') {
            let key = cells[1].trim_matches('`').trim_start_matches("[[").trim_start_matches('[');
            let key = key.trim_end_matches("]]").trim_end_matches(']');
            tables.last_mut().unwrap().push((key.to_string(), cells[2].to_string()));
        } else if !line.starts_with('|') {
            in_table = false;
        }
    }
    assert_eq!(
        tables.len(),
        5,
        "{SWEEPS}: expected the sweep file's, [budget]'s, [budget.online]'s, [[algos]]'s and [report]'s tables"
    );
    let minimal = r#"
        out = "o"
        seeds = [0]
        datasets = ["d.safetensors"]
        [budget]
        steps = 1
        eval_every = 1
        eval_episodes = 1
        batch_size = 1
        [budget.online]
        steps = 1
        [[algos]]
        algo = "bc"
        [report]
        metrics = []
    "#;
    let file: macflow::sweep::SweepFile = toml::from_str(minimal).unwrap();
    let value = serde_json::to_value(&file).unwrap();
    let keys = |v: &Value| -> BTreeSet<String> { v.as_object().unwrap().keys().cloned().collect() };
    for (table, fields) in [
        (&tables[0], &value),
        (&tables[1], &value["budget"]),
        (&tables[2], &value["budget"]["online"]),
        (&tables[3], &value["algos"][0]),
        (&tables[4], &value["report"]),
    ] {
        let documented: BTreeSet<String> = table.iter().map(|(k, _)| k.clone()).collect();
        assert_eq!(documented, keys(fields), "{SWEEPS}: keys of a table");
    }
    // A key documented as required fails to parse when it is left out, and only those.
    let sections = ["", "[budget]", "[budget.online]", "[[algos]]", "[report]"];
    for (table, section) in tables.iter().zip(sections) {
        for (key, default) in table {
            if key == "budget" || key == "algos" {
                continue; // tables of their own, required
            }
            let mut current = "";
            let without: String = minimal
                .lines()
                .filter(|l| {
                    let t = l.trim();
                    if t.starts_with('[') {
                        current = match t {
                            "[budget]" | "[budget.online]" | "[report]" => t,
                            _ => "[[algos]]",
                        };
                    }
                    !(current == section && t.starts_with(&format!("{key} =")))
                })
                .collect::<Vec<_>>()
                .join("\n");
            let parses = toml::from_str::<macflow::sweep::SweepFile>(&without).is_ok();
            assert_eq!(!parses, default == "required", "{SWEEPS}: `{key}` documented default {default}");
        }
    }
}
