//! The crates' inner layering, read from the sources: inside each crate no two top-level modules
//! reach each other through `crate::` paths, directly or around a longer circle (issue 35). Comments
//! and test modules are left out; a circle is named with the file of each step.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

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

/// Top-level module -> (module it names through `crate::`, the file that does).
fn module_graph(src: &Path) -> BTreeMap<String, BTreeMap<String, PathBuf>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let mut graph: BTreeMap<String, BTreeMap<String, PathBuf>> = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(src).unwrap();
        let top = rel.components().next().unwrap().as_os_str().to_string_lossy().trim_end_matches(".rs").to_string();
        if ["lib", "main"].contains(&top.as_str()) {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap();
        let body = text.split("#[cfg(test)]").next().unwrap_or("");
        let deps = graph.entry(top.clone()).or_default();
        for line in body.lines().filter(|l| !l.trim_start().starts_with("//")) {
            for (i, _) in line.match_indices("crate::") {
                let name: String = line[i + 7..].chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
                if !name.is_empty() && name != top {
                    deps.entry(name).or_insert_with(|| f.clone());
                }
            }
        }
    }
    let known: BTreeSet<String> = graph.keys().cloned().collect();
    for deps in graph.values_mut() {
        deps.retain(|d, _| known.contains(d));
    }
    graph
}

/// A path of modules from `start` back to itself, if there is one.
fn circle(graph: &BTreeMap<String, BTreeMap<String, PathBuf>>, start: &str) -> Option<Vec<String>> {
    let mut stack = vec![vec![start.to_string()]];
    let mut seen = BTreeSet::new();
    while let Some(path) = stack.pop() {
        for next in graph[path.last().unwrap()].keys() {
            if next == start {
                let mut p = path.clone();
                p.push(next.clone());
                return Some(p);
            }
            if seen.insert(next.clone()) {
                let mut p = path.clone();
                p.push(next.clone());
                stack.push(p);
            }
        }
    }
    None
}

#[test]
fn no_crate_has_a_circle_between_its_modules() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut circles = Vec::new();
    let mut modules = 0;
    for krate in ["ops", "models", "parallel", "checkpoints", "data", "serve", "trainer"] {
        let graph = module_graph(&root.join(krate).join("src"));
        modules += graph.len();
        for m in graph.keys() {
            if let Some(c) = circle(&graph, m) {
                let files: Vec<String> = c.windows(2).map(|w| graph[&w[0]][&w[1]].strip_prefix(&root).unwrap().display().to_string()).collect();
                circles.push(format!("{krate}: {} (through {})", c.join(" -> "), files.join(", ")));
            }
        }
    }
    assert!(modules > 40, "read only {modules} modules: the crate layout moved");
    assert!(circles.is_empty(), "modules that reach each other:\n{}", circles.join("\n"));
}
