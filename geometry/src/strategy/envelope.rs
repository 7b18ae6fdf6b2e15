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
//! next to its disk rim is at most as high). The cones rise at `cot θ / √2`
//! so that no facet of the piecewise-linear floor is steeper than θ (see
//! `cone_floor`): the walls of the mesh lie between θ and
//! `atan(√2 · tan θ)` from the axis, the price of an exact facet check.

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
}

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
    ) -> Option<HeightField> {
        if points_in_tool.is_empty() || nominal_in_tool.is_empty() {
            return None;
        }
        // Facet-safe rise: a plane through three grid nodes of a function
        // whose rise is at most s per mm has a gradient of at most √2·s (each
        // leg of the cell's triangle rises ≤ s·cell), so cones stamped at
        // cot θ / √2 give a mesh none of whose facets is steeper than θ.
        let slope = cut.slope() / std::f64::consts::SQRT_2;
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
        let reach = |c: f64| r + (cap - c).max(0.0) / slope;
        // Support of the cones below the cap, clipped to one cell beyond the
        // part (outside its footprint the envelope cuts nothing).
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for &(x, y, c) in &seeds {
            let rr = reach(c);
            lo = [lo[0].min(x - rr), lo[1].min(y - rr)];
            hi = [hi[0].max(x + rr), hi[1].max(y + rr)];
        }
        let mut cell = cell_mm;
        let (x0, y0, nx, ny) = loop {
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
                (y, x, c, reach(c))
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
                    let v = c + (d - r).max(0.0) * slope;
                    if v < *slot {
                        *slot = v;
                    }
                }
            }
        });
        let field = HeightField {
            x0,
            y0,
            cell_mm: cell,
            nx,
            ny,
            z,
            cap,
            lid,
        };
        Some(field)
    }

    fn at(&self, i: usize, j: usize) -> f64 {
        self.z[j * self.nx + i]
    }

    #[cfg(test)]
    /// The two triangles of cell (i, j), as node indices; the first covers
    /// u ≥ v of the cell's local coordinates, the second v > u.
    fn cell_triangles(&self, i: usize, j: usize) -> [[usize; 3]; 2] {
        let n = |a: usize, b: usize| b * self.nx + a;
        [
            [n(i, j), n(i + 1, j), n(i + 1, j + 1)],
            [n(i, j), n(i + 1, j + 1), n(i, j + 1)],
        ]
    }

    #[cfg(test)]
    /// Gradient of a cell triangle of `cell_triangles` (index 0 or 1).
    fn gradient(&self, t: &[usize; 3], first: bool) -> (f64, f64) {
        let h = self.cell_mm;
        let [a, b, c] = [self.z[t[0]], self.z[t[1]], self.z[t[2]]];
        if first {
            // (i,j) (i+1,j) (i+1,j+1)
            ((b - a) / h, (c - b) / h)
        } else {
            // (i,j) (i+1,j+1) (i,j+1)
            ((b - c) / h, (c - a) / h)
        }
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
        Some(if fu >= fv {
            f00 + fu * (f10 - f00) + fv * (f11 - f10)
        } else {
            f00 + fv * (f01 - f00) + fu * (f11 - f01)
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
                // Facing −z (out of the solid, which lies above).
                triangles.push([n(i, j), n(i + 1, j + 1), n(i + 1, j)]);
                triangles.push([n(i, j), n(i, j + 1), n(i + 1, j + 1)]);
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
        let f = HeightField::cone_floor(&[p], &slab(), &cut, 0.1, 1_000_000).expect("field");
        // Under the point: its depth less the margin, across the mill's radius.
        for (x, y) in [(0.0, 0.0), (1.9, 0.0), (0.0, -1.9), (1.3, 1.3)] {
            let z = f.floor_at(x, y).expect("inside");
            assert!((z - (15.0 - 0.2)).abs() < 1e-9, "({x}, {y}) -> {z}");
        }
        // 3 mm out: one mm of wall, rising at the facet-safe cot 18° / √2.
        let z = f.floor_at(3.0, 0.0).expect("inside");
        let exact = 14.8 + cut.slope() / std::f64::consts::SQRT_2;
        assert!((z - exact).abs() < 1e-9, "{z} vs {exact}");
        // Far out the floor is above the part: nothing is cut.
        assert!(f.floor_at(10.0, 0.0).is_none_or(|z| z >= 20.0));
    }

    #[test]
    fn two_sites_are_two_pits_not_one_bridge() {
        let cut = cut();
        let a = Point3::new(-10.0, 0.0, 19.0);
        let b = Point3::new(10.0, 0.0, 19.0);
        let f = HeightField::cone_floor(&[a, b], &slab(), &cut, 0.2, 1_000_000).expect("field");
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
        let f = HeightField::cone_floor(&pts, &slab(), &cut, 0.25, 1_000_000).expect("field");
        let limit = cut.slope() * (1.0 + 1e-9);
        for j in 0..f.ny - 1 {
            for i in 0..f.nx - 1 {
                for (k, t) in f.cell_triangles(i, j).iter().enumerate() {
                    let (gx, gy) = f.gradient(t, k == 0);
                    assert!(gx.hypot(gy) <= limit, "cell ({i}, {j}): {}", gx.hypot(gy));
                }
            }
        }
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
        )
        .expect("field");
        let pose = Isometry3::new(Vector3::new(5.0, 0.0, 1.0), Vector3::new(0.3, -0.2, 0.1));
        let mesh = f.solid_mesh(&pose);
        assert!(mesh.topology().is_watertight(), "{:?}", mesh.topology());
        assert!(mesh.signed_volume() > 0.0);
    }
}
