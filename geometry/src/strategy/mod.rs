//! Repair strategy (thesis §3.6–3.8): per damage region the smallest
//! tool-accessible cut, the table orientation (3+2) that makes it smallest,
//! and the two volumes the cell works with — the prepared part
//! `Ip = nominal ∖ envelopes` (what milling leaves) and the deposit
//! `A = nominal ∩ envelopes` (what the torch prints back).
//!
//! Improvements over the thesis: the thesis wraps all damage in one convex
//! envelope of inverted truncated cones (a Minkowski sum, §3.6.4) along the
//! machine z and splits the nominal with convex-hull and winding-number
//! tests. Here each region gets the exact *union* of the cones (a cone
//! distance transform over a height field in the tool frame: no bridging
//! between sites, no hull over concave damage), along the best of several
//! table orientations (a side-face defect is cut from the side instead of
//! from the top), and the volumes come from exact mesh booleans (Manifold),
//! so they are closed, oriented and balance to machine precision.
//!
//! Every run computes the validation of thesis table 5.6 ([`RegionChecks`],
//! [`PlanChecks`]): coverage of the damaged points, reachability of the
//! deposit along its axis, the cut's wall angles, the volume balance.

mod checks;
mod envelope;
mod solid;
mod table;

use nalgebra::{Rotation3, UnitQuaternion};
use parry3d_f64::shape::{TriMesh as ParryMesh, TriMeshFlags};
use rayon::prelude::*;
use serde::Serialize;

use crate::cloud::PointCloud;
use crate::damage::Damage;
use crate::kinematics::TableKinematics;
use crate::math::{Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;

pub use checks::{PlanChecks, RegionChecks};
pub use envelope::{CellSplit, Facets, HeightField};
pub use solid::prepare_nominal;
pub use table::{angles_for_axis, axis_for_angles};

/// The tools the cut must admit (config.toml `[strategy]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolConfig {
    /// Flat end mill diameter (mm; thesis §5.2: 4 mm).
    pub mill_diameter_mm: f64,
    /// Cutting length of the mill (mm): above it the holder must clear the walls.
    pub mill_flute_length_mm: f64,
    /// Diameter of the holder / collet nut above the flutes (mm).
    pub holder_diameter_mm: f64,
    /// PTA torch nozzle tip diameter (mm).
    pub nozzle_diameter_mm: f64,
    /// Half-width of the torch body above the nozzle (mm).
    pub torch_body_half_width_mm: f64,
    /// Height of the torch body's widest part above the nozzle tip (mm).
    pub torch_body_height_mm: f64,
    /// Nozzle-to-work distance while depositing (mm).
    pub torch_standoff_mm: f64,
    /// Smallest wall angle from the tool axis the torch accepts (degrees;
    /// the thesis keeps ≥ 72° between the cut's surface normals and z, i.e.
    /// walls ≥ 18° from vertical).
    pub min_wall_deg: f64,
}

impl Default for ToolConfig {
    fn default() -> Self {
        ToolConfig {
            mill_diameter_mm: 4.0,
            mill_flute_length_mm: 12.0,
            holder_diameter_mm: 10.0,
            nozzle_diameter_mm: 6.0,
            torch_body_half_width_mm: 14.0,
            torch_body_height_mm: 30.0,
            torch_standoff_mm: 8.0,
            min_wall_deg: 18.0,
        }
    }
}

/// Strategy settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StrategyConfig {
    pub tool: ToolConfig,
    /// Clean this far beyond the damage (mm): corrosion and heat-affected
    /// material at the interface.
    pub margin_mm: f64,
    /// Height-field cell of the final envelopes (mm).
    pub grid_mm: f64,
    /// Height-field cell used to score candidate orientations (mm).
    pub search_grid_mm: f64,
    /// Extra candidates: the region's normal tilted by this much in four
    /// directions (degrees; 0 = only "machine z" and "region normal").
    pub search_tilt_deg: f64,
    /// Table pitch limits (degrees); yaw is unlimited.
    pub pitch_min_deg: f64,
    pub pitch_max_deg: f64,
    /// The table's axes (config.toml `[table]`).
    pub table: TableKinematics,
    /// A height field never gets more nodes than this (the cell grows instead).
    pub max_grid_nodes: usize,
    /// Open edges of the nominal are closed when a hole has at most this
    /// many edges (0 = reject any open nominal).
    pub max_hole_edges: usize,
}

