-- Cell calibrations (issue #7; thesis §3.2.2), PostgreSQL dialect (keep in step
-- with ../sqlite/0003_calibration.sql): where the scanner is
-- (machine_from_scanner) and where the table's axes are, computed by the
-- calibration routines of POST /api/v1/cell/calibration from their
-- measurements. Rows are only inserted; the newest of a cell is the one in
-- use, and every scan plan records the version it was merged with.
CREATE TABLE calibrations (
    id          BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    cell_id     TEXT NOT NULL,
    -- `cal-1`, `cal-2`, … per cell.
    version     TEXT NOT NULL,
    -- JSON: machine_from_scanner (4×4 rows), t_alpha, yaw_axis, t_beta,
    -- pitch_axis (mm, unit vectors), and the measurements it came from.
    data        TEXT NOT NULL,
    created_by  TEXT NOT NULL,
    created_at  TEXT NOT NULL,
    UNIQUE (cell_id, version)
);
