//! Toolpaths and their proof (issue 5): z-level milling of the cut down to the
//! prepared part, PTA deposition of the missing volume layer by layer, the
//! KMotionCNC post-processor, and a digital-twin check of the emitted G-code
//! before anything moves.
//!
//! The thesis handed its volumes to Mastercam (milling) and Aplus (deposition)
//! and named bringing toolpaths into the sequence as its future work; this
//! module is that step. Every region is machined in its own table orientation
//! `(a, b)`: after the table move the region's access axis is machine +z, so
//! each region is a 3-axis job on height fields in the *region frame* (machine
//! frame F0 with the table at `(a, b)`; program coordinates are these machine
//! coordinates minus the tool's fixture offset, PROTOCOLS.md "Program
//! dialect").
//!
//! Inputs are in F0 with the table at home: the prepared part, each region's
//! deposit volume, and the stock (the cleaned scan, i.e. the worn part as it
//! is clamped). [`plan_and_verify`] plans both programs, writes them through
//! the post-processor, reads them back with [`crate::gcode::parse_program`]
//! and simulates them ([`verify`]).
//!
//! Pure: no I/O, no clock.

pub mod cases;
mod deposit;
pub(crate) mod grid;
mod mill;
pub mod post;
pub mod verify;

use serde::{Deserialize, Serialize};

use crate::gcode::{GcodeConfig, Position, WorkOffsets};
use crate::kinematics::TableKinematics;
use crate::math::{Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;
use crate::PointCloud;

pub use post::PostConfig;
pub use verify::{DepositCheck, MillCheck, ProgramSummary, VerifyReport};

/// One region to repair, as the strategy step hands it over (F0, table at home).
#[derive(Debug, Clone, PartialEq)]
pub struct ToolpathRegion {
    /// Damage region id (comments in the programs name it).
    pub id: u32,
    /// Table yaw for this region, degrees.
    pub a_deg: f64,
    /// Table pitch for this region, degrees.
    pub b_deg: f64,
    /// Direction from the part towards the tool, F0 at home (unit or not).
    /// The table pose `(a, b)` must turn it onto machine +z.
    pub access_axis: Vector3,
    /// The volume to deposit: closed mesh between the prepared surface and
    /// the nominal, F0 at home. Its footprint seen along the access axis is
    /// also where milling may remove material.
    pub deposit: TriMesh,
}

/// One cutter of the tool table (`[[toolpath.tools]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tool {
    pub number: u32,
    pub name: String,
    pub diameter_mm: f64,
    pub flutes: u32,
    pub flute_length_mm: f64,
    /// Tip to holder face, mm.
    pub stickout_mm: f64,
    pub holder_diameter_mm: f64,
    pub rpm: f64,
    pub feed_mm_per_min: f64,
    /// Feed of entry ramps, mm/min.
    pub plunge_mm_per_min: f64,
}

impl Default for Tool {
    /// The thesis's milling defaults: 4 mm two-flute flat end mill at
    /// 21 000 rpm, feed 70 mm/min, plunge 100 mm/min.
    fn default() -> Self {
        Tool {
            number: 1,
            name: "4 mm two-flute flat end mill".to_owned(),
            diameter_mm: 4.0,
            flutes: 2,
            flute_length_mm: 12.0,
            stickout_mm: 25.0,
            holder_diameter_mm: 20.0,
            rpm: 21000.0,
            feed_mm_per_min: 70.0,
            plunge_mm_per_min: 100.0,
        }
    }
}

/// `[toolpath.mill]`: z-level pocketing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MillConfig {
    /// Tool number in the tool table.
    pub tool: u32,
    /// Largest depth per z level, mm (thesis: 0.3).
    pub step_down_mm: f64,
    /// Depth per level of the wall finishing contours, mm (≤ step_down_mm).
    pub finish_step_down_mm: f64,
    /// Distance between raster rows as a fraction of the diameter (≤ 0.4).
    pub step_over_fraction: f64,
    /// Row distance of the floor finishing pass, fraction of the diameter.
    pub finish_step_over_fraction: f64,
    /// Entry ramp angle from horizontal, degrees.
    pub ramp_angle_deg: f64,
    /// Material roughing leaves on walls and floor for the finishing pass, mm.
    pub wall_allowance_mm: f64,
    pub floor_allowance_mm: f64,
    /// Air moves run this far above the highest material of the region, mm.
    pub clearance_mm: f64,
}

