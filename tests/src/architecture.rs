//! The module import graph of a crate, read from its sources, and the two
//! rules `docs/ARCHITECTURE.md` sets for it: no cycle, and no import from a
//! lower layer to a higher one.
//!
//! A node is a module (one file: `a/b.rs` or `a/b/mod.rs` is `a::b`). An
//! edge is a path that names another module of the same crate: `use
//! crate::a::b::C`, `super::x::f()`, `crate::a::b::f()` in code, `use`
//! trees expanded (`use crate::{a::X, b::Y}`). A path is resolved to the
//! longest module prefix it names. Paths to a module's own ancestors are
//! not edges: a parent is its children's context (`AppState` in `http`,
//! the device traits in the crate root), and it declares them. Test
//! modules (`#[cfg(test)] mod … { … }`) are not part of the graph. This is
//! what `cargo modules dependencies --acyclic` checks, without needing
//! the tool installed.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// A module path inside its crate: `["http", "jobs"]`; the root is `[]`.
pub type ModPath = Vec<String>;

/// The module graph of one crate.
#[derive(Debug, Clone, Default)]
pub struct Graph {
    pub modules: BTreeSet<ModPath>,
    /// Importer → imported, with one line that shows the import.
    pub edges: BTreeMap<ModPath, BTreeMap<ModPath, String>>,
}

/// Why a crate's sources could not be read (the message names the file).
#[derive(Debug)]
pub enum ReadError {
    Io(String),
}

impl std::fmt::Display for ReadError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReadError::Io(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for ReadError {}

/// Shows a module path as Rust does: `crate`, `http::jobs`.
pub fn show(m: &[String]) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

/// Every `.rs` file under `src_dir` with its module path.
pub fn read_crate(src_dir: &Path) -> Result<Vec<(ModPath, String)>, ReadError> {
    let mut out = Vec::new();
    let mut stack = vec![src_dir.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let entries = std::fs::read_dir(&dir)
            .map_err(|e| ReadError::Io(format!("cannot list {}: {e}", dir.display())))?;
        for entry in entries {
            let path = entry
                .map_err(|e| ReadError::Io(format!("cannot list {}: {e}", dir.display())))?
                .path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            if path.extension().and_then(|e| e.to_str()) != Some("rs") {
                continue;
            }
            let rel = path.strip_prefix(src_dir).unwrap_or(&path);
            let mut parts: Vec<String> = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            let last = parts.pop().unwrap_or_default();
            let stem = last.trim_end_matches(".rs").to_owned();
            // `main.rs` and `bin/` are binaries, not modules of the library.
            if parts.first().map(String::as_str) == Some("bin") || stem == "main" {
                continue;
            }
            if stem != "mod" && stem != "lib" {
                parts.push(stem);
            }
            let text = std::fs::read_to_string(&path)
                .map_err(|e| ReadError::Io(format!("cannot read {}: {e}", path.display())))?;
            out.push((parts, text));
        }
    }
    out.sort();
    Ok(out)
}

/// `source` without comments, string and char literals, and test modules.
pub fn strip(source: &str) -> String {
    let b = source.as_bytes();
    let mut out = String::with_capacity(source.len());
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        if c == b'/' && b.get(i + 1) == Some(&b'/') {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if c == b'/' && b.get(i + 1) == Some(&b'*') {
            let mut depth = 0;
            while i < b.len() {
                if b[i] == b'/' && b.get(i + 1) == Some(&b'*') {
                    depth += 1;
                    i += 2;
                } else if b[i] == b'*' && b.get(i + 1) == Some(&b'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
            out.push(' ');
        } else if c == b'r'
            && matches!(b.get(i + 1), Some(b'"') | Some(b'#'))
            && !ident_before(b, i)
        {
            // Raw string r"…" or r#"…"#.
            let mut j = i + 1;
            let mut hashes = 0;
            while b.get(j) == Some(&b'#') {
                hashes += 1;
                j += 1;
            }
            if b.get(j) != Some(&b'"') {
                out.push('r');
                i += 1;
                continue;
            }
            j += 1;
            'raw: while j < b.len() {
                if b[j] == b'"' && (0..hashes).all(|k| b.get(j + 1 + k) == Some(&b'#')) {
                    j += 1 + hashes;
                    break 'raw;
                }
                j += 1;
            }
            out.push_str("\"\"");
            i = j;
        } else if c == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                if b[i] == b'\\' {
                    i += 1;
                }
                i += 1;
            }
            i += 1;
            out.push_str("\"\"");
        } else if c == b'\'' {
            // A char literal ('a', '\n', '\u{1F600}') or a lifetime ('a).
            let close = if b.get(i + 1) == Some(&b'\\') {
                b[i + 2..]
                    .iter()
                    .position(|&x| x == b'\'')
                    .map(|p| i + 2 + p)
            } else if b.get(i + 2) == Some(&b'\'') {
                Some(i + 2)
            } else {
                // A multi-byte char ('é') or a lifetime.
                let rest = &source[i + 1..];
                let mut chars = rest.char_indices();
                match (chars.next(), chars.next()) {
                    (Some((_, ch)), Some((n, '\''))) if !ch.is_ascii() => Some(i + 1 + n),
                    _ => None,
                }
            };
            match close {
                Some(end) => {
                    out.push_str("' '");
                    i = end + 1;
                }
                None => {
                    out.push('\'');
                    i += 1;
                }
            }
        } else {
            let ch = source[i..].chars().next().unwrap_or(' ');
            out.push(ch);
            i += ch.len_utf8();
        }
    }
    drop_test_modules(&out)
}

