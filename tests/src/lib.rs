//! Shared helpers for mendcell's end-to-end tests.

use std::path::{Path, PathBuf};

/// The public test inputs in `../shared/data` beside the clone (or
/// `MENDCELL_SHARED_DATA`). Under CI a missing directory is a failure; on a
/// developer machine the caller skips and says so.
pub fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("MENDCELL_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "shared test data not found at {}; set MENDCELL_SHARED_DATA",
        dir.display()
    );
    eprintln!(
        "SKIPPED: shared test data not found at {} (set MENDCELL_SHARED_DATA)",
        dir.display()
    );
    None
}
