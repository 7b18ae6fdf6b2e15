//! The access envelope of one region as a height field in the tool frame
//! (z = access axis): the cut removes everything above
//!
//! `floor(x, y) = min_i [ h_i − margin + max(0, |(x, y) − q_i| − r_floor) · cot θ ]`,
//!
//! the union of inverted truncated cones (flat floor of the mill's radius,
//! walls flaring at θ from the axis) over the damaged points
//! `(q_i, h_i)`. That is z-monotone by construction (no undercut) and, unlike
//! the thesis's convex hull of the same cones (§3.6.4), follows concave
//! damage and never bridges two sites.
//!
//! Computed in two exact steps on the grid nodes: (1) each node takes the
//! lowest point whose floor disk covers it (a disk stamp, which also names
//! the point); (2) the winners' cones are stamped over the grid. A point
//! that wins no node only matters where its cone undercuts every winner's,
//! which costs at most `cot θ · cell/√2` of height (the winner at the node
//! next to its disk rim is at most as high).
//!
//! The cones rise at the true `cot θ`, but for a slack that follows the
//! walls' curvature (`CURVATURE_SLACK`: ≈ 0.2 mm of height 30 mm out, on
//! 0.25 mm cells). A plane through three nodes of a function rising at most
//! `cot θ` per mm can still be up to √2 steeper (each leg of a cell's right
//! triangle may rise the full `cot θ · cell`), so the mesh is made
//! facet-safe (`make_facets_safe`): each cell is split along the diagonal
//! whose two triangles follow the function (on a plane any split does, on a
//! curved wall with its slack one of the two does), and the few cells where
//! neither does (ridges where cones meet slantwise) have one node lowered by
//! the least amount that brings the cell's facets to the wall angle.
//! Lowering only deepens the cut, so every damaged point stays covered. No
//! facet of the floor is steeper than θ: the walls of the mesh lie between θ
//! and about 1 % flatter by the floor's rim, where the old fixed `cot θ / √2`
//! made them 6.7° flatter everywhere (24.7° for 18°).

use parry3d_f64::query::{Ray, RayCast};
use parry3d_f64::shape::{FeatureId, TriMesh as ParryMesh};
use rayon::prelude::*;

use super::CutShape;
use crate::math::{Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;

/// A floor height field over a regular grid in the tool frame.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightField {
    /// Tool-frame x, y of node (0, 0) (mm).
    pub x0: f64,
    pub y0: f64,
    pub cell_mm: f64,
    pub nx: usize,
    pub ny: usize,
    /// Floor height (tool-frame z) of node (i, j) at `j * nx + i`, never above `cap`.
    pub z: Vec<f64>,
    /// Above the whole nominal: a node at `cap` cuts nothing.
    pub cap: f64,
    /// Top of the envelope solid.
    pub lid: f64,
    /// How cell (i, j) (at `j * (nx − 1) + i`) is split into triangles.
    pub splits: Vec<CellSplit>,
}

/// The triangles of one grid cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CellSplit {
    /// Two triangles on the diagonal (i, j)–(i + 1, j + 1).
    Main,
    /// Two triangles on the diagonal (i + 1, j)–(i, j + 1).
    Anti,
}

/// How much flatter than the wall the cones are near their floor, per mm
/// of cell: the wall's slope at distance d from the cone's axis is
/// `cot θ · (1 − CURVATURE_SLACK · cell / d)`.
///
/// Why: a plane through three nodes of a curved wall samples its slope in
/// two directions at two places, so on a cone of radius d it can be steeper
/// than the wall by a fraction of order cell / d (measured: up to 0.1 % on
/// the walls of a tall cut, 5 % by the floor's rim). Walls exactly at θ have
/// no room for that: each node lowered to fix a facet drags the wall above it
/// down, and on a tall cut those drops add up (13,000 mm of drops and 2 % of
/// extra volume for a side defect cut from above). A slack that follows the
/// curvature absorbs it where it arises and costs only
/// `cot θ · CURVATURE_SLACK · cell · ln(d / r)` of height far out (≈ 0.2 mm
/// at d = 30 mm); a uniformly flatter wall costs more (measured on the same
/// tall cut: 3,890 mm³ with this, 3,894 mm³ with walls 1 % flatter; 0.05
/// leaves the drops adding up again, 0.2 costs more).
const CURVATURE_SLACK: f64 = 0.1;

