//! `/api/v1/cell/calibration`: the calibration routines of the thesis
//! §3.2.2 (see `mend_cell::calibration`). GET shows the calibration
//! in use; POST computes one from measurements, stores it under the next
//! version and merges every later scan with it.

use axum::extract::rejection::JsonRejection;
use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::Serialize;

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::Role;
use crate::store::calibration::CalibrationRecord;
use mend_cell::calibration::{CalibrationMeasurements, CalibrationView};
use mend_cell::CellOps;

/// The calibration in use, and the newest stored one.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct CellCalibration {
    /// What the next scan is merged with.
    pub in_use: CalibrationView,
    /// The newest stored calibration (none before the first POST).
    pub stored: Option<CalibrationRecord>,
}

fn cell(state: &AppState) -> Result<&std::sync::Arc<mend_cell::runtime::CellRuntime>, ApiError> {
    state
        .cell
        .as_ref()
        .ok_or_else(|| ApiError::conflict("this daemon runs without a cell; it has no calibration"))
}

/// The calibration in use.
#[utoipa::path(get, path = "/api/v1/cell/calibration", tag = "cell",
    responses((status = 200, body = CellCalibration), (status = 401, body = ErrorBody),
        (status = 409, description = "the daemon runs without a cell", body = ErrorBody)))]
pub async fn get_calibration(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<CellCalibration>, ApiError> {
    caller.require(Role::Viewer)?;
    let cell = cell(&state)?;
    let stored = state.runner.store().latest_calibration().await?;
    Ok(Json(CellCalibration {
        in_use: CalibrationView::from(&cell.calibration()),
        stored,
    }))
}

/// Computes a calibration from measurements (the plate's origin and
/// corners; one table point at three yaw and three pitch angles), stores it
/// under the next version and merges every later scan with it. Operator.
#[utoipa::path(post, path = "/api/v1/cell/calibration", tag = "cell",
    request_body = CalibrationMeasurements,
    responses((status = 201, body = CellCalibration), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody),
        (status = 409, description = "the cell's scanner is a simulator, which merges with its own calibration", body = ErrorBody),
        (status = 422, description = "the measurements make no calibration (which part, and why)", body = ErrorBody)))]
pub async fn post_calibration(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<CalibrationMeasurements>, JsonRejection>,
) -> Result<(StatusCode, Json<CellCalibration>), ApiError> {
    caller.require(Role::Operator)?;
    let Json(measurements) = body.map_err(|e| {
        ApiError::invalid(format!(
            "{}; send plate_in_scanner and plate_in_machine (5 points each: origin, then the four corners), \
             yaw_positions_in_scanner and pitch_positions_in_scanner (3 points each), in mm",
            e.body_text()
        ))
    })?;
    let cell = cell(&state)?;
    if cell.simulated_calibration() {
        return Err(ApiError::conflict(
            "this cell's scanner is a simulator, whose views merge with its own calibration (sim-default); \
             calibrate a cell with a real scanner shim ([scanner] kind = \"http\", sim_world = false)",
        ));
    }
    let data = measurements
        .compute()
        .map_err(|e| ApiError::invalid(format!("no calibration from these measurements: {e}")))?;
    let record = state
        .runner
        .store()
        .add_calibration(&data, &caller.who)
        .await?;
    let calibration = record.calibration().map_err(|e| ApiError::internal(&e))?;
    cell.use_calibration(calibration)
        .map_err(ApiError::conflict)?;
    Ok((
        StatusCode::CREATED,
        Json(CellCalibration {
            in_use: CalibrationView::from(&cell.calibration()),
            stored: Some(record),
        }),
    ))
}
