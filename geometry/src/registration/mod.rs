//! Registration: merging views into the machine frame, aligning the nominal
//! onto the scan (thesis §3.2, §3.4).

pub mod global;
pub mod icp;
pub mod merge;
pub mod symmetry;

pub use global::{align, refine, search, AlignConfig, AlignError, Alignment};
pub use icp::{
    icp_point_to_plane, icp_point_to_plane_with_residuals, IcpConfig, IcpResult, ResidualHistogram,
    Target,
};
pub use symmetry::Symmetry;