/// The wall profile of one inverted truncated cone.
#[derive(Debug, Clone, Copy)]
struct ConeWall {
    /// Rise per mm of run far from the axis.
    slope: f64,
    /// Radius of the flat floor.
    floor_radius: f64,
    /// `CURVATURE_SLACK · cell` (≤ half the floor radius), or 0 for no slack.
    bend: f64,
}

impl ConeWall {
    /// Height of the wall above the floor at distance `d` from the axis:
    /// `slope · ((d − r) − bend · ln(d / r))`, whose slope
    /// `slope · (1 − bend / d)` is never above `slope`.
    fn rise(&self, d: f64) -> f64 {
        let r = self.floor_radius;
        if d <= r {
            0.0
        } else {
            self.slope * ((d - r) - self.bend * (d / r).ln())
        }
    }

    /// A distance from the axis beyond which the wall has risen more than
    /// `height` (the slope is at least `slope · (1 − bend / r)`).
    fn reach(&self, height: f64) -> f64 {
        let r = self.floor_radius;
        r + height.max(0.0) / (self.slope * (1.0 - self.bend / r))
    }
}

/// What a floor is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Facets {
    /// A mesh to cut with: no facet steeper than the wall angle.
    AtWallAngle,
    /// Only the node heights count (scoring orientations by columns): the
    /// cells keep the plain split, whose facets may be up to √2 steeper.
    NodesOnly,
}

/// Facets are held this much (relative) below the wall slope, so that the
/// wall-angle check (which allows 1e-6° ≈ 6e-8 relative) still passes after
/// the booleans recompute the faces' normals in F0.
pub const FACET_MARGIN: f64 = 1e-9;

