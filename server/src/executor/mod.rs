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
pub mod settings;
mod steps;

use std::sync::Arc;

use futures_util::future::BoxFuture;
use mend_cell::CellOps;

use crate::config::Settings;
use crate::jobs::state::Step;
use crate::runner::{StepContext, StepError, StepExecutor, StepOutput};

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