impl Default for StrategyConfig {
    fn default() -> Self {
        StrategyConfig {
            tool: ToolConfig::default(),
            margin_mm: 0.2,
            grid_mm: 0.25,
            search_grid_mm: 1.0,
            search_tilt_deg: 20.0,
            pitch_min_deg: -90.0,
            pitch_max_deg: 90.0,
            table: TableKinematics::default(),
            max_grid_nodes: 250_000,
            max_hole_edges: 8,
        }
    }
}

/// The cut's shape, derived from the tools.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CutShape {
    /// Wall angle from the tool axis the envelope flares at (degrees).
    pub wall_deg: f64,
    /// What the torch alone needs (degrees): `max(min_wall_deg, torch body)`.
    pub torch_wall_deg: f64,
    /// Radius of the flat floor under each damaged point (mm): the mill's.
    pub floor_radius_mm: f64,
    pub margin_mm: f64,
}

impl CutShape {
    /// Rise of the wall per mm of run: cot(wall).
    pub fn slope(&self) -> f64 {
        1.0 / self.wall_deg.to_radians().tan()
    }
}

/// One damage region as the strategy needs it.
#[derive(Debug, Clone, PartialEq)]
pub struct RegionInput {
    pub id: u32,
    /// Its damaged points in F0, table at home (mm).
    pub points_in_machine: Vec<Point3>,
    /// Mean outward normal of the nominal over it (F0, unit).
    pub mean_outward_normal: Vector3,
}

/// The regions of a scan-to-damage result: its damaged scan points (F0).
pub fn regions_from_damage(clean_scan: &PointCloud, damage: &Damage) -> Vec<RegionInput> {
    damage
        .regions
        .iter()
        .map(|r| RegionInput {
            id: r.id,
            points_in_machine: r
                .scan_points
                .iter()
                .filter_map(|&i| clean_scan.points.get(i).copied())
                .collect(),
            mean_outward_normal: r.mean_nominal_normal,
        })
        .collect()
}

/// One orientation tried for a region.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Candidate {
    /// "home", "normal" or "tilted".
    pub kind: &'static str,
    pub a_deg: f64,
    pub b_deg: f64,
    pub access_axis: [f64; 3],
    /// Nominal volume inside the envelope on the search grid (mm³).
    pub estimated_removed_mm3: f64,
}

/// The plan for one (possibly merged) region.
#[derive(Debug, Clone)]
pub struct RegionPlan {
    pub id: u32,
    /// Input regions whose envelopes touched and were merged into this one.
    pub merged_ids: Vec<u32>,
    /// Table yaw and pitch for the cut and the deposit (degrees).
    pub a_deg: f64,
    pub b_deg: f64,
    /// Tool direction in F0 with the table at home, part → tool (unit).
    pub access_axis: Vector3,
    /// Volume of the nominal inside this region's envelope (mm³).
    pub removed_mm3: f64,
    /// `nominal ∩ envelope` of this region, F0, table at home.
    pub deposit: TriMesh,
    /// The envelope's floor in the tool frame (for toolpaths and checks).
    pub floor: HeightField,
    /// `machine_from_tool`: the tool frame (z = access axis) in F0.
    pub machine_from_tool: Isometry3,
    pub candidates: Vec<Candidate>,
    pub checks: RegionChecks,
}

