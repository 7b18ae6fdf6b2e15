//! The plan's validation, computed every run (thesis table 5.6): coverage of
//! the damaged points, reachability of the deposit along its axis, the cut's
//! wall angles, the volume balance and the meshes' closure.

use parry3d_f64::query::{PointQuery, Ray, RayCast};
use parry3d_f64::shape::{TriMesh as ParryMesh, TriMeshFlags};
use rayon::prelude::*;
use serde::Serialize;

use super::{CutShape, HeightField, Nominal, RegionPlan, Volumes};
use crate::math::{Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;

/// Checks of one region.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RegionChecks {
    /// Damaged points of the region.
    pub points: usize,
    /// Of those, inside the envelope (the cut reaches them).
    pub points_in_envelope: usize,
    /// Inside the envelope and the nominal: inside the deposit A.
    pub points_in_deposit: usize,
    /// Above the nominal surface (scan noise): not part of any volume.
    pub points_outside_nominal: usize,
    /// `points_in_envelope / points`.
    pub coverage: f64,
    /// Points of the deposit tested for reach along the axis…
    pub reach_samples: usize,
    /// …and how many of them have prepared material above them.
    pub shadowed: usize,
    /// Smallest angle between a cut face and the tool axis (degrees).
    pub min_wall_deg: f64,
    /// What the torch needs (degrees).
    pub required_wall_deg: f64,
    /// Cut faces turned towards the tool (an undercut).
    pub undercut_faces: usize,
    pub deposit_watertight: bool,
    pub ok: bool,
}

/// Checks of the whole plan.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanChecks {
    /// |vol(Ip) + vol(A) − vol(nominal)| / vol(nominal).
    pub volume_balance_error: f64,
    /// The balance is within 0.01 %.
    pub volume_ok: bool,
    pub prepared_watertight: bool,
    pub deposit_watertight: bool,
    pub regions_ok: bool,
    pub all_ok: bool,
}

/// A mesh for ray casts (no orientation needed); `None` when empty.
pub(crate) fn ray_shape(mesh: &TriMesh) -> Option<ParryMesh> {
    if mesh.triangles.is_empty() {
        return None;
    }
    ParryMesh::with_flags(
        mesh.vertices.clone(),
        mesh.triangles.clone(),
        TriMeshFlags::empty(),
    )
    .ok()
}