fn ident_before(b: &[u8], i: usize) -> bool {
    i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_')
}

/// Removes `#[cfg(test)] mod name { … }` blocks (already comment- and
/// string-free, so braces balance).
fn drop_test_modules(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(at) = rest.find("#[cfg(test)]") {
        let after = &rest[at + "#[cfg(test)]".len()..];
        let trimmed = after.trim_start();
        let is_mod = trimmed.starts_with("mod ") || trimmed.starts_with("pub mod ");
        let brace = trimmed.find('{');
        let semi = trimmed.find(';');
        match (is_mod, brace) {
            (true, Some(open)) if semi.is_none_or(|s| s > open) => {
                out.push_str(&rest[..at]);
                let start = rest.len() - trimmed.len() + open;
                let mut depth = 0usize;
                let mut end = rest.len();
                for (k, ch) in rest[start..].char_indices() {
                    match ch {
                        '{' => depth += 1,
                        '}' => {
                            depth -= 1;
                            if depth == 0 {
                                end = start + k + 1;
                                break;
                            }
                        }
                        _ => {}
                    }
                }
                rest = &rest[end..];
            }
            _ => {
                out.push_str(&rest[..at + "#[cfg(test)]".len()]);
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
}

/// Expands one `use` tree (`crate::{a::X, b::{self, Y}}`) into paths.
fn expand_use(tree: &str) -> Vec<Vec<String>> {
    fn split_top(s: &str) -> Vec<&str> {
        let mut parts = Vec::new();
        let (mut depth, mut from) = (0usize, 0usize);
        for (i, ch) in s.char_indices() {
            match ch {
                '{' => depth += 1,
                '}' => depth = depth.saturating_sub(1),
                ',' if depth == 0 => {
                    parts.push(&s[from..i]);
                    from = i + 1;
                }
                _ => {}
            }
        }
        parts.push(&s[from..]);
        parts
    }
    fn go(prefix: &[String], tree: &str, out: &mut Vec<Vec<String>>) {
        let tree = tree.trim();
        if tree.is_empty() {
            return;
        }
        if let Some(open) = tree.find('{') {
            let head = tree[..open].trim().trim_end_matches("::");
            let close = tree.rfind('}').unwrap_or(tree.len());
            let mut p = prefix.to_vec();
            p.extend(segments(head));
            for part in split_top(&tree[open + 1..close]) {
                go(&p, part, out);
            }
        } else {
            let path = tree.split(" as ").next().unwrap_or(tree);
            let mut p = prefix.to_vec();
            p.extend(segments(path));
            if p.last().map(String::as_str) == Some("self") {
                p.pop();
            }
            out.push(p);
        }
    }
    let mut out = Vec::new();
    go(&[], tree, &mut out);
    out
}

fn segments(path: &str) -> Vec<String> {
    path.split("::")
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty() && s != "*")
        .collect()
}

/// Every `crate::…`, `super::…` and `self::…` path in stripped source.
fn paths(stripped: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    // `use` trees, braces included.
    let mut rest = stripped;
    while let Some(at) = find_word(rest, "use") {
        let after = &rest[at + 3..];
        let Some(end) = after.find(';') else { break };
        out.extend(expand_use(&after[..end]));
        rest = &after[end..];
    }
    // Paths anywhere in code.
    let b = stripped.as_bytes();
    for root in ["crate", "super", "self"] {
        let mut from = 0;
        while let Some(at) = find_word(&stripped[from..], root) {
            let start = from + at;
            let mut end = start;
            while end < b.len()
                && (b[end].is_ascii_alphanumeric() || b[end] == b'_' || b[end] == b':')
            {
                end += 1;
            }
            let path = segments(&stripped[start..end]);
            if path.len() > 1 {
                out.push(path);
            }
            from = end.max(start + root.len());
        }
    }
    out
}

/// Byte offset of `word` standing alone (not part of an identifier).
fn find_word(s: &str, word: &str) -> Option<usize> {
    let b = s.as_bytes();
    let mut from = 0;
    while let Some(at) = s[from..].find(word) {
        let i = from + at;
        let j = i + word.len();
        let before = i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
        let after = j < b.len() && (b[j].is_ascii_alphanumeric() || b[j] == b'_');
        if !before && !after {
            return Some(i);
        }
        from = j;
    }
    None
}

/// The module graph of the crate made of `sources` (module path, text).
pub fn graph(sources: &[(ModPath, String)]) -> Graph {
    let modules: BTreeSet<ModPath> = sources.iter().map(|(m, _)| m.clone()).collect();
    let mut g = Graph {
        modules: modules.clone(),
        edges: BTreeMap::new(),
    };
    for (module, text) in sources {
        let stripped = strip(text);
        for path in paths(&stripped) {
            let mut base: Vec<String> = Vec::new();
            let mut rest = path.as_slice();
            match rest.first().map(String::as_str) {
                Some("crate") => rest = &rest[1..],
                Some("super") | Some("self") => {
                    base = module.clone();
                    while let Some(first) = rest.first() {
                        match first.as_str() {
                            "super" => {
                                base.pop();
                            }
                            "self" => {}
                            _ => break,
                        }
                        rest = &rest[1..];
                    }
                }
                _ => continue,
            }
            let mut full = base;
            full.extend(rest.iter().cloned());
            let target = (0..=full.len())
                .rev()
                .map(|k| full[..k].to_vec())
                .find(|p| modules.contains(p));
            let Some(target) = target else { continue };
            // Itself or an ancestor (the crate root included): not an edge.
            if target.len() <= module.len() && module[..target.len()] == target[..] {
                continue;
            }
            g.edges
                .entry(module.clone())
                .or_default()
                .entry(target)
                .or_insert_with(|| path.join("::"));
        }
    }
    g
}

/// The strongly connected components with more than one module (Tarjan):
/// each is a cycle of imports.
pub fn cycles(g: &Graph) -> Vec<Vec<ModPath>> {
    struct T<'a> {
        g: &'a Graph,
        index: BTreeMap<ModPath, usize>,
        low: BTreeMap<ModPath, usize>,
        stack: Vec<ModPath>,
        on: BTreeSet<ModPath>,
        next: usize,
        out: Vec<Vec<ModPath>>,
    }
    fn visit(t: &mut T<'_>, v: &ModPath) {
        t.index.insert(v.clone(), t.next);
        t.low.insert(v.clone(), t.next);
        t.next += 1;
        t.stack.push(v.clone());
        t.on.insert(v.clone());
        let targets: Vec<ModPath> =
            t.g.edges
                .get(v)
                .map(|e| e.keys().cloned().collect())
                .unwrap_or_default();
        for w in targets {
            if !t.index.contains_key(&w) {
                visit(t, &w);
                let lw = t.low[&w];
                let lv = t.low[v];
                t.low.insert(v.clone(), lv.min(lw));
            } else if t.on.contains(&w) {
                let iw = t.index[&w];
                let lv = t.low[v];
                t.low.insert(v.clone(), lv.min(iw));
            }
        }
        if t.low[v] == t.index[v] {
            let mut comp = Vec::new();
            while let Some(w) = t.stack.pop() {
                t.on.remove(&w);
                let done = &w == v;
                comp.push(w);
                if done {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                t.out.push(comp);
            }
        }
    }
    let mut t = T {
        g,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        next: 0,
        out: Vec::new(),
    };
    let all: Vec<ModPath> = g.modules.iter().cloned().collect();
    for v in &all {
        if !t.index.contains_key(v) {
            visit(&mut t, v);
        }
    }
    t.out
}

/// A crate's layers, lowest first: each a list of module patterns.
/// `name` is a module and everything under it; `*_settings` and
/// `*::settings` are settings sections wherever they are.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Layers(pub Vec<Vec<String>>);

impl Layers {
    /// The layer of `m`: a settings pattern first, else the longest
    /// module prefix named. The crate root has none (it only declares).
    pub fn of(&self, m: &[String]) -> Option<usize> {
        if m.is_empty() {
            return None;
        }
        let last = m[m.len() - 1].as_str();
        for (i, patterns) in self.0.iter().enumerate() {
            for p in patterns {
                let settings_role = (p == "*_settings" && last.ends_with("_settings"))
                    || (p == "*::settings" && m.len() > 1 && last == "settings");
                if settings_role {
                    return Some(i);
                }
            }
        }
        let mut best: Option<(usize, usize)> = None;
        for (i, patterns) in self.0.iter().enumerate() {
            for p in patterns.iter().filter(|p| !p.starts_with('*')) {
                let parts: Vec<&str> = p.split("::").collect();
                let matches =
                    parts.len() <= m.len() && parts.iter().zip(m).all(|(a, b)| *a == b.as_str());
                if matches && best.is_none_or(|(len, _)| parts.len() > len) {
                    best = Some((parts.len(), i));
                }
            }
        }
        best.map(|(_, i)| i)
    }

    /// Reads the table under the heading that names `krate` in
    /// ARCHITECTURE.md: rows `| N | what | `a`, `b::c`, `*_settings` |`.
    pub fn from_architecture(doc: &str, krate: &str) -> Option<Layers> {
        let heading = format!("`{krate}`");
        let mut lines = doc
            .lines()
            .skip_while(|l| !(l.starts_with('#') && l.contains(&heading)));
        lines.next()?;
        let mut layers: Vec<(usize, Vec<String>)> = Vec::new();
        for line in lines {
            if line.starts_with('#') {
                break;
            }
            let cells: Vec<&str> = line.split('|').map(str::trim).collect();
            if cells.len() < 4 {
                continue;
            }
            let Ok(n) = cells[1].parse::<usize>() else {
                continue;
            };
            let patterns = cells[3]
                .split('`')
                .skip(1)
                .step_by(2)
                .map(str::to_owned)
                .collect();
            layers.push((n, patterns));
        }
        if layers.is_empty() {
            return None;
        }
        layers.sort_by_key(|(n, _)| *n);
        Some(Layers(layers.into_iter().map(|(_, p)| p).collect()))
    }
}

/// What breaks the layering: imports from a lower layer to a higher one,
/// and modules no layer names.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LayerReport {
    /// (importer, its layer, imported, its layer, the path).
    pub upward: Vec<(String, usize, String, usize, String)>,
    pub unplaced: Vec<String>,
}

pub fn check_layers(g: &Graph, layers: &Layers) -> LayerReport {
    let mut report = LayerReport::default();
    for m in &g.modules {
        if !m.is_empty() && layers.of(m).is_none() {
            report.unplaced.push(show(m));
        }
    }
    for (from, targets) in &g.edges {
        for (to, path) in targets {
            if let (Some(lf), Some(lt)) = (layers.of(from), layers.of(to)) {
                if lf < lt {
                    report
                        .upward
                        .push((show(from), lf, show(to), lt, path.clone()));
                }
            }
        }
    }
    report
}