/// Volumes of the plan (mm³).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Volumes {
    pub nominal_mm3: f64,
    pub prepared_mm3: f64,
    pub deposit_mm3: f64,
    /// `nominal − prepared`: what the cut takes off the nominal (the chips
    /// are this less the missing volume).
    pub removed_mm3: f64,
}

/// Everything the strategy produced.
#[derive(Debug, Clone)]
pub struct RepairPlan {
    pub regions: Vec<RegionPlan>,
    /// `nominal ∖ ∪ envelopes`, F0, table at home.
    pub prepared: TriMesh,
    /// `nominal ∩ ∪ envelopes`, F0, table at home.
    pub deposit: TriMesh,
    pub volumes: Volumes,
    pub cut: CutShape,
    pub checks: PlanChecks,
    /// What was done to the nominal before the booleans (holes closed…).
    pub nominal_repairs: Vec<String>,
}

/// Why no plan was made; each message says what to change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StrategyError {
    #[error("strategy.{name} = {value} is out of range: expected {expected}; fix it in config.toml [strategy]")]
    InvalidConfig {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error(
        "the nominal is not a closed, consistently oriented solid ({boundary_edges} open, \
         {non_manifold_edges} non-manifold, {misoriented_edges} misoriented edges after closing \
         holes of up to {max_hole_edges} edges); repair the STL in CAD, or raise \
         strategy.max_hole_edges if it only has small holes"
    )]
    NominalNotClosed {
        boundary_edges: usize,
        non_manifold_edges: usize,
        misoriented_edges: usize,
        max_hole_edges: usize,
    },
    #[error(
        "the nominal encloses no volume ({volume_mm3} mm³); check the STL's units and winding"
    )]
    NominalEmpty { volume_mm3: f64 },
    #[error("the mesh boolean library rejected the {what} ({status}); repair the nominal STL (self-intersections?)")]
    Boolean { what: String, status: String },
    #[error("damage region {id} has {reason}; check the damage extraction settings ([damage])")]
    BadRegion { id: u32, reason: String },
    #[error("no table orientation within pitch {min_deg}°…{max_deg}° reaches damage region {id}; widen strategy.pitch_min_deg / pitch_max_deg")]
    NoOrientation { id: u32, min_deg: f64, max_deg: f64 },
}

fn check_range(
    name: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), StrategyError> {
    if value.is_finite() && ok {
        Ok(())
    } else {
        Err(StrategyError::InvalidConfig {
            name,
            value,
            expected,
        })
    }
}

