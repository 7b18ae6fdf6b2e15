//! The step executor that runs a repair job on a cell: the hardware steps
//! talk to the cell through [`CellOps`], the geometry steps run the pure
//! code of mend-geometry on the blocking pool (`spawn_blocking_in_span`), and
//! every step hands back its artifacts for the runner to store with its
//! transition. Nothing here keeps state between steps: each step reads its
//! inputs from the job's stored artifacts, so a restart or a retry of one step
//! needs nothing from memory.
//!
//! Artifact kinds (the dashboard and the reports read them by kind):
//! `nominal`, `raw_view`, `scan_plan`, `merged_scan`, `clean_scan`,
//! `alignment`, `damage`, `report`, `prepared`, `deposit`, `deposit_region`,
//! `mill_program`, `deposit_program`, `verify`, `verify_cloud`,
//! `rescan_machined`, `deviation_machined`, `deviation_machined_cloud`,
//! `rescan_printed`, `deviation_printed`, `deviation_printed_cloud`.

pub mod parameters;
mod steps;

use std::sync::Arc;

use futures_util::future::BoxFuture;
use mend_geometry::kinematics::TableKinematics;
use mend_geometry::math::Isometry3;
use mend_geometry::TriMesh;

use crate::config::Settings;
use crate::hardware::{HardwareError, ProgramReport, RawView};
use crate::jobs::runner::{StepContext, StepError, StepExecutor, StepOutput};
use crate::jobs::state::Step;

pub use steps::JobSettings;

/// Which kind of program runs: the cell arms the arc interlock only for
/// deposition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgramKind {
    Mill,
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

/// What the executor needs from the cell.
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

/// Runs every step of a job on one cell.
pub struct CellExecutor {
    settings: Arc<Settings>,
    cell: Arc<dyn CellOps>,
}

impl CellExecutor {
    pub fn new(settings: Arc<Settings>, cell: Arc<dyn CellOps>) -> CellExecutor {
        CellExecutor { settings, cell }
    }
}

impl StepExecutor for CellExecutor {
    fn run(&self, ctx: StepContext) -> BoxFuture<'static, Result<StepOutput, StepError>> {
        let settings = self.settings.clone();
        let cell = self.cell.clone();
        Box::pin(async move {
            let step = ctx.step;
            let result = match step {
                Step::Scan => steps::scan(&ctx, &settings, cell.as_ref()).await,
                Step::Align => steps::align(&ctx, &settings).await,
                Step::Extract => steps::extract(&ctx, &settings).await,
                Step::Prepare => steps::prepare(&ctx, &settings).await,
                Step::Machine => steps::machine(&ctx, &settings, cell.as_ref()).await,
                Step::Print => steps::print(&ctx, &settings, cell.as_ref()).await,
            };
            result.map_err(|e| StepError(format!("{step}: {e:#}")))
        })
    }

    fn stop_hardware(&self) -> BoxFuture<'static, ()> {
        let cell = self.cell.clone();
        Box::pin(async move { cell.stop().await })
    }

    fn hold_hardware(&self) -> BoxFuture<'static, Result<(), String>> {
        let cell = self.cell.clone();
        Box::pin(async move { cell.feed_hold().await.map_err(|e| e.to_string()) })
    }

    fn resume_hardware(&self) -> BoxFuture<'static, Result<(), String>> {
        let cell = self.cell.clone();
        Box::pin(async move { cell.resume().await.map_err(|e| e.to_string()) })
    }
}
