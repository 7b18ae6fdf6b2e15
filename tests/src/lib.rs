//! Shared helpers for mendcell's end-to-end tests.

pub mod architecture;

/// The public test inputs in `../shared/data` beside the clone (or
/// `MENDCELL_SHARED_DATA`); see `mendcell_test_support`.
pub use mendcell_test_support::shared_data;