impl Default for MillConfig {
    fn default() -> Self {
        MillConfig {
            tool: 1,
            step_down_mm: 0.3,
            finish_step_down_mm: 0.15,
            step_over_fraction: 0.4,
            finish_step_over_fraction: 0.25,
            ramp_angle_deg: 5.0,
            wall_allowance_mm: 0.1,
            floor_allowance_mm: 0.1,
            clearance_mm: 2.0,
        }
    }
}

/// `[toolpath.deposit]`: PTA layers and beads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepositConfig {
    pub layer_height_mm: f64,
    pub bead_width_mm: f64,
    /// Overlap of neighbouring raster beads, fraction of the bead width.
    pub overlap: f64,
    /// Torch tip above the surface the bead is laid on, mm.
    pub standoff_mm: f64,
    /// Torch travel speed with the arc on, mm/min.
    pub feed_mm_per_min: f64,
    /// Travel with the arc off runs this far above the torch's working
    /// height over the highest material, mm.
    pub clearance_mm: f64,
    /// Dwell between layers (interpass temperature), s.
    pub interlayer_dwell_s: f64,
    /// Gas flow before the pilot arc, s.
    pub preflow_s: f64,
    /// Gas flow after the arc, s.
    pub postflow_s: f64,
    /// Arc current, A (emitted as an M102 code through the post table).
    pub arc_current_a: f64,
    /// Powder-gas flow, l/min (emitted as an M103 code).
    pub powder_gas_l_per_min: f64,
}

impl Default for DepositConfig {
    fn default() -> Self {
        DepositConfig {
            layer_height_mm: 0.8,
            bead_width_mm: 3.0,
            overlap: 0.3,
            standoff_mm: 8.0,
            feed_mm_per_min: 150.0,
            clearance_mm: 5.0,
            interlayer_dwell_s: 20.0,
            preflow_s: 2.0,
            postflow_s: 3.0,
            arc_current_a: 40.0,
            powder_gas_l_per_min: 2.5,
        }
    }
}

/// `[toolpath]`: everything the planner and the twin need.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ToolpathConfig {
    /// Sample spacing of the planning height fields, mm.
    pub grid_mm: f64,
    /// Sample spacing of the digital twin (≤ 0.1 mm), mm.
    pub verify_grid_mm: f64,
    /// Machine Z (G53) of every table move and program start/end, mm.
    pub safe_z_mm: f64,
    pub rapid_mm_per_min: f64,
    pub accel_mm_per_s2: f64,
    pub rotary_rapid_deg_per_min: f64,
    pub rotary_accel_deg_per_s2: f64,
    pub mill: MillConfig,
    pub deposit: DepositConfig,
    pub tools: Vec<Tool>,
    /// The post table (`[post]` in config.toml; filled in by the caller).
    #[serde(skip)]
    pub post: PostConfig,
    /// The table calibration (`[table]`; filled in by the caller).
    #[serde(skip)]
    pub table: TableKinematics,
    /// Job name for the program comments.
    #[serde(skip)]
    pub job: String,
}

impl Default for ToolpathConfig {
    fn default() -> Self {
        ToolpathConfig {
            grid_mm: 0.1,
            verify_grid_mm: 0.1,
            safe_z_mm: 150.0,
            rapid_mm_per_min: 3000.0,
            accel_mm_per_s2: 200.0,
            rotary_rapid_deg_per_min: 1800.0,
            rotary_accel_deg_per_s2: 90.0,
            mill: MillConfig::default(),
            deposit: DepositConfig::default(),
            tools: vec![Tool::default()],
            post: PostConfig::default(),
            table: TableKinematics::default(),
            job: String::new(),
        }
    }
}

impl ToolpathConfig {
    /// The milling tool named by `mill.tool`.
    pub fn mill_tool(&self) -> Result<&Tool, ToolpathError> {
        self.tools
            .iter()
            .find(|t| t.number == self.mill.tool)
            .ok_or(ToolpathError::NoSuchTool(self.mill.tool))
    }

