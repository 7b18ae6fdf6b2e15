//! Test-only helpers shared by the tests of every crate in the workspace
//! (a dev-dependency only: nothing here ships).
//!
//! Outside CI a missing input is a skip that says so (`SKIPPED: ...` on
//! stdout); under CI (`CI` set) nothing may be skipped, so it is a failure.

use std::path::{Path, PathBuf};

/// The public test inputs (`../shared/data` beside the clone): the
/// `MENDCELL_SHARED_DATA` directory when set, else the first `shared/data`
/// beside this crate's directory or one of its ancestors, so a clone and
/// a git worktree of it (`/work/wt/NAME`) both find `/work/shared/data`.
pub fn shared_data() -> Option<PathBuf> {
    let dir = match std::env::var_os("MENDCELL_SHARED_DATA") {
        Some(dir) => PathBuf::from(dir),
        None => beside_an_ancestor("shared/data")
            .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data")),
    };
    if dir.is_dir() {
        return Some(dir);
    }
    skip_or_fail(&format!(
        "shared test data not found at {} (set MENDCELL_SHARED_DATA)",
        dir.display()
    ));
    None
}

/// The first existing `relative` path beside this crate's directory or one
/// of its ancestors (e.g. `shared/mtconnect`).
pub fn beside_an_ancestor(relative: &str) -> Option<PathBuf> {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join(relative))
        .find(|p| p.exists())
}

/// `shared_data()/sub`, when that directory exists.
pub fn shared_data_subdir(sub: &str) -> Option<PathBuf> {
    let dir = shared_data()?.join(sub);
    if dir.is_dir() {
        return Some(dir);
    }
    skip_or_fail(&format!("shared test data has no {}", dir.display()));
    None
}

/// The program `name` on PATH; `install` says how to get it.
pub fn program_on_path(name: &str, install: &str) -> Option<PathBuf> {
    let found = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|dir| dir.join(name))
            .find(|p| p.is_file())
    });
    if found.is_none() {
        skip_or_fail(&format!("{name} is not on PATH ({install})"));
    }
    found
}

fn skip_or_fail(why: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{why}: CI may skip nothing"
    );
    println!("SKIPPED: {why}");
}
