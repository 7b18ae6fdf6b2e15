//! The port the job executor drives the cell through: one trait, and the
//! values that cross it. The daemon's executor holds an `Arc<dyn CellOps>`;
//! the running cell ([`crate::runtime::CellRuntime`]) implements it, and so
//! can a test's scripted cell.

use futures_util::future::BoxFuture;
use mend_geometry::kinematics::TableKinematics;
use mend_geometry::math::Isometry3;
use mend_geometry::TriMesh;

use crate::{HardwareError, ProgramReport, RawView};

/// What a program does, and so what it may switch on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgramKind {
    /// Milling (or scanning): the pilot and the arc stay off.
    Mill,
    /// Deposition: the arc may burn while motion is armed.
    Deposit,
}

/// The calibration the cell merges views with (thesis §3.2.2).
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub machine_from_scanner: Isometry3,
    pub table: TableKinematics,
    /// Which stored calibration this is (recorded with every scan).
    pub version: String,
}

/// What a simulated cell needs to know that a real cell learns from the
/// physical world: which part is clamped, and what the part looks like after
/// a program ran. A real cell ignores these.
#[derive(Debug, Clone)]
pub enum SimHint {
    /// The job's nominal (in its CAD frame): the simulator clamps a worn copy.
    PartLoaded { nominal: TriMesh },
    /// The milling program finished: the part is now this (F0, table at home).
    Machined { prepared_in_machine: TriMesh },
    /// The deposition program finished: the part is now this (F0, table at home).
    Printed { repaired_in_machine: TriMesh },
}

/// What the job executor needs from the cell.
pub trait CellOps: Send + Sync + 'static {
    /// Moves the table to (a, b) degrees and takes one raw view.
    fn scan_at(&self, a_deg: f64, b_deg: f64) -> BoxFuture<'_, Result<RawView, HardwareError>>;
    /// Runs a program to its end under the cell's interlocks.
    fn run_program(
        &self,
        job_id: i64,
        name: String,
        program_text: String,
        kind: ProgramKind,
    ) -> BoxFuture<'_, Result<ProgramReport, HardwareError>>;
    /// Arc off first, then motion stopped.
    fn stop(&self) -> BoxFuture<'_, ()>;
    /// Feed hold (the arc out first); the program stays loaded.
    fn feed_hold(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(async {
            Err(HardwareError::Interlock(
                "this cell cannot hold a program".into(),
            ))
        })
    }
    /// Continues after a feed hold, under the same interlocks.
    fn resume(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(async {
            Err(HardwareError::Interlock(
                "this cell cannot resume a held program".into(),
            ))
        })
    }
    /// The calibration in use now.
    fn calibration(&self) -> Calibration;
    /// See [`SimHint`]; a real cell does nothing.
    fn sim_hint(&self, hint: SimHint);
}