    /// Checks every value the planner divides by or the bars depend on.
    pub fn validate(&self) -> Result<(), ToolpathError> {
        let tool = self.mill_tool()?;
        let checks: [(&'static str, f64, f64, f64, &'static str); 21] = [
            ("toolpath.grid_mm", self.grid_mm, 0.01, 1.0, "0.01 to 1 mm"),
            (
                "toolpath.verify_grid_mm",
                self.verify_grid_mm,
                0.01,
                0.1,
                "0.01 to 0.1 mm (the twin's bar)",
            ),
            (
                "toolpath.rapid_mm_per_min",
                self.rapid_mm_per_min,
                1.0,
                1e6,
                "a positive rate",
            ),
            (
                "toolpath.accel_mm_per_s2",
                self.accel_mm_per_s2,
                1.0,
                1e6,
                "a positive acceleration",
            ),
            (
                "toolpath.rotary_rapid_deg_per_min",
                self.rotary_rapid_deg_per_min,
                1.0,
                1e6,
                "a positive rate",
            ),
            (
                "toolpath.rotary_accel_deg_per_s2",
                self.rotary_accel_deg_per_s2,
                1.0,
                1e6,
                "a positive acceleration",
            ),
            (
                "toolpath.mill.step_down_mm",
                self.mill.step_down_mm,
                0.01,
                0.3,
                "0.01 to 0.3 mm (thesis)",
            ),
            (
                "toolpath.mill.finish_step_down_mm",
                self.mill.finish_step_down_mm,
                0.01,
                self.mill.step_down_mm.max(0.01),
                "0.01 mm to toolpath.mill.step_down_mm",
            ),
            (
                "toolpath.mill.step_over_fraction",
                self.mill.step_over_fraction,
                0.05,
                0.4,
                "0.05 to 0.4 of the diameter",
            ),
            (
                "toolpath.mill.finish_step_over_fraction",
                self.mill.finish_step_over_fraction,
                0.05,
                0.4,
                "0.05 to 0.4 of the diameter",
            ),
            (
                "toolpath.mill.ramp_angle_deg",
                self.mill.ramp_angle_deg,
                0.5,
                30.0,
                "0.5 to 30 degrees",
            ),
            (
                "toolpath.mill.wall_allowance_mm",
                self.mill.wall_allowance_mm,
                0.0,
                1.0,
                "0 to 1 mm",
            ),
            (
                "toolpath.mill.floor_allowance_mm",
                self.mill.floor_allowance_mm,
                0.0,
                1.0,
                "0 to 1 mm",
            ),
            (
                "toolpath.mill.clearance_mm",
                self.mill.clearance_mm,
                0.5,
                100.0,
                "0.5 to 100 mm",
            ),
            (
                "toolpath.tools diameter_mm",
                tool.diameter_mm,
                0.2,
                50.0,
                "0.2 to 50 mm",
            ),
            (
                "toolpath.tools feed_mm_per_min",
                tool.feed_mm_per_min.min(tool.plunge_mm_per_min),
                1.0,
                1e5,
                "positive feeds",
            ),
            (
                "toolpath.deposit.layer_height_mm",
                self.deposit.layer_height_mm,
                0.05,
                10.0,
                "0.05 to 10 mm",
            ),
            (
                "toolpath.deposit.bead_width_mm",
                self.deposit.bead_width_mm,
                0.2,
                30.0,
                "0.2 to 30 mm",
            ),
            (
                "toolpath.deposit.overlap",
                self.deposit.overlap,
                0.0,
                0.9,
                "0 to 0.9 of the bead width",
            ),
            (
                "toolpath.deposit.feed_mm_per_min",
                self.deposit.feed_mm_per_min,
                1.0,
                1e5,
                "a positive speed",
            ),
            (
                "toolpath.deposit.standoff_mm",
                self.deposit.standoff_mm,
                0.0,
                100.0,
                "0 to 100 mm",
            ),
        ];
        for (key, value, lo, hi, expected) in checks {
            if !(value.is_finite() && (lo..=hi).contains(&value)) {
                return Err(ToolpathError::BadConfig {
                    key,
                    value,
                    expected,
                });
            }
        }
        if !self.safe_z_mm.is_finite() {
            return Err(ToolpathError::BadConfig {
                key: "toolpath.safe_z_mm",
                value: self.safe_z_mm,
                expected: "a machine Z above the part in every table pose",
            });
        }
        self.post.validate()?;
        // Set-points must fit the bridge's 6-bit codes (thesis §4.4).
        self.post.current_code(self.deposit.arc_current_a)?;
        self.post.gas_code(self.deposit.powder_gas_l_per_min)?;
        Ok(())
    }