impl HeightField {
    /// The cone floor of `points_in_tool` for a part whose vertices are
    /// `nominal_in_tool`, on cells of `cell_mm` (coarsened to stay within
    /// `max_nodes`). `None` without points.
    pub fn cone_floor(
        points_in_tool: &[Point3],
        nominal_in_tool: &[Point3],
        cut: &CutShape,
        cell_mm: f64,
        max_nodes: usize,
        facets: Facets,
    ) -> Option<HeightField> {
        if points_in_tool.is_empty() || nominal_in_tool.is_empty() {
            return None;
        }
        // The wall slope, a hair under cot θ so that exact walls keep a
        // rounding-proof slack below the facet limit (`FACET_MARGIN`).
        let slope = cut.slope() * (1.0 - 2.0 * FACET_MARGIN);
        let r = cut.floor_radius_mm;
        let mut nmin = nominal_in_tool[0];
        let mut nmax = nominal_in_tool[0];
        for p in nominal_in_tool {
            nmin = nmin.inf(p);
            nmax = nmax.sup(p);
        }
        let top = points_in_tool.iter().map(|p| p.z).fold(nmax.z, f64::max);
        let cap = top + 1.0;
        let lid = cap + 1.0;
        let seeds: Vec<(f64, f64, f64)> = points_in_tool
            .iter()
            .map(|p| (p.x, p.y, p.z - cut.margin_mm))
            .collect();
        let wall = |cell: f64| ConeWall {
            slope,
            floor_radius: r,
            bend: match facets {
                Facets::AtWallAngle => (CURVATURE_SLACK * cell).min(0.5 * r),
                Facets::NodesOnly => 0.0,
            },
        };
        // Support of the cones below the cap, clipped to one cell beyond the
        // part (outside its footprint the envelope cuts nothing).
        let support = |wall: &ConeWall| {
            let mut lo = [f64::INFINITY; 2];
            let mut hi = [f64::NEG_INFINITY; 2];
            for &(x, y, c) in &seeds {
                let rr = wall.reach(cap - c);
                lo = [lo[0].min(x - rr), lo[1].min(y - rr)];
                hi = [hi[0].max(x + rr), hi[1].max(y + rr)];
            }
            (lo, hi)
        };
        let mut cell = cell_mm;
        let (x0, y0, nx, ny) = loop {
            let (lo, hi) = support(&wall(cell));
            let clip_lo = [nmin.x - 2.0 * cell, nmin.y - 2.0 * cell];
            let clip_hi = [nmax.x + 2.0 * cell, nmax.y + 2.0 * cell];
            let a = [lo[0].max(clip_lo[0]), lo[1].max(clip_lo[1])];
            let b = [hi[0].min(clip_hi[0]), hi[1].min(clip_hi[1])];
            if !(a[0] < b[0] && a[1] < b[1]) {
                return None;
            }
            // Nodes on multiples of the cell: reproducible grids.
            let x0 = (a[0] / cell).floor() * cell - cell;
            let y0 = (a[1] / cell).floor() * cell - cell;
            let nx = ((b[0] - x0) / cell).ceil() as usize + 2;
            let ny = ((b[1] - y0) / cell).ceil() as usize + 2;
            if nx.saturating_mul(ny) <= max_nodes.max(16) {
                break (x0, y0, nx, ny);
            }
            cell *= ((nx * ny) as f64 / max_nodes.max(16) as f64).sqrt() * 1.01;
        };
        let wall = wall(cell);

        // (1) Disk stamp: per node the lowest seed whose floor disk covers it.
        let mut order: Vec<usize> = (0..seeds.len()).collect();
        order.sort_by(|&a, &b| seeds[a].1.total_cmp(&seeds[b].1));
        let sorted_y: Vec<f64> = order.iter().map(|&i| seeds[i].1).collect();
        let mut winner: Vec<(f64, u32)> = vec![(f64::INFINITY, u32::MAX); nx * ny];
        winner.par_chunks_mut(nx).enumerate().for_each(|(j, row)| {
            let y = y0 + j as f64 * cell;
            let from = sorted_y.partition_point(|&v| v < y - r);
            let to = sorted_y.partition_point(|&v| v <= y + r);
            for &k in &order[from..to] {
                let (sx, sy, c) = seeds[k];
                let dy = y - sy;
                let half = (r * r - dy * dy).max(0.0).sqrt();
                let i_lo = (((sx - half - x0) / cell).ceil().max(0.0)) as usize;
                let i_hi = (((sx + half - x0) / cell).floor()).min((nx - 1) as f64);
                if i_hi < 0.0 {
                    continue;
                }
                for slot in row.iter_mut().take(i_hi as usize + 1).skip(i_lo) {
                    if c < slot.0 {
                        *slot = (c, k as u32);
                    }
                }
            }
        });
        let mut winners: Vec<u32> = winner
            .iter()
            .filter(|w| w.1 != u32::MAX)
            .map(|w| w.1)
            .collect();
        winners.sort_unstable();
        winners.dedup();
        if winners.is_empty() {
            // Every disk falls between nodes (a cell wider than the mill):
            // stamp all points.
            winners = (0..seeds.len() as u32).collect();
        }

        // (2) Cone stamp of the winners.
        let mut by_y: Vec<(f64, f64, f64, f64)> = winners
            .iter()
            .map(|&k| {
                let (x, y, c) = seeds[k as usize];
                (y, x, c, wall.reach(cap - c))
            })
            .collect();
        by_y.sort_by(|a, b| a.0.total_cmp(&b.0));
        let max_reach = by_y.iter().map(|s| s.3).fold(0.0, f64::max);
        let ys: Vec<f64> = by_y.iter().map(|s| s.0).collect();
        let mut z = vec![cap; nx * ny];
        z.par_chunks_mut(nx).enumerate().for_each(|(j, row)| {
            let y = y0 + j as f64 * cell;
            let from = ys.partition_point(|&v| v < y - max_reach);
            let to = ys.partition_point(|&v| v <= y + max_reach);
            for &(sy, sx, c, rr) in &by_y[from..to] {
                let dy = y - sy;
                if dy.abs() > rr {
                    continue;
                }
                let half = (rr * rr - dy * dy).sqrt();
                let i_lo = (((sx - half - x0) / cell).ceil().max(0.0)) as usize;
                let i_hi = ((sx + half - x0) / cell).floor().min((nx - 1) as f64);
                if i_hi < 0.0 {
                    continue;
                }
                for (i, slot) in row
                    .iter_mut()
                    .enumerate()
                    .take(i_hi as usize + 1)
                    .skip(i_lo)
                {
                    let dx = x0 + i as f64 * cell - sx;
                    let d = (dx * dx + dy * dy).sqrt();
                    let v = c + wall.rise(d);
                    if v < *slot {
                        *slot = v;
                    }
                }
            }
        });
        let mut field = HeightField {
            x0,
            y0,
            cell_mm: cell,
            nx,
            ny,
            z,
            cap,
            lid,
            splits: vec![CellSplit::Main; (nx - 1) * (ny - 1)],
        };
        if facets == Facets::AtWallAngle {
            field.make_facets_safe(cut.slope() * cell);
        }
        Some(field)
    }

