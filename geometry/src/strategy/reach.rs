//! Whether the whole tool, not only its flutes, reaches a cut along an
//! axis: the holder (a cylinder of the holder's diameter from the stickout
//! up, with the spindle above it taken as no wider) must stay clear of the
//! part and of the table while the tip works the cut's floor. The cut's
//! own walls already flare wide enough for it (`cut_shape`); what this
//! catches is other material within the holder's radius standing more than
//! a stickout above the floor — a tall wall beside a pocket, a boss, the
//! table itself when a low region is reached from the side (thesis §3.7
//! chooses the 3+2 orientation for the cut's volume; a real cell also needs
//! the tool to fit).

use crate::kinematics::TableKinematics;
use crate::math::{Isometry3, Point3};
use crate::mesh::TriMesh;
use crate::toolpath::grid::{self, Grid};

use super::HeightField;

/// The table platter as the holder sees it: a slab this far around the yaw
/// axis and this thick below the fixture plane (a conservative bound for
/// the cell's 300 mm plate).
const PLATTER_HALF_MM: f64 = 150.0;
const PLATTER_THICKNESS_MM: f64 = 40.0;

/// The holder the reach check keeps clear.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Holder {
    pub radius_mm: f64,
    /// Tip to holder face.
    pub stickout_mm: f64,
}

/// The platter slab's triangles in F0 with the table at home.
fn platter(table: &TableKinematics) -> Vec<[Point3; 3]> {
    let c = table.yaw_axis_point;
    let (h, t) = (PLATTER_HALF_MM, PLATTER_THICKNESS_MM);
    let corner = |sx: f64, sy: f64, z: f64| Point3::new(c.x + sx * h, c.y + sy * h, c.z + z);
    let mut out = Vec::new();
    for z in [0.0, -t] {
        let q = [
            corner(-1.0, -1.0, z),
            corner(1.0, -1.0, z),
            corner(1.0, 1.0, z),
            corner(-1.0, 1.0, z),
        ];
        out.push([q[0], q[1], q[2]]);
        out.push([q[0], q[2], q[3]]);
    }
    // The four sides.
    let sides = [
        ((-1.0, -1.0), (1.0, -1.0)),
        ((1.0, -1.0), (1.0, 1.0)),
        ((1.0, 1.0), (-1.0, 1.0)),
        ((-1.0, 1.0), (-1.0, -1.0)),
    ];
    for ((ax, ay), (bx, by)) in sides {
        let (a0, b0) = (corner(ax, ay, 0.0), corner(bx, by, 0.0));
        let (a1, b1) = (corner(ax, ay, -t), corner(bx, by, -t));
        out.push([a0, b0, b1]);
        out.push([a0, b1, a1]);
    }
    out
}

/// Cut nodes of `floor` (tool frame of `machine_from_tool`) where the
/// holder, with the tip on the floor, would stand in the prepared part or
/// the table: the count, and the worst intrusion along the axis, mm.
pub(crate) fn holder_blocked(
    nominal: &TriMesh,
    floor: &HeightField,
    machine_from_tool: &Isometry3,
    holder: Holder,
    table: &TableKinematics,
) -> (usize, f64) {
    if holder.radius_mm <= 0.0 || floor.nx < 2 || floor.ny < 2 {
        return (0, 0.0);
    }
    let tool_from_machine = machine_from_tool.inverse();
    let cell = floor.cell_mm;
    let m = (holder.radius_mm / cell).ceil() as usize + 1;
    let g = Grid::new(
        floor.x0 - m as f64 * cell,
        floor.y0 - m as f64 * cell,
        cell,
        floor.nx + 2 * m,
        floor.ny + 2 * m,
        0.0,
    );
    let (x1, y1) = g.xy(g.nx - 1, g.ny - 1);
    let mut triangles: Vec<[Point3; 3]> = Vec::new();
    let near = |t: &[Point3; 3]| {
        let (lx, hx) = (
            t[0].x.min(t[1].x).min(t[2].x),
            t[0].x.max(t[1].x).max(t[2].x),
        );
        let (ly, hy) = (
            t[0].y.min(t[1].y).min(t[2].y),
            t[0].y.max(t[1].y).max(t[2].y),
        );
        hx >= g.x0 && lx <= x1 && hy >= g.y0 && ly <= y1
    };
    for t in 0..nominal.triangles.len() {
        let c = nominal.corners(t).map(|p| tool_from_machine * p);
        if near(&c) {
            triangles.push(c);
        }
    }
    let (part_top, _) = grid::zbuffer(&g, &triangles);
    let slab: Vec<[Point3; 3]> = platter(table)
        .iter()
        .map(|t| t.map(|p| tool_from_machine * p))
        .filter(|t| near(t))
        .collect();
    let (table_top, _) = grid::zbuffer(&g, &slab);
    // What stands after the cut: the part below the floor where the
    // envelope passes, the table everywhere.
    let floor_at = |i: usize, j: usize| -> Option<f64> {
        let (fi, fj) = (i.checked_sub(m)?, j.checked_sub(m)?);
        (fi < floor.nx && fj < floor.ny).then(|| floor.z[fj * floor.nx + fi])
    };
    let mut standing = g.like(f64::NEG_INFINITY);
    for j in 0..g.ny {
        for i in 0..g.nx {
            let k = g.idx(i, j);
            let mut top = part_top.v[k];
            if let Some(f) = floor_at(i, j) {
                if f < floor.cap {
                    top = top.min(f);
                }
            }
            standing.v[k] = top.max(table_top.v[k]);
        }
    }
    let reach = standing.max_filter_disk(holder.radius_mm);
    let mut blocked = 0;
    let mut worst = 0.0f64;
    for fj in 0..floor.ny {
        for fi in 0..floor.nx {
            let f = floor.z[fj * floor.nx + fi];
            let k = g.idx(fi + m, fj + m);
            // Only where the envelope removes part material.
            if !(f < floor.cap && part_top.v[k] > f + 1e-6) {
                continue;
            }
            let over = reach.v[k] - (f + holder.stickout_mm);
            if over > 1e-3 {
                blocked += 1;
                worst = worst.max(over);
            }
        }
    }
    (blocked, worst)
}