    /// Interpreter settings that match the post: the fixture offsets.
    pub fn gcode_config(&self) -> GcodeConfig {
        let mut offsets = [Position::ZERO; 6];
        let set =
            |slot: &mut Position, o: [f64; 3]| *slot = Position::new(o[0], o[1], o[2], 0.0, 0.0);
        if let Some(k) = post::fixture_index(&self.post.mill_fixture) {
            set(&mut offsets[k], self.post.mill_offset_mm);
        }
        if let Some(k) = post::fixture_index(&self.post.torch_fixture) {
            set(&mut offsets[k], self.post.torch_offset_mm);
        }
        GcodeConfig {
            work_offsets: WorkOffsets(offsets),
            ..GcodeConfig::default()
        }
    }
}

/// What went wrong; each message says what to change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ToolpathError {
    #[error("no regions to plan; the strategy step found nothing to repair")]
    NoRegions,
    #[error("the stock (cleaned scan) has no finite points; check the scan and the crop box")]
    EmptyStock,
    #[error("the prepared part has no triangles; check the strategy step's output")]
    EmptyPrepared,
    #[error("region {id}: the deposit volume is {reason}; the strategy step must hand over a closed, outward-facing mesh")]
    BadDeposit { id: u32, reason: String },
    #[error("region {id}: table pose a={a_deg}° b={b_deg}° turns the access axis {angle_deg:.2}° away from the tool axis (+z); fix the region's angles or the [table] calibration")]
    AxisMismatch {
        id: u32,
        a_deg: f64,
        b_deg: f64,
        angle_deg: f64,
    },
    #[error("region {id}: {what} is not finite; the input has NaN or infinite values")]
    NotFinite { id: u32, what: &'static str },
    #[error("region {id}: a {cells}-sample height field is too large; raise toolpath.grid_mm or split the region")]
    GridTooLarge { id: u32, cells: usize },
    #[error("config: {key} = {value} is out of range: expected {expected}")]
    BadConfig {
        key: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error("config: toolpath.mill.tool = {0} is not in the tool table [[toolpath.tools]]")]
    NoSuchTool(u32),
    #[error("config: [post] {key} = {value:?} is not valid: {expected}")]
    BadPost {
        key: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("the emitted {program} program does not read back ({message}); this is a bug in the post-processor, report it with the inputs")]
    ReadBack {
        program: &'static str,
        message: String,
    },
}

/// Lengths and time of one emitted program.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RegionStats {
    pub id: u32,
    pub mill_levels: usize,
    pub mill_passes: usize,
    /// Passes too short to enter with a ramp; left for the twin to report.
    pub mill_skipped_passes: usize,
    /// Rest-machining passes: short finishing passes through the cutter
    /// centres that alone reach what the other passes left above the
    /// finishing step (the floors of mill-wide cones).
    #[serde(default)]
    pub mill_spot_passes: usize,
    pub deposit_layers: usize,
    pub deposit_beads: usize,
    /// Enclosed volume of the region's deposit mesh, mm³.
    pub deposit_volume_mm3: f64,
}

/// Everything [`plan_and_verify`] produces for one job.
#[derive(Debug, Clone, PartialEq)]
pub struct ToolpathOutput {
    /// mill.nc: all regions, milling tool, fixture `post.mill_fixture`.
    pub mill_nc: String,
    /// deposit.nc: all regions, PTA torch, fixture `post.torch_fixture`.
    pub deposit_nc: String,
    pub verify: VerifyReport,
    /// The simulated machined surface over each region's footprint, F0 at
    /// home, coloured by deviation from the prepared part (blue gouge, green
    /// on size, red material left); for verify_mill.ply.
    pub verify_cloud: PointCloud,
    /// Deviation per point of `verify_cloud`, mm (positive: material left).
    pub verify_deviation_mm: Vec<f64>,
    pub mill: ProgramSummary,
    pub deposit: ProgramSummary,
    pub regions: Vec<RegionStats>,
}

/// A region moved into its table pose: the geometry both the planner and
/// the twin work on, in the region frame (tool along +z).
#[derive(Debug, Clone)]
pub(crate) struct PosedRegion {
    pub id: u32,
    pub a_deg: f64,
    pub b_deg: f64,
    pub posed_from_home: Isometry3,
    /// Prepared triangles near the region.
    pub prepared: Vec<[Point3; 3]>,
    pub deposit: Vec<[Point3; 3]>,
    /// Stock points near the region.
    pub stock: Vec<Point3>,
    /// The deposit's xy bounding box: (xmin, ymin, xmax, ymax).
    pub footprint: (f64, f64, f64, f64),
    pub deposit_volume_mm3: f64,
}