    /// Splits every cell so that none of its facets rises more than
    /// `max_rise` per cell length (`cot θ · cell`), lowering nodes where
    /// neither split can.
    ///
    /// A cell's four edge rises `bottom = z10 − z00`, `top = z11 − z01`,
    /// `left = z01 − z00`, `right = z11 − z10` give the gradients (× cell) of
    /// its triangles: (bottom, right) and (top, left) for the main diagonal,
    /// (bottom, left) and (top, right) for the anti-diagonal. Of the splits
    /// within the limit the one with the lower floor is kept (`fit_cell`).
    /// Where neither is (a ridge where two cones meet crosses the cell
    /// slantwise), the node whose lowering brings the steeper triangle to
    /// the limit by the least amount is lowered, and the cells around it are
    /// looked at again (a worklist; nodes only go down, so it ends). With
    /// the walls' curvature slack this is rare: on the generated cases 1 to
    /// 56 lowerings per envelope, and 527 summing to 1.1 mm on a 40 mm deep
    /// cut from above.
    fn make_facets_safe(&mut self, max_rise: f64) {
        let (nx, ny) = (self.nx, self.ny);
        if nx < 2 || ny < 2 {
            return;
        }
        // Lowered nodes go to the stamp's slope: the same slack as the walls.
        let target = max_rise * (1.0 - 2.0 * FACET_MARGIN);
        let accept2 = (max_rise * (1.0 - FACET_MARGIN)).powi(2);
        let cells_x = nx - 1;
        let z = &self.z;
        let first: Vec<Option<CellSplit>> = (0..cells_x * (ny - 1))
            .into_par_iter()
            .map(|c| fit_cell(&cell_corners(z, nx, c % cells_x, c / cells_x), accept2))
            .collect();
        let mut queued = vec![false; first.len()];
        let mut queue = std::collections::VecDeque::new();
        for (c, fit) in first.iter().enumerate() {
            match fit {
                Some(split) => self.splits[c] = *split,
                None => {
                    queued[c] = true;
                    queue.push_back(c);
                }
            }
        }
        // Each lowering is at least a rounding step; bounded all the same
        // (a cell left steep fails the plan's wall check, it does not hang).
        let mut budget = 64 * first.len() + 1024;
        while let Some(c) = queue.pop_front() {
            queued[c] = false;
            let (i, j) = (c % cells_x, c / cells_x);
            let corners = cell_corners(&self.z, nx, i, j);
            if let Some(split) = fit_cell(&corners, accept2) {
                self.splits[c] = split;
                continue;
            }
            let anti = split_rise2(&corners, true) < split_rise2(&corners, false);
            self.splits[c] = if anti {
                CellSplit::Anti
            } else {
                CellSplit::Main
            };
            if budget == 0 {
                break;
            }
            budget -= 1;
            let (node, drop) = lowering(&corners, anti, target);
            let (di, dj) = [(0, 0), (1, 0), (0, 1), (1, 1)][node];
            let (ni, nj) = (i + di, j + dj);
            self.z[nj * nx + ni] -= drop;
            // The (up to) four cells sharing the node.
            for cj in nj.saturating_sub(1)..=nj.min(ny - 2) {
                for ci in ni.saturating_sub(1)..=ni.min(nx - 2) {
                    let k = cj * cells_x + ci;
                    if !queued[k] {
                        queued[k] = true;
                        queue.push_back(k);
                    }
                }
            }
        }
    }

    fn at(&self, i: usize, j: usize) -> f64 {
        self.z[j * self.nx + i]
    }

    #[cfg(test)]
    /// The triangles of cell (i, j) in the tool frame, counter-clockwise seen
    /// from the tool.
    fn cell_facets(&self, i: usize, j: usize) -> Vec<[Point3; 3]> {
        let corners = [
            self.node(i, j),
            self.node(i + 1, j),
            self.node(i, j + 1),
            self.node(i + 1, j + 1),
        ];
        match self.splits[j * (self.nx - 1) + i] {
            CellSplit::Main => vec![
                [corners[0], corners[1], corners[3]],
                [corners[0], corners[3], corners[2]],
            ],
            CellSplit::Anti => vec![
                [corners[0], corners[1], corners[2]],
                [corners[1], corners[3], corners[2]],
            ],
        }
    }