impl StrategyConfig {
    /// The cut's wall angle and floor from the tools.
    ///
    /// Every body above the tool tip must clear a cone that flares at the
    /// wall angle from the floor's rim: the holder at the flute length
    /// (`r_floor + L_flute·tan θ ≥ r_holder`), the nozzle at the standoff,
    /// the torch body at standoff + body height. The wall angle is the
    /// largest angle these and the thesis's 18° require.
    pub fn cut_shape(&self) -> Result<CutShape, StrategyError> {
        let t = &self.tool;
        check_range(
            "mill_diameter_mm",
            t.mill_diameter_mm,
            t.mill_diameter_mm > 0.0,
            "a positive diameter (mm)",
        )?;
        for (name, v) in [
            ("mill_flute_length_mm", t.mill_flute_length_mm),
            ("torch_standoff_mm", t.torch_standoff_mm),
            ("torch_body_height_mm", t.torch_body_height_mm),
        ] {
            check_range(name, v, v > 0.0, "a positive length (mm)")?;
        }
        for (name, v) in [
            ("holder_diameter_mm", t.holder_diameter_mm),
            ("nozzle_diameter_mm", t.nozzle_diameter_mm),
            ("torch_body_half_width_mm", t.torch_body_half_width_mm),
        ] {
            check_range(name, v, v >= 0.0, "a length ≥ 0 (mm)")?;
        }
        check_range(
            "min_wall_deg",
            t.min_wall_deg,
            (0.0..=60.0).contains(&t.min_wall_deg),
            "0–60 degrees from the tool axis",
        )?;
        check_range(
            "margin_mm",
            self.margin_mm,
            self.margin_mm >= 0.0,
            "a margin ≥ 0 (mm)",
        )?;
        check_range(
            "grid_mm",
            self.grid_mm,
            self.grid_mm >= 0.01 && self.grid_mm <= 5.0,
            "0.01–5 mm",
        )?;
        check_range(
            "search_grid_mm",
            self.search_grid_mm,
            self.search_grid_mm >= 0.01 && self.search_grid_mm <= 10.0,
            "0.01–10 mm",
        )?;
        check_range(
            "search_tilt_deg",
            self.search_tilt_deg,
            (0.0..=90.0).contains(&self.search_tilt_deg),
            "0–90 degrees",
        )?;
        check_range(
            "pitch_min_deg",
            self.pitch_min_deg,
            self.pitch_min_deg >= -180.0 && self.pitch_min_deg <= self.pitch_max_deg,
            "−180…pitch_max_deg degrees",
        )?;
        check_range(
            "pitch_max_deg",
            self.pitch_max_deg,
            self.pitch_max_deg <= 180.0,
            "pitch_min_deg…180 degrees",
        )?;
        let r = t.mill_diameter_mm / 2.0;
        let need = |half_width: f64, height: f64| -> f64 {
            ((half_width - r).max(0.0) / height).atan().to_degrees()
        };
        let torch = t
            .min_wall_deg
            .max(need(t.nozzle_diameter_mm / 2.0, t.torch_standoff_mm))
            .max(need(
                t.torch_body_half_width_mm,
                t.torch_standoff_mm + t.torch_body_height_mm,
            ));
        let wall = torch.max(need(t.holder_diameter_mm / 2.0, t.mill_flute_length_mm));
        check_range(
            "tool (derived wall angle)",
            wall,
            wall <= 75.0,
            "tools that fit a cut with walls ≤ 75° from the axis (smaller holder or torch body)",
        )?;
        Ok(CutShape {
            wall_deg: wall.max(0.5),
            torch_wall_deg: torch,
            floor_radius_mm: r,
            margin_mm: self.margin_mm,
        })
    }
}

/// The rotation taking the tool frame (z = `axis`) to F0.
pub(crate) fn machine_from_tool(axis: &Vector3) -> Isometry3 {
    let z = Vector3::z();
    let rotation = UnitQuaternion::rotation_between(&z, axis).unwrap_or_else(|| {
        // axis = −z: half a turn about x.
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_axis_angle(
            &Vector3::x_axis(),
            std::f64::consts::PI,
        ))
    });
    Isometry3::from_parts(nalgebra::Translation3::identity(), rotation)
}

/// The nominal as prepared for the plan, with what it takes to score cuts.
pub(crate) struct Nominal {
    pub mesh: TriMesh,
    pub shape: ParryMesh,
    pub volume_mm3: f64,
}

/// A region's chosen orientation and its envelope.
struct Oriented {
    a_deg: f64,
    b_deg: f64,
    axis: Vector3,
    machine_from_tool: Isometry3,
    floor: HeightField,
    candidates: Vec<Candidate>,
}

fn validate_region(region: &RegionInput) -> Result<(), StrategyError> {
    if region.points_in_machine.is_empty() {
        return Err(StrategyError::BadRegion {
            id: region.id,
            reason: "no points".into(),
        });
    }
    if let Some(p) = region
        .points_in_machine
        .iter()
        .find(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(StrategyError::BadRegion {
            id: region.id,
            reason: format!("a non-finite point {p}"),
        });
    }
    Ok(())
}

