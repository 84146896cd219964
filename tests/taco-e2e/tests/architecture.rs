//! ARCHITECTURE.md's rules, checked against the workspace as it is: the crate table (between
//! the `architecture-rules` markers) against `cargo metadata`, and the error and lint rules
//! against the sources. The table is the single statement of the rules; this test reads it.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

/// Top-level folders a crate may live under.
const TOP_FOLDERS: [&str; 6] = ["sim", "models", "proto", "server", "client", "tests"];

fn root() -> PathBuf {
    taco_e2e::workspace_root()
}

/// One row of the table.
#[derive(Debug)]
struct Rule {
    folder: String,
    allowed: BTreeSet<String>,
    never: BTreeSet<String>,
}

fn list(cell: &str) -> BTreeSet<String> {
    cell.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty() && *s != "—" && *s != "-")
        .map(String::from)
        .collect()
}

fn rules() -> BTreeMap<String, Rule> {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let begin = text
        .find("<!-- architecture-rules:begin -->")
        .expect("begin marker");
    let end = text
        .find("<!-- architecture-rules:end -->")
        .expect("end marker");
    let mut out = BTreeMap::new();
    for line in text[begin..end].lines().filter(|l| l.starts_with('|')) {
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        assert_eq!(cells.len(), 4, "table row with 4 cells: {line}");
        if cells[0] == "crate" || cells[0].starts_with("---") {
            continue;
        }
        let prev = out.insert(
            cells[0].to_string(),
            Rule {
                folder: cells[1].to_string(),
                allowed: list(cells[2]),
                never: list(cells[3]),
            },
        );
        assert!(prev.is_none(), "{} listed twice", cells[0]);
    }
    assert!(out.len() >= 10, "the table lost rows: {out:?}");
    out
}

fn metadata() -> Value {
    let triple = format!(
        "{}-unknown-{}-gnu",
        std::env::consts::ARCH,
        std::env::consts::OS
    );
    let out = Command::new(env!("CARGO"))
        .current_dir(root())
        .args([
            "metadata",
            "--format-version",
            "1",
            "--filter-platform",
            &triple,
        ])
        .output()
        .expect("running cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("cargo metadata JSON")
}

struct Workspace {
    /// Package id → name, for every package of the graph.
    names: BTreeMap<String, String>,
    /// Workspace member name → manifest directory.
    members: BTreeMap<String, PathBuf>,
    /// Package id → (dependency id, is a normal or build dependency).
    deps: BTreeMap<String, Vec<(String, bool)>>,
    /// Workspace member name → package id.
    ids: BTreeMap<String, String>,
    /// Workspace member name → its targets' kinds and source paths.
    targets: BTreeMap<String, Vec<(Vec<String>, PathBuf)>>,
}

fn workspace() -> Workspace {
    let m = metadata();
    let member_ids: BTreeSet<&str> = m["workspace_members"]
        .as_array()
        .expect("workspace_members")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    let mut w = Workspace {
        names: BTreeMap::new(),
        members: BTreeMap::new(),
        deps: BTreeMap::new(),
        ids: BTreeMap::new(),
        targets: BTreeMap::new(),
    };
    for p in m["packages"].as_array().expect("packages") {
        let id = p["id"].as_str().expect("id").to_string();
        let name = p["name"].as_str().expect("name").to_string();
        if member_ids.contains(id.as_str()) {
            let manifest = PathBuf::from(p["manifest_path"].as_str().expect("manifest_path"));
            w.members.insert(
                name.clone(),
                manifest.parent().expect("manifest dir").to_path_buf(),
            );
            w.ids.insert(name.clone(), id.clone());
            let targets = p["targets"]
                .as_array()
                .expect("targets")
                .iter()
                .map(|t| {
                    let kinds = t["kind"]
                        .as_array()
                        .expect("kind")
                        .iter()
                        .filter_map(Value::as_str)
                        .map(String::from)
                        .collect();
                    (
                        kinds,
                        PathBuf::from(t["src_path"].as_str().expect("src_path")),
                    )
                })
                .collect();
            w.targets.insert(name.clone(), targets);
        }
        w.names.insert(id, name);
    }
    for node in m["resolve"]["nodes"].as_array().expect("resolve.nodes") {
        let id = node["id"].as_str().expect("node id").to_string();
        let deps = node["deps"]
            .as_array()
            .expect("deps")
            .iter()
            .map(|d| {
                let kinds = d["dep_kinds"].as_array().expect("dep_kinds");
                // kind null: normal; "build": build script. Dev dependencies never ship.
                let shipped = kinds
                    .iter()
                    .any(|k| k["kind"].is_null() || k["kind"].as_str() == Some("build"));
                (d["pkg"].as_str().expect("pkg").to_string(), shipped)
            })
            .collect();
        w.deps.insert(id, deps);
    }
    w
}

impl Workspace {
    /// Names of everything `member` reaches through normal and build dependencies.
    fn reachable(&self, member: &str) -> BTreeSet<String> {
        let mut seen = BTreeSet::new();
        let mut queue = VecDeque::from([self.ids[member].clone()]);
        while let Some(id) = queue.pop_front() {
            for (dep, shipped) in self.deps.get(&id).into_iter().flatten() {
                if *shipped && seen.insert(dep.clone()) {
                    queue.push_back(dep.clone());
                }
            }
        }
        seen.iter().map(|id| self.names[id].clone()).collect()
    }

    /// Workspace members `member` depends on directly (normal or build).
    fn direct_members(&self, member: &str) -> BTreeSet<String> {
        self.deps[&self.ids[member]]
            .iter()
            .filter(|(_, shipped)| *shipped)
            .map(|(id, _)| self.names[id].clone())
            .filter(|n| self.members.contains_key(n))
            .collect()
    }
}

#[test]
fn every_crate_is_a_leaf_folder_named_after_it() {
    let w = workspace();
    let rules = rules();
    let root = root();
    for (name, dir) in &w.members {
        let rel = dir
            .strip_prefix(&root)
            .expect("member inside the workspace");
        let parts: Vec<_> = rel
            .iter()
            .map(|c| c.to_string_lossy().to_string())
            .collect();
        assert_eq!(parts.len(), 2, "{name} lives in {rel:?}, not <top>/<crate>");
        assert!(
            TOP_FOLDERS.contains(&parts[0].as_str()),
            "{name} lives under {}, not one of {TOP_FOLDERS:?}",
            parts[0]
        );
        assert_eq!(parts[1], *name, "{name}'s folder is named {}", parts[1]);
        let rule = rules
            .get(name)
            .unwrap_or_else(|| panic!("{name} is missing from ARCHITECTURE.md's table"));
        assert_eq!(Path::new(&rule.folder), rel, "{name}'s folder in the table");
        for (other, odir) in &w.members {
            assert!(
                other == name || !odir.starts_with(dir),
                "{other} sits inside {name}'s folder"
            );
        }
    }
    for name in rules.keys() {
        assert!(
            w.members.contains_key(name),
            "the table lists {name}, which is not a crate"
        );
    }
}

#[test]
fn dependencies_follow_the_table() {
    let w = workspace();
    let rules = rules();
    let mut broken = Vec::new();
    for (name, rule) in &rules {
        for dep in w.direct_members(name) {
            if !rule.allowed.contains(&dep) {
                broken.push(format!(
                    "{name} depends on {dep}, which the table does not allow"
                ));
            }
        }
        let reach = w.reachable(name);
        for bad in rule.never.intersection(&reach) {
            broken.push(format!("{name} reaches {bad} through its dependencies"));
        }
        for dep in &rule.allowed {
            assert!(
                rules.contains_key(dep),
                "{name}: allowed dependency {dep} is not a workspace crate"
            );
        }
    }
    assert!(broken.is_empty(), "{}", broken.join("\n"));
}

/// The library sources of a crate (its `lib` target's folder), without `main.rs`, `bin/` and
/// the `#[cfg(test)]` part at the end of each file.
fn library_sources(w: &Workspace, name: &str) -> Vec<(PathBuf, String)> {
    let Some((_, lib)) = w.targets[name]
        .iter()
        .find(|(kinds, _)| kinds.iter().any(|k| k == "lib"))
    else {
        return Vec::new();
    };
    let dir = lib.parent().expect("lib folder").to_path_buf();
    let mut out = Vec::new();
    let mut stack = vec![dir];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("read_dir").flatten() {
            let p = e.path();
            if p.is_dir() {
                if p.file_name().is_some_and(|n| n != "bin") {
                    stack.push(p);
                }
            } else if p.extension().is_some_and(|x| x == "rs")
                && p.file_name().is_some_and(|n| n != "main.rs")
            {
                let text = std::fs::read_to_string(&p).expect("source");
                let code = match text.find("\n#[cfg(test)]") {
                    Some(i) => text[..i].to_string(),
                    None => text,
                };
                out.push((p, code));
            }
        }
    }
    out
}