    #[cfg(test)]
    /// Gradient (rise per mm in x and y) of a facet.
    fn gradient(t: &[Point3; 3]) -> (f64, f64) {
        let n = (t[1] - t[0]).cross(&(t[2] - t[0]));
        (-n.x / n.z, -n.y / n.z)
    }

    /// The floor at tool-frame (x, y) on the mesh's triangles; `None` outside the grid.
    pub fn floor_at(&self, x: f64, y: f64) -> Option<f64> {
        let u = (x - self.x0) / self.cell_mm;
        let v = (y - self.y0) / self.cell_mm;
        if !(u >= 0.0 && v >= 0.0) {
            return None;
        }
        let (i, j) = (u.floor() as usize, v.floor() as usize);
        let (i, j) = (
            i.min(self.nx.saturating_sub(2)),
            j.min(self.ny.saturating_sub(2)),
        );
        if i + 1 >= self.nx || j + 1 >= self.ny {
            return None;
        }
        let (fu, fv) = (u - i as f64, v - j as f64);
        if fu > 1.0 + 1e-9 || fv > 1.0 + 1e-9 {
            return None;
        }
        let (f00, f10, f11, f01) = (
            self.at(i, j),
            self.at(i + 1, j),
            self.at(i + 1, j + 1),
            self.at(i, j + 1),
        );
        Some(match self.splits[j * (self.nx - 1) + i] {
            CellSplit::Main if fu >= fv => f00 + fu * (f10 - f00) + fv * (f11 - f10),
            CellSplit::Main => f00 + fv * (f01 - f00) + fu * (f11 - f01),
            CellSplit::Anti if fu + fv <= 1.0 => f00 + fu * (f10 - f00) + fv * (f01 - f00),
            CellSplit::Anti => f11 + (1.0 - fu) * (f01 - f11) + (1.0 - fv) * (f10 - f11),
        })
    }

    /// Whether a tool-frame point is inside the envelope solid.
    pub fn contains_in_tool(&self, p: &Point3) -> bool {
        self.floor_at(p.x, p.y)
            .is_some_and(|f| p.z >= f && p.z <= self.lid)
    }

    /// Tool-frame position of node (i, j).
    pub fn node(&self, i: usize, j: usize) -> Point3 {
        Point3::new(
            self.x0 + i as f64 * self.cell_mm,
            self.y0 + j as f64 * self.cell_mm,
            self.at(i, j),
        )
    }

    /// Volume of `nominal` (in F0) inside the envelope, by columns: the
    /// length of each node's vertical line (tool frame) inside the part
    /// above the floor, times the cell area. For scoring orientations.
    pub fn nominal_volume_above(&self, nominal: &ParryMesh, machine_from_tool: &Isometry3) -> f64 {
        let dir = machine_from_tool * -Vector3::z();
        let area = self.cell_mm * self.cell_mm;
        (0..self.ny)
            .into_par_iter()
            .map(|j| {
                let mut sum = 0.0;
                for i in 0..self.nx {
                    let f = self.at(i, j);
                    if f >= self.cap {
                        continue;
                    }
                    let top = self.node(i, j);
                    let origin = machine_from_tool * Point3::new(top.x, top.y, self.lid);
                    sum += inside_length(nominal, &origin, &dir, self.lid - f);
                }
                sum * area
            })
            .sum()
    }

