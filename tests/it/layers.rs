//! The layering of `src/` (docs/ARCHITECTURE.md), checked on the source text:
//!
//! 1. the layers `core` < `runtime` < `offline` < `hil` < `main`: a file uses only its own
//!    layer and the ones below (`crate::…` paths, `cstrctl::…` in main.rs);
//! 2. the core is pure: no files, sockets, clocks, threads, processes, environment or logging;
//! 3. the plant (src/core/plant.rs, src/core/plant_tick.rs, src/runtime/plant/) uses nothing of
//!    the controller;
//! 4. no import cycle between modules: the graph of `core::X`, `runtime::X`, `offline::X`,
//!    `hil` and `main` (X a file or folder below the layer's folder) has no cycle.
//!
//! Only library code counts: a file is read up to its `#[cfg(test)]` module (unit tests, like
//! the integration tests, may use any layer), and comments are skipped.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const LAYERS: [&str; 5] = ["core", "runtime", "offline", "hil", "main"];

/// What the core must not touch (rule 2).
const IMPURE: [&str; 12] = [
    "std::fs",
    "std::thread",
    "std::process",
    "std::env",
    "std::io::stdin",
    "Instant",
    "SystemTime",
    "UdpSocket",
    "tokio::",
    "libc::",
    "socket2::",
    "tracing::",
];

fn src() -> PathBuf {
    crate::support::repo().join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The module a file belongs to: `core::filter`, `runtime::controller`, `hil`, `main`; None for
/// lib.rs and a layer's mod.rs (they only declare modules).
fn module_of(rel: &Path) -> Option<String> {
    let parts: Vec<String> = rel.iter().map(|s| s.to_string_lossy().into_owned()).collect();
    let stem = |s: &str| s.trim_end_matches(".rs").to_string();
    match parts.as_slice() {
        [f] if f == "lib.rs" => None,
        [f] => Some(stem(f)),
        [_, f] if f == "mod.rs" => None,
        [layer, rest @ ..] => Some(format!("{layer}::{}", stem(&rest[0]))),
        [] => None,
    }
}

/// Library code of a file: up to its test module, without comments.
fn library_code(text: &str) -> String {
    let end = text.find("\n#[cfg(test)]").unwrap_or(text.len());
    let mut out = String::new();
    let mut in_block = false;
    for line in text[..end].lines() {
        let mut l = line;
        if in_block {
            match l.find("*/") {
                Some(i) => {
                    in_block = false;
                    l = &l[i + 2..];
                }
                None => continue,
            }
        }
        if let Some(i) = l.find("/*") {
            in_block = !l[i..].contains("*/");
            l = &l[..i];
        }
        let code = match l.find("//") {
            // `//` inside a string ("http://…") is rare here; a path after it would be missed,
            // never invented.
            Some(i) => &l[..i],
            None => l,
        };
        out.push_str(code);
        out.push('\n');
    }
    out
}

fn ident_at(s: &str) -> &str {
    let end = s.find(|c: char| !(c.is_alphanumeric() || c == '_')).unwrap_or(s.len());
    &s[..end]
}

/// The modules (`core::filter`, `hil`, …) a piece of code names through `root::` paths,
/// grouped imports (`root::{a::b, c}`) included.
fn referenced(code: &str, root: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let pat = format!("{root}::");
    let mut from = 0;
    while let Some(i) = code[from..].find(&pat) {
        let at = from + i;
        from = at + pat.len();
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
            continue;
        }
        let rest = &code[from..];
        let mut paths = Vec::new();
        if let Some(group) = rest.strip_prefix('{') {
            let close = group.find('}').unwrap_or(group.len());
            // Nested groups are not used at the crate root; the first segment of each item is.
            for item in group[..close].split(',') {
                paths.push(item.trim().to_string());
            }
        } else {
            let end = rest
                .find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
                .unwrap_or(rest.len());
            let head = &rest[..end];
            match rest[end..].strip_prefix('{') {
                // `root::layer::{a, b::c}`: one path per item.
                Some(group) if head.ends_with("::") => {
                    let close = group.find('}').unwrap_or(group.len());
                    for item in group[..close].split(',') {
                        paths.push(format!("{head}{}", item.trim()));
                    }
                }
                _ => paths.push(head.to_string()),
            }
        }
        for p in paths {
            let mut seg = p.split("::").map(ident_at).filter(|s| !s.is_empty());
            match (seg.next(), seg.next()) {
                (Some(layer), Some(m)) if LAYERS[..3].contains(&layer) => {
                    out.insert(format!("{layer}::{m}"));
                }
                (Some(layer), _) if LAYERS[..3].contains(&layer) => {
                    out.insert(format!("{layer}::*"));
                }
                (Some(top), _) => {
                    out.insert(top.to_string());
                }
                _ => {}
            }
        }
    }
    out
}

fn layer_of(module: &str) -> usize {
    let top = module.split("::").next().unwrap();
    LAYERS.iter().position(|l| *l == top).unwrap_or_else(|| panic!("no layer for {module}"))
}

