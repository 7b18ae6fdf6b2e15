//! The module import graph of every crate: no cycle, and (for the crates
//! `docs/ARCHITECTURE.md` layers) no import from a lower layer to a higher
//! one and no module left out of the layers.

use std::path::{Path, PathBuf};

use mendcell_e2e::architecture::{
    check_layers, cycles, graph, read_crate, show, strip, Graph, Layers, ModPath,
};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn architecture() -> String {
    let path = root().join("docs/ARCHITECTURE.md");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

fn crate_graph(dir: &str) -> Graph {
    let sources = read_crate(&root().join(dir).join("src")).unwrap_or_else(|e| panic!("{e}"));
    assert!(sources.len() > 3, "{dir}/src has almost no modules");
    graph(&sources)
}

fn describe_cycles(g: &Graph) -> String {
    cycles(g)
        .iter()
        .map(|comp| {
            let members: Vec<String> = comp.iter().map(|m| show(m)).collect();
            let inside: Vec<String> = comp
                .iter()
                .flat_map(|a| {
                    g.edges
                        .get(a)
                        .into_iter()
                        .flatten()
                        .filter(|(b, _)| comp.contains(b))
                        .map(move |(b, path)| format!("{} -> {} ({path})", show(a), show(b)))
                })
                .collect();
            format!("[{}]: {}", members.join(", "), inside.join("; "))
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn assert_layered(dir: &str, krate: &str) {
    let g = crate_graph(dir);
    let c = describe_cycles(&g);
    assert!(c.is_empty(), "{krate}: import cycles:\n{c}");
    let layers = Layers::from_architecture(&architecture(), krate)
        .unwrap_or_else(|| panic!("docs/ARCHITECTURE.md has no layer table for `{krate}`"));
    let report = check_layers(&g, &layers);
    assert!(
        report.unplaced.is_empty(),
        "{krate}: modules no layer of docs/ARCHITECTURE.md names (place them there): {:?}",
        report.unplaced
    );
    assert!(
        report.upward.is_empty(),
        "{krate}: imports from a lower layer to a higher one:\n{}",
        report
            .upward
            .iter()
            .map(|(a, la, b, lb, p)| format!("  {a} (layer {la}) -> {b} (layer {lb}) via {p}"))
            .collect::<Vec<_>>()
            .join("\n")
    );
}

#[test]
fn the_daemon_crate_has_no_cycle_and_no_upward_import() {
    assert_layered("server", "mendcell");
}

#[test]
fn the_cell_crate_has_no_cycle_and_no_upward_import() {
    assert_layered("cell", "mend-cell");
}

#[test]
fn the_geometry_crate_has_no_cycle() {
    let g = crate_graph("geometry");
    let c = describe_cycles(&g);
    assert!(c.is_empty(), "mend-geometry: import cycles:\n{c}");
}

fn m(path: &str) -> ModPath {
    path.split("::")
        .filter(|s| !s.is_empty())
        .map(str::to_owned)
        .collect()
}

fn sources(files: &[(&str, &str)]) -> Vec<(ModPath, String)> {
    files.iter().map(|(p, t)| (m(p), t.to_string())).collect()
}

#[test]
fn a_cycle_through_use_trees_and_inline_paths_is_found() {
    let g = graph(&sources(&[
        ("", "pub mod a; pub mod b; pub mod c;"),
        ("a", "use crate::{b::{self, Thing}, x};\npub fn f() {}"),
        ("b", "pub struct Thing;\npub fn g() { crate::c::h() }"),
        ("c", "pub fn h() { super::a::f() }"),
    ]));
    let found = cycles(&g);
    assert_eq!(found, vec![vec![m("a"), m("b"), m("c")]], "{g:?}");
}

#[test]
fn imports_of_ancestors_comments_strings_and_tests_are_no_edges() {
    let g = graph(&sources(&[
        ("", "pub mod http; pub mod store; pub struct Root;"),
        (
            "http",
            "pub mod jobs; pub struct AppState; use jobs::create;",
        ),
        (
            "http::jobs",
            "use super::AppState; use crate::Root;\n\
             // use crate::store::Store;\n\
             const S: &str = \"crate::store::Store\";\n\
             const R: &str = r#\"crate::store::x\"#;\n\
             fn f<'a>(x: &'a str) -> char { 'c' }\n\
             #[cfg(test)]\nmod tests { use crate::store::Store; }",
        ),
        ("store", "pub struct Store;"),
    ]));
    assert!(cycles(&g).is_empty());
    assert!(!g.edges.contains_key(&m("http::jobs")), "{:?}", g.edges);
    // The comment, the strings and the test module are gone; code stays.
    let stripped = strip("fn f() {} // crate::x\n#[cfg(test)]\nmod tests { fn t() {} }\nfn g() {}");
    assert!(stripped.contains("fn f()") && stripped.contains("fn g()"));
    assert!(!stripped.contains("crate::x") && !stripped.contains("fn t()"));
}

#[test]
fn an_upward_import_and_an_unplaced_module_are_reported() {
    let doc = "## Layers of `demo`\n\n| layer | what | modules |\n|---|---|---|\n\
               | 0 | sections | `*_settings`, `*::settings` |\n\
               | 1 | storage | `store` |\n\
               | 2 | interfaces | `http` |\n";
    let layers = Layers::from_architecture(doc, "demo").expect("table");
    assert_eq!(layers.of(&m("http::jobs")), Some(2));
    assert_eq!(layers.of(&m("http::settings")), Some(0));
    assert_eq!(layers.of(&m("plant_settings")), Some(0));
    let g = graph(&sources(&[
        ("", ""),
        ("store", "use crate::http::jobs::JobDetail;"),
        ("http", "pub mod jobs; pub mod settings;"),
        (
            "http::jobs",
            "use crate::store::Store; pub struct JobDetail;",
        ),
        ("http::settings", "use crate::store::Store;"),
        ("cli", "use crate::http::jobs::JobDetail;"),
    ]));
    let report = check_layers(&g, &layers);
    let upward: Vec<(String, String)> = report
        .upward
        .iter()
        .map(|(a, _, b, _, _)| (a.clone(), b.clone()))
        .collect();
    assert!(
        upward.contains(&("store".into(), "http::jobs".into())),
        "{report:?}"
    );
    assert!(
        upward.contains(&("http::settings".into(), "store".into())),
        "a settings section importing storage: {report:?}"
    );
    assert!(
        !upward.iter().any(|(a, _)| a == "http::jobs"),
        "downward is fine: {report:?}"
    );
    assert_eq!(report.unplaced, vec!["cli".to_owned()]);
    // And the store ↔ http::jobs pair is a cycle.
    assert!(!cycles(&g).is_empty());
}