    /// The closed envelope solid in F0: the floor (facing away from the
    /// tool), walls up the grid's border, a flat lid above the part.
    pub fn solid_mesh(&self, machine_from_tool: &Isometry3) -> TriMesh {
        let (nx, ny) = (self.nx, self.ny);
        let mut vertices: Vec<Point3> = Vec::with_capacity(nx * ny + 2 * (nx + ny));
        for j in 0..ny {
            for i in 0..nx {
                vertices.push(machine_from_tool * self.node(i, j));
            }
        }
        let n = |i: usize, j: usize| (j * nx + i) as u32;
        let mut triangles: Vec<[u32; 3]> = Vec::with_capacity(2 * nx * ny + 8 * (nx + ny));
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                // Facing −z (out of the solid, which lies above): clockwise
                // seen from the tool.
                let corners = [n(i, j), n(i + 1, j), n(i, j + 1), n(i + 1, j + 1)];
                match self.splits[j * (nx - 1) + i] {
                    CellSplit::Main => {
                        triangles.push([corners[0], corners[3], corners[1]]);
                        triangles.push([corners[0], corners[2], corners[3]]);
                    }
                    CellSplit::Anti => {
                        triangles.push([corners[0], corners[2], corners[1]]);
                        triangles.push([corners[1], corners[2], corners[3]]);
                    }
                }
            }
        }
        // Border loop, counter-clockwise seen from the tool.
        let mut border: Vec<(usize, usize)> = Vec::new();
        border.extend((0..nx).map(|i| (i, 0)));
        border.extend((1..ny).map(|j| (nx - 1, j)));
        border.extend((0..nx - 1).rev().map(|i| (i, ny - 1)));
        border.extend((1..ny - 1).rev().map(|j| (0, j)));
        let top_start = vertices.len() as u32;
        for &(i, j) in &border {
            let p = self.node(i, j);
            vertices.push(machine_from_tool * Point3::new(p.x, p.y, self.lid));
        }
        let centre = vertices.len() as u32;
        let mid = Point3::new(
            self.x0 + (nx - 1) as f64 * self.cell_mm / 2.0,
            self.y0 + (ny - 1) as f64 * self.cell_mm / 2.0,
            self.lid,
        );
        vertices.push(machine_from_tool * mid);
        let m = border.len();
        for k in 0..m {
            let k1 = (k + 1) % m;
            let (b0, b1) = (n(border[k].0, border[k].1), n(border[k1].0, border[k1].1));
            let (t0, t1) = (top_start + k as u32, top_start + k1 as u32);
            triangles.push([b0, b1, t1]);
            triangles.push([b0, t1, t0]);
            triangles.push([centre, t0, t1]);
        }
        TriMesh {
            vertices,
            triangles,
        }
    }
}

/// Floor heights of cell (i, j)'s corners: (i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1).
fn cell_corners(z: &[f64], nx: usize, i: usize, j: usize) -> [f64; 4] {
    let k = j * nx + i;
    [z[k], z[k + 1], z[k + nx], z[k + nx + 1]]
}

/// The right triangles of a cell's split, each as (right-angle corner,
/// corner along x from it, corner along y from it), corners numbered as in
/// [`cell_corners`]. The gradient × cell of such a triangle is
/// `(z[x] − z[right], z[y] − z[right])` up to sign.
fn split_triangles(anti: bool) -> [[usize; 3]; 2] {
    if anti {
        // (0,0)(1,0)(0,1) and (1,1)(0,1)(1,0).
        [[0, 1, 2], [3, 2, 1]]
    } else {
        // (1,0)(0,0)(1,1) and (0,1)(1,1)(0,0).
        [[1, 0, 3], [2, 3, 0]]
    }
}

/// Squared rise × cell of the steeper triangle of a split.
fn split_rise2(c: &[f64; 4], anti: bool) -> f64 {
    split_triangles(anti)
        .iter()
        .map(|&[r, x, y]| (c[x] - c[r]).powi(2) + (c[y] - c[r]).powi(2))
        .fold(0.0, f64::max)
}

/// The split of a cell none of whose facets rises more than `√accept2` per
/// cell length: of the two diagonals within it, the one with the lower
/// floor (joining the lower pair of corners); `None` when neither is.
///
/// Why the lower: a cell across the rim of a floor (a mill-wide disk at one
/// damaged point's depth) has corners on the floor and corners up the wall,
/// and its facets lift the rim into the mill's disk, so the mill centred on
/// the floor rests on them above it. The diagonal joining the higher pair
/// spreads a high corner over the whole cell, the lower one over half of
/// it. Measured on the pipeline-made die cavity (noisy scan points, a floor
/// of many such disks): what a 4 mm mill can reach at best (the prepared
/// surface closed by the mill's disk, on 0.025 mm) is 0.248 mm above the
/// prepared part with the lower diagonal, 0.267 mm with the higher; the
/// generated cavity's A grows by 0.2 mm³ (0.05 %).
fn fit_cell(c: &[f64; 4], accept2: f64) -> Option<CellSplit> {
    let main = split_rise2(c, false) <= accept2;
    let anti = split_rise2(c, true) <= accept2;
    match (main, anti) {
        (true, true) if c[1] + c[2] < c[0] + c[3] => Some(CellSplit::Anti),
        (true, _) => Some(CellSplit::Main),
        (false, true) => Some(CellSplit::Anti),
        (false, false) => None,
    }
}

