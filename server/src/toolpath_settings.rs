//! Settings of the toolpath step: config.toml sections `[toolpath]` (with
//! `[toolpath.mill]`, `[toolpath.deposit]`, `[[toolpath.tools]]`) and `[post]`.
//! The types and their defaults are the geometry crate's
//! (`mend_geometry::toolpath`), one source of truth; they already carry
//! unit-suffixed names and serde.

pub use mend_geometry::toolpath::{PostConfig as PostSettings, ToolpathConfig as ToolpathSettings};