struct Graph {
    /// module → (modules it uses, the file that uses each first).
    edges: BTreeMap<String, BTreeMap<String, String>>,
    violations: Vec<String>,
}

fn check(root: &Path) -> Graph {
    let mut files = Vec::new();
    rust_files(root, &mut files);
    let mut g = Graph { edges: BTreeMap::new(), violations: Vec::new() };
    for path in files {
        let rel = path.strip_prefix(root).unwrap().to_path_buf();
        let Some(module) = module_of(&rel) else { continue };
        let shown = format!("src/{}", rel.display());
        let code = library_code(&std::fs::read_to_string(&path).unwrap());
        let prefix = if module == "main" { "cstrctl" } else { "crate" };
        let uses = referenced(&code, prefix);
        for u in &uses {
            if u.ends_with("::*") || !LAYERS.contains(&u.split("::").next().unwrap()) {
                g.violations.push(format!("{shown}: `{prefix}::{u}` is not a module of a layer"));
                continue;
            }
            if layer_of(u) > layer_of(&module) {
                g.violations.push(format!(
                    "{shown} ({}) uses `{prefix}::{u}`, a layer above ({})",
                    LAYERS[layer_of(&module)],
                    LAYERS[layer_of(u)]
                ));
            }
            let plant = module.ends_with("::plant") || module.ends_with("::plant_tick");
            if plant && u.ends_with("::controller") {
                g.violations.push(format!("{shown}: the plant uses the controller (`{u}`)"));
            }
            if *u != module {
                g.edges
                    .entry(module.clone())
                    .or_default()
                    .entry(u.clone())
                    .or_insert(shown.clone());
            }
        }
        if module.starts_with("core::") {
            for word in IMPURE {
                if code.contains(word) {
                    g.violations
                        .push(format!("{shown}: the core must be pure, but it uses {word}"));
                }
            }
        }
        g.edges.entry(module).or_default();
    }
    g
}

/// A cycle in the module graph, as the list of modules around it.
fn find_cycle(edges: &BTreeMap<String, BTreeMap<String, String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        edges: &BTreeMap<String, BTreeMap<String, String>>,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in edges.get(n).into_iter().flat_map(|e| e.keys()) {
            match state.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let at = stack.iter().position(|s| s == m).unwrap();
                    let mut c = stack[at..].to_vec();
                    c.push(m.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(m, edges, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in edges.keys() {
        if state.get(n.as_str()).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(n, edges, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

#[test]
fn every_file_uses_only_its_layer_and_those_below_and_the_core_is_pure() {
    let g = check(&src());
    assert!(g.edges.len() >= 20, "too few modules found: {:?}", g.edges.keys());
    assert!(g.violations.is_empty(), "layering violations:\n{}", g.violations.join("\n"));
}

#[test]
fn there_is_no_import_cycle_between_modules() {
    let g = check(&src());
    if let Some(c) = find_cycle(&g.edges) {
        let hops: Vec<String> = c
            .windows(2)
            .map(|w| format!("{} → {} (in {})", w[0], w[1], g.edges[&w[0]][&w[1]]))
            .collect();
        panic!("import cycle:\n{}", hops.join("\n"));
    }
}

/// The checker itself, on a small tree with one violation of each kind.
#[test]
fn the_checker_finds_each_kind_of_violation() {
    let dir = tempfile::tempdir().unwrap();
    let w = |p: &str, s: &str| {
        let p = dir.path().join(p);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, s).unwrap();
    };
    w("lib.rs", "pub mod core;\npub mod runtime;\n");
    w("core/mod.rs", "pub mod a;\n");
    w("core/a.rs", "use crate::core::b::X;\n// crate::hil in a comment does not count\n");
    w(
        "core/b.rs",
        "use crate::core::a::Y;\nuse std::fs;\n#[cfg(test)]\nmod tests { use crate::hil; }\n",
    );
    w("core/plant.rs", "use crate::{core::a, runtime::controller::Z};\n");
    w("runtime/controller/mod.rs", "use crate::core::{a::X, b};\n");
    w("main.rs", "use cstrctl::runtime::{controller, os};\n");
    let g = check(dir.path());
    let v = g.violations.join("\n");
    assert!(v.contains("src/core/b.rs: the core must be pure, but it uses std::fs"), "{v}");
    assert!(v.contains("src/core/plant.rs (core) uses `crate::runtime::controller`"), "{v}");
    assert!(v.contains("src/core/plant.rs: the plant uses the controller"), "{v}");
    assert_eq!(g.violations.len(), 3, "{v}");
    let used = |m: &str| g.edges[m].keys().cloned().collect::<Vec<_>>();
    assert_eq!(used("runtime::controller"), ["core::a", "core::b"]);
    assert_eq!(used("main"), ["runtime::controller", "runtime::os"]);
    assert_eq!(used("core::b"), ["core::a"], "a unit test's imports do not count");
    let c = find_cycle(&g.edges).expect("core::a ↔ core::b");
    assert_eq!(c, ["core::a", "core::b", "core::a"]);
}
