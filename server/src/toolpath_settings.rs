//! Settings of the toolpath step: config.toml sections `[toolpath]` (with
//! `[toolpath.mill]`, `[toolpath.deposit]`, `[[toolpath.tools]]`) and `[post]`.
//! The types and their defaults are the geometry crate's
//! (`mend_geometry::toolpath`), one source of truth; they already carry
//! unit-suffixed names and serde.

pub use mend_geometry::toolpath::{PostConfig as PostSettings, ToolpathConfig as ToolpathSettings};

use crate::config::Settings;

/// The full configuration the planner takes: `[toolpath]`, the `[post]`
/// table, the `[table]` calibration and the job's name for the comments.
pub fn toolpath_config(settings: &Settings, job: &str) -> mend_geometry::toolpath::ToolpathConfig {
    let mut cfg = settings.toolpath.clone();
    cfg.post = settings.post.clone();
    cfg.table = settings.table.kinematics();
    cfg.job = job.to_owned();
    cfg
}