/// Envelope of `points` along `axis` on a grid of `cell` mm.
fn envelope_along(
    nominal: &Nominal,
    points: &[Point3],
    axis: &Vector3,
    cut: &CutShape,
    cell: f64,
    facets: Facets,
    config: &StrategyConfig,
) -> Option<(Isometry3, HeightField)> {
    let machine_from_tool = machine_from_tool(axis);
    let tool_from_machine = machine_from_tool.inverse();
    let points_in_tool: Vec<Point3> = points.iter().map(|p| tool_from_machine * p).collect();
    let nominal_in_tool: Vec<Point3> = nominal
        .mesh
        .vertices
        .iter()
        .map(|p| tool_from_machine * p)
        .collect();
    let floor = HeightField::cone_floor(
        &points_in_tool,
        &nominal_in_tool,
        cut,
        cell,
        config.max_grid_nodes,
        facets,
    )?;
    Some((machine_from_tool, floor))
}

/// Chooses the table angles for `points` (thesis §3.7, 3+2): the candidate
/// whose envelope holds the least nominal volume.
fn orient(
    nominal: &Nominal,
    id: u32,
    points: &[Point3],
    normal: &Vector3,
    extra_axes: &[Vector3],
    cut: &CutShape,
    config: &StrategyConfig,
) -> Result<Oriented, StrategyError> {
    let limits = (config.pitch_min_deg, config.pitch_max_deg);
    let mut tries: Vec<(&'static str, f64, f64)> = vec![("home", 0.0, 0.0)];
    let normal = normal.try_normalize(1e-9).unwrap_or_else(Vector3::z);
    let mut wanted: Vec<(&'static str, Vector3)> = vec![("normal", normal)];
    for axis in extra_axes {
        wanted.push(("merged", *axis));
    }
    if config.search_tilt_deg > 0.0 {
        // Four tilts of the normal: towards and away from z, and sideways.
        let side = normal
            .cross(&Vector3::z())
            .try_normalize(1e-6)
            .unwrap_or_else(Vector3::x);
        let up = side.cross(&normal);
        for dir in [side, -side, up, -up] {
            let rot = UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_normalize(normal.cross(&dir)),
                config.search_tilt_deg.to_radians(),
            );
            wanted.push(("tilted", rot * normal));
        }
    }
    for (kind, axis) in wanted {
        if let Some((a, b)) = angles_for_axis(&config.table, &axis, limits) {
            tries.push((kind, a, b));
        }
    }
    // Same axis twice is scored once.
    let mut unique: Vec<(&'static str, f64, f64, Vector3)> = Vec::new();
    for (kind, a, b) in tries {
        let axis = axis_for_angles(&config.table, a, b);
        if unique
            .iter()
            .all(|u| u.3.angle(&axis) > 0.2f64.to_radians())
        {
            unique.push((kind, a, b, axis));
        }
    }
    let scored: Vec<Candidate> = unique
        .par_iter()
        .filter_map(|&(kind, a, b, axis)| {
            let (mft, floor) = envelope_along(
                nominal,
                points,
                &axis,
                cut,
                config.search_grid_mm,
                Facets::NodesOnly,
                config,
            )?;
            let removed = floor.nominal_volume_above(&nominal.shape, &mft);
            Some(Candidate {
                kind,
                a_deg: a,
                b_deg: b,
                access_axis: [axis.x, axis.y, axis.z],
                estimated_removed_mm3: removed,
            })
        })
        .collect();
    let best = scored
        .iter()
        .min_by(|x, y| x.estimated_removed_mm3.total_cmp(&y.estimated_removed_mm3))
        .copied()
        .ok_or(StrategyError::NoOrientation {
            id,
            min_deg: limits.0,
            max_deg: limits.1,
        })?;
    let axis = Vector3::from(best.access_axis);
    let (machine_from_tool, floor) = envelope_along(
        nominal,
        points,
        &axis,
        cut,
        config.grid_mm,
        Facets::AtWallAngle,
        config,
    )
    .ok_or(StrategyError::NoOrientation {
        id,
        min_deg: limits.0,
        max_deg: limits.1,
    })?;
    Ok(Oriented {
        a_deg: best.a_deg,
        b_deg: best.b_deg,
        axis,
        machine_from_tool,
        floor,
        candidates: scored,
    })
}

/// A region being planned: its inputs (merged) and its orientation.
struct Working {
    ids: Vec<u32>,
    points: Vec<Point3>,
    normal: Vector3,
    oriented: Oriented,
    envelope: solid::Solid,
    deposit: solid::Solid,
}

/// Plans the repair of `regions` on `nominal_in_machine` (F0, table at home).
pub fn plan(
    nominal_in_machine: &TriMesh,
    regions: &[RegionInput],
    config: &StrategyConfig,
) -> Result<RepairPlan, StrategyError> {
    let cut = config.cut_shape()?;
    for r in regions {
        validate_region(r)?;
    }
    let (mesh, nominal_repairs) = prepare_nominal(nominal_in_machine, config.max_hole_edges)?;
    let shape = ParryMesh::with_flags(
        mesh.vertices.clone(),
        mesh.triangles.clone(),
        TriMeshFlags::ORIENTED,
    )
    .map_err(|e| StrategyError::Boolean {
        what: "nominal".into(),
        status: format!("{e:?}"),
    })?;
    let nominal_solid = solid::Solid::from_mesh(&mesh, "nominal")?;
    let nominal = Nominal {
        volume_mm3: nominal_solid.volume(),
        mesh,
        shape,
    };

    let build = |ids: Vec<u32>,
                 points: Vec<Point3>,
                 normal: Vector3,
                 extra: &[Vector3]|
     -> Result<Working, StrategyError> {
        let id = ids.iter().copied().min().unwrap_or(0);
        let oriented = orient(&nominal, id, &points, &normal, extra, &cut, config)?;
        let envelope = solid::Solid::envelope(&oriented.floor, &oriented.machine_from_tool)?;
        let deposit = nominal_solid.intersection(&envelope);
        Ok(Working {
            ids,
            points,
            normal,
            oriented,
            envelope,
            deposit,
        })
    };

    let mut working: Vec<Working> = regions
        .par_iter()
        .map(|r| {
            build(
                vec![r.id],
                r.points_in_machine.clone(),
                r.mean_outward_normal,
                &[],
            )
        })
        .collect::<Result<_, _>>()?;

    // Regions whose envelopes overlap inside the part are one cut: merge
    // them and orient the union again (both regions' axes stay candidates).
    loop {
        let mut pair = None;
        'search: for i in 0..working.len() {
            for j in i + 1..working.len() {
                if working[i].deposit.overlaps(&working[j].deposit) {
                    pair = Some((i, j));
                    break 'search;
                }
            }
        }
        let Some((i, j)) = pair else { break };
        let b = working.remove(j);
        let a = working.remove(i);
        let weight = |w: &Working| w.points.len() as f64;
        let normal = (a.normal * weight(&a) + b.normal * weight(&b))
            .try_normalize(1e-9)
            .unwrap_or(a.normal);
        let mut ids = a.ids.clone();
        ids.extend(&b.ids);
        let mut points = a.points;
        points.extend(b.points);
        let merged = build(ids, points, normal, &[a.oriented.axis, b.oriented.axis])?;
        working.insert(i, merged);
    }

    let envelopes: Vec<&solid::Solid> = working.iter().map(|w| &w.envelope).collect();
    let all_envelopes = solid::Solid::union_all(&envelopes);
    let prepared = nominal_solid.difference(&all_envelopes);
    let deposit = nominal_solid.intersection(&all_envelopes);
    let prepared_mesh = prepared.to_mesh();
    let deposit_mesh = deposit.to_mesh();
    let prepared_shape = checks::ray_shape(&prepared_mesh);

    let region_plans: Vec<RegionPlan> = working
        .into_par_iter()
        .map(|w| {
            let deposit_mesh = w.deposit.to_mesh();
            let cut_faces = w.deposit.faces_from(&w.envelope);
            let checks = checks::region_checks(
                &w.points,
                &nominal,
                &w.oriented.floor,
                &w.oriented.machine_from_tool,
                &deposit_mesh,
                &cut_faces,
                prepared_shape.as_ref(),
                &cut,
            );
            let mut merged_ids = w.ids.clone();
            merged_ids.sort_unstable();
            RegionPlan {
                id: merged_ids[0],
                merged_ids,
                a_deg: w.oriented.a_deg,
                b_deg: w.oriented.b_deg,
                access_axis: w.oriented.axis,
                removed_mm3: w.deposit.volume(),
                deposit: deposit_mesh,
                floor: w.oriented.floor,
                machine_from_tool: w.oriented.machine_from_tool,
                candidates: w.oriented.candidates,
                checks,
            }
        })
        .collect();

    let volumes = Volumes {
        nominal_mm3: nominal.volume_mm3,
        prepared_mm3: prepared.volume(),
        deposit_mm3: deposit.volume(),
        removed_mm3: nominal.volume_mm3 - prepared.volume(),
    };
    let checks = checks::plan_checks(&volumes, &prepared_mesh, &deposit_mesh, &region_plans);
    Ok(RepairPlan {
        regions: region_plans,
        prepared: prepared_mesh,
        deposit: deposit_mesh,
        volumes,
        cut,
        checks,
        nominal_repairs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_tools_give_the_thesis_wall_and_the_mill_floor() {
        let cut = StrategyConfig::default()
            .cut_shape()
            .expect("defaults are valid");
        assert!((cut.wall_deg - 18.0).abs() < 1e-12, "{cut:?}");
        assert!((cut.floor_radius_mm - 2.0).abs() < 1e-12);
        assert!((cut.slope() - 1.0 / 18f64.to_radians().tan()).abs() < 1e-12);
    }

    #[test]
    fn a_wide_torch_body_steepens_nothing_but_flares_the_walls() {
        let mut config = StrategyConfig::default();
        config.tool.torch_body_half_width_mm = 40.0;
        let cut = config.cut_shape().expect("valid");
        // atan((40 − 2) / (8 + 30)) = 45°.
        assert!((cut.wall_deg - 45.0).abs() < 1e-9, "{cut:?}");
        assert!((cut.torch_wall_deg - 45.0).abs() < 1e-9);
    }

    #[test]
    fn bad_settings_name_the_key() {
        let mut config = StrategyConfig::default();
        config.tool.mill_diameter_mm = f64::NAN;
        let err = config.cut_shape().unwrap_err();
        assert!(err.to_string().contains("mill_diameter_mm"), "{err}");
        let config = StrategyConfig {
            pitch_min_deg: 10.0,
            pitch_max_deg: -10.0,
            ..StrategyConfig::default()
        };
        assert!(matches!(
            config.cut_shape(),
            Err(StrategyError::InvalidConfig { .. })
        ));
    }

    #[test]
    fn no_damage_leaves_the_nominal_whole() {
        let die = crate::synth::parts::die(40.0).expect("die");
        let plan = plan(&die, &[], &StrategyConfig::default()).expect("plan");
        assert!(plan.regions.is_empty());
        assert!(plan.deposit.triangles.is_empty());
        let rel = (plan.volumes.prepared_mm3 - die.signed_volume()).abs() / die.signed_volume();
        assert!(rel < 1e-9, "{rel}");
        assert!(plan.checks.all_ok, "{:?}", plan.checks);
    }

    #[test]
    fn a_region_with_a_nan_point_is_refused() {
        let die = crate::synth::parts::die(40.0).expect("die");
        let region = RegionInput {
            id: 7,
            points_in_machine: vec![Point3::new(0.0, 0.0, 39.0), Point3::new(f64::NAN, 0.0, 0.0)],
            mean_outward_normal: Vector3::z(),
        };
        let err = plan(&die, &[region], &StrategyConfig::default()).unwrap_err();
        assert!(
            matches!(err, StrategyError::BadRegion { id: 7, .. }),
            "{err}"
        );
    }
}