/// The least lowering of one corner of the steeper triangle of a split
/// that brings that triangle within `target` rise per cell: (corner, drop).
///
/// With `a = z[x] − z[r]`, `b = z[y] − z[r]` the triangle is within the limit
/// L when `a² + b² ≤ L²`. Lowering the x corner by δ needs `|b| ≤ L` and
/// gives `a − δ = √(L² − b²)`; the y corner likewise; lowering the
/// right-angle corner adds δ to both: `(a + δ)² + (b + δ)² = L²`, whose
/// smaller root is `(−(a + b) − √(2L² − (a − b)²)) / 2`. When no single
/// corner can do it (an edge alone is steeper than allowed), the edge
/// that is steepest for its length has its upper end brought down to the
/// limit, and the worklist does the rest.
fn lowering(c: &[f64; 4], anti: bool, target: f64) -> (usize, f64) {
    let [r, x, y] = split_triangles(anti)
        .into_iter()
        .max_by(|s, t| {
            let rise = |&[r, x, y]: &[usize; 3]| (c[x] - c[r]).powi(2) + (c[y] - c[r]).powi(2);
            rise(s).total_cmp(&rise(t))
        })
        .unwrap_or([0, 1, 2]);
    let (a, b) = (c[x] - c[r], c[y] - c[r]);
    let l2 = target * target;
    let mut best: Option<(usize, f64)> = None;
    let mut consider = |corner: usize, drop: f64| {
        if drop > 0.0 && drop.is_finite() && best.is_none_or(|(_, d)| drop < d) {
            best = Some((corner, drop));
        }
    };
    if b * b <= l2 {
        consider(x, a - (l2 - b * b).sqrt());
    }
    if a * a <= l2 {
        consider(y, b - (l2 - a * a).sqrt());
    }
    let disc = 2.0 * l2 - (a - b).powi(2);
    if disc >= 0.0 {
        consider(r, (-(a + b) - disc.sqrt()) / 2.0);
    }
    if let Some(found) = best {
        return found;
    }
    // Legs may rise `target`, the hypotenuse `√2 · target`.
    let edges = [
        (x, r, target),
        (y, r, target),
        (x, y, std::f64::consts::SQRT_2 * target),
    ];
    let (p, q, limit) = edges
        .into_iter()
        .max_by(|e, f| {
            let excess = |&(p, q, l): &(usize, usize, f64)| (c[p] - c[q]).abs() / l;
            excess(e).total_cmp(&excess(f))
        })
        .unwrap_or(edges[0]);
    let (high, low) = if c[p] > c[q] { (p, q) } else { (q, p) };
    (
        high,
        (c[high] - c[low] - limit).max(f64::EPSILON * c[high].abs().max(1.0)),
    )
}

