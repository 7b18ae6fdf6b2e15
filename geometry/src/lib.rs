//! mend-geometry: the pure geometry core of mendcell.
//!
//! Everything here is a function from inputs and a config struct to outputs: no
//! async, no clock, no network. The one exception is [`io`], whose readers and
//! writers work on any `std::io::Read` / `Write` (and open files by path for
//! convenience), because the formats are part of the geometry contract.
//!
//! Units: millimetres and degrees at every boundary, radians only inside maths.
//! Frames: see `DESIGN.md`; transforms are named `target_from_source`.

pub mod calibration;
pub mod cloud;
pub mod damage;
pub mod gcode;
pub mod io;
pub mod kinematics;
pub mod math;
pub mod mesh;
pub mod pipeline;
pub mod registration;
pub mod repair;
pub mod stock;
pub mod strategy;
pub mod synth;
pub mod toolpath;

pub use cloud::PointCloud;
pub use mesh::TriMesh;
