//! `GET /api/v1/fleet/jobs`: the jobs of every cell sharing this daemon's
//! database (deploy/README.md "A plant with several cells"), read-only, so
//! the dashboard of any cell can show the fleet. Acting on a job is only
//! possible on the cell that owns it.

use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::Json;
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::Role;
use crate::store::JobRecord;

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct FleetQuery {
    /// Only this cell's jobs.
    pub cell: Option<String>,
    /// 1 to 1000, default 100.
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    /// Default 0.
    #[param(minimum = 0)]
    pub offset: Option<i64>,
}

/// The fleet's jobs and which cell this daemon is.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct FleetJobs {
    /// This daemon's `fleet.cell_id`.
    pub this_cell: String,
    /// Newest first, each with its `cell_id`.
    pub jobs: Vec<JobRecord>,
}

/// Lists the jobs of every cell on this database, newest first.
#[utoipa::path(get, path = "/api/v1/fleet/jobs", tag = "jobs", params(FleetQuery),
    responses((status = 200, body = FleetJobs), (status = 401, body = ErrorBody),
        (status = 422, description = "bad paging", body = ErrorBody)))]
pub async fn fleet_jobs(
    State(state): State<AppState>,
    caller: Caller,
    query: Result<Query<FleetQuery>, QueryRejection>,
) -> Result<Json<FleetJobs>, ApiError> {
    caller.require(Role::Viewer)?;
    let Query(q) = query.map_err(|e| ApiError::invalid(e.body_text()))?;
    let limit = q.limit.unwrap_or(100);
    let offset = q.offset.unwrap_or(0);
    if !(1..=1000).contains(&limit) || offset < 0 {
        return Err(ApiError::invalid(
            "limit must be 1 to 1000 and offset 0 or more",
        ));
    }
    let store = state.runner.store();
    Ok(Json(FleetJobs {
        this_cell: store.cell_id().to_owned(),
        jobs: store.fleet_jobs(q.cell.as_deref(), limit, offset).await?,
    }))
}