/// Largest distance a region's height fields reach past its footprint, mm.
pub(crate) fn region_margin(cfg: &ToolpathConfig) -> f64 {
    let tool = cfg
        .mill_tool()
        .map(|t| t.holder_diameter_mm.max(t.diameter_mm) / 2.0)
        .unwrap_or(10.0);
    tool.max(cfg.deposit.bead_width_mm) + 2.0
}

pub(crate) fn pose_region(
    region: &ToolpathRegion,
    prepared: &TriMesh,
    stock: &PointCloud,
    cfg: &ToolpathConfig,
) -> Result<PosedRegion, ToolpathError> {
    let id = region.id;
    if !(region.a_deg.is_finite() && region.b_deg.is_finite()) {
        return Err(ToolpathError::NotFinite {
            id,
            what: "the table angle",
        });
    }
    let axis = region.access_axis;
    if !axis.iter().all(|v| v.is_finite()) || axis.norm() < 1e-9 {
        return Err(ToolpathError::NotFinite {
            id,
            what: "the access axis",
        });
    }
    if region.deposit.triangles.is_empty() {
        return Err(ToolpathError::BadDeposit {
            id,
            reason: "empty".to_owned(),
        });
    }
    if !region.deposit.max_index_ok() {
        return Err(ToolpathError::BadDeposit {
            id,
            reason: "indexing vertices it does not have".to_owned(),
        });
    }
    if !region
        .deposit
        .vertices
        .iter()
        .all(|p| p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(ToolpathError::NotFinite {
            id,
            what: "a deposit vertex",
        });
    }
    let topology = region.deposit.topology();
    if !topology.is_watertight() {
        return Err(ToolpathError::BadDeposit {
            id,
            reason: format!("not watertight ({topology:?})"),
        });
    }
    let volume = region.deposit.signed_volume();
    if volume <= 0.0 {
        return Err(ToolpathError::BadDeposit {
            id,
            reason: format!("inside out (volume {volume:.3} mm³)"),
        });
    }
    let posed_from_home = cfg.table.posed_from_home(region.a_deg, region.b_deg);
    let tool_axis = posed_from_home.rotation * axis.normalize();
    let angle_deg = tool_axis.z.clamp(-1.0, 1.0).acos().to_degrees();
    if angle_deg > 0.5 {
        return Err(ToolpathError::AxisMismatch {
            id,
            a_deg: region.a_deg,
            b_deg: region.b_deg,
            angle_deg,
        });
    }
    // Exactly vertical in the region frame: the residual tilt (< 0.5°) is
    // the table's, not the tool's; we machine along the machine's +z.
    let deposit: Vec<[Point3; 3]> = (0..region.deposit.triangles.len())
        .map(|t| region.deposit.corners(t).map(|p| posed_from_home * p))
        .collect();
    let mut fp = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    for p in deposit.iter().flatten() {
        fp = (fp.0.min(p.x), fp.1.min(p.y), fp.2.max(p.x), fp.3.max(p.y));
    }
    let m = region_margin(cfg);
    let near =
        |p: &Point3| p.x >= fp.0 - m && p.x <= fp.2 + m && p.y >= fp.1 - m && p.y <= fp.3 + m;
    let mut posed_prepared = Vec::new();
    for t in 0..prepared.triangles.len() {
        let c = prepared.corners(t).map(|p| posed_from_home * p);
        if !c.iter().all(|p| p.coords.iter().all(|v| v.is_finite())) {
            return Err(ToolpathError::NotFinite {
                id,
                what: "a prepared-part vertex",
            });
        }
        let (x0, x1) = (
            c[0].x.min(c[1].x).min(c[2].x),
            c[0].x.max(c[1].x).max(c[2].x),
        );
        let (y0, y1) = (
            c[0].y.min(c[1].y).min(c[2].y),
            c[0].y.max(c[1].y).max(c[2].y),
        );
        if x1 >= fp.0 - m && x0 <= fp.2 + m && y1 >= fp.1 - m && y0 <= fp.3 + m {
            posed_prepared.push(c);
        }
    }
    let posed_stock: Vec<Point3> = stock
        .points
        .iter()
        .filter(|p| p.coords.iter().all(|v| v.is_finite()))
        .map(|p| posed_from_home * p)
        .filter(near)
        .collect();
    Ok(PosedRegion {
        id,
        a_deg: region.a_deg,
        b_deg: region.b_deg,
        posed_from_home,
        prepared: posed_prepared,
        deposit,
        stock: posed_stock,
        footprint: fp,
        deposit_volume_mm3: volume,
    })
}