/// The stretches of `origin + t·dir`, 0 ≤ t ≤ `max_t`, inside a closed
/// mesh, for an origin outside it (entries and exits by hit parity).
fn inside_intervals(
    mesh: &ParryMesh,
    origin: &Point3,
    dir: &Vector3,
    max_t: f64,
) -> Vec<(f64, f64)> {
    let mut hits = Vec::new();
    let mut t_from = 0.0;
    for _ in 0..256 {
        let ray = Ray::new(origin + dir * t_from, *dir);
        let Some(toi) = mesh.cast_local_ray(&ray, max_t - t_from, false) else {
            break;
        };
        let t = t_from + toi;
        hits.push(t);
        t_from = t + 1e-7;
        if t_from >= max_t {
            break;
        }
    }
    hits.chunks_exact(2).map(|c| (c[0], c[1])).collect()
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn region_checks(
    points: &[Point3],
    nominal: &Nominal,
    floor: &HeightField,
    machine_from_tool: &Isometry3,
    deposit: &TriMesh,
    cut_faces: &[[Point3; 3]],
    prepared: Option<&ParryMesh>,
    cut: &CutShape,
) -> RegionChecks {
    let tool_from_machine = machine_from_tool.inverse();
    let (in_env, in_dep, outside) = points
        .par_iter()
        .map(|p| {
            let e = floor.contains_in_tool(&(tool_from_machine * p));
            let n = nominal.shape.contains_local_point(p);
            (usize::from(e), usize::from(e && n), usize::from(!n))
        })
        .reduce(|| (0, 0, 0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2));

    // Reach: midpoints of the deposit's stretches along tool-axis lines at
    // cell centres (never on a grid-aligned part face), at most ~60 × 60.
    let axis = machine_from_tool * Vector3::z();
    let (mut samples, mut shadowed) = (0usize, 0usize);
    if let (Some(dep), Some(prep)) = (ray_shape(deposit), prepared) {
        let stride = (floor.nx.max(floor.ny) / 60).max(1);
        let z_min = floor.z.iter().copied().fold(f64::INFINITY, f64::min);
        let up_length = floor.lid - z_min + 10.0;
        let columns: Vec<(usize, usize)> = (0..floor.ny.saturating_sub(1))
            .step_by(stride)
            .flat_map(|j| {
                (0..floor.nx.saturating_sub(1))
                    .step_by(stride)
                    .map(move |i| (i, j))
            })
            .collect();
        let (s, sh) = columns
            .par_iter()
            .map(|&(i, j)| {
                let p = floor.node(i, j);
                let (x, y) = (p.x + floor.cell_mm * 0.5, p.y + floor.cell_mm * 0.5);
                let Some(f) = floor.floor_at(x, y) else {
                    return (0, 0);
                };
                if f >= floor.cap {
                    return (0, 0);
                }
                let top = machine_from_tool * Point3::new(x, y, floor.lid + 1.0);
                let length = floor.lid + 1.0 - f + 1.0;
                let mut count = (0, 0);
                for (a, b) in inside_intervals(&dep, &top, &-axis, length) {
                    if b - a < 1e-6 {
                        continue;
                    }
                    let m = top - axis * (0.5 * (a + b));
                    count.0 += 1;
                    let ray = Ray::new(m, axis);
                    if prep
                        .cast_local_ray(&ray, up_length, false)
                        .is_some_and(|toi| toi > 1e-6)
                    {
                        count.1 += 1;
                    }
                }
                count
            })
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        samples = s;
        shadowed = sh;
    }

    // Walls: each cut face's outward normal (out of A, into the prepared
    // part) against the axis; tilt from the axis = asin(−n·axis).
    let mut min_wall = 90.0f64;
    let mut undercut = 0;
    for [a, b, c] in cut_faces {
        let cross = (b - a).cross(&(c - a));
        let area = cross.norm() / 2.0;
        if area < 1e-6 {
            continue;
        }
        let n = cross / (2.0 * area);
        let s = n.dot(&axis);
        if s > 1e-9 {
            undercut += 1;
            continue;
        }
        min_wall = min_wall.min((-s).clamp(-1.0, 1.0).asin().to_degrees());
    }
    let watertight = deposit.triangles.is_empty() || deposit.topology().is_watertight();
    let n = points.len();
    let required = cut.torch_wall_deg;
    let ok =
        in_env == n && shadowed == 0 && undercut == 0 && min_wall >= required - 1e-6 && watertight;
    RegionChecks {
        points: n,
        points_in_envelope: in_env,
        points_in_deposit: in_dep,
        points_outside_nominal: outside,
        coverage: if n == 0 {
            1.0
        } else {
            in_env as f64 / n as f64
        },
        reach_samples: samples,
        shadowed,
        min_wall_deg: min_wall,
        required_wall_deg: required,
        undercut_faces: undercut,
        deposit_watertight: watertight,
        ok,
    }
}

pub(crate) fn plan_checks(
    volumes: &Volumes,
    prepared: &TriMesh,
    deposit: &TriMesh,
    regions: &[RegionPlan],
) -> PlanChecks {
    let error = (volumes.prepared_mm3 + volumes.deposit_mm3 - volumes.nominal_mm3).abs()
        / volumes.nominal_mm3.abs().max(1e-12);
    let prepared_watertight = prepared.topology().is_watertight();
    let deposit_watertight = deposit.triangles.is_empty() || deposit.topology().is_watertight();
    let regions_ok = regions.iter().all(|r| r.checks.ok);
    let volume_ok = error <= 1e-4;
    PlanChecks {
        volume_balance_error: error,
        volume_ok,
        prepared_watertight,
        deposit_watertight,
        regions_ok,
        all_ok: volume_ok && prepared_watertight && deposit_watertight && regions_ok,
    }
}