#[test]
fn libraries_have_typed_errors() {
    let w = workspace();
    let mut broken = Vec::new();
    for name in w.members.keys().filter(|n| *n != "taco-e2e") {
        for (path, code) in library_sources(&w, name) {
            for (i, line) in code.lines().enumerate() {
                let l = line.trim_start();
                if l.starts_with("//") {
                    continue;
                }
                let at = format!("{}:{}", path.display(), i + 1);
                if l.contains("anyhow") {
                    broken.push(format!("{at}: anyhow in library code"));
                }
                if let Some(r) = l.find("Result<") {
                    // `Result<T, String>` (not a parser inside a binary: those live in main.rs).
                    if l[r..].contains(", String>") {
                        broken.push(format!("{at}: Result<_, String> in library code"));
                    }
                }
            }
        }
    }
    assert!(broken.is_empty(), "{}", broken.join("\n"));
}

#[test]
fn every_crate_takes_the_workspace_lints() {
    let w = workspace();
    for (name, dir) in &w.members {
        let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).expect("Cargo.toml");
        assert!(
            manifest.contains("[lints]\nworkspace = true"),
            "{name}: Cargo.toml lacks `[lints] workspace = true`"
        );
    }
    let root_manifest = std::fs::read_to_string(root().join("Cargo.toml")).expect("Cargo.toml");
    assert!(root_manifest.contains("unsafe_code = \"deny\""));
    for file in [
        "server/taco-server/src/lib.rs",
        "server/taco-server/src/main.rs",
        "proto/taco-proto/src/lib.rs",
    ] {
        let text = std::fs::read_to_string(root().join(file)).expect(file);
        assert!(
            text.contains("#![deny(clippy::unwrap_used)]"),
            "{file} must deny clippy::unwrap_used"
        );
    }
}

#[test]
fn the_rules_parser_reads_the_cells() {
    assert_eq!(
        list("taco-core, taco-sim"),
        BTreeSet::from(["taco-core".to_string(), "taco-sim".to_string()])
    );
    assert!(list("—").is_empty());
}