/// Widest gap between scan points still read as one surface, mm: a few
/// scanner spacings (a PhoXi at 500 mm samples every ~0.6 mm, and merged
/// views interleave).
pub(crate) const STOCK_GAP_MM: f64 = 1.0;

/// A sample grid over the footprint grown by `margin`.
pub(crate) fn region_grid(
    r: &PosedRegion,
    margin: f64,
    cell: f64,
) -> Result<grid::Grid, ToolpathError> {
    let (x0, y0) = (r.footprint.0 - margin, r.footprint.1 - margin);
    let nx = ((r.footprint.2 + margin - x0) / cell).ceil() as usize + 1;
    let ny = ((r.footprint.3 + margin - y0) / cell).ceil() as usize + 1;
    let cells = nx.saturating_mul(ny);
    if cells > 40_000_000 {
        return Err(ToolpathError::GridTooLarge { id: r.id, cells });
    }
    Ok(grid::Grid::new(x0, y0, cell, nx, ny, 0.0))
}

/// Top of the stock over each sample, from the cleaned scan.
///
/// The scan is a noisy, partial sampling of the worn part (depth noise of
/// a few tenths of a mm, reflection outliers of up to tens of mm, points a
/// scanner spacing apart), not a solid. Taken at face value, its highest
/// point per sample stands up to ~1 mm above the part everywhere and a
/// surviving outlier tens of mm above it: the planner then mills noise
/// (terraces above the bar at the cut's rim) and the twin finds the holder
/// "hitting" specks of air. The part the cell repairs is the nominal less
/// the damage (wear, cavities, fractures take material away; thesis §3.5),
/// so the stock is bounded by the nominal: the scan's height, capped at the
/// nominal's top (`prepared ∪ deposit`), never below the prepared part.
/// Inside the deposit's footprint a gap of the scan wider than `gap_mm`
/// is assumed to be material up to the nominal (the safe guess for a
/// cutter: milling air costs time, leaving material costs the repair);
/// elsewhere a gap is the prepared surface (= the nominal there).
/// Samples where no nominal surface exists (off the part) hold no stock:
/// what the scan shows there is noise or fixture the cleaning keeps out.
pub(crate) fn stock_heights(
    g: &grid::Grid,
    stock: &[Point3],
    prepared_top: &grid::Grid,
    deposit_top: &grid::Grid,
    gap_mm: f64,
) -> grid::Grid {
    let mut raw = g.like(f64::NEG_INFINITY);
    for p in stock {
        if let Some((i, j)) = g.nearest(p.x, p.y) {
            let k = g.idx(i, j);
            if p.z > raw.v[k] {
                raw.v[k] = p.z;
            }
        }
    }
    // The scan's surface with its gaps between points closed: a
    // morphological closing (dilation, then erosion, by a disk of half the
    // gap), which fills holes up to `gap_mm` across but, unlike the
    // dilation alone, does not lift a slope by its rise over the radius.
    let radius = (gap_mm / 2.0).max(g.cell * 1.5);
    let dilated = raw.max_filter_disk(radius);
    let mut negated = dilated.like(f64::NEG_INFINITY);
    for (n, &d) in negated.v.iter_mut().zip(&dilated.v) {
        // Unseen samples do not pull the erosion down.
        *n = if d.is_finite() { -d } else { f64::NEG_INFINITY };
    }
    let eroded = negated.max_filter_disk(radius);
    let mut seen = dilated.like(f64::NEG_INFINITY);
    for k in 0..seen.v.len() {
        if dilated.v[k].is_finite() {
            seen.v[k] = -eroded.v[k];
        }
    }
    let mut s = g.like(f64::NEG_INFINITY);
    for k in 0..s.v.len() {
        let (p, d) = (prepared_top.v[k], deposit_top.v[k]);
        let nominal = p.max(d);
        if !nominal.is_finite() {
            continue;
        }
        let scanned = if seen.v[k].is_finite() {
            seen.v[k]
        } else if d.is_finite() {
            nominal
        } else {
            f64::NEG_INFINITY
        };
        s.v[k] = scanned.min(nominal).max(p);
    }
    s
}

