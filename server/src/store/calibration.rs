//! SQL of the cell calibrations (thesis §3.2.2): versioned rows,
//! the newest of this cell in use.

use sqlx::any::AnyRow;
use sqlx::Row;

use super::{now, Result, Store, StoreError};

/// One stored calibration.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct CalibrationRecord {
    pub id: i64,
    /// `cal-1`, `cal-2`, … per cell; recorded with every scan merged with it.
    pub version: String,
    /// machine_from_scanner (4×4 rows), t_alpha, yaw_axis, t_beta,
    /// pitch_axis (mm, unit vectors) and the measurements.
    #[schema(value_type = Object)]
    pub data: serde_json::Value,
    pub created_by: String,
    /// RFC 3339, UTC.
    pub created_at: String,
}

impl CalibrationRecord {
    /// The calibration this row holds; `Err` says what is unreadable.
    pub fn calibration(&self) -> std::result::Result<mend_cell::Calibration, String> {
        mend_cell::calibration::from_stored(&self.version, &self.data)
    }
}

fn calibration_from_row(r: &AnyRow) -> Result<CalibrationRecord> {
    let data: String = r.try_get("data")?;
    Ok(CalibrationRecord {
        id: r.try_get("id")?,
        version: r.try_get("version")?,
        data: serde_json::from_str(&data)
            .map_err(|e| StoreError::Corrupt(format!("calibration data: {e}")))?,
        created_by: r.try_get("created_by")?,
        created_at: r.try_get("created_at")?,
    })
}

impl Store {
    /// Stores a new calibration of this cell under the next version.
    pub async fn add_calibration(
        &self,
        data: &serde_json::Value,
        who: &str,
    ) -> Result<CalibrationRecord> {
        let _guard = self.write.lock().await;
        let at = now();
        let count: i64 = sqlx::query("SELECT COUNT(*) AS n FROM calibrations WHERE cell_id = $1")
            .bind(&*self.cell)
            .fetch_one(&self.pool)
            .await?
            .try_get("n")?;
        let version = format!("cal-{}", count + 1);
        let text = data.to_string();
        let row = sqlx::query(
            "INSERT INTO calibrations (cell_id, version, data, created_by, created_at) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(&*self.cell)
        .bind(&version)
        .bind(&text)
        .bind(who)
        .bind(&at)
        .fetch_one(&self.pool)
        .await?;
        Ok(CalibrationRecord {
            id: row.try_get("id")?,
            version,
            data: data.clone(),
            created_by: who.to_owned(),
            created_at: at,
        })
    }

    /// The newest calibration of this cell, if any.
    pub async fn latest_calibration(&self) -> Result<Option<CalibrationRecord>> {
        let row = sqlx::query(
            "SELECT id, version, data, created_by, created_at FROM calibrations \
             WHERE cell_id = $1 ORDER BY id DESC LIMIT 1",
        )
        .bind(&*self.cell)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| calibration_from_row(&r)).transpose()
    }
}