/// Length of the ray `origin + t·dir`, 0 ≤ t ≤ `max_t`, inside `mesh`
/// (closed, outward-oriented), for an origin outside it. Entries and exits
/// are told apart by the hit triangle's normal, so a hit on a shared edge
/// counted twice does no harm.
pub(crate) fn inside_length(mesh: &ParryMesh, origin: &Point3, dir: &Vector3, max_t: f64) -> f64 {
    let n_tri = mesh.indices().len() as u32;
    let mut t_from = 0.0;
    let mut entered: Option<f64> = None;
    let mut length = 0.0;
    for _ in 0..256 {
        if t_from >= max_t {
            break;
        }
        let ray = Ray::new(origin + dir * t_from, *dir);
        let Some(hit) = mesh.cast_local_ray_and_get_normal(&ray, max_t - t_from, false) else {
            break;
        };
        let t = t_from + hit.time_of_impact;
        let tri = match hit.feature {
            FeatureId::Face(i) => i % n_tri.max(1),
            _ => 0,
        };
        let entering = mesh
            .triangle(tri)
            .normal()
            .is_some_and(|n| n.dot(dir) < 0.0);
        match (entering, entered) {
            (true, None) => entered = Some(t),
            (false, Some(a)) => {
                length += t - a;
                entered = None;
            }
            _ => {}
        }
        t_from = t + 1e-7;
    }
    if let Some(a) = entered {
        length += max_t - a;
    }
    length
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::strategy::StrategyConfig;

    fn cut() -> CutShape {
        StrategyConfig::default().cut_shape().expect("defaults")
    }

    fn slab() -> Vec<Point3> {
        // A 40 × 40 footprint, 20 high.
        let mut v = Vec::new();
        for &x in &[-20.0, 20.0] {
            for &y in &[-20.0, 20.0] {
                for &z in &[0.0, 20.0] {
                    v.push(Point3::new(x, y, z));
                }
            }
        }
        v
    }

    #[test]
    fn one_point_gives_a_flat_floor_and_walls_at_the_wall_angle() {
        let cut = cut();
        let p = Point3::new(0.0, 0.0, 15.0);
        let f = HeightField::cone_floor(&[p], &slab(), &cut, 0.1, 1_000_000, Facets::AtWallAngle)
            .expect("field");
        // Under the point: its depth less the margin, across the mill's radius.
        for (x, y) in [(0.0, 0.0), (1.9, 0.0), (0.0, -1.9), (1.3, 1.3)] {
            let z = f.floor_at(x, y).expect("inside");
            assert!((z - (15.0 - 0.2)).abs() < 1e-9, "({x}, {y}) -> {z}");
        }
        // 3 mm out (a node): one mm of wall, rising at cot 18° less at most
        // the curvature slack at the rim, not at a flattened slope.
        let z = f.floor_at(3.0, 0.0).expect("inside");
        let exact = 14.8 + cut.slope();
        let flattest = 14.8 + cut.slope() * (1.0 - CURVATURE_SLACK * 0.1 / 2.0);
        assert!(z <= exact && z >= flattest, "{z} vs {exact}");
        // Far out the floor is above the part: nothing is cut.
        assert!(f.floor_at(10.0, 0.0).is_none_or(|z| z >= 20.0));
    }

    #[test]
    fn two_sites_are_two_pits_not_one_bridge() {
        let cut = cut();
        let a = Point3::new(-10.0, 0.0, 19.0);
        let b = Point3::new(10.0, 0.0, 19.0);
        let f =
            HeightField::cone_floor(&[a, b], &slab(), &cut, 0.2, 1_000_000, Facets::AtWallAngle)
                .expect("field");
        assert!(f.floor_at(-10.0, 0.0).expect("in") < 19.0);
        assert!(f.floor_at(10.0, 0.0).expect("in") < 19.0);
        // Half-way between them the floor is above the part's top (z = 20).
        assert!(f.floor_at(0.0, 0.0).is_none_or(|z| z >= 20.0));
    }

    #[test]
    fn no_floor_triangle_is_steeper_than_the_wall() {
        let cut = cut();
        let pts: Vec<Point3> = (0..40)
            .map(|k| {
                let t = k as f64 * 0.37;
                Point3::new(
                    3.0 * t.cos() + 0.1 * k as f64,
                    2.0 * t.sin(),
                    12.0 + (k % 5) as f64,
                )
            })
            .collect();
        let f = HeightField::cone_floor(&pts, &slab(), &cut, 0.25, 1_000_000, Facets::AtWallAngle)
            .expect("field");
        let limit = cut.slope() * (1.0 - FACET_MARGIN / 2.0);
        let mut steepest = 0.0f64;
        for j in 0..f.ny - 1 {
            for i in 0..f.nx - 1 {
                for t in f.cell_facets(i, j).iter() {
                    let (gx, gy) = HeightField::gradient(t);
                    assert!(gx.hypot(gy) <= limit, "cell ({i}, {j}): {}", gx.hypot(gy));
                    steepest = steepest.max(gx.hypot(gy));
                }
            }
        }
        // …and the walls are at the wall angle, not flattened to be safe.
        assert!(steepest >= 0.999 * cut.slope(), "{steepest}");
        for p in &pts {
            assert!(f.contains_in_tool(p), "{p}");
        }
    }

    #[test]
    fn the_solid_is_closed_and_outward() {
        let cut = cut();
        let f = HeightField::cone_floor(
            &[Point3::new(1.0, 2.0, 18.0)],
            &slab(),
            &cut,
            0.5,
            1_000_000,
            Facets::AtWallAngle,
        )
        .expect("field");
        let pose = Isometry3::new(Vector3::new(5.0, 0.0, 1.0), Vector3::new(0.3, -0.2, 0.1));
        let mesh = f.solid_mesh(&pose);
        assert!(mesh.topology().is_watertight(), "{:?}", mesh.topology());
        assert!(mesh.signed_volume() > 0.0);
    }
}