/// One instruction of a planned program, in the region frame (machine
/// coordinates with the table at the region's pose), before the post.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Op {
    Comment(String),
    /// G53 G0 Z safe.
    SafeZ,
    /// G0 A B (at safe Z).
    Table {
        a: f64,
        b: f64,
    },
    Rapid(Point3),
    Feed(Point3, f64),
    Dwell(f64),
    SpindleOn(f64),
    SpindleOff,
    /// One of the cell's M-codes with its P word, and why.
    Cell {
        code: u32,
        p: Option<u32>,
        what: &'static str,
    },
}

/// Plans, posts and verifies both programs for all regions.
pub fn plan_and_verify(
    prepared: &TriMesh,
    regions: &[ToolpathRegion],
    stock: &PointCloud,
    cfg: &ToolpathConfig,
) -> Result<ToolpathOutput, ToolpathError> {
    let planned = plan_programs(prepared, regions, stock, cfg)?;
    let twin = verify::verify(&planned.mill_nc, &planned.deposit_nc, &planned.posed, cfg)?;
    Ok(ToolpathOutput {
        mill_nc: planned.mill_nc,
        deposit_nc: planned.deposit_nc,
        verify: twin.report,
        verify_cloud: twin.cloud,
        verify_deviation_mm: twin.deviation_mm,
        mill: twin.mill_summary,
        deposit: twin.deposit_summary,
        regions: planned.regions,
    })
}

/// Both programs, planned and posted, not yet verified.
#[derive(Debug, Clone)]
pub struct PlannedPrograms {
    pub mill_nc: String,
    pub deposit_nc: String,
    pub regions: Vec<RegionStats>,
    posed: Vec<PosedRegion>,
}

/// Plans and posts both programs without the twin (the benchmark's
/// "both toolpaths"; [`plan_and_verify`] is this plus [`verify_programs`]).
pub fn plan_programs(
    prepared: &TriMesh,
    regions: &[ToolpathRegion],
    stock: &PointCloud,
    cfg: &ToolpathConfig,
) -> Result<PlannedPrograms, ToolpathError> {
    cfg.validate()?;
    if regions.is_empty() {
        return Err(ToolpathError::NoRegions);
    }
    if prepared.triangles.is_empty() || !prepared.max_index_ok() {
        return Err(ToolpathError::EmptyPrepared);
    }
    if !stock
        .points
        .iter()
        .any(|p| p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(ToolpathError::EmptyStock);
    }
    let posed: Vec<PosedRegion> = regions
        .iter()
        .map(|r| pose_region(r, prepared, stock, cfg))
        .collect::<Result<_, _>>()?;
    let mut stats: Vec<RegionStats> = posed
        .iter()
        .map(|r| RegionStats {
            id: r.id,
            deposit_volume_mm3: r.deposit_volume_mm3,
            ..Default::default()
        })
        .collect();
    let mut mill_ops = Vec::new();
    let mut deposit_ops = Vec::new();
    for (r, s) in posed.iter().zip(stats.iter_mut()) {
        mill_ops.extend(mill::plan(r, cfg, s)?);
        deposit_ops.extend(deposit::plan(r, cfg, s)?);
    }
    let mill_nc = post::mill_program(&mill_ops, cfg)?;
    let deposit_nc = post::deposit_program(&deposit_ops, cfg)?;
    Ok(PlannedPrograms {
        mill_nc,
        deposit_nc,
        regions: stats,
        posed,
    })
}

/// Verifies programs as emitted (or edited by hand) against the inputs
/// they were planned for: the twin alone. Returns the report, the deviation
/// cloud (F0 at home) and its deviations in mm.
pub fn verify_programs(
    mill_nc: &str,
    deposit_nc: &str,
    prepared: &TriMesh,
    regions: &[ToolpathRegion],
    stock: &PointCloud,
    cfg: &ToolpathConfig,
) -> Result<(VerifyReport, PointCloud, Vec<f64>), ToolpathError> {
    cfg.validate()?;
    if regions.is_empty() {
        return Err(ToolpathError::NoRegions);
    }
    let posed: Vec<PosedRegion> = regions
        .iter()
        .map(|r| pose_region(r, prepared, stock, cfg))
        .collect::<Result<_, _>>()?;
    let twin = verify::verify(mill_nc, deposit_nc, &posed, cfg)?;
    Ok((twin.report, twin.cloud, twin.deviation_mm))
}
